"""The light a metaball's own sample misses: its own layer (docs/algorithm.md, "The light does
not depend on the metaball size").

The sweep gives each metaball the light its footprint reads times its own transmittance. Two
things make that depend on the metaball size, and both are corrected here, outside the sweep
(the sweep's matrix, what the metaballs further on read, is not changed):

- **Its own layer.** The soft order hides a writer at equal depth completely, so a metaball sees
  none of the neighbours beside it, whose Gaussians put half their column above its centre. Its
  sample gets, per neighbour j, j's column optical depth at its centre (``tau0_j exp(-d^2 /
  (2 sigma_j^2))``, d the lateral distance) times the share of it that lies nearer the light and
  the soft order hides: ``Phi(dz / sigma_j) - (1 - exp(-dz / h))`` (the second term only for dz >
  0, j nearer the light by dz; h the soft depth). The sum over neighbours is clamped at >= 0
  (the term only adds what the order hides). Continuous in the light direction and the same in
  any processing order.
- **As the matrix would show it.** The matrix shows a reader a write over its footprint as the
  footprint's *mean* of transmittances, so a dense write darkens what follows by at most the
  footprint weights' self-overlap q = sum(w^2) / sum(w) (the anti-aliased edge keeps the rest):
  the hidden depth X is taken as one more such write, ``-log(1 - q (1 - exp(-X / q)))`` (X
  where it is thin, at most ``-log(1 - q)`` where it is dense). Summed as depths, eight dense
  overlapping metaballs came out darkest toward the light.
- **Its own half column.** The write spreads the metaball's column mass over its discrete
  footprint (mean optical depth ``tau_mean``, mass exact on the matrix); at its centre it lies
  ``tau0 / 2`` deep in itself, so its sample gets ``tau0 / 2 - tau_mean`` more.

The neighbour pairs (all j within PAIR_RADII of j's radius) are found once per cloud and kept
(:data:`_PAIRS`, like light_gradient's geometry), so a relight pays one pass over the pairs.
"""

from __future__ import annotations

import math
import threading

import numpy as np

from . import kernels
from ._value_cache import ValueCache
from .light_gradient import _first, _grid, _reach

#: A pair counts within PAIR_RADII sqrt(r_i^2 + r_j^2) (1.7 radii for equal ones: the writer's
#: column averaged over the reader's footprint is exp(-2.9) of its peak there), faded out over
#: the last TAPER of that distance so that a pair coming into reach as a cloud moves does not
#: jump.
PAIR_RADII = 1.2
TAPER = 0.2
#: Exponents below -this count as exp(-EXP_FLOOR) ~ 3e-20 (the compiled loop's exp is valid to
#: +-45, :func:`cloudmatrix._numba_sweep._exp_in_range`).
EXP_FLOOR = 44.0
#: Abramowitz & Stegun 7.1.26 (|error| < 1.5e-7): erf(x) = 1 - poly(t) exp(-x^2), t = 1 / (1 +
#: P x), x >= 0; the same in the NumPy path and the compiled loop.
_ERF_P = 0.3275911
_ERF_A = (0.254829592, -0.284496736, 1.421413741, -1.453152027, 1.061405429)


def _pairs_loop(centers, radii, ijk, dims, cell, first, limit, s0, p0, src, dst):
    """Pairs (writer, reader) with |c_i - c_j|^2 < limit^2 (r_i^2 + r_j^2), in positions of the
    cell-sorted arrays, from metaball ``s0`` on, written from ``p0``: each unordered pair is
    found once, by the larger metaball (ties: the lower position), within limit sqrt 2 r of
    it, and written both ways; only the cells that ball reaches are looked at. Returns (the
    metaball it stopped at, pairs written): stopped before N where ``src`` is full."""
    p = p0
    lim2 = limit * limit
    for s in range(s0, centers.shape[0]):
        rs = radii[s]
        ball2 = 2.0 * lim2 * rs * rs
        k = int(math.ceil(math.sqrt(ball2) / cell))
        cx, cy, cz = centers[s, 0], centers[s, 1], centers[s, 2]
        mark = p
        for gx in range(ijk[s, 0] - k, ijk[s, 0] + k + 1):
            ex = max(abs(gx - ijk[s, 0]) - 1, 0) * cell  # the nearest a centre in it can be
            for gy in range(ijk[s, 1] - k, ijk[s, 1] + k + 1):
                ey = max(abs(gy - ijk[s, 1]) - 1, 0) * cell
                left = ball2 - ex * ex - ey * ey
                if left <= 0.0:
                    continue
                kz = min(int(math.ceil(math.sqrt(left) / cell)), k)
                row = (gx * dims[1] + gy) * dims[2]
                for c in range(first[row + ijk[s, 2] - kz], first[row + ijk[s, 2] + kz + 1]):
                    if p + 2 > src.shape[0]:
                        return s, mark  # s again from its first pair, in a longer array
                    rc = radii[c]
                    d0 = centers[c, 0] - cx
                    d1 = centers[c, 1] - cy
                    d2 = centers[c, 2] - cz
                    # c's own search finds it where c is larger (or c is s); written always,
                    # kept where it counts: no branch to mispredict
                    keep = (((rc < rs) | ((rc == rs) & (c > s)))
                            & (d0 * d0 + d1 * d1 + d2 * d2 < lim2 * (rs * rs + rc * rc)))
                    src[p] = s
                    dst[p] = c
                    src[p + 1] = c
                    dst[p + 1] = s
                    p += 2 * keep
    return centers.shape[0], p


