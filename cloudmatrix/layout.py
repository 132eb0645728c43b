"""Where each metaball lands on a light's recording matrix.

A layout fixes the discretisation shared by the fast and the reference sweeps: the matrix shape,
each metaball's centre element (the element containing its projected centre) and where inside it
the centre lies (a sub-position on a PHASES x PHASES grid, coarser for big footprints, see
:func:`phase_steps`), its footprint radius in elements (quantised to 1/QUANT element), its read
radius (footprint plus ring) and the processing order (nearest to the light first). Footprints are
anti-aliased: an element's weight is the share of it the disc covers, approximated by
``clip(radius + 0.5 - distance, 0, 1)``, so a metaball gliding across the matrix changes what it
reads and writes smoothly instead of a whole element at a time.

A turning sun must change the lighting smoothly (docs/algorithm.md, "Smooth under a turning
light"): the matrix axes turn continuously with the light (:func:`light_basis`), centres snap to
1/16 element where footprints are small, and ``soft_depth`` lets the sweep fade in the shadow of a
metaball that is barely nearer the light, so two neighbours trading places in the processing
order change nothing at the moment they trade.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import kernels
from .lights import DirectionalLight, PointLight

#: Footprint radii are quantised to 1/QUANT of an element.
QUANT = 4
#: Sub-element positions of a centre per axis (the finest grid; big footprints use a coarser one).
PHASES = 16
#: A footprint of radius r elements snaps its centre to about 1 / (PHASE_DETAIL / r) element: a
#: snap then moves the footprint's rim by the same small share of its radius whatever its size
#: (1/36 here), and a big footprint needs few classes.
PHASE_DETAIL = 36.0
#: Largest distance of a quantised centre from its element's centre, per axis.
MAX_OFFSET = 0.5 - 0.5 / PHASES
#: Largest footprint radius in elements; bigger metaballs are clipped to it.
MAX_FOOTPRINT = 48.0
#: The same for point lights, where a metaball around the light would cover a whole face.
MAX_FOOTPRINT_POINT = 16.0
#: The most matrix elements a layout may use.
MAX_ELEMENTS = 1 << 25
#: The most stencil entries (footprint + ring over all metaballs) a first pass may touch.
MAX_STENCIL_ENTRIES = 60_000_000


@dataclass
class Layout:
    """Per-light discretisation. Arrays are in input order unless noted."""

    shape: tuple[int, int]   # (rows, cols) of the flat matrix
    row: np.ndarray          # (N,) int64 centre element row
    col: np.ndarray          # (N,) int64 centre element column
    phase: np.ndarray        # (N,) int64 sub-element position, px + PHASES * py
    fp_key: np.ndarray       # (N,) int64 footprint radius in 1/QUANT elements
    ring_factor: float       # ring width as a share of the footprint radius (at least 1 element)
    order: np.ndarray        # (N,) processing order, nearest to the light first
    distance: np.ndarray     # (N,) distance to the light plane (sun) or the light (point)
    element_size: float      # world units (sun) or tangent units at unit distance (point)
    soft_depth: float = 0.0  # world units over which a nearer metaball's shadow fades in (0: sharp)
    radius_elements: np.ndarray | None = None  # (N,) footprint radius in elements, not quantised

    @property
    def center_flat(self) -> np.ndarray:
        return self.row * self.shape[1] + self.col

    def footprint_radius(self, key=None) -> np.ndarray:
        key = self.fp_key if key is None else key
        return np.asarray(key, dtype=np.float64) / QUANT

    def read_radius(self, key=None) -> np.ndarray:
        """Footprint plus ring: ring = max(1 element, ring_factor * footprint radius)."""
        r = self.footprint_radius(key)
        return r + np.maximum(1.0, self.ring_factor * r)

    def reach(self, key=None) -> np.ndarray:
        """Largest |dx| or |dy| (elements) of an element the read disc touches."""
        return np.floor(self.read_radius(key) + 0.5 + MAX_OFFSET).astype(np.int64)

    def offset(self, phase=None):
        """Centre position relative to its element's centre, (ox, oy) in elements."""
        phase = self.phase if phase is None else np.asarray(phase)
        px, py = phase % PHASES, phase // PHASES
        return (px + 0.5) / PHASES - 0.5, (py + 0.5) / PHASES - 0.5


def coverage(radius, distance):
    """Share of an element inside a disc, from the distance of its centre (a 1-element ramp)."""
    return np.clip(radius + 0.5 - distance, 0.0, 1.0)


def phase_steps(key) -> np.ndarray:
    """Sub-positions per axis for footprints of radius key / QUANT elements: a power of two, at
    most PHASES, about PHASE_DETAIL / radius."""
    r = np.maximum(np.asarray(key, dtype=np.float64) / QUANT, 1e-9)
    exp = np.clip(np.round(np.log2(PHASE_DETAIL / r)), 0, np.log2(PHASES))
    return (2 ** exp).astype(np.int64)


