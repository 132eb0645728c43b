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



#: exp without a library call, so that the loop over a stencil's gains vectorises: exp(x) =
#: exp(x / 256)^256, the Taylor series of exp(x / 256) to degree 11 (truncation < 1e-18 where
#: |x| <= EXP_RANGE), squared 8 times (rounding grows to ~5e-14 relative). Gains are undone log
#: changes, at most log 2 and rarely below -20 (the light's change from 1 to SOFT_EPS); those
#: below -EXP_RANGE take numpy's exp instead.
EXP_RANGE = 45.0
_TAYLOR = tuple(1.0 / float(np.prod(np.arange(1, n + 1))) for n in range(12))


@njit(cache=True, nogil=True, inline="always")
def _exp_in_range(x):
    t = _TAYLOR
    y = x * (1.0 / 256.0)
    p = t[11]
    p = p * y + t[10]
    p = p * y + t[9]
    p = p * y + t[8]
    p = p * y + t[7]
    p = p * y + t[6]
    p = p * y + t[5]
    p = p * y + t[4]
    p = p * y + t[3]
    p = p * y + t[2]
    p = p * y + t[1]
    p = p * y + t[0]
    for _ in range(8):
        p *= p
    return p


@njit(cache=True, nogil=True, inline="always")
def _gains(undone, gain, inverse, count, lowest):
    """gain[:count] = exp(undone[:count]) and ``inverse`` its reciprocal; ``lowest`` is
    min(undone[:count], 0)."""
    for k in range(count):
        g = _exp_in_range(undone[k])
        gain[k] = g
        inverse[k] = 1.0 / g
    if lowest < -EXP_RANGE:
        for k in range(count):
            if undone[k] < -EXP_RANGE:
                gain[k] = np.exp(undone[k])
                inverse[k] = 1.0 / gain[k]


#: the soft sweep re-refers the stored log changes to the current depth when it has moved this
#: many soft depths past the reference (keeps exp((at - z) / h) a per-metaball factor without
#: overflow)
RENORMALISE = 20.0


# The soft order's state, ``state`` (cells, 3 m) for m matrices (the light, then with m = 2 the
# unscattered beam): per element and matrix its light v (columns 0..m-1), its recent writers' log
# change referred to the depth ``zref`` (m..2m-1) and log(v + eps) (2m..3m-1), one cache line for
# all. Keeping log(v + eps) makes a full-coverage write free of transcendentals: there the new
# light is far = min(G g - eps, 1) (G = I_p + eps, g the gain undone, from the read), so
# log(new + eps) = min(log G + log g, log(1 + eps)), and the reference loop's change
# log((new + eps) / (v + eps)) is that minus the stored log(v + eps). Per metaball the kernels
# gather the log changes undone (``scratch`` rows 0 and 3: light, beam), take their exp and its
# reciprocal in one loop over contiguous scratch (rows 1, 2 and 4, 5), then sum and write: the
# full-coverage entries (the first ``n_full`` of a class's footprint) without a branch.


@njit(cache=True, nogil=True, inline="always")
def _renormalise(state, m, q):
    """Refer every stored log change to a new depth (``q`` = exp((zref - z) / h))."""
    for e in range(state.shape[0]):
        for j in range(m, 2 * m):
            state[e, j] *= q


@njit(cache=True, nogil=True, inline="always")
def _undone(state, base, off, c, count, j, m, q, cap, out):
    """The log change that matrix ``j``'s first ``count`` stencil elements undo, into ``out``;
    returns the lowest (or 0)."""
    lowest = 0.0
    for k in range(count):
        x = min(state[base + off[c, k], m + j] * q, cap)
        out[k] = x
        lowest = min(lowest, x)
    return lowest


@njit(cache=True, nogil=True, inline="always")
def _write(state, e, j, m, w, got_eps, gain, inv_q, eps):
    """soft_write for matrix ``j`` at element ``e`` with coverage ``w`` (``got_eps`` = I_p +
    eps)."""
    far = min(got_eps * gain - eps, 1.0)
    old = state[e, j]
    new = old + w * (far - old)
    log_new = np.log(new + eps)
    state[e, m + j] += (log_new - state[e, 2 * m + j]) * inv_q
    state[e, 2 * m + j] = log_new
    state[e, j] = new


@njit(cache=True, nogil=True, inline="always")
def _write_full(state, e, j, m, got_eps, log_got_eps, undone, gain, inv_q, eps, log_top):
    """:func:`_write` where the coverage is 1: no log (see above)."""
    new = min(got_eps * gain - eps, 1.0)
    log_new = min(log_got_eps + undone, log_top)
    state[e, m + j] += (log_new - state[e, 2 * m + j]) * inv_q
    state[e, 2 * m + j] = log_new
    state[e, j] = new