def _by_reader_loop(src, dst, n, out_src, start):
    """The pairs sorted by reader, each reader's writers ascending (as the NumPy path's
    argsort): two stable counting sorts, by writer and then by reader; fills ``out_src`` and
    ``start`` (N + 1, zeros on entry)."""
    count = np.zeros(n + 1, np.int64)
    for p in range(src.shape[0]):
        count[src[p] + 1] += 1
    for i in range(n):
        count[i + 1] += count[i]
    by_src, dst_by_src = np.empty_like(src), np.empty_like(dst)
    for p in range(src.shape[0]):
        q = count[src[p]]
        by_src[q] = src[p]
        dst_by_src[q] = dst[p]
        count[src[p]] = q + 1
    for p in range(dst.shape[0]):
        start[dst[p] + 1] += 1
    for i in range(n):
        start[i + 1] += start[i]
    fill = start[:n].copy()
    for p in range(dst_by_src.shape[0]):
        out_src[fill[dst_by_src[p]]] = by_src[p]
        fill[dst_by_src[p]] += 1


def _terms_loop(centers, radii, src, dst, limit, taper, offset, amp, inv_wide, inv_width):
    """:func:`_pair_terms` pair by pair (the compiled path; same arithmetic, double
    precision, stored single)."""
    for p in range(src.shape[0]):
        j, i = src[p], dst[p]
        x0 = centers[i, 0] - centers[j, 0]
        x1 = centers[i, 1] - centers[j, 1]
        x2 = centers[i, 2] - centers[j, 2]
        sigma2 = (0.5 * radii[j]) ** 2
        wide2 = sigma2 + (0.5 * radii[i]) ** 2
        reach = limit * 2.0 * np.sqrt(wide2)
        u = min(max((np.sqrt(x0 * x0 + x1 * x1 + x2 * x2) / reach - 1 + taper) / taper, 0.0), 1.0)
        fade = 1.0 - u * u * (3.0 - 2.0 * u)
        offset[p, 0], offset[p, 1], offset[p, 2] = x0, x1, x2
        amp[p] = fade * sigma2 / wide2
        inv_wide[p] = 0.5 / wide2
        inv_width[p] = 1.0 / np.sqrt(2.0 * sigma2)


def _pair_terms(centers, radii, src, dst):
    """Per pair (writer j, reader i): c_i - c_j, sigma_j^2 / w^2 times the fade near the
    pair's reach, 1 / (2 w^2), 1 / (sigma_j sqrt 2), w^2 = sigma_j^2 + sigma_i^2; single
    precision (halves the memory a relight streams through; 1e-7 relative)."""
    m = len(src)
    loop = kernels.compiled(_terms_loop)
    if loop is not None:
        terms = (np.empty((m, 3), np.float32), np.empty(m, np.float32),
                 np.empty(m, np.float32), np.empty(m, np.float32))
        loop(centers, radii, src, dst, PAIR_RADII, TAPER, *terms)
        return terms
    offset = centers[dst] - centers[src]
    sigma2, wide2 = (0.5 * radii[src]) ** 2, (0.5 * radii[src]) ** 2 + (0.5 * radii[dst]) ** 2
    reach = PAIR_RADII * 2.0 * np.sqrt(wide2)
    u = np.clip((np.sqrt(np.einsum("ij,ij->i", offset, offset)) / reach - 1 + TAPER) / TAPER, 0, 1)
    fade = 1.0 - u * u * (3.0 - 2.0 * u)
    return (offset.astype(np.float32), (fade * sigma2 / wide2).astype(np.float32),
            (0.5 / wide2).astype(np.float32), (1.0 / np.sqrt(2.0 * sigma2)).astype(np.float32))