def _phase_steps_per_metaball(key: np.ndarray) -> np.ndarray:
    """:func:`phase_steps` of every metaball's key, looked up in a table of the keys 0..max (a
    few hundred logs instead of one per metaball: ~1 ms at 24 000)."""
    if not len(key):
        return np.empty(0, np.int64)
    return phase_steps(np.arange(int(key.max()) + 1))[key]


def _snap(u: np.ndarray, steps: np.ndarray, lo: int = 0, hi: int | None = None):
    """Element index and sub-element phase of element-unit coordinates. Phases are positions on
    the PHASES grid; with fewer ``steps`` per element a centre takes the fine position next to
    the centre of its coarse bin (at most half a fine step off)."""
    cell = np.floor(u)
    if hi is not None:
        cell = np.clip(cell, lo, hi)
    frac = np.clip(u - cell, 0.0, 1.0 - 1e-12)
    coarse = np.minimum((frac * steps).astype(np.int64), steps - 1)
    stride = PHASES // steps
    return cell.astype(np.int64), coarse * stride + stride // 2


def light_basis(direction) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors spanning the plane perpendicular to ``direction``: the world x and y axes
    turned by the smallest rotation that takes straight down (0, 0, -1) onto ``direction``.

    They turn continuously with the light (a basis picked from the light's smallest component
    jumped by up to 90 degrees where two components crossed, and every footprint jumped with it);
    the one direction where this rotation is undefined, straight up, uses fixed axes.
    """
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    c = -d[2]  # cos of the angle between straight down and d
    if c < -1.0 + 1e-9:  # straight up
        return np.array([1.0, 0.0, 0.0]), np.array([0.0, -1.0, 0.0])
    axis = np.array([d[1], -d[0], 0.0])  # (0, 0, -1) x d
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]],
                  [-axis[1], axis[0], 0.0]])
    rot = np.eye(3) + k + k @ k / (1.0 + c)  # Rodrigues for unit vectors: a -> d
    return rot[:, 0], rot[:, 1]


def _quantise(radius_elements: np.ndarray, cap: float = MAX_FOOTPRINT) -> np.ndarray:
    r = np.minimum(radius_elements, cap)
    return np.round(r * QUANT).astype(np.int64)


def _processing_order(distance, x, y, radii) -> np.ndarray:
    """Nearest first; ties broken by position and size so input order never matters."""
    # 4x cheaper than lexsort and the same order when no two distances tie (then any sort
    # gives it, so not the stable one: ~0.9 of its time); ties take the lexsort.
    order = _argsort(distance)
    if len(order) and (np.diff(distance[order]) > 0).all():
        return order
    return np.lexsort((radii, y, x, distance))


def _argsort(values: np.ndarray) -> np.ndarray:
    """np.argsort(values, kind="stable") of float64 ``values`` without NaN, as a compiled
    radix sort where numba is installed (~8x faster at 24 000: the four sky layouts and the sun's sort each frame)."""
    loop = kernels.compiled(_radix_argsort_loop) if kernels.active() == "numba" else None
    if loop is None or len(values) < 2:
        return np.argsort(values)
    out = np.empty(len(values), np.int64)
    keys = np.asarray(values, np.float64) + 0.0  # -0.0 becomes 0.0: a tie, as for numpy
    loop(keys.view(np.uint64), out, np.empty_like(out))
    return out


def _radix_argsort_loop(bits, out, spare):
    """A stable LSD radix argsort of float64 values given as their bits (uint64) into ``out``:
    each value's bits made to sort as unsigned integers (negatives: all bits flipped, others:
    the sign bit set), then 11-bit digits, lowest first, a pass skipped where every value has
    the same digit (the high digits of values in a narrow range)."""
    n = bits.shape[0]
    sign = np.uint64(1) << np.uint64(63)
    keys = np.empty(n, np.uint64)
    for i in range(n):
        b = bits[i]
        keys[i] = ~b if b & sign else b | sign
        out[i] = i
    counts = np.zeros(2048, np.int64)
    for shift in range(0, 64, 11):
        counts[:] = 0
        for i in range(n):
            counts[(keys[i] >> np.uint64(shift)) & np.uint64(2047)] += 1
        if counts.max() == n:
            continue
        total = 0
        for d in range(2048):
            c = counts[d]
            counts[d] = total
            total += c
        for i in range(n):
            j = out[i]
            d = (keys[j] >> np.uint64(shift)) & np.uint64(2047)
            spare[counts[d]] = j
            counts[d] += 1
        out[:] = spare


def _check_size(rows: int, cols: int, what: str) -> None:
    if rows * cols > MAX_ELEMENTS:
        raise ValueError(
            f"recording matrix would be {rows} x {cols} elements ({what}); "
            "raise pixel_size or lower scale"
        )


def _project(centers, axis) -> np.ndarray:
    """``centers @ axis`` without BLAS: OpenBLAS threads a (N, 3) product and its worker then
    spins for a while on the other core, where the fixed sky's worker thread sweeps (a cold
    frame of the compact 24k cloud, one thread, near idle: 606 ms wall with OpenBLAS's
    threads, 389 with ``OPENBLAS_NUM_THREADS=1``)."""
    a = np.asarray(axis, np.float64)
    return centers[:, 0] * a[0] + centers[:, 1] * a[1] + centers[:, 2] * a[2]


def directional_layout(centers, radii, light: DirectionalLight, element_size, ring_factor,
                       soft_depth=0.0):
    """Orthographic matrix perpendicular to a sun, just large enough for every read disc (where
    numba is installed, its per-metaball arithmetic in two compiled loops,
    :func:`_directional_compiled`: the same layout, ~0.6x of the NumPy steps' time at 24 000)."""
    plain = (len(centers) and np.asarray(centers).dtype == np.float64
             and np.asarray(radii).dtype == np.float64)  # (else NumPy's own promotions)
    loops = _layout_loops() if kernels.active() == "numba" and plain else None
    if loops is not None:
        return _directional_compiled(loops, centers, radii, light, element_size, ring_factor,
                                     soft_depth)
    u, v = light_basis(light.direction)
    x = _project(centers, u) / element_size
    y = _project(centers, v) / element_size
    depth = _project(centers, light.direction)
    key = _quantise(radii / element_size)
    none = np.empty(0, np.int64)
    lay = Layout((0, 0), none, none, none, key, ring_factor, none, depth, element_size,
                 float(soft_depth), radii / element_size)
    reach = lay.reach() + 1.0
    # Anchored to the cloud itself, so moving the cloud moves the grid with it.
    x0 = np.min(x - reach) if len(x) else 0.0
    y0 = np.min(y - reach) if len(y) else 0.0
    steps = _phase_steps_per_metaball(key)
    col, px = _snap(x - x0, steps)
    row, py = _snap(y - y0, steps)
    cols = int(np.max(col + reach)) + 2 if len(x) else 1
    rows = int(np.max(row + reach)) + 2 if len(y) else 1
    _check_size(rows, cols, f"element size {element_size:.4g}")
    lay.shape, lay.row, lay.col, lay.phase = (rows, cols), row, col, px + PHASES * py
    lay.order = _processing_order(depth, x, y, radii)
    return lay


def _grid_loop(centers, radii, u, v, w, element_size, ring_factor, x, y, depth, key, reach):
    """Per metaball its matrix coordinates x, y (elements), its depth along ``w``, its radius
    key and its reach (:meth:`Layout.reach`), in :func:`directional_layout`'s arithmetic, step
    for step; returns the lowest x and y less their reach and one element."""
    x0 = np.inf
    y0 = np.inf
    for i in range(centers.shape[0]):
        c0, c1, c2 = centers[i, 0], centers[i, 1], centers[i, 2]
        x[i] = (c0 * u[0] + c1 * u[1] + c2 * u[2]) / element_size
        y[i] = (c0 * v[0] + c1 * v[1] + c2 * v[2]) / element_size
        depth[i] = c0 * w[0] + c1 * w[1] + c2 * w[2]
        k = np.int64(np.round(min(radii[i] / element_size, MAX_FOOTPRINT) * QUANT))
        key[i] = k
        r = np.float64(k) / QUANT
        reach[i] = np.int64(np.floor(r + max(1.0, ring_factor * r) + 0.5 + MAX_OFFSET))
        x0 = min(x0, x[i] - (np.float64(reach[i]) + 1.0))
        y0 = min(y0, y[i] - (np.float64(reach[i]) + 1.0))
    return x0, y0


def _snap_loop(x, x0, steps_of, key, reach, cells, phase, weight):
    """:func:`_snap` of ``x - x0`` with each metaball's steps (``steps_of[key]``): the element
    into ``cells``, the phase times ``weight`` added to ``phase``; returns the largest element
    plus its reach and one (the matrix's extent along x, less 2)."""
    top = -np.inf
    for i in range(x.shape[0]):
        at = x[i] - x0
        cell = np.floor(at)
        frac = min(max(at - cell, 0.0), 1.0 - 1e-12)
        steps = steps_of[key[i]]
        coarse = min(np.int64(frac * steps), steps - 1)
        stride = PHASES // steps
        cells[i] = np.int64(cell)
        phase[i] += (coarse * stride + stride // 2) * weight
        top = max(top, cell + (np.float64(reach[i]) + 1.0))
    return top


_LAYOUT_LOOPS: list = []


def _layout_loops():
    """(:func:`_grid_loop`, :func:`_snap_loop`) compiled (once), or None without numba."""
    if not _LAYOUT_LOOPS:
        grid, snap = kernels.compiled(_grid_loop), kernels.compiled(_snap_loop)
        _LAYOUT_LOOPS.append(None if grid is None or snap is None else (grid, snap))
    return _LAYOUT_LOOPS[0]


def _directional_compiled(loops, centers, radii, light, element_size, ring_factor, soft_depth):
    """:func:`directional_layout` with its per-metaball steps in compiled loops: the same
    arithmetic in the same order (tests/core/test_layout_compiled.py checks the two to the
    bit)."""
    grid, snap = loops
    u, v = light_basis(light.direction)
    n = len(centers)
    centers, radii = np.ascontiguousarray(centers), np.ascontiguousarray(radii)
    x, y, depth = np.empty(n), np.empty(n), np.empty(n)
    key, reach = np.empty(n, np.int64), np.empty(n, np.int64)
    x0, y0 = grid(centers, radii, u, v, np.asarray(light.direction, np.float64),
                  float(element_size), float(ring_factor), x, y, depth, key, reach)
    steps_of = phase_steps(np.arange(int(key.max()) + 1))
    col, row, phase = np.empty(n, np.int64), np.empty(n, np.int64), np.zeros(n, np.int64)
    cols = int(snap(x, x0, steps_of, key, reach, col, phase, 1)) + 2
    rows = int(snap(y, y0, steps_of, key, reach, row, phase, PHASES)) + 2
    _check_size(rows, cols, f"element size {element_size:.4g}")
    lay = Layout((rows, cols), row, col, phase, key, ring_factor, np.empty(0, np.int64), depth,
                 element_size, float(soft_depth), radii / element_size)
    lay.order = _processing_order(depth, x, y, radii)
    return lay


# Cube faces: (major axis, the two in-plane axes).
_FACE_AXES = ((0, 1, 2), (1, 2, 0), (2, 0, 1))


def point_layout(centers, radii, light: PointLight, element_size, ring_factor, soft_depth=0.0):
    """Six perspective matrices (a cube map around the light), stacked as rows of one matrix.

    ``element_size`` is the tangent-plane size of an element at unit distance. Each face is padded
    by the widest read radius so a stencil never leaves its face; metaballs near a seam see only
    the light on their own face (a documented approximation).
    """
    w = centers - light.position
    dist = np.linalg.norm(w, axis=1)
    major = np.argmax(np.abs(w), axis=1)
    n = len(w)
    a = np.empty(n)
    b = np.empty(n)
    depth = np.empty(n)
    face = np.empty(n, np.int64)
    for k, i, j in _FACE_AXES:
        sel = major == k
        wk = np.abs(w[sel, k])
        depth[sel] = np.maximum(wk, 1e-12)
        a[sel] = w[sel, i] / depth[sel]
        b[sel] = w[sel, j] / depth[sel]
        face[sel] = 2 * k + (w[sel, k] < 0)
    res = int(np.clip(np.ceil(2.0 / element_size), 8, 2048))
    h = 2.0 / res
    key = _quantise(radii / depth / h, MAX_FOOTPRINT_POINT)
    none = np.empty(0, np.int64)
    lay = Layout((0, 0), none, none, none, key, ring_factor, none, dist, h, float(soft_depth),
                 radii / depth / h)
    margin = int(np.max(lay.reach())) + 1 if n else 1
    pad = res + 2 * margin
    _check_size(6 * pad, pad, f"cube face {res} elements")
    steps = _phase_steps_per_metaball(key)
    col, px = _snap((a + 1.0) / h, steps, 0, res - 1)
    row, py = _snap((b + 1.0) / h, steps, 0, res - 1)
    lay.shape, lay.phase = (6 * pad, pad), px + PHASES * py
    lay.col, lay.row = margin + col, face * pad + margin + row
    lay.order = _processing_order(dist, face * 4.0 + a, b, radii)
    return lay


def make_layout(centers, radii, light, element_size, ring_factor, soft_depth=0.0) -> Layout:
    """``soft_depth``: world depth over which the sweep fades in a nearer metaball's shadow
    (:attr:`Layout.soft_depth`; 0 = the paper's sharp order)."""
    if isinstance(light, PointLight):
        return point_layout(centers, radii, light, element_size, ring_factor, soft_depth)
    return directional_layout(centers, radii, light, element_size, ring_factor, soft_depth)
