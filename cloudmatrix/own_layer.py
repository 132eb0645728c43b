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
(:data:`_PAIRS`, like light_gradient's geometry), so a relight pays one pass over the pairs;
each unordered pair is kept once and passed once for both its directions (docs/performance.md:
the sums in another order than over ordered pairs, within ~1e-15; the terms the same).
"""

from __future__ import annotations

import math
import sys
import threading
from typing import NamedTuple

import numpy as np

from . import kernels
from ._value_cache import ValueCache
from .light_gradient import _grid, _reach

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
#: The pass's vector width in pairs (AVX2: eight floats, its pair terms are float32): each
#: reader's pairs are passed in whole vectors (:func:`_hidden_loop`).
LANES = 8


def _reader_pairs_loop(centers, radii, ijk, dims, cell, first, limit, taper, s0, p0, start,
                       src, terms):
    """Each unordered pair once: reader i's partners j > i with |c_i - c_j|^2 < limit^2 (r_i^2
    + r_j^2) and the terms of both directions (:func:`_pair_terms`), all in positions of the
    cell-sorted arrays, from reader ``s0`` on, written from ``p0``: reader i's pairs are
    ``start[i]:start[i + 1]``, so they need no sort. The metaballs of one cell share their
    candidates: those after the cell's first in the cells within limit sqrt(r^2 + r_max^2) of
    the cell (r its largest radius) that lie within their own reach of the readers' box,
    gathered once into contiguous scratch, which each of them then scans; the terms of the
    cell's pairs then in one loop (:func:`_pair_terms_loop`). Returns the reader it stopped at
    (N when done; before N where ``src`` is full: that reader again, in longer arrays)."""
    n = centers.shape[0]
    p = p0
    lim2 = limit * limit
    r_max = radii.max() if n else 0.0
    sigma2 = (0.5 * radii) ** 2  # per metaball: the pair's terms (the same arithmetic)
    cand = np.empty((5, 1024))  # candidates: x, y, z, r^2, sigma^2 (rows); cand_id: positions
    cand_id = np.empty(1024, np.int64)
    dist2, keep = np.empty(1024), np.empty(1024, np.bool_)  # per candidate, for one reader
    kept = np.empty(1024, np.int64)
    near = np.empty((3, 4096))  # the cell's pairs: sigma_j^2, sigma_i^2, distance^2 (rows)
    box = np.empty((2, 3))
    s = s0
    while s < n:
        end = s + 1  # the readers in s's cell (from s)
        while end < n and (ijk[end, 0] == ijk[s, 0]) & (ijk[end, 1] == ijk[s, 1]) & (
                ijk[end, 2] == ijk[s, 2]):
            end += 1
        r_cell = radii[s:end].max()
        for a in range(3):  # the readers' box: a candidate counts within its reach of it
            box[0, a], box[1, a] = centers[s:end, a].min(), centers[s:end, a].max()
        m = _cell_candidates(centers, radii, sigma2, ijk[s], dims, cell, first,
                             lim2 * (r_cell * r_cell + r_max * r_max), s + 1, cand, cand_id,
                             box, lim2, r_cell * r_cell)
        if m < 0:  # scratch too short
            cand, cand_id = np.empty((5, -2 * m)), np.empty(-2 * m, np.int64)
            continue
        if m > kept.shape[0]:
            dist2, keep = np.empty(2 * m), np.empty(2 * m, np.bool_)
            kept = np.empty(2 * m, np.int64)
        if (end - s) * m > near.shape[1]:
            near = np.empty((3, 2 * (end - s) * m))
        p_cell = p
        for i in range(s, end):
            start[i] = p
            if p + m > src.shape[0]:  # i again from its first pair, in longer arrays
                _pair_terms_loop(near, p_cell, p, limit, taper, terms)
                return i
            count = _reader_writers(centers[i], radii[i] * radii[i], lim2, i, cand, cand_id, m,
                                    dist2, keep, kept)
            own = sigma2[i]
            for t in range(count):  # the kept partners' offsets; what their terms need
                q, at = kept[t], p - p_cell + t
                src[p + t] = cand_id[q]
                terms[0, p + t] = centers[i, 0] - cand[0, q]
                terms[1, p + t] = centers[i, 1] - cand[1, q]
                terms[2, p + t] = centers[i, 2] - cand[2, q]
                near[0, at], near[1, at], near[2, at] = cand[4, q], own, dist2[q]
            p += count
        _pair_terms_loop(near, p_cell, p, limit, taper, terms)
        s = end
    start[n] = p
    return n


def _pair_terms_loop(near, lo, hi, limit, taper, terms):
    """The rows 3-5 of ``terms[:, lo:hi]`` from ``near`` (:func:`_reader_pairs_loop`: per pair
    from ``lo`` on, sigma_j^2, sigma_i^2 and the squared distance). No branch and each row a
    view of its own, so that it vectorises (compiled with numpy's error model: the divisions and
    square roots four at a time); a pair inside its taper has u < 0, so its fade comes out 1.0
    exactly, as :func:`_pair_terms` has it."""
    wide_j, own, dist2 = near[0], near[1], near[2]
    inv_wide, amp, amp_back = terms[3, lo:hi], terms[4, lo:hi], terms[5, lo:hi]
    for t in range(hi - lo):
        wide2 = wide_j[t] + own[t]
        reach = limit * 2.0 * np.sqrt(wide2)
        u = min(max((np.sqrt(dist2[t]) / reach - 1 + taper) / taper, 0.0), 1.0)
        fade = 1.0 - u * u * (3.0 - 2.0 * u)
        inv_wide[t] = 0.5 / wide2
        amp[t] = fade * wide_j[t] / wide2
        amp_back[t] = fade * own[t] / wide2


def _reader_writers(at, r2, lim2, i, cand, cand_id, m, dist2, keep, kept):
    """Which of the m candidates count for the reader at ``at`` (radius^2 ``r2``, position
    i; only those after it): their squared distances into ``dist2``, their indices into
    ``kept``; returns how many. The distances in a loop of their own (it vectorises), then the
    indices."""
    for q in range(m):
        x0 = at[0] - cand[0, q]
        x1 = at[1] - cand[1, q]
        x2 = at[2] - cand[2, q]
        dist2[q] = x0 * x0 + x1 * x1 + x2 * x2
        keep[q] = (dist2[q] < lim2 * (r2 + cand[3, q])) & (cand_id[q] > i)
    count = 0
    for q in range(m):  # written always, kept where it counts: no branch
        kept[count] = q
        count += keep[q]
    return count


def _cell_candidates(centers, radii, sigma2, at, dims, cell, first, reach2, after, cand,
                     cand_id, box, lim2, r2):
    """Into ``cand`` (x, y, z, r^2, sigma^2 by row) and ``cand_id``: every metaball j from
    position ``after`` on in the cells whose box lies within sqrt(reach2) of the box of cell
    ``at`` (a disc of columns, each column's rows contiguous in the sorted order) that lies
    within its own reach of the readers' ``box`` (lower and upper corner by row): squared
    distance < lim2 (r2 + r_j^2), r2 the readers' largest squared radius. No reader of the box
    can count a j beyond that (each rounding step is monotone: the reader's own test in the
    same arithmetic gives at least as much), so the readers find the same pairs in the same
    order from fewer candidates. Returns how many, or minus the count needed where the scratch
    is too short."""
    k = int(math.ceil(math.sqrt(reach2) / cell))
    b00, b01, b02, b10, b11, b12 = box[0, 0], box[0, 1], box[0, 2], box[1, 0], box[1, 1], box[1, 2]
    m = 0
    for gx in range(at[0] - k, at[0] + k + 1):
        ex = max(abs(gx - at[0]) - 1, 0) * cell  # the nearest two points of the boxes can be
        for gy in range(at[1] - k, at[1] + k + 1):
            ey = max(abs(gy - at[1]) - 1, 0) * cell
            left = reach2 - ex * ex - ey * ey
            if left <= 0.0:
                continue
            kz = min(int(math.ceil(math.sqrt(left) / cell)), k)
            row = (gx * dims[1] + gy) * dims[2] + at[2]
            lo, hi = max(first[row - kz], after), first[row + kz + 1]
            if hi <= lo:
                continue
            if m + hi - lo > cand.shape[1]:
                return -(m + hi - lo) - _rest(first, dims, at, k)
            for c in range(lo, hi):  # written always, kept where it counts: no branch
                x0, x1, x2 = centers[c, 0], centers[c, 1], centers[c, 2]
                rc2 = radii[c] * radii[c]
                d0 = max(max(b00 - x0, x0 - b10), 0.0)
                d1 = max(max(b01 - x1, x1 - b11), 0.0)
                d2 = max(max(b02 - x2, x2 - b12), 0.0)
                cand[0, m], cand[1, m], cand[2, m] = x0, x1, x2
                cand[3, m] = rc2
                cand[4, m] = sigma2[c]
                cand_id[m] = c
                m += np.int64(d0 * d0 + d1 * d1 + d2 * d2 < lim2 * (r2 + rc2))
    return m


def _rest(first, dims, at, k):
    """An upper bound on the metaballs in the (2k + 1)^3 cells around cell ``at``."""
    total = 0
    for gx in range(at[0] - k, at[0] + k + 1):
        for gy in range(at[1] - k, at[1] + k + 1):
            row = (gx * dims[1] + gy) * dims[2] + at[2]
            total += first[row + k + 1] - first[row - k]
    return total


def _pair_terms(centers, radii, src, dst):
    """Per pair (reader i = ``dst``, partner j = ``src``), the rows of :attr:`Pairs.terms`
    (6, m): c_i - c_j, 1 / (2 w^2), sigma_j^2 / w^2 and sigma_i^2 / w^2 (j's write on i, i's
    on j) times the fade near the pair's reach, w^2 = sigma_j^2 + sigma_i^2; single precision
    (halves the memory a relight streams through; 1e-7 relative). The NumPy path's; the
    compiled finder computes the same in its loop."""
    offset = centers[dst] - centers[src]
    sigma2_j, sigma2_i = (0.5 * radii[src]) ** 2, (0.5 * radii[dst]) ** 2
    wide2 = sigma2_j + sigma2_i
    reach = PAIR_RADII * 2.0 * np.sqrt(wide2)
    u = np.clip((np.sqrt(np.einsum("ij,ij->i", offset, offset)) / reach - 1 + TAPER) / TAPER, 0, 1)
    fade = 1.0 - u * u * (3.0 - 2.0 * u)
    return np.vstack([offset.T, 0.5 / wide2, fade * sigma2_j / wide2,
                      fade * sigma2_i / wide2]).astype(np.float32)


def _widths(radii):
    """1 / (sigma sqrt 2) per metaball, single precision (a pair's erf argument: |a| times the
    writer's)."""
    return (1.0 / np.sqrt(2.0 * (0.5 * radii) ** 2)).astype(np.float32)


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


#: The compiled finder's cells hold about this many metaballs on average (the cells a cloud
#: occupies): the metaballs of a cell share one gather of candidates, so fuller cells gather
#: less often but give each reader more candidates to test (fewer since the gather keeps only
#: those within reach of the readers' box). Measured (24k, thread time, docs/performance.md):
#: the compact cloud 22.9-23.4 ms at 36 a cell against 26.4-27.1 at 5.5 and 41.4 at 2.1; the
#: cumulus takes 5.5 a cell either way (before the box: 99 ms at 5.5 against 103 at 36).
CELL_FILL = 16.0


def _pair_grid(centers, radii):
    """(cell size, integer cells (N, 3) sorted by cell key, dims, that order, each key's start
    in it (:func:`cloudmatrix.light_gradient._first`)): cells the largest metaball's search
    radius (limit sqrt 2 r) wide, or that over 2 or 3, whichever holds nearest CELL_FILL
    metaballs an occupied cell, and a margin of one search radius (a search never wraps to
    another row). Compiled (:func:`_cells` and :func:`_counting_sort`, the same cells and the
    same order as NumPy's floor and stable argsort): 1-2 ms against ~9 ms in NumPy at 24k."""
    reach = PAIR_RADII * math.sqrt(2.0) * float(radii.max())
    lo = centers.min(0)

    def cells(split):
        occupied, ijk, dims = _cells(centers, lo, reach / split)
        return abs(math.log(len(centers) / occupied / CELL_FILL)), split, ijk, dims

    _, split, ijk, dims = min((cells(split) for split in (1, 2, 3)), key=lambda c: c[:2])
    margin = split + 1
    ijk += margin
    dims = dims + 2 * margin
    order, first = _counting_sort((ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2],
                                  int(np.prod(dims)))
    return reach / split, ijk[order], dims, order, first


def _cells(centers, lo, size):
    """(occupied cells, integer cells floor((c - lo) / size) (N, 3), their dims) of cells of
    ``size`` from the corner ``lo``."""
    n = centers.shape[0]
    ijk = np.empty((n, 3), np.int64)
    dims = np.ones(3, np.int64)
    for i in range(n):
        for a in range(3):
            ijk[i, a] = np.int64(np.floor((centers[i, a] - lo[a]) / size))
            dims[a] = max(dims[a], ijk[i, a] + 1)
    seen = np.zeros(dims[0] * dims[1] * dims[2], np.bool_)
    occupied = 0
    for i in range(n):
        key = (ijk[i, 0] * dims[1] + ijk[i, 1]) * dims[2] + ijk[i, 2]
        occupied += not seen[key]
        seen[key] = True
    return occupied, ijk, dims


def _counting_sort(keys, cells):
    """(the stable order of ``keys`` in [0, cells), each key's start in it (cells + 1))."""
    first = np.zeros(cells + 1, np.int64)
    for key in keys:
        first[key + 1] += 1
    for c in range(cells):
        first[c + 1] += first[c]
    at = first[:-1].copy()
    order = np.empty(keys.shape[0], np.int64)
    for i in range(keys.shape[0]):
        order[at[keys[i]]] = i
        at[keys[i]] += 1
    return order, first


def _pairs_compiled(loop, centers, radii):
    """The compiled finder's pairs (:class:`Pairs`, in cell order, each unordered pair once);
    the arrays grow where a cloud has more pairs than guessed and the search goes on from the
    reader where it stopped."""
    n = len(centers)
    cell, ijk, dims, order, first = _pair_grid(centers, radii)
    radii = radii[order]
    args = (centers[order], radii, ijk, dims, cell, first, PAIR_RADII, TAPER)
    start = np.zeros(n + 1, np.int64)
    arrays = _reused_or_new(int(1.1 * _LAST_DENSITY[0] * n) + 64)
    s = 0
    while True:
        s = loop(*args, s, start[s], start, *arrays)
        if s == n:
            break
        done = int(start[s])  # readers before s are complete: guess the rest from them
        guess = int(1.15 * done * n / max(s, 1)) + 1024
        arrays = _pair_arrays(max(guess, int(1.5 * len(arrays[0]))), arrays, done)
    m = int(start[n])
    _LAST_DENSITY[0] = m / n
    if len(arrays[0]) > 2 * m + 64:  # a sparser cloud than the last: do not keep the rest
        # (at most twice the pairs kept: a spare from a denser frame is reused as it is, a copy
        # into fresh arrays cost the page faults the spare saves)
        arrays, spare = _pair_arrays(m, arrays, m), arrays
        with _SPARE_LOCK:
            _SPARE[:] = [spare]
    return Pairs(order, start, _widths(radii), arrays[0][:m], arrays[1][:, :m])


#: Pairs a metaball in the last cloud searched (at first 16, each unordered pair once): the first guess of the next
#: search's arrays. An animated cloud's frames have about the same density, so its searches
#: do not grow them (growing cost the compact 24k cloud 30-60 ms: a copy and fresh pages).
_LAST_DENSITY = [16.0]


#: One set of pair arrays a dropped cloud left (:func:`_recycle`), for the next search: fresh
#: memory is dear (the compact 24k cloud's 57 MB of pairs cost a cold frame 20-70 ms of page
#: faults, the more with numpy's transparent huge pages; 29 MB since each pair is kept once).
_SPARE: list = []
_SPARE_LOCK = threading.Lock()


def _reused_or_new(m):
    """Arrays for at least m pairs (:func:`_pair_arrays`): the spare set where it is long
    enough, else new ones."""
    with _SPARE_LOCK:
        spare = _SPARE.pop() if _SPARE else None
    if spare is not None and len(spare[0]) >= m:
        return spare
    return _pair_arrays(m)


def _recycle(dropped: list) -> None:
    """Keep the arrays of the pairs the cache dropped as the spare set, where nothing else
    holds them (a pass of another thread may still be reading them: then they are left to
    the garbage collector)."""
    while dropped:  # popped, so that its views die here unless someone else holds them
        bases = [a if a.base is None else a.base for a in dropped.pop()[3:]]
        # each base held by this list, the generator's name and getrefcount's argument only
        if all(sys.getrefcount(b) == 3 for b in bases):
            with _SPARE_LOCK:
                _SPARE[:] = [tuple(bases)]


def _pair_arrays(m, old=None, kept=0):
    """(src int32 (m,), terms float32 (6, m)) for m pairs (:class:`Pairs`), the first
    ``kept`` copied from ``old``."""
    new = np.empty(m, np.int32), np.empty((6, m), np.float32)
    if old is not None:
        new[0][:kept], new[1][:, :kept] = old[0][:kept], old[1][:, :kept]
    return new


class Pairs(NamedTuple):
    """A cloud's pairs, each unordered pair once, in positions of the metaballs taken in
    ``order`` (N,): reader i's are ``start[i]:start[i + 1]`` (N + 1), ``src`` their partners j
    (j > i); per metaball 1 / (sigma sqrt 2) (``width``); per pair the rows of ``terms`` (6,
    m): c_i - c_j, 1 / (2 w^2), sigma_j^2 / w^2 (j's write on i) and sigma_i^2 / w^2 (i's on
    j), both times the fade near the pair's reach, w^2 = sigma_j^2 + sigma_i^2. By row, so
    that the pass reads each term contiguously (:func:`_hidden_loop`: pairs as rows of 4 or
    2 columns cost it 1.8x in shuffles)."""
    order: np.ndarray
    start: np.ndarray
    width: np.ndarray
    src: np.ndarray
    terms: np.ndarray

    offset = property(lambda self: self.terms[:3].T, doc="c_i - c_j per pair (m, 3)")
    inv_wide = property(lambda self: self.terms[3], doc="1 / (2 w^2) per pair")
    amp = property(lambda self: self.terms[4], doc="j's write on i: sigma_j^2 / w^2, faded")
    amp_back = property(lambda self: self.terms[5], doc="i's on j: sigma_i^2 / w^2, faded")

    @property
    def dst(self):
        """Each pair's reader (positions in ``order``)."""
        return np.repeat(np.arange(len(self.order)), np.diff(self.start))

    def directed(self):
        """(writer, reader, c_reader - c_writer, sigma_writer^2 / w^2 (faded), 1 / (2 w^2),
        the writer's 1 / (sigma sqrt 2)) per ordered pair, both ways of each pair, in
        positions."""
        src, dst = self.src.astype(np.int64), self.dst
        cat = np.concatenate
        return (cat([src, dst]), cat([dst, src]), cat([self.offset, -self.offset]),
                cat([self.amp, self.amp_back]), cat([self.inv_wide, self.inv_wide]),
                self.width[cat([src, dst])])

    def by_index(self):
        """:meth:`directed` in the metaballs' own indices, sorted by reader and then writer:
        the same from either finder."""
        src, dst, *terms = self.directed()
        src, dst = self.order[src], self.order[dst]
        by = np.lexsort((src, dst))
        return (src[by], dst[by], *(t[by] for t in terms))


#: The pairs of the last clouds: a relight of the same metaballs only changes the light. Four,
#: as the fixed sky keeps: a scene's clouds relit in turn (the live handler) each keep theirs.
_PAIRS = ValueCache(kept=4)
_PAIRS_LOCK = threading.Lock()
_LOOP_LOCK = threading.Lock()  # compiling: the fixed sky's worker thread may ask meanwhile


def pairs(centers, radii) -> Pairs:
    """Every pair that counts, grouped by reader (:class:`Pairs`), from the cache when the same
    centres and radii were seen before. One search at a time: the fixed sky's worker thread
    and the caller's ask for the same cloud's pairs at once on a cold frame (searching twice, they
    cost twice, and their two entries evicted the cache's other clouds)."""
    found = _PAIRS.get((centers, radii))
    if found is None:
        dropped = []
        with _PAIRS_LOCK:
            found = _PAIRS.get((centers, radii))  # the other thread may have found them
            if found is None:
                found = _searched_pairs(centers, radii)
                dropped = _PAIRS.put((centers, radii), (), found)
        _recycle(dropped)
    return found


_FINDER: list = []


def _finder():
    """:func:`_reader_pairs_loop` compiled with its helpers (once per process), or None where
    numba cannot be imported."""
    with _LOOP_LOCK:
        if not _FINDER:
            _FINDER.append(_compile_finder() if kernels.available() else None)
        return _FINDER[0]


def _compile_finder():
    import numba

    def jit(fn, **options):
        return numba.njit(cache=True, nogil=True, **options)(getattr(fn, "py_func", fn))

    global _cell_candidates, _reader_writers, _pair_terms_loop, _rest, _cells, _counting_sort
    _rest, _cell_candidates, _reader_writers, _pair_terms_loop, _cells, _counting_sort = (
        jit(_rest), jit(_cell_candidates), jit(_reader_writers),
        jit(_pair_terms_loop, error_model="numpy"), jit(_cells), jit(_counting_sort))
    return jit(_reader_pairs_loop)


def _searched_pairs(centers, radii):
    loop = _finder()
    if loop is not None:
        return _pairs_compiled(loop, centers, radii)
    n = len(centers)
    src, dst = _pairs_numpy(centers, radii)
    once = dst < src  # each unordered pair read by its lower index
    src, dst = src[once], dst[once]
    by_reader = np.argsort(dst * np.int64(n) + src)  # keys unique: each pair once
    src, dst = src[by_reader], dst[by_reader]
    start = np.zeros(n + 1, np.int64)
    np.cumsum(np.bincount(dst, minlength=n), out=start[1:])
    return Pairs(np.arange(n), start, _widths(radii), src.astype(np.int32),
                 _pair_terms(centers, radii, src, dst))


# Per pair, j the writer and i the reader, a = (c_i - c_j) . the light's axis (how much nearer
# the light j lies), l^2 = |c_i - c_j|^2 - a^2 (lateral): j's column averaged over i's footprint
# (a disc of radius 2 sigma_i, whose second moment is a Gaussian's of sigma_i) is tau0_j
# (sigma_j^2 / w^2) exp(-l^2 / (2 w^2)), w^2 = sigma_j^2 + sigma_i^2 (the matrix's own mean, so a
# coaxial column adds up as the sweep's footprint means do); its share beyond |a| along the axis
# is 1 - Phi(t sqrt 2) = erfc(t) / 2 = poly(k) exp(-t^2) / 2, t = |a| / (sigma_j sqrt 2) (A&S
# 7.1.26). The hidden share: Phi less what the soft order shows, 1 - exp(-a / h), where j is
# nearer (a > 0), so exp(-a / h) - erfc(t) / 2; erfc(t) / 2 where it is deeper. Two exps a pair.


def _tail(t, lateral):
    """erfc(t) / 2 times the lateral factor: 0.5 poly(k) k exp(-lateral - t^2)."""
    a1, a2, a3, a4, a5 = _ERF_A
    k = 1.0 / (1.0 + _ERF_P * t)
    return 0.5 * ((((a5 * k + a4) * k + a3) * k + a2) * k + a1) * k * _exp(
        max(-lateral - t * t, -EXP_FLOOR))


#: The compiled pass's per-pair terms in single precision (eight lanes of AVX2, not four): its
#: constants as float32 (a float64 one would widen the arithmetic it meets). The terms are
#: A&S's 1.5e-7 approximations of float32 inputs already; each reader's sums and its partners'
#: stay double (docs/performance.md, "The own layer's pair terms in float32").
_F32 = np.float32
_ERF_P32 = _F32(_ERF_P)
_ERF_A32 = tuple(_F32(a) for a in _ERF_A)
_FLOOR32 = _F32(EXP_FLOOR)
#: exp(x) for -EXP_FLOOR <= x <= 0 in float32: x = k log 2 + r, k = round(x / log 2) (x <= 0:
#: truncating x / log 2 - 1/2 rounds it, an int32 conversion AVX2 makes in vectors), exp(r) = 1 +
#: r + r^2 P(r) with Cephes expf's P of degree 5 (~1 ulp for |r| <= log(2) / 2), 2^k added to
#: the exponent bits. log 2 as one float32 (fastmath folds a two-part split back into it): its
#: error 1.9e-9 times k, within 3e-8 for x > -10, 1.2e-7 at x = -44 (where exp(x) < 1e-19).
_LOG2E32 = _F32(1.4426950408889634)
_LN2_32 = _F32(math.log(2.0))
_EXP_P32 = tuple(_F32(c) for c in (1.9875691500e-4, 1.3981999507e-3, 8.3334519073e-3,
                                   4.1665795894e-2, 1.6666665459e-1, 5.0000001201e-1))
_HALF32, _ONE32, _ZERO32 = _F32(0.5), _F32(1.0), _F32(0.0)


def _exp32(x):
    """exp(x), x float32 in [-EXP_FLOOR, 0] (:data:`_EXP_P32`), float32 (within 2e-7
    relative)."""
    k = np.int32(x * _LOG2E32 - _HALF32)
    kf = _F32(k)
    r = x - kf * _LN2_32
    c = _EXP_P32
    q = ((((c[0] * r + c[1]) * r + c[2]) * r + c[3]) * r + c[4]) * r + c[5]
    p = _F32(q * r * r + r + _ONE32)
    return np.int32(p.view(np.int32) + (k << np.int32(23))).view(np.float32)


def _tail32(t, lateral):
    """:func:`_tail` in float32 (t and lateral float32, >= 0)."""
    a1, a2, a3, a4, a5 = _ERF_A32
    k = _ONE32 / (_ONE32 + _ERF_P32 * t)
    return _HALF32 * ((((a5 * k + a4) * k + a3) * k + a2) * k + a1) * k * _exp32(
        max(-lateral - t * t, -_FLOOR32))


def _pair_shares(lo, wide, count, x, y, z, inv_wide, amp, amp_back, axis, width_i, inv_h,
                 width_j, fwd, rev, fwd_j, rev_j):
    """One reader's pairs ``lo:wide`` (``count`` of them live) along ``axis`` (3,), all float32:
    into ``fwd``, ``rev`` j's hidden share on i times its amplitude (the forward sweep's, the
    reverse's), into ``fwd_j``, ``rev_j`` i's on j, per pair from 0 (``width_j``: the
    partners' widths, gathered). No double in it, so it vectorises eight pairs wide."""
    u0, u1, u2 = axis[0], axis[1], axis[2]
    for p in range(lo, wide):
        e, q = np.uint64(p), np.uint64(p - lo)
        live = _F32(q < count)
        x0, x1, x2 = x[e], y[e], z[e]
        a = x0 * u0 + x1 * u1 + x2 * u2  # > 0: j nearer the light than i
        lateral = max(x0 * x0 + x1 * x1 + x2 * x2 - a * a, _ZERO32) * inv_wide[e]
        shown = _exp32(max(-lateral - abs(a) * inv_h, -_FLOOR32))
        tail = _tail32(abs(a) * width_j[q], lateral)  # j's column on i
        tail_j = _tail32(abs(a) * width_i, lateral)  # i's on j
        weight = amp[e] * live
        weight_j = amp_back[e] * live
        fwd[q] = weight * (shown - tail if a > 0 else tail)
        rev[q] = weight * (shown - tail if a < 0 else tail)
        fwd_j[q] = weight_j * (shown - tail_j if a < 0 else tail_j)
        rev_j[q] = weight_j * (shown - tail_j if a > 0 else tail_j)


def _reader_sums(lo, wide, count, x, y, z, inv_wide, amp, amp_back, axis, tau_i, width_i,
                 inv_h, tau_j, width_j, shares, sum_j, back_j):
    """One reader's pairs ``lo:wide`` (``count`` of them live) along ``axis`` (3,) float32:
    returns (its forward sum, its reverse sum) and writes its partners' forward and reverse
    sums from it into ``sum_j`` and ``back_j`` (:func:`_hidden_loop`; ``tau_j``, ``width_j``
    the partners' tau0 and widths, gathered). The pairs' shares in float32
    (:func:`_pair_shares`, into ``shares`` (4, widest reader) float32), then the sums in double
    in a loop of their own. Unsigned indices: bounds LLVM can check, so both vectorise."""
    fwd, rev, fwd_j, rev_j = shares[0], shares[1], shares[2], shares[3]
    _pair_shares(lo, wide, count, x, y, z, inv_wide, amp, amp_back, axis, width_i, inv_h,
                 width_j, fwd, rev, fwd_j, rev_j)
    total = 0.0
    total_back = 0.0
    for p in range(wide - lo):
        q = np.uint64(p)
        total += tau_j[q] * np.float64(fwd[q])
        total_back += tau_j[q] * np.float64(rev[q])
        sum_j[q] = tau_i * np.float64(fwd_j[q])
        back_j[q] = tau_i * np.float64(rev_j[q])
    return total, total_back


def _vector_end(lo, hi, m):
    """Whole vectors of LANES pairs from ``lo``: the lanes past ``hi`` read the next reader's
    pairs (all finite) and weigh 0, so no pair takes the loop's scalar remainder."""
    return min(lo + (hi - lo + LANES - 1) // LANES * LANES, m)


def _gather(lo, wide, src, tau0, width, tau_j, width_j):
    """The partners' tau0 and widths of pairs ``lo:wide`` into ``tau_j``, ``width_j`` from 0."""
    for p in range(lo, wide):
        tau_j[p - lo] = tau0[src[p]]
        width_j[p - lo] = width[src[p]]


def _hidden_loop(start, src, x, y, z, inv_wide, amp, amp_back, width, axis, tau0, inv_h, out,
                 back, scratch, shares):
    """Adds to ``out[i]`` the sum of i's writers' hidden columns and to ``back[i]`` the same for
    the sweep the other way with the same soft depth (the reverse's nearer writers are the
    forward's deeper ones: the same exps), visiting each unordered pair once (pairs
    ``start[i]:start[i + 1]``, partners j > i): the two directions share a, the lateral
    distance and the soft order's exp (three exps a pair for both ways of both, four before).
    Per reader: j's tau0 and width gathered (``scratch`` (3, widest reader) double, its first
    row, and ``shares`` (5, widest reader) float32, its last), the terms
    (:func:`_reader_sums`: they vectorise, no gather; j's two sums into scratch rows 1 and 2),
    then j's sums added to j. Each pair's shares in float32, the sums in double
    (:func:`_hidden_numpy` all in double: within 1e-6, docs/performance.md)."""
    tau_j, sum_j, back_j, width_j = scratch[0], scratch[1], scratch[2], shares[4]
    m = src.shape[0]
    axis32, inv_h32 = axis[0].astype(np.float32), _F32(inv_h)
    for i in range(out.shape[0]):
        lo, hi = start[i], start[i + 1]
        wide = _vector_end(lo, hi, m)
        _gather(lo, wide, src, tau0, width, tau_j, width_j)
        total, total_back = _reader_sums(lo, wide, np.uint64(hi - lo), x, y, z, inv_wide, amp,
                                         amp_back, axis32, tau0[i], width[i], inv_h32, tau_j,
                                         width_j, shares, sum_j, back_j)
        out[i] += total
        for p in range(lo, hi):
            out[src[p]] += sum_j[p - lo]
        if back is not None:  # None: compiled without the reverse sums (a sun's pass)
            back[i] += total_back
            for p in range(lo, hi):
                back[src[p]] += back_j[p - lo]


def _hidden_loop_four(start, src, x, y, z, inv_wide, amp, amp_back, width, axes, tau0, inv_h,
                      out, back, scratch, shares):
    """:func:`_hidden_loop` along four shared axes at once (``axes`` (4, 3); ``out`` and
    ``back`` (4, N); ``scratch`` (9, widest reader) double: the partners' tau0, then their two
    sums per axis; ``shares`` as there): a cold frame's sun and the fixed sky's three axes.
    Each reader's partners gathered once and their sums added in one loop; each axis's terms
    in loops of their own, as in the one-axis pass, so each axis's sums are the same to the bit
    (0.93x of four passes on the compact 24k cloud, 0.84x when they were double; a loop over
    the axes instead of four written out stopped it vectorising)."""
    tau_j, width_j = scratch[0], shares[4]
    s0, b0, s1, b1 = scratch[1], scratch[2], scratch[3], scratch[4]
    s2, b2, s3, b3 = scratch[5], scratch[6], scratch[7], scratch[8]
    m = src.shape[0]
    axes32, inv_h32 = axes.astype(np.float32), _F32(inv_h)
    for i in range(out.shape[1]):
        lo, hi = start[i], start[i + 1]
        wide = _vector_end(lo, hi, m)
        _gather(lo, wide, src, tau0, width, tau_j, width_j)
        count, tau_i, width_i = np.uint64(hi - lo), tau0[i], width[i]
        total, total_back = _reader_sums(lo, wide, count, x, y, z, inv_wide, amp, amp_back,
                                         axes32[0], tau_i, width_i, inv_h32, tau_j, width_j,
                                         shares, s0, b0)
        out[0, i] += total
        back[0, i] += total_back
        total, total_back = _reader_sums(lo, wide, count, x, y, z, inv_wide, amp, amp_back,
                                         axes32[1], tau_i, width_i, inv_h32, tau_j, width_j,
                                         shares, s1, b1)
        out[1, i] += total
        back[1, i] += total_back
        total, total_back = _reader_sums(lo, wide, count, x, y, z, inv_wide, amp, amp_back,
                                         axes32[2], tau_i, width_i, inv_h32, tau_j, width_j,
                                         shares, s2, b2)
        out[2, i] += total
        back[2, i] += total_back
        total, total_back = _reader_sums(lo, wide, count, x, y, z, inv_wide, amp, amp_back,
                                         axes32[3], tau_i, width_i, inv_h32, tau_j, width_j,
                                         shares, s3, b3)
        out[3, i] += total
        back[3, i] += total_back
        for p in range(lo, hi):
            j, q = src[p], p - lo
            out[0, j] += s0[q]
            back[0, j] += b0[q]
            out[1, j] += s1[q]
            back[1, j] += b1[q]
            out[2, j] += s2[q]
            back[2, j] += b2[q]
            out[3, j] += s3[q]
            back[3, j] += b3[q]


def _hidden_loop_per_ball(start, src, x, y, z, inv_wide, amp, amp_back, width, axis, tau0,
                          inv_h, out, back, scratch, shares):
    """:func:`_hidden_loop` with an axis per reader (a point light's): the two directions of a
    pair see it along different axes, so they share nothing but the pair's terms. In double
    (it does not vectorise: each pair gathers j's axis); ``scratch`` and ``shares`` unused
    (the shared-axis pass's)."""
    for i in range(out.shape[0]):
        tau_i, width_i = tau0[i], np.float64(width[i])
        total = 0.0
        total_back = 0.0
        for p in range(start[i], start[i + 1]):
            j = src[p]
            x0, x1, x2 = np.float64(x[p]), np.float64(y[p]), np.float64(z[p])
            wide = np.float64(inv_wide[p])
            sq = x0 * x0 + x1 * x1 + x2 * x2
            a = x0 * axis[i, 0] + x1 * axis[i, 1] + x2 * axis[i, 2]  # along i's axis
            lateral = max(sq - a * a, 0.0) * wide
            shown = _exp(max(-lateral - abs(a) * inv_h, -EXP_FLOOR))
            tail = _tail(abs(a) * np.float64(width[j]), lateral)
            a_j = -(x0 * axis[j, 0] + x1 * axis[j, 1] + x2 * axis[j, 2])  # c_j - c_i, j's axis
            lateral_j = max(sq - a_j * a_j, 0.0) * wide
            shown_j = _exp(max(-lateral_j - abs(a_j) * inv_h, -EXP_FLOOR))
            tail_j = _tail(abs(a_j) * width_i, lateral_j)
            weight = tau0[j] * np.float64(amp[p])
            weight_j = tau_i * np.float64(amp_back[p])
            total += weight * (shown - tail if a > 0 else tail)
            total_back += weight * (shown - tail if a < 0 else tail)
            out[j] += weight_j * (shown_j - tail_j if a_j > 0 else tail_j)
            if back is not None:
                back[j] += weight_j * (shown_j - tail_j if a_j < 0 else tail_j)
        out[i] += total
        if back is not None:
            back[i] += total_back


def _hidden_numpy(found, axis, tau0, inv_h, inv_h_back, n):
    """:func:`_hidden_loop` in NumPy: (forward, reverse or None), each pair's two directions
    from one set of its geometry where the axis is shared."""
    x = np.asarray(found.offset, np.float64)
    src, dst = found.src.astype(np.int64), found.dst
    width = np.asarray(found.width, np.float64)
    out = np.zeros(n)
    back = None if inv_h_back is None else np.zeros(n)
    shared = len(axis) == 1
    seen = None
    for sign, reader, writer, amp in ((1.0, dst, src, found.amp), (-1.0, src, dst, found.amp_back)):
        if shared and seen is not None:  # the other direction: a turned round, the rest the same
            a, lateral, shown, shown_back = -seen[0], *seen[1:]
        else:
            a = sign * (x @ axis[0] if shared else np.einsum("ij,ij->i", x, axis[reader]))
            lateral = np.maximum(np.einsum("ij,ij->i", x, x) - a * a, 0.0) * found.inv_wide
            shown, shown_back = (None if inv is None else
                                 np.exp(np.maximum(-lateral - np.abs(a) * inv, -EXP_FLOOR))
                                 for inv in (inv_h, inv_h_back))
            seen = (a, lateral, shown, shown_back)
        tail = _tail_numpy(np.abs(a) * width[writer], lateral)
        weight = tau0[writer] * np.asarray(amp, np.float64)
        out += np.bincount(reader, weight * np.where(a > 0, shown - tail, tail), minlength=n)
        if back is not None:
            back += np.bincount(reader, weight * np.where(a < 0, shown_back - tail, tail),
                                minlength=n)
    return out, back


def _tail_numpy(t, lateral):
    """:func:`_tail` on arrays."""
    a1, a2, a3, a4, a5 = _ERF_A
    k = 1.0 / (1.0 + _ERF_P * t)
    return 0.5 * ((((a5 * k + a4) * k + a3) * k + a2) * k + a1) * k * np.exp(
        np.maximum(-lateral - t * t, -EXP_FLOOR))


_LOOP: list = []


def _exp(x):
    return math.exp(x)


def _compiled():
    """(:func:`_hidden_loop`, :func:`_hidden_loop_per_ball`, :func:`_hidden_loop_four`)
    compiled by numba with fastmath
    and the sweep's vectorisable exp (once per process), or None where numba cannot be
    imported. Locked: the fixed sky's worker thread may ask while the caller's thread is
    compiling them."""
    with _LOOP_LOCK:
        if not _LOOP:
            _LOOP.append(_compile_hidden_loop())
        return _LOOP[0]


def _compile_hidden_loop():
    if not kernels.available():
        return None
    import numba

    from . import _numba_sweep

    global _exp, _tail, _reader_sums, _vector_end, _exp32, _tail32, _pair_shares, _gather
    _exp = _numba_sweep._exp_in_range
    inline = numba.njit(inline="always", fastmath=True, error_model="numpy")
    _tail, _reader_sums, _vector_end, _exp32, _tail32, _pair_shares, _gather = (
        inline(getattr(f, "py_func", f))
        for f in (_tail, _reader_sums, _vector_end, _exp32, _tail32, _pair_shares, _gather))
    jit = numba.njit(cache=True, nogil=True, fastmath=True, error_model="numpy")
    return jit(_hidden_loop), jit(_hidden_loop_per_ball), jit(_hidden_loop_four)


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
    axis = np.ascontiguousarray(axis, np.float64).reshape(-1, 3)
    tau0 = np.ascontiguousarray(tau0, np.float64)

    def inverse(h):
        return 0.0 if h is None or h <= 0 else 1.0 / h

    inv_h, inv_back = inverse(soft_depth), inverse(back_soft_depth)
    if n < 2:
        out, back = np.zeros(n), np.zeros(n)
    else:
        found = pairs(centers, radii)
        order = found.order
        out, back = (np.empty(n), np.empty(n))
        out[order], back[order] = _hidden_in_order(
            found, axis[order] if len(axis) > 1 else axis, tau0[order], inv_h,
            None if back_soft_depth is None else inv_back)
    out = as_shown(_sharp_is_zero(out, soft_depth), overlap)
    if back_soft_depth is None:
        return out
    return out, as_shown(_sharp_is_zero(back, back_soft_depth), overlap)


def hidden_depths(centers, radii, tau0, axes, soft_depth):
    """:func:`hidden_depth` both ways along each of ``axes`` (K, 3), all with ``soft_depth``:
    (forward, reverse), each (K, N), not yet as shown (:func:`as_shown`: each axis's sweep has
    its own matrix). The same, axis by axis, as K calls of :func:`hidden_depth` (to the bit:
    with numba and four axes one pass, :func:`_hidden_loop_four`, as a cold frame's sun and
    fixed sky take)."""
    n = len(centers)
    axes = np.ascontiguousarray(axes, np.float64).reshape(-1, 3)
    tau0 = np.ascontiguousarray(tau0, np.float64)
    out, back = np.zeros((len(axes), n)), np.zeros((len(axes), n))
    if n >= 2:
        found = pairs(centers, radii)
        inv_h = 0.0 if soft_depth <= 0 else 1.0 / soft_depth
        loops = _compiled()
        if loops is not None and kernels.active() == "numba" and len(axes) == 4:
            given = (found.start, found.src, *found.terms, found.width)
            got = np.zeros((4, n)), np.zeros((4, n))
            loops[2](*given, axes, tau0[found.order], inv_h, *got, *_scratch(found, 9))
        else:
            sums = [_hidden_in_order(found, axis[None], tau0[found.order], inv_h, inv_h)
                    for axis in axes]
            got = np.array([f for f, _ in sums]), np.array([b for _, b in sums])
        for into, sums in zip((out, back), got, strict=True):
            into[:, found.order] = sums
    return (np.stack([_sharp_is_zero(row, soft_depth) for row in out]),
            np.stack([_sharp_is_zero(row, soft_depth) for row in back]))


def _hidden_in_order(found, axis, tau0, inv_h, inv_back):
    """(forward, reverse: zeros where ``inv_back`` is None) hidden sums in the pairs' order."""
    n = len(tau0)
    out, back = np.zeros(n), np.zeros(n)
    loops = _compiled()
    if loops is not None and kernels.active() == "numba":
        loop = loops[len(axis) > 1]
        given = (found.start, found.src, *found.terms, found.width)
        scratch = _scratch(found, 3)
        loop(*given, axis, tau0, inv_h, out, back if inv_back == inv_h else None, *scratch)
        if inv_back is not None and inv_back != inv_h:  # its own pass, the axis turned
            loop(*given, -axis, tau0, inv_back, back, None, *scratch)
        return out, back
    out, got = _hidden_numpy(found, axis, tau0, inv_h, inv_back, n)
    return out, back if got is None else got


def _scratch(found, rows):
    """The compiled passes' scratch: (``rows`` double, 5 float32) rows as wide as the widest
    reader's pairs and a vector more (:func:`_hidden_loop`)."""
    wide = int(np.diff(found.start).max(initial=0)) + LANES
    return np.empty((rows, wide)), np.empty((5, wide), np.float32)


def as_shown(hidden, overlap):
    """Optical depth ``hidden`` as a write over a footprint of self-overlap ``overlap`` (0 <
    q <= 1) shows it to the footprint's mean read: -log(1 - q (1 - exp(-hidden / q))); the same
    to first order, at most -log(1 - q) (Jensen: the matrix reads a mean of transmittances).
    Unchanged without ``overlap``."""
    if overlap is None:
        return hidden
    return -np.log1p(-overlap * -np.expm1(-hidden / overlap))


def shown_sky_factors(hidden, back, overlap, tau, kept, cap):
    """A sky axis's light factors (forward, reverse) from its pass's hidden depths ``hidden`` and
    ``back`` (not yet as shown): ``faces exp(min(kept (tau - as_shown(h, overlap)), cap))``,
    faces = (1 + exp(-kept tau)) / 2 (its own write as the mean of its two faces:
    ``first_pass._Optics.both_ways_of``); ``tau`` (the write's mean depth) and ``kept`` (the
    share of a depth the light keeps) per metaball or one number. With numba one loop
    (:func:`_sky_factors_loop`; NumPy's seven passes of exps and logs cost a compact 24k
    cloud's cold frame ~1.7 ms an axis, three axes at its end), else those passes."""
    loop = _compiled_factors() if kernels.active() == "numba" and overlap is not None else None
    if loop is None:
        faces = 0.5 * (1.0 + np.exp(-kept * tau))
        return tuple(faces * np.exp(np.minimum(kept * (tau - as_shown(h, overlap)), cap))
                     for h in (hidden, back))
    n = len(hidden)
    out, out_back = np.empty(n), np.empty(n)

    def per_ball(a):
        return np.ascontiguousarray(np.broadcast_to(np.asarray(a, np.float64), (n,)))

    loop(per_ball(hidden), per_ball(back), per_ball(overlap), per_ball(tau), per_ball(kept),
         float(cap), out, out_back)
    return out, out_back


def _sky_factors_loop(hidden, back, overlap, tau, kept, cap, out, out_back):
    """:func:`shown_sky_factors`' factors into ``out`` and ``out_back``, as_shown taken as
    -log((1 - q) + q exp(-h / q)) (the same value as -log1p(-q expm1(-h / q)), no cancellation
    where h is large and q near 1), by the sweep's exp and log (no library call: the loop
    vectorises; each within ~1e-15 of libm's, their arguments clamped to +-EXP_SWEEP_RANGE,
    where the factors are 0 or ~1e-304 either way)."""
    floor = -_EXP_SWEEP_RANGE
    for i in range(hidden.shape[0]):
        q, k, t = overlap[i], kept[i], tau[i]
        faces = 0.5 * (1.0 + _exp(max(-k * t, floor)))
        shown = -_log(1.0 - q + q * _exp(max(-hidden[i] / q, floor)))
        shown_back = -_log(1.0 - q + q * _exp(max(-back[i] / q, floor)))
        out[i] = faces * _exp(max(min(k * (t - shown), cap), floor))
        out_back[i] = faces * _exp(max(min(k * (t - shown_back), cap), floor))


#: the sweep's exp's range (:data:`cloudmatrix._numba_sweep.EXP_RANGE`)
_EXP_SWEEP_RANGE = 700.0
_FACTORS: list = []


def _log(x):
    return math.log(x)


def _compiled_factors():
    """:func:`_sky_factors_loop` compiled (once per process) with the sweep's exp and log, or
    None where numba cannot be imported."""
    _compiled()  # the sweep's exp as _exp
    with _LOOP_LOCK:
        if not _FACTORS:
            _FACTORS.append(_compile_factors() if kernels.available() else None)
        return _FACTORS[0]


def _compile_factors():
    import numba

    from . import _numba_sweep

    global _log
    _log = _numba_sweep._log_positive
    jit = numba.njit(cache=True, nogil=True, fastmath=True, error_model="numpy")
    return jit(_sky_factors_loop)


def _sharp_is_zero(hidden, soft_depth):
    """Clamped at >= 0; nothing hidden by the sharp order."""
    return np.zeros(len(hidden)) if soft_depth <= 0 else np.maximum(hidden, 0.0)