def _pairs_numpy(centers, radii):
    """The same pairs in NumPy: for each cell offset within the largest reach, the candidates."""
    cell, ijk, dims, order, sorted_keys = _grid(centers, radii)
    keys = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    reach = int(_reach(radii, cell).max())
    span = np.arange(-reach, reach + 1)
    ox, oy, oz = np.meshgrid(span, span, span, indexing="ij")
    src, dst = [], []
    for off in ((ox * dims[1] + oy) * dims[2] + oz).ravel():
        start = np.searchsorted(sorted_keys, keys + off, side="left")
        count = np.searchsorted(sorted_keys, keys + off, side="right") - start
        s = np.repeat(np.arange(len(centers)), count)
        local = np.arange(len(s)) - np.repeat(np.cumsum(count) - count, count)
        c = order[np.repeat(start, count) + local]
        x = centers[c] - centers[s]
        d = np.einsum("ij,ij->i", x, x)
        keep = ((d < PAIR_RADII**2 * (radii[s] ** 2 + radii[c] ** 2)) & (c != s)
                & (d < 4.0 * radii[s] ** 2))  # what s's own search (2 r_s) reaches
        back = keep & (d >= 4.0 * radii[c] ** 2)
        src += [s[keep], c[back]]
        dst += [c[keep], s[back]]
    return np.concatenate(src), np.concatenate(dst)


#: The compiled finder's cells: the largest metaball's search radius (limit sqrt 2 r) over
#: this. Light_gradient's cells (2/3 of the smallest radius) made the 24k cumulus' search
#: look up ~80 rows of cells a metaball in a 10 MB table, most of them empty; 2 took it from
#: 62 to 45 ms (the compact cloud's: 169 to 168; 3 would give 57 and 146).
CELLS_PER_REACH = 2.0


def _pair_grid(centers, radii):
    """(cell size, integer cells (N, 3), dims, order sorted by cell key, sorted keys), as
    light_gradient's grid with CELLS_PER_REACH cells across the largest search radius and a
    margin of that many cells (a search never wraps to another row)."""
    reach = PAIR_RADII * math.sqrt(2.0) * float(radii.max())
    cell = reach / CELLS_PER_REACH
    margin = int(math.ceil(reach / cell)) + 1
    ijk = np.floor((centers - centers.min(0)) / cell).astype(np.int64) + margin
    dims = ijk.max(0) + margin + 1
    keys = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    order = np.argsort(keys, kind="stable")
    return cell, ijk, dims, order, keys[order]


def _pairs_compiled(loop, centers, radii):
    """(writer, reader) index arrays from the compiled finder, unordered; the arrays grow
    where a cloud has more pairs than guessed and the search goes on where it stopped."""
    cell, ijk, dims, order, sorted_keys = _pair_grid(centers, radii)
    args = (centers[order], radii[order], ijk[order], dims, cell, _first(sorted_keys, dims),
            PAIR_RADII)
    src = dst = np.empty(0, np.int64)
    s, p = 0, 0
    while s < len(centers):
        grown = max(2 * len(src), 32 * len(centers) + 64)
        src, dst = np.resize(src, grown), np.resize(dst, grown)
        s, p = loop(*args, s, p, src, dst)
    return order[src[:p]], order[dst[:p]]


#: The pairs of the last clouds: a relight of the same metaballs only changes the light. Four,
#: as the fixed sky keeps: a scene's clouds relit in turn (the live handler) each keep theirs.
_PAIRS = ValueCache(kept=4)
_PAIRS_LOCK = threading.Lock()


def pairs(centers, radii):
    """Every pair that counts, sorted by reader, from the cache when the same centres and radii
    were seen before: (writer j, reader i, c_i - c_j, sigma_j^2 / w^2, 1 / (2 w^2), 1 / (sigma_j
    sqrt 2), where each reader's pairs start (N + 1)), w^2 = sigma_j^2 + sigma_i^2 (the first
    times the fade near the pair's reach). One search at a time: the fixed sky's worker thread
    and the caller's ask for the same cloud's pairs at once on a cold frame (searching twice, they
    cost twice, and their two entries evicted the cache's other clouds)."""
    found = _PAIRS.get((centers, radii))
    if found is None:
        with _PAIRS_LOCK:
            found = _PAIRS.get((centers, radii))  # the other thread may have found them
            if found is None:
                found = _searched_pairs(centers, radii)
                _PAIRS.put((centers, radii), (), found)
    return found


