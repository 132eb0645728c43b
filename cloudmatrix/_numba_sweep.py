"""The first pass's sequential loop, compiled by numba (imported only through kernels.py).

The paper's loop over the per-class stencil tables of :func:`cloudmatrix.sweep._class_tables`:
per metaball in processing order, the footprint and disc means, Eq. 3, then the coverage blend
over the footprint. Live stencil entries come first in each table row (footprint, then ring), so
the loops stop at the class's counts and never touch the padding. Per-metaball arrays come in
processing order (rank r is the r-th metaball swept forward), so the loop streams through them
and only the matrix is read at scattered places. Matrix indices are cast to unsigned
(``np.uint64``): numba then skips the negative-index wraparound, four instructions per read.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numba.core import cgutils
from numba.extending import intrinsic


@intrinsic
def _borrowed(typingctx, arr):
    """``arr`` with a null reference count (meminfo): the soft kernels' inlined helpers incref
    and decref every array they are passed, per metaball, with atomic instructions (full
    barriers on x86); on a null meminfo those are a null check. Safe because the kernel's
    caller holds the arrays for the whole call and nothing keeps the borrowed view."""

    def codegen(context, builder, signature, args):
        ary = context.make_array(signature.args[0])(context, builder, args[0])
        ary.meminfo = cgutils.get_null_value(ary.meminfo.type)
        return ary._getvalue()

    return arr(arr), codegen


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
            v = matrix[np.uint64(base + off[c, k])]
            fp += v * w_fp[c, k]
            disc += v * w_disc[c, k]
        for k in range(nf, n_disc[c]):
            disc += matrix[np.uint64(base + off[c, k])] * w_disc[c, k]
        got = fp * trans[r] + disc * scatter[r]
        for k in range(nf):
            e = np.uint64(base + off[c, k])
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
            e = np.uint64(base + off[c, k])
            v = both[e, 0]
            fp += v * w_fp[c, k]
            fp_beam += both[e, 1] * w_fp[c, k]
            disc += v * w_disc[c, k]
        for k in range(nf, n_disc[c]):
            disc += both[np.uint64(base + off[c, k]), 0] * w_disc[c, k]
        got = fp * trans[r] + disc * scatter[r]
        got_beam = fp_beam * trans[r]
        for k in range(nf):
            e = np.uint64(base + off[c, k])
            w = raw_fp[c, k]
            both[e, 0] += w * (got - both[e, 0])
            both[e, 1] += w * (got_beam - both[e, 1])
        value[r, 0] = got
        value[r, 1] = got_beam
        value[r, 2] = fp



#: exp without a library call, so that the loop over a stencil's reads vectorises: x = k log 2
#: + r (k = round(x / log 2), log 2 in two parts so that r keeps its bits), |r| <= log(2) / 2,
#: exp(r) = 1 + r q(r) with q of degree 9 (a least-squares fit to (exp(r) - 1) / r in relative
#: error, within ~1.2e-15 of exp on that interval; exp(0) = 1 exactly, so an element left at 0
#: reads exactly 0), and 2^k added to the exponent bits (int32, which AVX2 converts in vectors).
#: Valid for |x| <= EXP_RANGE; its arguments are log(seen / SOFT_EPS + 1), between -log 2 and a
#: little above -log(SOFT_EPS) ~ 20.7, and a stencil with one outside takes numpy's exp. (Before:
#: exp(x / 256)^256 by a Taylor series and 8 squarings, 21 operations against 15, ~5e-14.)
EXP_RANGE = 700.0
_LOG2E = 1.4426950408889634
_LN2_HI = 6.93147180369123816490e-01  # fdlibm's split of log 2
_LN2_LO = 1.90821492927058770002e-10
_EXP_Q = (1.000000000000005, 0.49999999999998396, 0.16666666666558433, 0.04166666666800964,
          0.008333333384427637, 0.0013888888571469654, 0.00019841171675250057,
          2.4801862495392674e-05, 2.763965108557281e-06, 2.750379661212136e-07)


@njit(cache=True, nogil=True, inline="always")
def _exp_in_range(x):
    k = np.floor(x * _LOG2E + 0.5)
    r = (x - k * _LN2_HI) - k * _LN2_LO
    c = _EXP_Q
    q = c[9]
    q = q * r + c[8]
    q = q * r + c[7]
    q = q * r + c[6]
    q = q * r + c[5]
    q = q * r + c[4]
    q = q * r + c[3]
    q = q * r + c[2]
    q = q * r + c[1]
    q = q * r + c[0]
    p = 1.0 + r * q
    bits = np.float64(p).view(np.int64) + (np.int64(np.int32(k)) << 52)
    return np.int64(bits).view(np.float64)


#: the soft sweep re-refers the stored log changes to the current depth when it has moved this
#: many soft depths past the reference (keeps exp((at - z) / h) a per-metaball factor without
#: overflow)
RENORMALISE = 20.0

# log without a library call, so that the rim writes' logs vectorise: y = 2^k m with m in
# [sqrt(1/2), sqrt(2)) (k from y's bits minus those of sqrt(1/2), through an int64 view),
# log m = 2 atanh(s), s = (m - 1) / (m + 1), |s| < 0.172, its odd series to s^19 (truncation
# < 1e-17). For positive normal y; within ~4e-15 of log up to 1e10 (its arguments here are
# light / SOFT_EPS + 1, times at most 2, and at least 1/2, see below).
_LOG_OFF = 0x3FE6A09E667F3BCD  # the bits of sqrt(1/2)
_LOG_TERMS = tuple(2.0 / (2 * j + 1) for j in range(10))
_LN2 = float(np.log(2.0))


@njit(cache=True, nogil=True, inline="always")
def _log_positive(y):
    bits = np.float64(y).view(np.int64)
    k = (bits - _LOG_OFF) >> 52
    m = np.int64(bits - (k << 52)).view(np.float64)
    s = (m - 1.0) / (m + 1.0)
    s2 = s * s
    t = _LOG_TERMS
    p = t[9]
    p = p * s2 + t[8]
    p = p * s2 + t[7]
    p = p * s2 + t[6]
    p = p * s2 + t[5]
    p = p * s2 + t[4]
    p = p * s2 + t[3]
    p = p * s2 + t[2]
    p = p * s2 + t[1]
    p = p * s2 + t[0]
    return np.float64(np.int32(k)) * _LN2 + s * p


# The soft order's state, ``state`` (cells, 2 m) for m matrices (the light, then with m = 2 the
# unscattered beam), in the log domain and in units of SOFT_EPS (light v / eps, so the
# reference's eps is 1 here and its incident light 1 is ``top`` = 1 / eps): per element and
# matrix l = log(v + 1) (columns 0..m-1) and the recent writers' log change referred to the
# depth ``zref`` (m..2m-1), one cache line for all; v = expm1(l), taken once after the sweep
# (an element left at 0 stays exactly 0). With x = the change undone (min(change * exp((zref -
# z) / h), log 2), the reference's soft_seen), a read is one exp: seen + 1 = exp(l - x); a
# full-coverage write none: the new light is far = min(G e^x, R (v + 1), top + 1) - 1 (G = I_p
# + 1, R = SOFT_MAX_WRITE, ``log_ratio`` its log), so log(far + 1) = min(log G + x, l + log R,
# log(top + 1)); a rim write (coverage w) one log: log(v + 1 + w (far - v)) = x + log(s + w (G
# - s)), s = seen + 1, where G e^x is the smallest of the three (else log(u + w (far + 1 - u)),
# u = s e^x = v + 1). The reference loop's change log((new + eps) / (v +
# eps)) is then the new log minus the old. Per metaball the kernels gather x and l - x into
# contiguous scratch, take the exps and the weighted sums in one loop that vectorises, write
# the full-coverage entries (the first ``n_full`` of a class's footprint), then the rim's
# logs, again in one vectorised loop. Scratch rows per matrix j: 3 j (x), 3 j + 1 (l - x),
# 3 j + 2 (seen + 1); row 6 the rim's log arguments, 7 + j the rim's new logs. Since l >= 0
# and x <= log 2, seen + 1 >= 1/2, so I_p + 1 and the rim's log arguments are >= 1/2 too.
SCRATCH_ROWS = 9
#: the rim logs' vector width (AVX2: four doubles): :func:`_rim_logs` runs in whole vectors, so
#: the scratch rows are LANES - 1 longer than the widest stencil
LANES = 4


@njit(cache=True, nogil=True, inline="always")
def _renormalise(state, m, q):
    """Refer every stored log change to a new depth (``q`` = exp((zref - z) / h))."""
    for e in range(state.shape[0]):
        for j in range(m, 2 * m):
            state[e, j] *= q


@njit(cache=True, nogil=True, inline="always")
def _gather(state, base, off, c, start, count, j, m, q, cap, xs, ts, lo, hi, low):
    """Matrix ``j``'s undone change x and l - x for stencil entries start..count-1
    into ``xs``, ``ts``; returns the lowest and highest of the latter (with ``lo``, ``hi``) and
    the lowest x (with ``low``)."""
    for k in range(start, count):
        e = np.uint64(base + off[c, k])
        x = min(state[e, m + j] * q, cap)
        t = state[e, j] - x
        xs[k] = x
        ts[k] = t
        lo = min(lo, t)
        hi = max(hi, t)
        low = min(low, x)
    return lo, hi, low


@njit(cache=True, nogil=True, inline="always")
def _seen_sums(ts, ss, w_a, w_b, c, count, in_range):
    """ss[:count] = exp(ts[:count]) (seen + 1); returns the sums of seen weighted by rows
    ``c`` of ``w_a`` and ``w_b``."""
    sum_a = 0.0
    sum_b = 0.0
    if in_range:
        for k in range(count):
            s = _exp_in_range(ts[k])
            ss[k] = s
            sum_a += (s - 1.0) * w_a[c, k]
            sum_b += (s - 1.0) * w_b[c, k]
    else:
        for k in range(count):
            ss[k] = np.exp(ts[k])
        for k in range(count):
            sum_a += (ss[k] - 1.0) * w_a[c, k]
            sum_b += (ss[k] - 1.0) * w_b[c, k]
    return sum_a, sum_b


@njit(cache=True, nogil=True, inline="always")
def _seen_sum(ts, ss, w, c, count, in_range):
    """:func:`_seen_sums` with one weight table."""
    total = 0.0
    if in_range:
        for k in range(count):
            s = _exp_in_range(ts[k])
            ss[k] = s
            total += (s - 1.0) * w[c, k]
    else:
        for k in range(count):
            ss[k] = np.exp(ts[k])
        for k in range(count):
            total += (ss[k] - 1.0) * w[c, k]
    return total


@njit(cache=True, nogil=True, inline="always")
def _write_full(state, base, off, c, count, j, m, xs, log_got, log_top, log_ratio, inv_q):
    """Matrix ``j``'s coverage-1 writes (stencil entries 0..count-1): no transcendental."""
    for k in range(count):
        e = np.uint64(base + off[c, k])
        a = min(log_got + xs[k], state[e, j] + log_ratio, log_top)
        state[e, m + j] += (a - state[e, j]) * inv_q
        state[e, j] = a