@njit(cache=True, nogil=True, error_model="numpy", fastmath=True)
def sweep_soft(state, depth, soft_depth, centre, cls, off, w_fp, w_disc, raw_fp, n_fp, n_disc,
               n_full, trans, scatter, value, reverse, eps, max_log_gain, scratch):
    """:func:`sweep` with the soft order of ``cloudmatrix.sweep.soft_seen`` / ``soft_write``, one
    matrix (``state`` (cells, 3), see above). Depth is non-decreasing in processing order, so
    instead of each element's write depth the loop keeps every change referred to one depth
    ``zref``: a metaball at z sees it times exp((zref - z) / h), one factor per metaball (the
    reference loop's exp((at - z) / h) per element, which it clips at exp(-40)). ``scratch``
    (6, widest stencil); ``value`` (ranks, 3) gets I_p, 0 and the light arriving at p."""
    n = centre.shape[0]
    sign = -1.0 if reverse else 1.0
    inv_h = 1.0 / soft_depth
    log_top = np.log(1.0 + eps)
    zref = sign * depth[n - 1 if reverse else 0]
    undone, gain, inverse = scratch[0], scratch[1], scratch[2]
    for i in range(n):
        r = n - 1 - i if reverse else i
        c = cls[r]
        base = centre[r]
        nf, nd = n_fp[c], n_disc[c]
        z = sign * depth[r]
        if z - zref > RENORMALISE * soft_depth:
            _renormalise(state, 1, np.exp((zref - z) * inv_h))
            zref = z
        q = np.exp((zref - z) * inv_h)
        lowest = _undone(state, base, off, c, nd, 0, 1, q, max_log_gain, undone)
        _gains(undone, gain, inverse, nd, lowest)
        fp = 0.0
        disc = 0.0
        for k in range(nd):
            seen = (state[base + off[c, k], 0] + eps) * inverse[k] - eps
            fp += seen * w_fp[c, k]  # 0 past the footprint
            disc += seen * w_disc[c, k]
        got = fp * trans[r] + disc * scatter[r]
        got_eps = got + eps
        log_got_eps = np.log(got_eps)
        inv_q = 1.0 / q
        for k in range(n_full[c]):
            _write_full(state, base + off[c, k], 0, 1, got_eps, log_got_eps, undone[k], gain[k],
                        inv_q, eps, log_top)
        for k in range(n_full[c], nf):
            _write(state, base + off[c, k], 0, 1, raw_fp[c, k], got_eps, gain[k], inv_q, eps)
        value[r, 0] = got
        value[r, 2] = fp


@njit(cache=True, nogil=True, error_model="numpy", fastmath=True)
def sweep_soft_with_beam(state, depth, soft_depth, centre, cls, off, w_fp, w_disc, raw_fp, n_fp,
                         n_disc, n_full, trans, scatter, value, reverse, eps, max_log_gain,
                         scratch):
    """:func:`sweep_soft` over the light and the unscattered beam (``state`` (cells, 6)): the
    beam's Eq. 3 is T_p times its footprint mean. ``value`` gets I_p, D_p and the light
    arriving at p."""
    n = centre.shape[0]
    sign = -1.0 if reverse else 1.0
    inv_h = 1.0 / soft_depth
    log_top = np.log(1.0 + eps)
    zref = sign * depth[n - 1 if reverse else 0]
    undone0, gain0, inverse0 = scratch[0], scratch[1], scratch[2]
    undone1, gain1, inverse1 = scratch[3], scratch[4], scratch[5]
    for i in range(n):
        r = n - 1 - i if reverse else i
        c = cls[r]
        base = centre[r]
        nf, nd = n_fp[c], n_disc[c]
        z = sign * depth[r]
        if z - zref > RENORMALISE * soft_depth:
            _renormalise(state, 2, np.exp((zref - z) * inv_h))
            zref = z
        q = np.exp((zref - z) * inv_h)
        lowest0 = 0.0
        lowest1 = 0.0
        for k in range(nf):  # both matrices' log changes undone, one pass
            e = base + off[c, k]
            x0 = min(state[e, 2] * q, max_log_gain)
            x1 = min(state[e, 3] * q, max_log_gain)
            undone0[k] = x0
            undone1[k] = x1
            lowest0 = min(lowest0, x0)
            lowest1 = min(lowest1, x1)
        for k in range(nf, nd):
            x0 = min(state[base + off[c, k], 2] * q, max_log_gain)
            undone0[k] = x0
            lowest0 = min(lowest0, x0)
        _gains(undone0, gain0, inverse0, nd, lowest0)
        _gains(undone1, gain1, inverse1, nf, lowest1)
        fp0 = 0.0
        fp1 = 0.0
        disc = 0.0
        for k in range(nf):
            e = base + off[c, k]
            seen0 = (state[e, 0] + eps) * inverse0[k] - eps
            fp0 += seen0 * w_fp[c, k]
            fp1 += ((state[e, 1] + eps) * inverse1[k] - eps) * w_fp[c, k]
            disc += seen0 * w_disc[c, k]
        for k in range(nf, nd):
            disc += ((state[base + off[c, k], 0] + eps) * inverse0[k] - eps) * w_disc[c, k]
        got0 = fp0 * trans[r] + disc * scatter[r]
        got1 = fp1 * trans[r]
        got0_eps, got1_eps = got0 + eps, got1 + eps
        log0, log1 = np.log(got0_eps), np.log(got1_eps)
        inv_q = 1.0 / q
        for k in range(n_full[c]):
            e = base + off[c, k]
            _write_full(state, e, 0, 2, got0_eps, log0, undone0[k], gain0[k], inv_q, eps, log_top)
            _write_full(state, e, 1, 2, got1_eps, log1, undone1[k], gain1[k], inv_q, eps, log_top)
        for k in range(n_full[c], nf):
            e = base + off[c, k]
            w = raw_fp[c, k]
            _write(state, e, 0, 2, w, got0_eps, gain0[k], inv_q, eps)
            _write(state, e, 1, 2, w, got1_eps, gain1[k], inv_q, eps)
        value[r, 0] = got0
        value[r, 1] = got1
        value[r, 2] = fp0
