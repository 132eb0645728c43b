"""The recording-matrix sweep (Eq. 3), as a plain reference loop and as a batched fast path.

Per metaball p, in order: I_prev = weighted mean of the matrix over p's footprint, I_k = weighted
mean over the footprint plus ring, I_p = I_prev * T_p + I_k * S_p, then I_p is written over the
footprint (v <- v + w (I_p - v), w = the element's coverage, 1 inside). T_p = 1 - e_p is the
footprint transmittance, S_p = e_p * albedo_p * r the share of the extinguished light scattered
forward onto the path.

The fast path sweeps together metaballs that touch no common cell of a coarse grid over the
matrix; metaballs whose stencils could overlap keep their processing order, so the result is that
of the sequential loop.

Soft order (``Layout.soft_depth`` = h > 0, docs/algorithm.md "Smooth under a turning light"):
each element also keeps the recent writers' log light change, decayed with depth, and a metaball
at depth z sees every writer k's darkening only in part, 1 - exp(-(z - z_k) / h); it writes its
result with the unseen part applied again, so what lies further behind sees them all. Two
neighbours at equal depth then see none of each other, and when a turning light swaps their
order nothing jumps. h -> 0 is the paper's sharp order.
"""

from __future__ import annotations

import threading

import numpy as np

from .layout import MAX_STENCIL_ENTRIES, PHASES, Layout, coverage

#: Side of the scheduling cells, in elements.
CELL = 6
#: One float per element, as in the paper; double precision so that the batched sweep and the
#: loop agree to ~1e-12 even where the sky part is a small difference (float32 gave 4e-4 there).
DTYPE = np.float64
#: Keeps the soft order's light ratios finite where the light is zero.
SOFT_EPS = 1e-9
#: Depths (in soft_depth) past which a writer's change counts in full.
SOFT_REACH = 40.0
#: Most log brightening the soft order undoes (a factor of 2): brightening is the ring's
#: scattered light filling a darker element, and undone without a limit it grows without one
#: where the light is near zero (the sky's sweep of differences).
SOFT_MAX_BRIGHTENING = float(np.log(2.0))
#: Most one soft write brightens an element (a factor 1.25): a write reapplies the unseen
#: changes of nearer writers as ratios, and where the element is much darker than the writer's
#: footprint mean (the replacement's own brightening, reapplied) these compounded down a column
#: of metaballs until the light grew with depth (docs/algorithm.md, "Soft order down a column").
SOFT_MAX_WRITE = 1.25
SOFT_MAX_WRITE_LOG = float(np.log(SOFT_MAX_WRITE))


def soft_seen(v, logs, at, z, h):
    """Soft order: what a metaball at sweep depth ``z`` sees of elements holding light ``v`` and
    the recent writers' log light change ``logs`` (referred to depth ``at``). Returns (seen, the
    change referred to ``z``, exp of the part undone)."""
    # Past SOFT_REACH depths a change counts in full (exp(-40) ~ 4e-18; slow subnormals avoided).
    decayed = logs * np.exp(np.clip((at - z) / h, -SOFT_REACH, 0.0))
    gain = np.exp(np.minimum(decayed, SOFT_MAX_BRIGHTENING))
    return (v + SOFT_EPS) / gain - SOFT_EPS, decayed, gain


def soft_write(v, w, value, decayed, gain):
    """Soft order: blend ``v`` toward ``value`` as seen from far behind (the undone change
    applied again: ``gain``, from :func:`soft_seen`) with weight ``w``; returns (new light, new
    log change)."""
    # Never above the incident light, nor above SOFT_MAX_WRITE times what the element holds.
    far = np.minimum((value + SOFT_EPS) * gain, SOFT_MAX_WRITE * (v + SOFT_EPS)) - SOFT_EPS
    far = np.minimum(far, 1.0)
    new = v + w * (far - v)
    return new, decayed + np.log((new + SOFT_EPS) / (v + SOFT_EPS))


def _weights(r_fp, r_read, dist, centre):
    """Footprint and disc coverage of elements at ``dist``; the centre element is always fully
    in the footprint, so a metaball smaller than an element still reads and writes one."""
    w_fp = coverage(r_fp, dist)
    w_disc = coverage(r_read, dist)
    w_fp[..., centre] = 1.0
    w_disc[..., centre] = 1.0
    return w_fp, w_disc


# --------------------------------------------------------------------------- reference


def _stencil_window(layout: Layout, p: int):
    """Metaball ``p``'s square of the (rows x cols) matrix: (the (row, column) slices, each
    element's distance from the centre in elements, footprint and disc coverage), all
    (2 reach + 1)^2."""
    key = layout.fp_key[p]
    reach = int(layout.reach(key))
    r0, c0 = layout.row[p] - reach, layout.col[p] - reach
    box = (slice(r0, r0 + 2 * reach + 1), slice(c0, c0 + 2 * reach + 1))
    ox, oy = layout.offset(layout.phase[p])
    dy, dx = np.mgrid[-reach : reach + 1, -reach : reach + 1]
    dist = np.hypot(dx - ox, dy - oy)
    w_fp, w_disc = _weights(float(layout.footprint_radius(key)), float(layout.read_radius(key)),
                            dist.ravel(), (2 * reach + 1) * reach + reach)
    return box, dist, w_fp.reshape(dist.shape), w_disc.reshape(dist.shape)