def _searched_pairs(centers, radii):
    n = len(centers)
    loop = kernels.compiled(_pairs_loop)
    if loop is None:
        src, dst = _pairs_numpy(centers, radii)
        # the same pairs in the same order from either finder (keys unique: each pair once)
        by_reader = np.argsort(dst * np.int64(n) + src)
        src, dst = src[by_reader], dst[by_reader]
        start = np.zeros(n + 1, np.int64)
        np.cumsum(np.bincount(dst, minlength=n), out=start[1:])
    else:
        src, dst = _pairs_compiled(loop, centers, radii)
        src_by_reader, start = np.empty_like(src), np.zeros(n + 1, np.int64)
        kernels.compiled(_by_reader_loop)(src, dst, n, src_by_reader, start)
        src, dst = src_by_reader, np.repeat(np.arange(n), np.diff(start))
    return (src.astype(np.int32), dst, *_pair_terms(centers, radii, src, dst), start)


# Per pair, j the writer and i the reader, a = (c_i - c_j) . the light's axis (how much nearer
# the light j lies), l^2 = |c_i - c_j|^2 - a^2 (lateral): j's column averaged over i's footprint
# (a disc of radius 2 sigma_i, whose second moment is a Gaussian's of sigma_i) is tau0_j
# (sigma_j^2 / w^2) exp(-l^2 / (2 w^2)), w^2 = sigma_j^2 + sigma_i^2 (the matrix's own mean, so a
# coaxial column adds up as the sweep's footprint means do); its share beyond |a| along the axis
# is 1 - Phi(t sqrt 2) = erfc(t) / 2 = poly(k) exp(-t^2) / 2, t = |a| / (sigma_j sqrt 2) (A&S
# 7.1.26). The hidden share: Phi less what the soft order shows, 1 - exp(-a / h), where j is
# nearer (a > 0), so exp(-a / h) - erfc(t) / 2; erfc(t) / 2 where it is deeper. Two exps a pair.


def _hidden_loop(start, src, offset, amp, inv_wide, inv_width, axis, per_ball, tau0, inv_h,
                 out, back):
    """``out[i]`` = the sum of its writers' hidden columns (pairs ``start[i]:start[i + 1]``),
    ``back[i]`` the same for the sweep the other way with the same soft depth (the reverse's
    nearer writers are the forward's deeper ones: the same exps). Double precision, as
    :func:`_hidden_numpy`; no branch in the pair loop, so that it vectorises (a flag for
    another reverse soft depth there, even loop-invariant, cost 40 %: :func:`_compiled`)."""
    a1, a2, a3, a4, a5 = _ERF_A
    for i in range(out.shape[0]):
        b = i if per_ball else 0
        u0, u1, u2 = axis[b, 0], axis[b, 1], axis[b, 2]
        total = 0.0
        total_back = 0.0
        for p in range(start[i], start[i + 1]):
            x0, x1, x2 = np.float64(offset[p, 0]), np.float64(offset[p, 1]), np.float64(offset[p, 2])
            a = x0 * u0 + x1 * u1 + x2 * u2
            lateral = max(x0 * x0 + x1 * x1 + x2 * x2 - a * a, 0.0) * np.float64(inv_wide[p])
            t = abs(a) * np.float64(inv_width[p])
            k = 1.0 / (1.0 + _ERF_P * t)
            tail = 0.5 * ((((a5 * k + a4) * k + a3) * k + a2) * k + a1) * k * _exp(
                max(-lateral - t * t, -EXP_FLOOR))
            nearer = _exp(max(-lateral - abs(a) * inv_h, -EXP_FLOOR)) - tail
            weight = tau0[src[p]] * np.float64(amp[p])
            total += weight * (nearer if a > 0 else tail)
            total_back += weight * (nearer if a < 0 else tail)
        out[i] = total
        back[i] = total_back


