"""The first pass's sequential loop, compiled by numba (imported only through kernels.py).

The paper's loop over the per-class stencil tables of :func:`cloudmatrix.sweep._class_tables`:
per metaball in processing order, the footprint and disc means, Eq. 3, then the coverage blend
over the footprint. Live stencil entries come first in each table row (footprint, then ring), so
the loops stop at the class's counts and never touch the padding. Per-metaball arrays come in
processing order (rank r is the r-th metaball swept forward), so the loop streams through them
and only the matrix is read at scattered places.
"""

from __future__ import annotations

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