def reference_sweep(layout: Layout, matrix: np.ndarray, trans, scatter, order,
                    direct: np.ndarray | None = None, reverse: bool = False,
                    soft_depth: float | None = None):
    """Sequential loop straight from the paper (with the soft order where the soft depth,
    ``soft_depth`` or else ``layout.soft_depth``, is > 0). Returns I_p per metaball (input
    order).

    direct: optional second matrix carrying only the unscattered beam (Eq. 3 without its
    scattering term); then returns (I_p, D_p, I_{p-1}), I_{p-1} the light arriving at p.
    reverse: ``order`` runs away from the light (the sky's sweep), so depth counts the other way."""
    rows, cols = layout.shape
    grid = matrix.reshape(rows, cols)
    beam = None if direct is None else direct.reshape(rows, cols)
    h = layout.soft_depth if soft_depth is None else soft_depth
    sign = -1.0 if reverse else 1.0
    logs, logs_beam = np.zeros((rows, cols)), np.zeros((rows, cols))
    at = np.full((rows, cols), -np.inf)
    out = np.zeros(len(layout.row))
    out_d = np.zeros(len(layout.row))
    out_in = np.zeros(len(layout.row))
    for p in order:
        box, dist, w_fp, w_disc = _stencil_window(layout, p)
        window = grid[box]
        z = sign * layout.distance[p]
        seen = window
        if h > 0:
            seen, decayed, gain = soft_seen(window, logs[box], at[box], z, h)
        i_prev = (seen * w_fp).sum() / w_fp.sum()
        i_k = (seen * w_disc).sum() / w_disc.sum()
        value = i_prev * trans[p] + i_k * scatter[p]
        if beam is not None:
            bw = beam[box]
            if h > 0:
                b_seen, b_decayed, b_gain = soft_seen(bw, logs_beam[box], at[box], z, h)
                d_p = (b_seen * w_fp).sum() / w_fp.sum() * trans[p]
                bw[...], logs_beam[box] = soft_write(bw, w_fp, d_p, b_decayed, b_gain)
            else:
                d_p = (bw * w_fp).sum() / w_fp.sum() * trans[p]
                bw += w_fp * (d_p - bw)
            out_d[p] = d_p
            out_in[p] = i_prev
        if h > 0:
            window[...], logs[box] = soft_write(window, w_fp, value, decayed, gain)
            at[box] = z
        else:
            window += w_fp * (value - window)
        out[p] = value
    return out if beam is None else (out, out_d, out_in)


# --------------------------------------------------------------------------- fast