def _hidden_numpy(src, dst, offset, amp, inv_wide, inv_width, axis, tau0, inv_h, inv_h_back,
                  n):
    """:func:`_hidden_loop` in NumPy: (forward, reverse or None)."""
    offset, amp, inv_wide, inv_width = (np.asarray(v, np.float64)
                                        for v in (offset, amp, inv_wide, inv_width))
    a = offset @ axis[0] if len(axis) == 1 else np.einsum("ij,ij->i", offset, axis[dst])
    lateral = np.maximum(np.einsum("ij,ij->i", offset, offset) - a * a, 0.0) * inv_wide
    t = np.abs(a) * inv_width
    k = 1.0 / (1.0 + _ERF_P * t)
    a1, a2, a3, a4, a5 = _ERF_A
    tail = 0.5 * ((((a5 * k + a4) * k + a3) * k + a2) * k + a1) * k * np.exp(
        np.maximum(-lateral - t * t, -EXP_FLOOR))
    weight = tau0[src] * amp

    def total(inv, nearer_side):
        nearer = np.exp(np.maximum(-lateral - np.abs(a) * inv, -EXP_FLOOR)) - tail
        return np.bincount(dst, weight * np.where(nearer_side, nearer, tail), n)

    back = None if inv_h_back is None else total(inv_h_back, a < 0)
    return total(inv_h, a > 0), back


_LOOP: list = []
_LOOP_LOCK = threading.Lock()


def _exp(x):
    return math.exp(x)


def _compiled():
    """:func:`_hidden_loop` compiled by numba with fastmath and the sweep's vectorisable exp
    (once per process), or None where numba cannot be imported. Locked: the fixed sky's
    worker thread may ask while the caller's thread is compiling it."""
    with _LOOP_LOCK:
        if not _LOOP:
            _LOOP.append(_compile_hidden_loop())
        return _LOOP[0]


def _compile_hidden_loop():
    if not kernels.available():
        return None
    import numba

    from . import _numba_sweep

    global _exp
    _exp = _numba_sweep._exp_in_range
    return numba.njit(cache=True, nogil=True, fastmath=True, error_model="numpy")(_hidden_loop)


def hidden_depth(centers, radii, tau0, axis, soft_depth, back_soft_depth=None, overlap=None):
    """Per metaball, the optical depth of its neighbours' columns above its centre that the
    soft order of depth ``soft_depth`` hides from it (>= 0; 0 everywhere for the sharp order).
    ``axis``: the direction the sweep runs, (3,) or per metaball (N, 3) (a point light's;
    the sweep's depth difference is then taken along it). With ``back_soft_depth``, returns
    (forward, the same for the sweep running the other way with that soft depth: the sky's).
    ``overlap``: each reader's footprint self-overlap on the sweep's matrix
    (:func:`cloudmatrix.sweep.footprint_overlap`); the depth is then as that matrix would show
    it (:func:`as_shown`)."""
    n = len(centers)
    src, dst, offset, amp, inv_wide, inv_width, start = pairs(centers, radii) if n > 1 else (
        (None,) * 7)
    axis = np.ascontiguousarray(axis, np.float64).reshape(-1, 3)
    tau0 = np.ascontiguousarray(tau0, np.float64)

    def inverse(h):
        return 0.0 if h is None or h <= 0 else 1.0 / h

    inv_h, inv_back = inverse(soft_depth), inverse(back_soft_depth)
    out, back = np.zeros(n), np.zeros(n if back_soft_depth is not None else 0)
    loop = _compiled()
    if n < 2:
        pass
    elif loop is not None and kernels.active() == "numba":
        given = (start, src, offset, amp, inv_wide, inv_width)
        if back_soft_depth is None:
            back = np.zeros(n)  # computed with the forward, not returned
        loop(*given, axis, len(axis) > 1, tau0, inv_h, out, back)
        if back_soft_depth is not None and inv_back != inv_h:  # its own pass, the axis turned
            loop(*given, -axis, len(axis) > 1, tau0, inv_back, back, np.zeros(n))
    else:
        out, got = _hidden_numpy(src, dst, offset, amp, inv_wide, inv_width, axis, tau0, inv_h,
                                 None if back_soft_depth is None else inv_back, n)
        back = back if got is None else got
    out = as_shown(_sharp_is_zero(out, soft_depth), overlap)
    if back_soft_depth is None:
        return out
    return out, as_shown(_sharp_is_zero(back, back_soft_depth), overlap)


def as_shown(hidden, overlap):
    """Optical depth ``hidden`` as a write over a footprint of self-overlap ``overlap`` (0 <
    q <= 1) shows it to the footprint's mean read: -log(1 - q (1 - exp(-hidden / q))); the same
    to first order, at most -log(1 - q) (Jensen: the matrix reads a mean of transmittances).
    Unchanged without ``overlap``."""
    if overlap is None:
        return hidden
    return -np.log1p(-overlap * -np.expm1(-hidden / overlap))


def _sharp_is_zero(hidden, soft_depth):
    """Clamped at >= 0; nothing hidden by the sharp order."""
    return np.zeros(len(hidden)) if soft_depth <= 0 else np.maximum(hidden, 0.0)