@njit(cache=True, nogil=True, inline="always")
def _rim_logs_branchy(ss, xs, ts, raw_fp, c, start, count, got_eps, log_got, log_top, top,
                      log_ratio, arg, lg):
    """lg[k] = log(new v + 1) after the matrix's rim write, k in start..count-1, entry by
    entry (:func:`_rim_logs`; numpy's exp where an x is outside the fast one's range)."""
    for k in range(start, count):
        s, x, w = ss[k], xs[k], raw_fp[c, k]
        if log_got + x <= log_top and log_got <= ts[k] + log_ratio:
            arg[k] = s + w * (got_eps - s)
            lg[k] = x
        else:  # the value seen from far behind is capped (incident light, most brightening)
            ex = _exp_in_range(x) if x >= -EXP_RANGE else np.exp(x)  # x <= log 2 here
            u = s * ex
            far = min(top + 1.0, got_eps * ex, u * np.exp(log_ratio))
            arg[k] = u + w * (far - u)
            lg[k] = 0.0
    rim, out = arg[start:count], lg[start:count]  # a range(start, count) loop does not vectorise
    for i in range(rim.shape[0]):
        out[i] += _log_positive(rim[i])


@njit(cache=True, nogil=True, inline="always")
def _rim_logs(ss, xs, ts, raw_fp, c, start, count, got_eps, log_got, log_top, top, log_ratio,
              arg, lg, low):
    """lg[k] = log(new v + 1) after the matrix's rim write, k in start..count-1 (see above;
    ``low``: at most the least x among them). Both cases' log arguments are taken for every
    entry and one is picked, in one loop that vectorises: the capped case is ~40 % of a compact
    cloud's rim entries, a branch the CPU mispredicts. Where an x is outside the fast exp's
    range, :func:`_rim_logs_branchy`, the same entry by entry."""
    grow = np.exp(log_ratio)
    # whole vectors: the lanes past count take what the scratch and the table hold there
    # (finite) and write past it, where nothing reads (the scratch is LANES - 1 wider)
    end = min(start + (count - start + LANES - 1) // LANES * LANES, raw_fp.shape[1])
    s_r, x_r, t_r, w_r = ss[start:end], xs[start:end], ts[start:end], raw_fp[c, start:end]
    out = lg[start:end]  # a range(start, count) loop does not vectorise
    if low < -EXP_RANGE:
        _rim_logs_branchy(ss, xs, ts, raw_fp, c, start, count, got_eps, log_got, log_top, top,
                          log_ratio, arg, lg)
        return
    for i in range(s_r.shape[0]):
        s, x = s_r[i], x_r[i]
        plain = (log_got + x <= log_top) & (log_got <= t_r[i] + log_ratio)
        ex = _exp_in_range(x)
        u = s * ex
        far = min(top + 1.0, got_eps * ex, u * grow)
        a = s + w_r[i] * (got_eps - s) if plain else u + w_r[i] * (far - u)
        out[i] = (x if plain else 0.0) + _log_positive(a)


@njit(cache=True, nogil=True, inline="always")
def _write_rim(state, base, off, c, start, count, j, m, lg, inv_q):
    for k in range(start, count):
        e = np.uint64(base + off[c, k])
        state[e, m + j] += (lg[k] - state[e, j]) * inv_q
        state[e, j] = lg[k]


@njit(cache=True, nogil=True, error_model="numpy", fastmath=True)
def sweep_soft(state, depth, soft_depth, centre, cls, off, w_fp, w_disc, raw_fp, n_fp, n_disc,
               n_full, trans, scatter, value, reverse, top, max_log_gain, log_ratio, scratch):
    """:func:`sweep` with the soft order of ``cloudmatrix.sweep.soft_seen`` / ``soft_write``, one
    matrix (``state`` (cells, 2), see above). Depth is non-decreasing in processing order, so
    instead of each element's write depth the loop keeps every change referred to one depth
    ``zref``: a metaball at z sees it times exp((zref - z) / h), one factor per metaball (the
    reference loop's exp((at - z) / h) per element, which it clips at exp(-40)). ``scratch``
    (SCRATCH_ROWS, widest stencil); ``value`` (ranks, 3) gets I_p, 0 and the light arriving at
    p."""
    state, depth, centre, cls, off = (_borrowed(state), _borrowed(depth), _borrowed(centre),
                                      _borrowed(cls), _borrowed(off))
    w_fp, w_disc, raw_fp, n_fp, n_disc = (_borrowed(w_fp), _borrowed(w_disc), _borrowed(raw_fp),
                                          _borrowed(n_fp), _borrowed(n_disc))
    n_full, trans, scatter, value, scratch = (_borrowed(n_full), _borrowed(trans),
                                              _borrowed(scatter), _borrowed(value),
                                              _borrowed(scratch))
    n = centre.shape[0]
    sign = -1.0 if reverse else 1.0
    inv_h = 1.0 / soft_depth
    log_top = np.log(top + 1.0)
    zref = sign * depth[n - 1 if reverse else 0]
    xs, ts, ss, arg, lg = scratch[0], scratch[1], scratch[2], scratch[6], scratch[7]
    for i in range(n):
        r = n - 1 - i if reverse else i
        c = cls[r]
        base = centre[r]
        nf, nd, nfu = n_fp[c], n_disc[c], n_full[c]
        z = sign * depth[r]
        if z - zref > RENORMALISE * soft_depth:
            _renormalise(state, 1, np.exp((zref - z) * inv_h))
            zref = z
        q = np.exp((zref - z) * inv_h)
        lo, hi, low = _gather(state, base, off, c, 0, nd, 0, 1, q, max_log_gain, xs, ts, 0.0,
                              0.0, 0.0)
        fp, disc = _seen_sums(ts, ss, w_fp, w_disc, c, nd, lo >= -EXP_RANGE and hi <= EXP_RANGE)
        got = fp * trans[r] + disc * scatter[r]
        got_eps = got + 1.0
        log_got = np.log(got_eps)
        inv_q = 1.0 / q
        _write_full(state, base, off, c, nfu, 0, 1, xs, log_got, log_top, log_ratio, inv_q)
        _rim_logs(ss, xs, ts, raw_fp, c, nfu, nf, got_eps, log_got, log_top, top, log_ratio,
                  arg, lg, low)
        _write_rim(state, base, off, c, nfu, nf, 0, 1, lg, inv_q)
        value[r, 0] = got
        value[r, 2] = fp


@njit(cache=True, nogil=True, error_model="numpy", fastmath=True)
def sweep_soft_with_beam(state, depth, soft_depth, centre, cls, off, w_fp, w_disc, raw_fp, n_fp,
                         n_disc, n_full, trans, scatter, value, reverse, top, max_log_gain,
                         log_ratio, scratch):
    """:func:`sweep_soft` over the light and the unscattered beam (``state`` (cells, 4)): the
    beam's Eq. 3 is T_p times its footprint mean. ``value`` gets I_p, D_p and the light
    arriving at p."""
    state, depth, centre, cls, off = (_borrowed(state), _borrowed(depth), _borrowed(centre),
                                      _borrowed(cls), _borrowed(off))
    w_fp, w_disc, raw_fp, n_fp, n_disc = (_borrowed(w_fp), _borrowed(w_disc), _borrowed(raw_fp),
                                          _borrowed(n_fp), _borrowed(n_disc))
    n_full, trans, scatter, value, scratch = (_borrowed(n_full), _borrowed(trans),
                                              _borrowed(scatter), _borrowed(value),
                                              _borrowed(scratch))
    n = centre.shape[0]
    sign = -1.0 if reverse else 1.0
    inv_h = 1.0 / soft_depth
    log_top = np.log(top + 1.0)
    zref = sign * depth[n - 1 if reverse else 0]
    xs0, ts0, ss0, xs1, ts1, ss1 = scratch[0], scratch[1], scratch[2], scratch[3], scratch[4], scratch[5]
    arg, lg0, lg1 = scratch[6], scratch[7], scratch[8]
    for i in range(n):
        r = n - 1 - i if reverse else i
        c = cls[r]
        base = centre[r]
        nf, nd, nfu = n_fp[c], n_disc[c], n_full[c]
        z = sign * depth[r]
        if z - zref > RENORMALISE * soft_depth:
            _renormalise(state, 2, np.exp((zref - z) * inv_h))
            zref = z
        q = np.exp((zref - z) * inv_h)
        lo = 0.0
        hi = 0.0
        low = 0.0
        for k in range(nf):  # both matrices' footprint in one pass
            e = np.uint64(base + off[c, k])
            x0 = min(state[e, 2] * q, max_log_gain)
            x1 = min(state[e, 3] * q, max_log_gain)
            t0 = state[e, 0] - x0
            t1 = state[e, 1] - x1
            xs0[k] = x0
            xs1[k] = x1
            ts0[k] = t0
            ts1[k] = t1
            lo = min(lo, min(t0, t1))
            hi = max(hi, max(t0, t1))
            low = min(low, min(x0, x1))
        lo, hi, low = _gather(state, base, off, c, nf, nd, 0, 2, q, max_log_gain, xs0, ts0, lo,
                              hi, low)
        in_range = lo >= -EXP_RANGE and hi <= EXP_RANGE
        fp0, disc = _seen_sums(ts0, ss0, w_fp, w_disc, c, nd, in_range)
        fp1 = _seen_sum(ts1, ss1, w_fp, c, nf, in_range)
        got0 = fp0 * trans[r] + disc * scatter[r]
        got1 = fp1 * trans[r]
        g0, g1 = got0 + 1.0, got1 + 1.0
        l0, l1 = np.log(g0), np.log(g1)
        inv_q = 1.0 / q
        for k in range(nfu):  # both matrices' full-coverage writes in one pass
            e = np.uint64(base + off[c, k])
            a0 = min(l0 + xs0[k], state[e, 0] + log_ratio, log_top)
            a1 = min(l1 + xs1[k], state[e, 1] + log_ratio, log_top)
            state[e, 2] += (a0 - state[e, 0]) * inv_q
            state[e, 3] += (a1 - state[e, 1]) * inv_q
            state[e, 0] = a0
            state[e, 1] = a1
        _rim_logs(ss0, xs0, ts0, raw_fp, c, nfu, nf, g0, l0, log_top, top, log_ratio, arg,
                  lg0, low)
        _rim_logs(ss1, xs1, ts1, raw_fp, c, nfu, nf, g1, l1, log_top, top, log_ratio, arg,
                  lg1, low)
        for k in range(nfu, nf):
            e = np.uint64(base + off[c, k])
            state[e, 2] += (lg0[k] - state[e, 0]) * inv_q
            state[e, 3] += (lg1[k] - state[e, 1]) * inv_q
            state[e, 0] = lg0[k]
            state[e, 1] = lg1[k]
        value[r, 0] = got0
        value[r, 1] = got1
        value[r, 2] = fp0