def _cell_predecessors(layout: Layout, order: np.ndarray) -> np.ndarray:
    """(N, K) ranks of the metaballs each rank must wait for: in every grid cell under its read
    disc, the previous metaball (in processing order) touching that cell; N where none."""
    n = len(order)
    reach = layout.reach()[order]
    row, col = layout.row[order], layout.col[order]
    ncx = layout.shape[1] // CELL + 1
    cx0, cx1 = (col - reach) // CELL, (col + reach) // CELL
    cy0, cy1 = (row - reach) // CELL, (row + reach) // CELL
    wx, wy = cx1 - cx0 + 1, cy1 - cy0 + 1
    k = int((wx * wy).max())
    slot = np.arange(k)
    sx, sy = slot[None, :] % wx[:, None], slot[None, :] // wx[:, None]
    used = sy < wy[:, None]
    cell = (cy0[:, None] + sy) * ncx + cx0[:, None] + sx
    ncells = ncx * (layout.shape[0] // CELL + 1)
    cell = np.where(used, cell, ncells).ravel()  # unused slots share a sink cell, skipped below
    key = cell.astype(np.int16) if ncells < 32767 else cell.astype(np.int32)
    by_cell = np.argsort(key, kind="stable")  # radix sort; keeps rank order inside each cell
    cell_sorted = cell[by_cell]
    prev = np.full(len(cell), n)
    same = (cell_sorted[1:] == cell_sorted[:-1]) & (cell_sorted[1:] < ncells)
    prev[by_cell[1:][same]] = by_cell[:-1][same] // k
    return prev.reshape(n, k)


def conflict_levels(layout: Layout, order: np.ndarray, block: int = 128) -> list[np.ndarray]:
    """Batches of metaballs that can be swept together without changing the sequential result.

    Two metaballs touching a common grid cell (under their read discs) keep their processing
    order; level(j) = 1 + max level of the metaballs j waits for (a longest path). Levels are
    found block by block in rank order: inside a block of ranks, Jacobi iterations settle the
    few chains that stay inside it. Returns the batches (metaball indices) in sweep order.
    """
    n = len(order)
    if n == 0:
        return []
    pred = _cell_predecessors(layout, order)
    level = np.zeros(n + 1, np.int64)  # level[n] = 0 stands for "nobody"
    for a in range(0, n, block):
        b = min(a + block, n)
        p = pred[a:b]
        current = level[a:b]
        while True:
            new = level[p].max(axis=1) + 1
            if np.array_equal(new, current):
                break
            level[a:b] = new
    level = level[:n]
    ranks = np.argsort(level, kind="stable")
    counts = np.bincount(level)[1:]
    return np.split(order[ranks], np.cumsum(counts)[:-1])


class FastPlan:
    """Batches and stencils for one layout, reusable for the forward and the reverse sweep.

    Metaballs are stored in batch order. Stencils are kept per class (footprint radius and
    sub-element phase, a few hundred classes): ``off`` the flat element offsets (footprint
    first, then ring, then padding that points one matrix size further, into a zero block
    appended for the sweep), the normalised footprint and disc weights and the raw footprint
    coverage. Each batch gathers its metaballs' rows of these small tables, so nothing of the
    size of all stencils together is built; Eq. 3 is then one or two weighted sums per batch and
    the write-back one blend of the leading (footprint) columns.
    """

    def __init__(self, layout: Layout, trans: np.ndarray, scatter: np.ndarray, codes=None):
        levels = conflict_levels(layout, layout.order)
        self.n_batches = len(levels)
        cls, (off, w_fp, w_disc, n_fp, n_disc, raw_fp) = layout_tables(layout, codes)
        perm = np.concatenate(levels) if levels else np.zeros(0, np.int64)
        self.perm = perm
        self.cells = layout.shape[0] * layout.shape[1]
        c = cls[perm]
        self.cls, self.centre = c, layout.center_flat[perm][:, None]
        self.off, self.w_fp, self.w_disc, self.raw_fp = off, w_fp, w_disc, raw_fp
        self.trans, self.scatter = trans[perm], scatter[perm]
        self.depth, self.soft_depth = layout.distance[perm], layout.soft_depth
        # One combined weight table when every metaball has the same e and albedo.
        uniform = bool(len(trans)) and np.ptp(trans) == 0 and np.ptp(scatter) == 0
        self.table_w = w_fp * trans[0] + w_disc * scatter[0] if uniform else None
        bounds = np.cumsum([0] + [len(lv) for lv in levels])
        read = n_fp if not np.any(scatter) else n_disc  # the beam alone reads no ring
        rw = np.maximum.reduceat(read[c], bounds[:-1]) if levels else []
        ww = np.maximum.reduceat(n_fp[c], bounds[:-1]) if levels else []
        self.batches = [(int(bounds[k]), int(bounds[k + 1]), int(rw[k]), int(ww[k]))
                        for k in range(len(levels))]

    def _work(self, matrix):
        """The matrix followed by as many zeros: stencil padding reads and writes there."""
        work = np.zeros(2 * self.cells, DTYPE)
        work[: self.cells] = matrix
        return work

    def _stencils(self, reverse):
        """Per batch: (slice into batch order, class rows, element indices, disc width,
        footprint width)."""
        for a, b, rw, ww in reversed(self.batches) if reverse else self.batches:
            cc = self.cls[a:b]
            yield slice(a, b), cc, self.centre[a:b] + self.off[cc, :rw], rw, ww

    def _eq3(self, v, rows, cc, rw, ww):
        """I_p = T_p * footprint mean + S_p * disc mean, from the gathered values ``v``."""
        if self.table_w is not None:
            return np.einsum("ij,ij->i", v, self.table_w[cc, :rw])
        return (np.einsum("ij,ij->i", v[:, :ww], self.w_fp[cc, :ww]) * self.trans[rows]
                + np.einsum("ij,ij->i", v, self.w_disc[cc, :rw]) * self.scatter[rows])

    def sweep(self, matrix: np.ndarray, reverse: bool = False, direct: np.ndarray | None = None,
              soft_depth: float | None = None, final=(True, True), arriving=False):
        """Run Eq. 3 over all batches, updating ``matrix`` (flat, rows x cols) in place; returns
        I_p in input order. With ``direct`` (a second matrix), also sweeps the
        unscattered beam and returns (I_p, D_p, I_{p-1}). ``soft_depth``: the soft order's
        depth for this sweep (default the layout's; 0 = the sharp order). ``final``: whether
        the caller needs the final ``matrix`` and ``direct`` (:meth:`LoopPlan.sweep`; here
        they are updated either way). ``arriving`` (soft order, no ``direct``): returns (I_p,
        I_p, I_{p-1}), the beam alone's light as its own beam."""
        h = self.soft_depth if soft_depth is None else soft_depth
        if h > 0:
            return self._sweep_soft(matrix, direct, reverse, h, arriving)
        if direct is not None:
            return self._sweep_with_beam(matrix, direct, reverse)
        value = np.zeros(len(self.perm), DTYPE)
        work = self._work(matrix)
        for rows, cc, idx, rw, ww in self._stencils(reverse):
            v = work[idx]
            got = self._eq3(v, rows, cc, rw, ww)
            old = v[:, :ww]
            # Columns past a metaball's own footprint have weight 0 and write back what they
            # read: no other metaball of the batch touches them.
            work[idx[:, :ww]] = old + self.raw_fp[cc, :ww] * (got[:, None] - old)
            value[rows] = got
        matrix[:] = work[: self.cells]
        out = np.empty(len(value))
        out[self.perm] = value
        return out

    def _sweep_with_beam(self, matrix, direct, reverse):
        """Both matrices side by side: one gather, the beam's Eq. 3 is T_p times its footprint
        mean."""
        both = np.zeros((2 * self.cells, 2), DTYPE)
        both[: self.cells, 0] = matrix
        both[: self.cells, 1] = direct
        value = np.zeros((len(self.perm), 2), DTYPE)
        arriving = np.zeros(len(self.perm), DTYPE)
        for rows, cc, idx, rw, ww in self._stencils(reverse):
            v = both[idx]
            mean_fp = np.einsum("ijk,ij->ik", v[:, :ww], self.w_fp[cc, :ww])
            got = np.stack([self._eq3(v[..., 0], rows, cc, rw, ww),
                            mean_fp[:, 1] * self.trans[rows]], axis=1)
            old = v[:, :ww]
            both[idx[:, :ww]] = old + self.raw_fp[cc, :ww, None] * (got[:, None, :] - old)
            value[rows] = got
            arriving[rows] = mean_fp[:, 0]
        matrix[:] = both[: self.cells, 0]
        direct[:] = both[: self.cells, 1]
        out = np.empty((len(value), 3))
        out[self.perm, :2] = value
        out[self.perm, 2] = arriving
        return out[:, 0], out[:, 1], out[:, 2]

    def _sweep_soft(self, matrix, direct, reverse, h, arriving=False):
        """The soft order (see the module docstring) over soft depth ``h``, with or without the
        beam: per matrix the light and its recent log change, and one depth matrix shared by
        both."""
        sign = -1.0 if reverse else 1.0
        mats = [matrix] if direct is None else [matrix, direct]
        light = [self._work(m) for m in mats]
        logs = [np.zeros(2 * self.cells) for _ in mats]
        at = np.full(2 * self.cells, -np.inf)
        value = np.zeros((len(self.perm), 3), DTYPE)
        for rows, cc, idx, rw, ww in self._stencils(reverse):
            z = sign * self.depth[rows][:, None]
            fp, w = idx[:, :ww], self.raw_fp[cc, :ww]
            got = []
            for k in range(len(mats)):
                seen, decayed, gain = soft_seen(light[k][idx], logs[k][idx], at[idx], z, h)
                if k == 0:
                    got.append(self._eq3(seen, rows, cc, rw, ww))
                    value[rows, 2] = np.einsum("ij,ij->i", seen[:, :ww], self.w_fp[cc, :ww])
                else:  # the beam: T_p times its footprint mean
                    got.append(np.einsum("ij,ij->i", seen[:, :ww], self.w_fp[cc, :ww])
                               * self.trans[rows])
                new, log_new = soft_write(light[k][fp], w, got[k][:, None], decayed[:, :ww],
                                          gain[:, :ww])
                light[k][fp], logs[k][fp] = new, log_new
                value[rows, k] = got[k]
            at[fp] = z
        out = np.empty((len(value), 3))
        out[self.perm] = value
        for m, work in zip(mats, light, strict=True):
            m[:] = work[: self.cells]
        if direct is None:
            return (out[:, 0], out[:, 0], out[:, 2]) if arriving else out[:, 0]
        return out[:, 0], out[:, 1], out[:, 2]


def sweep_soft_together(plans: list[FastPlan], matrices, reverse, h: float) -> np.ndarray:
    """Independent soft-order sweeps of one matrix each (``plans[s]`` over ``matrices[s]``,
    backwards where ``reverse[s]``, soft depth ``h`` > 0), run as one: the s-th sweep's k-th
    batch joins every other sweep's k-th batch, each sweep on its own stretch of one work array,
    so the NumPy calls per batch are paid once for all (the fixed sky's eight sweeps: the
    batches of the longest, not of all eight). Each sweep gets what its own
    :meth:`FastPlan.sweep` gives (the same arithmetic per metaball, to rounding); the matrices
    are left as they came. Returns I_p per sweep, (sweeps, N), input order."""
    joined = _Joined(plans, reverse)
    light = np.concatenate([p._work(m) for p, m in zip(plans, matrices, strict=True)])
    logs = np.zeros(len(light))
    at = np.full(len(light), -np.inf)
    value = np.zeros(len(joined.cls))
    for a, b, rw, ww in joined.batches:
        cc = joined.cls[a:b]
        idx = joined.centre[a:b] + joined.off[cc, :rw]
        z = joined.depth[a:b, None]
        seen, decayed, gain = soft_seen(light[idx], logs[idx], at[idx], z, h)
        got = (np.einsum("ij,ij->i", seen[:, :ww], joined.w_fp[cc, :ww]) * joined.trans[a:b]
               + np.einsum("ij,ij->i", seen, joined.w_disc[cc, :rw]) * joined.scatter[a:b])
        fp = idx[:, :ww]
        light[fp], logs[fp] = soft_write(light[fp], joined.raw_fp[cc, :ww], got[:, None],
                                         decayed[:, :ww], gain[:, :ww])
        at[fp] = z
        value[a:b] = got
    out = np.zeros((len(plans), len(plans[0].perm)))
    out[joined.sweep, joined.metaball] = value
    return out


class _Joined:
    """:func:`sweep_soft_together`'s joined schedule: per row (the sweeps' metaballs, batch by
    batch), its class in the stacked tables, its centre in the joined work array, T_p, S_p,
    signed depth, sweep and metaball; the joined batches (start, end, disc width, footprint
    width)."""

    def __init__(self, plans, reverse):
        width = max(p.off.shape[1] for p in plans)
        tables = {name: [] for name in ("off", "w_fp", "w_disc", "raw_fp")}
        rows = {name: [] for name in ("cls", "centre", "trans", "scatter", "depth", "sweep",
                                      "metaball", "batch", "rw", "ww")}
        n_class = base = 0
        for s, (plan, back) in enumerate(zip(plans, reverse, strict=True)):
            pad = width - plan.off.shape[1]
            tables["off"].append(np.pad(plan.off, ((0, 0), (0, pad)), constant_values=plan.cells))
            for name in ("w_fp", "w_disc", "raw_fp"):
                tables[name].append(np.pad(getattr(plan, name), ((0, 0), (0, pad))))
            spans = np.array(plan.batches, np.int64).reshape(-1, 4)  # (start, end, rw, ww)
            batch = np.repeat(np.arange(len(spans)), spans[:, 1] - spans[:, 0])
            rows["rw"].append(spans[batch, 2])
            rows["ww"].append(spans[batch, 3])
            count = spans[:, 1] - spans[:, 0]
            order = np.arange(len(plan.perm))
            if back:  # the last batch first; inside a batch any order
                batch = len(count) - 1 - batch
                order = np.argsort(batch, kind="stable")
                batch = batch[order]
                rows["rw"][-1], rows["ww"][-1] = rows["rw"][-1][order], rows["ww"][-1][order]
            rows["cls"].append(plan.cls[order] + n_class)
            rows["centre"].append(plan.centre[order, 0] + base)
            rows["trans"].append(plan.trans[order])
            rows["scatter"].append(plan.scatter[order])
            rows["depth"].append((-1.0 if back else 1.0) * plan.depth[order])
            rows["sweep"].append(np.full(len(order), s))
            rows["metaball"].append(plan.perm[order])
            rows["batch"].append(batch)
            n_class += len(plan.off)
            base += 2 * plan.cells
        for name, parts in tables.items():
            setattr(self, name, np.concatenate(parts))
        joined = {name: np.concatenate(parts) for name, parts in rows.items()}
        order = np.argsort(joined["batch"], kind="stable")  # batch k of every sweep, in turn
        for name, values in joined.items():
            setattr(self, name, values[order])
        self.centre = self.centre[:, None]
        starts = np.flatnonzero(np.diff(self.batch, prepend=-1))
        rw = np.maximum.reduceat(self.rw, starts)
        ww = np.maximum.reduceat(self.ww, starts)
        ends = np.append(starts[1:], len(self.batch))
        self.batches = [(int(a), int(b), int(r), int(w))
                        for a, b, r, w in zip(starts, ends, rw, ww, strict=True)]


class LoopPlan:
    """The paper's sequential loop in processing order, compiled (``loop``: the numba kernels of
    :mod:`cloudmatrix._numba_sweep`), over the same class tables as :class:`FastPlan`; no
    conflict schedule. Same ``sweep`` contract as :meth:`FastPlan.sweep`."""

    def __init__(self, layout: Layout, trans: np.ndarray, scatter: np.ndarray, loop,
                 codes=None):
        self.loop, self.n_batches = loop, len(layout.order)  # one metaball a step
        cls, self.tables = layout_tables(layout, codes)
        self.order = layout.order
        # Per-metaball data by rank (processing order), so the loop streams through it.
        self.ranked = (np.ascontiguousarray(layout.center_flat[self.order], dtype=np.int64),
                       np.ascontiguousarray(cls[self.order], dtype=np.int64))
        self.trans = np.ascontiguousarray(trans[self.order], dtype=DTYPE)
        self.scatter = np.ascontiguousarray(scatter[self.order], dtype=DTYPE)
        self.depth = np.ascontiguousarray(layout.distance[self.order], dtype=DTYPE)
        self.soft_depth = float(layout.soft_depth)
        self.n_full = _full_coverage_counts(self.tables[5], self.tables[3])
        # the beam alone (no S_p) reads no ring: the kernels stop at the footprint
        self.n_read = self.tables[3] if not np.any(scatter) else self.tables[4]

    def sweep(self, matrix: np.ndarray, reverse: bool = False, direct: np.ndarray | None = None,
              soft_depth: float | None = None, final=(True, True), arriving=False):
        """:meth:`FastPlan.sweep`; a matrix whose ``final`` is False is left as it came where
        the soft kernels would have to convert it back from their logs (~2 ms per 100 000
        elements)."""
        off, w_fp, w_disc, n_fp, _n_disc, raw_fp = self.tables
        stencils = (*self.ranked, off, w_fp, w_disc, raw_fp, n_fp, self.n_read, self.trans,
                    self.scatter)
        h = self.soft_depth if soft_depth is None else float(soft_depth)
        if h > 0:
            return self._sweep_soft(matrix, direct, reverse, stencils, h, final, arriving)
        if direct is None:
            ranked = np.zeros(len(self.order), DTYPE)
            self.loop.sweep(matrix, *stencils, ranked, reverse)
        else:
            both = np.stack([matrix, direct], axis=1)
            ranked = np.zeros((len(self.order), 3), DTYPE)
            self.loop.sweep_with_beam(both, *stencils, ranked, reverse)
            matrix[:], direct[:] = both[:, 0], both[:, 1]
        out = np.empty_like(ranked)
        out[self.order] = ranked
        return out if direct is None else (out[:, 0], out[:, 1], out[:, 2])

    def _sweep_soft(self, matrix, direct, reverse, stencils, h, final, arriving=False):
        """The soft order (module docstring) in the log domain, light in units of SOFT_EPS:
        per element log(light / eps + 1) (and the beam's) and their recent log changes, side
        by side (:mod:`cloudmatrix._numba_sweep`)."""
        mats = [matrix] if direct is None else [matrix, direct]
        state = np.zeros((len(matrix), 2 * len(mats)), DTYPE)
        for k, m in enumerate(mats):
            state[:, k] = _log_light(m)
        ranked = np.zeros((len(self.order), 3), DTYPE)
        width = max(int(self.n_read.max(initial=0)), 1)
        scratch = np.zeros((self.loop.SCRATCH_ROWS, width + self.loop.LANES - 1), DTYPE)
        kernel = self.loop.sweep_soft if direct is None else self.loop.sweep_soft_with_beam
        kernel(state, self.depth, h, *stencils[:8], self.n_full, *stencils[8:],
               ranked, reverse, 1.0 / SOFT_EPS, SOFT_MAX_BRIGHTENING, SOFT_MAX_WRITE_LOG, scratch)
        for k, m in enumerate(mats):
            if final[k]:
                m[:] = np.expm1(state[:, k]) * SOFT_EPS
        if direct is None and not arriving:  # only the light's column back in input order
            out = np.empty(len(self.order))
            out[self.order] = ranked[:, 0] * SOFT_EPS
            return out
        out = np.empty_like(ranked)
        out[self.order] = ranked * SOFT_EPS
        return out[:, 0], out[:, 0 if direct is None else 1], out[:, 2]


def _log_light(m):
    """log(m / SOFT_EPS + 1), the soft kernels' light; one log for a uniform matrix (a sun's
    sweep starts from 1 everywhere: the log of 100 000 elements cost ~2 ms)."""
    if len(m) and m.min() == m.max():
        return np.full(len(m), np.log1p(DTYPE(m[0]) / SOFT_EPS))
    return np.log1p(np.asarray(m, DTYPE) / SOFT_EPS)


#: _full_coverage_counts of the cached class sets' tables: id(raw_fp) -> (raw_fp, counts)
_FULL_COUNTS: dict = {}


def _full_coverage_counts(raw_fp, n_fp):
    """Per class, how many leading footprint entries have coverage 1 (the soft kernels write
    those without a log); kept for the last few tables (a set cache hit returns the same
    read-only ``raw_fp``)."""
    with _STENCILS_LOCK:
        hit = _FULL_COUNTS.get(id(raw_fp))
        if hit is not None and hit[0] is raw_fp:
            return hit[1]
        counts = _leading_full(raw_fp, n_fp)
        while len(_FULL_COUNTS) >= _STENCILS_KEPT:
            _FULL_COUNTS.pop(next(iter(_FULL_COUNTS), None), None)
        _FULL_COUNTS[id(raw_fp)] = (raw_fp, counts)
        return counts


def _leading_full(raw_fp, n_fp):
    past = np.arange(raw_fp.shape[1] + 1)[None, :] >= n_fp[:, None]  # a column past every row
    partial = np.pad(raw_fp != 1.0, ((0, 0), (0, 1))) | past
    return np.argmax(partial, axis=1).astype(np.int64)


def footprint_area(layout: Layout, codes: np.ndarray | None = None) -> np.ndarray:
    """Each metaball's footprint area on the matrix, in elements: the sum of its elements'
    coverage (the centre element counts in full), what its write spreads its column mass over
    (``codes``: the classes to build the tables for, :func:`_class_tables`)."""
    cls, tables = layout_tables(layout, codes)
    return tables[5].sum(axis=1)[cls]


def footprint_overlap(layout: Layout, codes: np.ndarray | None = None) -> np.ndarray:
    """Each metaball's footprint weights' self-overlap, sum(w^2) / sum(w) (1 for a footprint of
    whole elements; less where the anti-aliased edge is a large part of it): the share of the
    light a same-footprint write of zero transmittance takes from the footprint's mean read
    (``codes`` as :func:`footprint_area`)."""
    cls, tables = layout_tables(layout, codes)
    raw = tables[5]
    return ((raw * raw).sum(axis=1) / raw.sum(axis=1))[cls]


def class_codes(layout: Layout) -> np.ndarray:
    """The stencil classes present in ``layout``, as sorted codes (radius key x PHASES^2 +
    sub-element phase): what :func:`_class_tables` builds tables for."""
    return np.flatnonzero(np.bincount(_codes(layout)))


def layout_tables(layout: Layout, codes: np.ndarray | None = None):
    """:func:`_class_tables` of ``layout``, kept on the layout (a layout is not changed once
    made): a first pass asks for each layout's tables three times (its sweep plan, its
    footprint area, its footprint overlap), and each time rebuilt the flat offsets."""
    kept = layout.__dict__.setdefault("_class_tables", {})
    key = None if codes is None else np.asarray(codes).tobytes()
    if key not in kept:
        kept[key] = _class_tables(layout, codes)
    return kept[key]


def _codes(layout: Layout) -> np.ndarray:
    return layout.fp_key * (PHASES * PHASES) + layout.phase


def _class_tables(layout: Layout, codes: np.ndarray | None = None):
    """Each metaball's stencil class (footprint radius key and sub-element phase) in input order,
    and the classes' tables (:func:`_stencil_tables`) for ``codes`` (sorted, every class of
    the layout among them; default :func:`class_codes`: layouts that pass the same set share one
    cached set of tables). Refuses a first pass that would touch more than MAX_STENCIL_ENTRIES
    matrix entries."""
    n_phase = PHASES * PHASES
    code = _codes(layout)
    if codes is None:
        present = np.bincount(code) > 0  # np.unique(code, return_inverse=True), without its sort
        codes, cls = np.flatnonzero(present), (np.cumsum(present) - 1)[code]
    else:  # a lookup table: 20x cheaper than searchsorted here
        index = np.zeros(int(codes[-1]) + 1 if len(codes) else 1, np.int64)
        index[codes] = np.arange(len(codes))
        cls = index[code]
    tables = _stencil_tables(layout, codes // n_phase, codes % n_phase)
    n_fp, n_disc = tables[3], tables[4]
    entries = int(n_disc[cls].sum())
    if entries > MAX_STENCIL_ENTRIES:
        raise ValueError(
            f"first pass would touch {entries} matrix entries (footprints up to "
            f"{n_fp.max()} elements); raise pixel_size or lower scale"
        )
    return cls, tables


#: Stencils of the last few class sets. A relight of the same cloud meets the same classes
#: (radius keys and phases) frame after frame; only the flat offsets follow the matrix width.
_STENCILS: dict = {}
_STENCILS_KEPT = 4
#: Each class's own stencil row (its live entries), for a set that misses: a turning light
#: changes which phases are present, so a new set is mostly classes seen before. A row does not
#: depend on the other classes of its set (:func:`_local_stencils`), so a set built from cached
#: rows equals one built afresh, to the bit.
_CLASS_ROWS: dict = {}
_CLASS_ROWS_KEPT = 4096
#: Held while these caches change: the fixed sky's worker thread builds tables beside the
#: caller's (first_pass._FixedSkyJob).
_STENCILS_LOCK = threading.Lock()


def _stencil_tables(layout: Layout, keys: np.ndarray, phases: np.ndarray):
    """Per class (radius key, sub-element phase): flat element offsets sorted footprint first,
    the normalised footprint and disc weights, and the footprint and disc counts."""
    r_fp, r_read = layout.footprint_radius(keys), layout.read_radius(keys)
    ox, oy = layout.offset(phases)
    reach = layout.reach(keys)
    # Keyed on everything the stencils are made of, so a changed layout rule cannot hit.
    per_class = np.stack([r_fp, r_read, ox, oy, reach.astype(np.float64)], axis=1)
    key = per_class.tobytes()
    with _STENCILS_LOCK:
        local = _STENCILS.get(key)
        if local is None:
            local = _assembled(layout, keys, phases, [row.tobytes() for row in per_class])
            while len(_STENCILS) >= _STENCILS_KEPT:
                _STENCILS.pop(next(iter(_STENCILS), None), None)  # the oldest
            _STENCILS[key] = local
    dy, dx, wf, wd, n_fp, n_disc, raw_fp = local
    live = np.arange(dy.shape[1])[None, :] < n_disc[:, None]
    off = np.where(live, dy * layout.shape[1] + dx, layout.shape[0] * layout.shape[1])
    return off, wf, wd, n_fp, n_disc, raw_fp  # pads of ``off``: one matrix further


def _assembled(layout, keys, phases, class_keys):
    """:func:`_local_stencils` of a class set from the cached rows of its classes, computing
    only the classes not seen before; arrays read-only (they are shared)."""
    missing = [i for i, k in enumerate(class_keys) if k not in _CLASS_ROWS]
    if missing:
        dy, dx, wf, wd, n_fp, n_disc, raw_fp = _local_stencils(layout, keys[missing],
                                                                 phases[missing])
        for j, i in enumerate(missing):
            n = n_disc[j]
            _CLASS_ROWS[class_keys[i]] = (*(a[j, :n].copy() for a in (dy, dx, wf, wd, raw_fp)),
                                          int(n_fp[j]))
    rows = [_CLASS_ROWS[k] for k in class_keys]  # before the bound drops any of them
    while len(_CLASS_ROWS) > _CLASS_ROWS_KEPT:
        _CLASS_ROWS.pop(next(iter(_CLASS_ROWS), None), None)
    n_disc = np.array([len(r[0]) for r in rows], np.int64)
    n_fp = np.array([r[5] for r in rows], np.int64)
    width = int(n_disc.max())
    columns = np.arange(width)[None, :] < n_disc[:, None]
    local = [np.zeros((len(rows), width), np.int64) for _ in range(2)]
    local += [np.zeros((len(rows), width)) for _ in range(3)]
    for part, table in enumerate(local):
        table[columns] = np.concatenate([r[part] for r in rows])
    dy, dx, wf, wd, raw_fp = local
    local = (dy, dx, wf, wd, n_fp, n_disc, raw_fp)
    for a in local:
        a.setflags(write=False)
    return local


def _local_stencils(layout: Layout, keys: np.ndarray, phases: np.ndarray):
    """:func:`_stencil_tables` before the matrix width is known: each entry's (dy, dx) from the
    centre element instead of its flat offset. Each class's row (its first n_disc entries)
    depends on that class alone: entries in the order of an exact distance sort (ties in raster
    order, the same for any grid size), weights normalised by a sum in that order."""
    reach = int(layout.reach(keys).max())
    dy, dx = np.mgrid[-reach : reach + 1, -reach : reach + 1]
    dy, dx = dy.ravel(), dx.ravel()
    centre = (2 * reach + 1) * reach + reach
    phase_set, by_phase = np.unique(phases, return_inverse=True)
    ox, oy = layout.offset(phase_set)
    dist = np.hypot(dx[None, :] - ox[:, None], dy[None, :] - oy[:, None])  # per phase
    w_fp, w_disc = _weights(layout.footprint_radius(keys)[:, None],
                            layout.read_radius(keys)[:, None], dist[by_phase], centre)
    in_fp, in_disc = w_fp > 0, w_disc > 0
    n_fp, n_disc = in_fp.sum(axis=1), in_disc.sum(axis=1)
    width = int(n_disc.max())
    order = _footprint_then_ring(dist, by_phase, in_fp, in_disc & ~in_fp, width)
    live = np.arange(width)[None, :] < n_disc[:, None]
    wf = np.take_along_axis(w_fp, order, axis=1) * live
    wd = np.take_along_axis(w_disc, order, axis=1) * live
    wf /= np.cumsum(wf, axis=1)[:, -1:]  # in entry order: trailing pads change nothing
    wd /= np.cumsum(wd, axis=1)[:, -1:]
    raw_fp = np.take_along_axis(w_fp, order, axis=1) * (np.arange(width)[None, :] < n_fp[:, None])
    return dy[order], dx[order], wf, wd, n_fp, n_disc, raw_fp


def _footprint_then_ring(dist, by_phase, in_fp, in_ring, width):
    """Each class's stencil elements (rows of ``in_fp``, ``in_ring``): the footprint, then the
    ring, each nearest first, ties by element index, padded with element 0 to ``width``. One
    stable argsort of the distances per sub-element phase (``dist`` rows), not one per class."""
    near = np.argsort(dist, axis=1, kind="stable")[by_phase]
    rows = np.arange(len(by_phase))[:, None]
    keep = np.concatenate([in_fp[rows, near], in_ring[rows, near]], axis=1)
    picked = np.concatenate([near, near], axis=1)
    r, c = np.nonzero(keep)
    order = np.zeros((len(by_phase), width), np.int64)
    order[r, (np.cumsum(keep, axis=1) - 1)[r, c]] = picked[r, c]
    return order
