"""The first pass's sequential loop, compiled by numba (imported only through kernels.py).

The paper's loop over the per-class stencil tables of :func:`cloudmatrix.sweep._class_tables`:
per metaball in processing order, the footprint and disc means, Eq. 3, then the coverage blend
over the footprint. Live stencil entries come first in each table row (footprint, then ring), so
the loops stop at the class's counts and never touch the padding. Per-metaball arrays come in
processing order (rank r is the r-th metaball swept forward), so the loop streams through them
and only the matrix is read at scattered places.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def sweep(matrix, centre, cls, off, w_fp, w_disc, raw_fp, n_fp, n_disc, trans, scatter, value,
          reverse):
    """Eq. 3 for every rank, first to last (last to first if ``reverse``); ``matrix`` (flat)
    updated in place, I_p written to ``value`` (by rank)."""
    n = centre.shape[0]
    for i in range(n):
        r = n - 1 - i if reverse else i
        c = cls[r]
        base = centre[r]
        nf = n_fp[c]
        fp = 0.0
        disc = 0.0
        for k in range(nf):
            v = matrix[base + off[c, k]]
            fp += v * w_fp[c, k]
            disc += v * w_disc[c, k]
        for k in range(nf, n_disc[c]):
            disc += matrix[base + off[c, k]] * w_disc[c, k]
        got = fp * trans[r] + disc * scatter[r]
        for k in range(nf):
            e = base + off[c, k]
            matrix[e] += raw_fp[c, k] * (got - matrix[e])
        value[r] = got


@njit(cache=True, nogil=True)
def sweep_with_beam(both, centre, cls, off, w_fp, w_disc, raw_fp, n_fp, n_disc, trans, scatter,
                    value, reverse):
    """:func:`sweep` over ``both`` (cells, 2): the matrix beside the unscattered beam (Eq. 3
    without its scattering term), one cache line for the two. ``value`` (ranks, 3) gets I_p,
    D_p and the light arriving at p (the footprint mean, I_{p-1})."""
    n = centre.shape[0]
    for i in range(n):
        r = n - 1 - i if reverse else i
        c = cls[r]
        base = centre[r]
        nf = n_fp[c]
        fp = 0.0
        fp_beam = 0.0
        disc = 0.0
        for k in range(nf):
            e = base + off[c, k]
            v = both[e, 0]
            fp += v * w_fp[c, k]
            fp_beam += both[e, 1] * w_fp[c, k]
            disc += v * w_disc[c, k]
        for k in range(nf, n_disc[c]):
            disc += both[base + off[c, k], 0] * w_disc[c, k]
        got = fp * trans[r] + disc * scatter[r]
        got_beam = fp_beam * trans[r]
        for k in range(nf):
            e = base + off[c, k]
            w = raw_fp[c, k]
            both[e, 0] += w * (got - both[e, 0])
            both[e, 1] += w * (got_beam - both[e, 1])
        value[r, 0] = got
        value[r, 1] = got_beam
        value[r, 2] = fp



#: below this size exp(x) and log(1 + x) are their Taylor series (error < x^4 / 4 ~ 1e-17):
#: most of the soft sweep's changes seen are long decayed, and its writes far from the rim small
SMALL = 1e-4


@njit(cache=True, nogil=True, inline="always")
def _exp_small(x):
    if abs(x) < SMALL:
        return 1.0 + x * (1.0 + x * (0.5 + x / 6.0))
    return np.exp(x)


@njit(cache=True, nogil=True, inline="always")
def _log1p_small(x):
    if abs(x) < SMALL:
        return x * (1.0 - x * (0.5 - x / 3.0))
    return np.log1p(x)


#: the soft sweep re-refers the stored log changes to the current depth when it has moved this
#: many soft depths past the reference (keeps exp((at - z) / h) a per-metaball factor without
#: overflow)
RENORMALISE = 20.0


@njit(cache=True, nogil=True)
def sweep_soft(mats, logs, depth, soft_depth, centre, cls, off, w_fp, w_disc, raw_fp, n_fp,
               n_disc, trans, scatter, value, reverse, eps, max_log_gain, gains):
    """:func:`sweep` with the soft order of ``cloudmatrix.sweep.soft_seen`` / ``soft_write``:
    ``mats`` (cells, m) holds the light (column 0) and, with m = 2, the unscattered beam;
    ``logs`` (cells, m) their recent writers' log change. Depth is non-decreasing in processing
    order, so instead of each element's write depth the loop keeps every change referred to one
    depth ``zref``: a metaball at z sees it times exp((zref - z) / h), one factor per metaball
    (the reference loop's exp((at - z) / h) per element, which it clips at exp(-40)).
    ``gains`` is scratch (widest footprint, m); ``value`` (ranks, 3) gets I_p, D_p and the light
    arriving at p."""
    n = centre.shape[0]
    m = mats.shape[1]
    sign = -1.0 if reverse else 1.0
    zref = sign * depth[n - 1 if reverse else 0]
    for i in range(n):
        r = n - 1 - i if reverse else i
        c = cls[r]
        base = centre[r]
        nf = n_fp[c]
        z = sign * depth[r]
        if z - zref > RENORMALISE * soft_depth:
            q = np.exp((zref - z) / soft_depth)
            for e in range(logs.shape[0]):
                for j in range(m):
                    logs[e, j] *= q
            zref = z
        q = np.exp((zref - z) / soft_depth)
        fp0 = 0.0
        fp1 = 0.0
        disc = 0.0
        for k in range(n_disc[c]):
            e = base + off[c, k]
            for j in range(m if k < nf else 1):
                decayed = logs[e, j] * q
                gain = _exp_small(min(decayed, max_log_gain))
                seen = (mats[e, j] + eps) / gain - eps
                if j == 0:
                    disc += seen * w_disc[c, k]
                if k < nf:
                    gains[k, j] = gain
                    if j == 0:
                        fp0 += seen * w_fp[c, k]
                    else:
                        fp1 += seen * w_fp[c, k]
        got0 = fp0 * trans[r] + disc * scatter[r]
        got1 = fp1 * trans[r]
        for k in range(nf):
            e = base + off[c, k]
            w = raw_fp[c, k]
            for j in range(m):
                far = min(((got0 if j == 0 else got1) + eps) * gains[k, j] - eps, 1.0)
                old = mats[e, j]
                new = old + w * (far - old)
                mats[e, j] = new
                # the change so far, referred to z, plus this write's; stored referred to zref
                logs[e, j] = logs[e, j] + _log1p_small((new - old) / (old + eps)) / q
        value[r, 0] = got0
        value[r, 1] = got1
        value[r, 2] = fp0
