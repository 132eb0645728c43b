"""Multiple scattering on a coarse grid, fed by the first pass's beam (issue 14).

The recording matrix gives each metaball its unscattered sunlight D (the shadows). The light
scattered out of the beam is solved on a coarse world grid by discrete ordinates with the
medium's Henyey-Greenstein phase split by delta-M (Wiscombe 1977): a share f = g^2 of every
scattering stays in the forward peak, the rest leaves with the lobe g' = (g - f) / (1 - f):

    dL/ds = -sigma_t' L + sigma_s' [D' p'(s . w) + (phi + 3 g' F . w) / 4 pi]
    sigma_t' = sigma_t - f sigma_s,   sigma_s' = (1 - f) sigma_s,   D' = exp(-tau'),

along the grid's 26 lattice directions (upwind, an exact exponential per cell step, the
scattered light's phase cut to its P1 part: phi the fluence, F the flux), by source iteration
from zero; D' is marched through the grid toward the sun. Pass two (:func:`colours`), per
metaball toward the eye e, before albedo / 4 pi and with mean-1 phases as in the split model:

    D HG(cos, g) + w peak(cos) + 4 pi f L(e) + (1 - f) (phi + 3 g' F . e)

(the first term is the exact single scattering of the matrix's beam, as in Nakajima & Tanaka's
TMS correction; ``peak`` = HG(cos, peak_g) minus the truncated lobe (1 - f) HG(cos, g'), >= 0:
the light delta-M keeps in the beam, scattered toward the eye only near the forward direction;
its weight w (:func:`peak_weight`) makes the two beam terms equal, in the forward direction,
the forward series of the peak's light on the grid's optical depth (:func:`forward_series`:
its spread grows with the number of peak scatterings), in place of the first shipped model's
delta-M excess D' - D;
L(e) is, as shipped, a von Mises-Fisher lobe of the fluence phi and mean direction F / phi at the
metaball (:func:`lobe_radiance`; per-point terms a billboard shader evaluates:
:func:`point_terms`, ``cloudmatrix.shading``'s MULTIPLE); the study's march through the grid along
e and the P1 part remain as ``colours(eye_term=...)``). No constant is fitted to a reference except
``peak_g`` (docs/evaluation.md, "Multiple scattering by discrete ordinates"). Directional lights
only; other light parts keep their beam's single scattering. Each separate cloud gets its own
grid (:func:`pieces`; lit through the others' shadows). The settings' defaults: 16 cells, 8
source iterations from zero, one empty cell around the cloud (10 iterations and two cells gave the
same figures at 0.6x the cells and 0.8x the sweeps).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import threading
from dataclasses import dataclass

import numpy as np

from . import kernels, shading
from ._value_cache import ValueCache
from .lights import DirectionalLight
from .metaballs import Metaballs
from .optics import henyey_greenstein, luminance

#: The 26 lattice directions: the steps to a cell's neighbours across faces, edges and corners.
OFFSETS = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)
                    if (i, j, k) != (0, 0, 0)], np.int64)
DIRECTIONS = OFFSETS / np.linalg.norm(OFFSETS, axis=1)[:, None]


@functools.cache
def solid_angles(n: int = 200_000) -> np.ndarray:
    """Each lattice direction's share of the sphere (its nearest-direction cell), in sr, from
    n points of a Fibonacci sphere (deterministic; sums to 4 pi; computed once, on first use:
    ~0.1 s)."""
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    r = np.sqrt(1.0 - z * z)
    phi = math.pi * (3.0 - math.sqrt(5.0)) * k
    v = np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)
    near = np.argmax(v @ DIRECTIONS.T, axis=1)
    out = np.bincount(near, minlength=len(DIRECTIONS)) / n * 4.0 * math.pi
    out.flags.writeable = False
    return out


@dataclass(frozen=True)
class MultipleScattering:
    """The grid solve's settings. resolution: cells along the longest axis of each piece's box
    (:func:`pieces`: one grid per separate cloud); iterations: source iterations; g: the
    medium's HG asymmetry; peak_g: the lobe of the light delta-M keeps in the beam; pad_cells:
    empty cells around the cloud (the gathers near the cloud's edge read real cells);
    forward_weight: the peak lobe's weight matched to the forward series (:func:`peak_weight`;
    False: delta-M's excess beam D' - D, the model as first shipped); max_pieces: the most
    grids (a cloudscape of more separate clouds gets one grid over all; 1: always one);
    lobe_fit: the per-point fluence and mean direction fitted per cell to the solve's radiance
    in its 26 directions, each weighted by its solid angle / radiance^lobe_fit
    (:func:`fit_lobe`; 0: plain least squares, 2: relative errors; None: the solve's moments,
    the model before; 1 chosen on the training clouds: docs/evaluation.md item 10);
    cell_depth: the most optical depth (sigma_t' x cell size) a piece's densest cell may hold
    before its grid is refined (:func:`depth_factor`; None: never; docs/evaluation.md 12c);
    sun_depth: each directional sun's beam and forward peak from its optical depth tau by the
    additive depth matrix (:mod:`cloudmatrix.sun_depth`): D = exp(-tau), the peak's weight on
    :func:`peak_depth`, each with its own exact log-gradient (docs/evaluation.md item 17; False:
    the recording matrix's D and the grid's depth, the model before); peak_start, peak_end: the
    deep-core switch of the peak's depth from tau to the grid's (:func:`peak_depth`), a linear
    ramp from tau 3 to 9 (refitted by issue 14's rule among the settings smooth under a turning
    sun: docs/evaluation.md item 17b; row 7's hard step at 8 before)."""

    resolution: int = 16
    iterations: int = 8
    g: float = 0.85
    peak_g: float = 0.7
    pad_cells: int = 1
    forward_weight: bool = True
    max_pieces: int = 8
    lobe_fit: float | None = 1.0
    cell_depth: float | None = 3.4
    sun_depth: bool = True
    peak_start: float = 3.0
    peak_end: float = 9.0

    @property
    def forward_share(self) -> float:
        return self.g * self.g

    @property
    def g_prime(self) -> float:
        return (self.g - self.forward_share) / (1.0 - self.forward_share)

    def check(self):
        if not (isinstance(self.resolution, int) and self.resolution >= 2):
            raise ValueError(f"MultipleScattering.resolution = {self.resolution!r}: need an int >= 2")
        if not (isinstance(self.iterations, int) and self.iterations >= 1):
            raise ValueError(f"MultipleScattering.iterations = {self.iterations!r}: need an int >= 1")
        if not 0.0 <= self.g < 1.0:
            raise ValueError(f"MultipleScattering.g = {self.g}: must be in [0, 1)")
        if not 0.0 <= self.peak_g < 1.0:
            raise ValueError(f"MultipleScattering.peak_g = {self.peak_g}: must be in [0, 1)")
        if self.lobe_fit is not None and not 0.0 <= self.lobe_fit <= 4.0:
            raise ValueError(f"MultipleScattering.lobe_fit = {self.lobe_fit}: must be None or "
                             "in [0, 4]")
        if self.cell_depth is not None and not self.cell_depth > 0.0:
            raise ValueError(f"MultipleScattering.cell_depth = {self.cell_depth}: must be None "
                             "or > 0")
        if not (np.isfinite(self.peak_start) and np.isfinite(self.peak_end)
                and 0.0 <= self.peak_start <= self.peak_end):
            raise ValueError(f"MultipleScattering.peak_start, peak_end = {self.peak_start}, "
                             f"{self.peak_end}: need 0 <= peak_start <= peak_end, finite")
        if not (isinstance(self.max_pieces, int) and self.max_pieces >= 1):
            raise ValueError(f"MultipleScattering.max_pieces = {self.max_pieces!r}: need an int "
                             ">= 1")


@dataclass
class Grid:
    origin: np.ndarray  # (3,) world position of cell (0, 0, 0)'s corner
    h: float            # cell size
    shape: tuple        # (nx, ny, nz)


@dataclass
class PieceLight:
    """One piece's grid and fields (what a march toward the eye needs)."""

    index: np.ndarray    # the piece's metaballs (indices into the cloud)
    grid: Grid
    sig_t: np.ndarray    # sigma_t' per cell
    albedo: np.ndarray   # sigma_s' / sigma_t' per cell
    sun: np.ndarray      # first scattering's emission per unit extinction and sr, before p'
    moments: np.ndarray  # (4, ...) fluence and flux of the scattered light
    lobe: np.ndarray | None = None  # (4, ...) the fitted lobe's fluence and flux (lobe_fit)


@dataclass
class ScatteredLight:
    """One directional light's solve, per unit irradiance: each piece's grid and fields and, at
    each metaball, the reduced beam D', the fluence and the flux (from its own piece's grid)."""

    light: DirectionalLight
    pieces: tuple        # of PieceLight
    beam: np.ndarray     # (N,) D' at each metaball
    fluence: np.ndarray  # (N,) phi at each metaball
    flux: np.ndarray     # (N, 3) F at each metaball
    model: MultipleScattering = MultipleScattering()  # the settings it was solved with

    def _only(self) -> PieceLight:
        if len(self.pieces) != 1:
            raise ValueError(f"ScatteredLight: {len(self.pieces)} grids (one per separate "
                             "cloud): read .pieces")
        return self.pieces[0]

    grid = property(lambda self: self._only().grid)
    sig_t = property(lambda self: self._only().sig_t)
    albedo = property(lambda self: self._only().albedo)
    sun = property(lambda self: self._only().sun)
    moments = property(lambda self: self._only().moments)


#: the fewest cells across a piece's thinnest extent (its box around the metaballs' 3 sigma): a
#: deck 3.5 units thick and 70 long had two on 16 cells along its length, its depth toward the
#: sun smeared and its forward peak 1.6x too bright (docs/lookdev.md, "The stratocumulus");
#: the test clouds have 7.8 or more, shapes.cumulus 5.5-5.9, so their grids stay as they were
MIN_THIN_CELLS = 4
#: the most cells along the longest axis MIN_THIN_CELLS may ask for, in units of ``resolution``
MAX_THIN_FACTOR = 3


def make_grid(metaballs: Metaballs, model: MultipleScattering, finer: float = 1.0,
              bounds: tuple | None = None) -> Grid:
    """Cubic cells around every metaball's 3 sigma, ``resolution`` along the longest axis, finer
    where the box is thin: at least MIN_THIN_CELLS across its thinnest axis; the cell then
    divided by ``finer`` (:func:`depth_factor`); at most MAX_THIN_FACTOR x ``resolution`` along
    the longest. ``bounds``: the metaballs' box (:func:`_bounds`) where it is known."""
    lo, hi = _bounds(metaballs) if bounds is None else bounds
    longest = max(float((hi - lo).max()), 1e-12)
    h = longest / model.resolution
    h = max(min(h, float((hi - lo).min()) / MIN_THIN_CELLS) / finer,
            longest / (MAX_THIN_FACTOR * model.resolution))
    n = np.ceil((hi - lo) / h - 1e-9).astype(int) + 2 * model.pad_cells
    n = np.maximum(n, 1)
    origin = 0.5 * (lo + hi) - 0.5 * n * h
    return Grid(origin.astype(np.float64), h, tuple(int(v) for v in n))


#: the most :func:`depth_factor` refines a grid by (32 cells where 16 were)
MAX_DEPTH_FACTOR = 2.0


def depth_factor(sig_t: np.ndarray, h: float, model: MultipleScattering) -> float:
    """How much finer a piece's grid must be for its densest cell to hold at most
    ``model.cell_depth`` of optical depth: depth / cell_depth, between 1 and MAX_DEPTH_FACTOR.
    In proportion, not in steps, so a cloud that changes a little from frame to frame changes
    its cell a little, as a growing box does: no frame where the grid jumps (a step of 1.5x
    moved the scattered light 6.3 % in one frame of a growing cumulonimbus; docs/evaluation.md
    12c)."""
    depth = float(sig_t.max(initial=0.0)) * h
    if model.cell_depth is None or depth <= model.cell_depth:
        return 1.0
    return min(MAX_DEPTH_FACTOR, depth / model.cell_depth)


def _bounds(metaballs: Metaballs) -> tuple:
    """(lo, hi) (3,): the box around every metaball's 3 sigma."""
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    _loop(_bounds_loop)(np.ascontiguousarray(metaballs.centers, np.float64),
                        np.ascontiguousarray(metaballs.sigma, np.float64), lo, hi)
    return lo, hi


def _bounds_loop(centers, sigma, lo, hi):
    """lo, hi: the least centre - 3 sigma and the greatest centre + 3 sigma per axis (one pass,
    the same bits as NumPy's reductions: min and max round nothing; six running values in
    registers, not in lo and hi: 3x faster)."""
    l0, l1, l2, h0, h1, h2 = lo[0], lo[1], lo[2], hi[0], hi[1], hi[2]
    for i in range(centers.shape[0]):
        r = 3 * sigma[i]
        x, y, z = centers[i, 0], centers[i, 1], centers[i, 2]
        l0, l1, l2 = min(l0, x - r), min(l1, y - r), min(l2, z - r)
        h0, h1, h2 = max(h0, x + r), max(h1, y + r), max(h2, z + r)
    lo[0], lo[1], lo[2], hi[0], hi[1], hi[2] = l0, l1, l2, h0, h1, h2
    return lo


def _bounds_numpy(centers, sigma, lo, hi):
    lo[:] = (centers - 3 * sigma[:, None]).min(0)
    hi[:] = (centers + 3 * sigma[:, None]).max(0)
    return lo


def _boxes(metaballs: Metaballs, labels: np.ndarray, k: int) -> tuple:
    """(lo, hi) (k, 3): each label's box around its metaballs' 3 sigma."""
    order = np.argsort(labels, kind="stable")
    starts = np.searchsorted(labels[order], np.arange(k))
    s = 3 * metaballs.sigma[order, None]
    centers = metaballs.centers[order]
    return (np.minimum.reduceat(centers - s, starts), np.maximum.reduceat(centers + s, starts))


def _merged_boxes(lo, hi, group, k) -> tuple:
    """The boxes around each group's boxes."""
    new_lo, new_hi = np.full((k, 3), np.inf), np.full((k, 3), -np.inf)
    np.minimum.at(new_lo, group, lo)
    np.maximum.at(new_hi, group, hi)
    return new_lo, new_hi


def _touching(metaballs: Metaballs) -> np.ndarray:
    """(N,) labels 0 .. k - 1 of the metaballs' connected pieces: centres binned into cells of
    3 sigma_max, neighbouring occupied cells (26 around) joined (two metaballs whose 3 sigma
    spheres touch are always joined; a gap wider than 6 sigma_max always separates)."""
    flat = np.zeros(len(metaballs), np.int64)
    shape = _loop(_cells_loop)(np.ascontiguousarray(metaballs.centers, np.float64),
                               1.5 * float(metaballs.radii.max()), flat)
    shape = tuple(int(v) for v in shape)
    if np.prod(shape, dtype=np.float64) > MAX_LABEL_CELLS:  # this spread is one grid anyway
        return np.zeros(len(metaballs), np.int64)
    grid = np.empty(shape, np.int64)
    count = _loop(_number_loop)(flat, grid)  # occupied cells numbered, -1 elsewhere
    root = _loop(_label_loop)(grid, OFFSETS[13:], np.zeros(int(count), np.int64))
    return _loop(_rank_loop)(root, grid.reshape(-1), flat, np.empty(len(flat), np.int64))


def _number_loop(flat, grid):
    """grid: the cells listed in flat numbered 0, 1, .. in raster order, the others -1;
    returns how many."""
    g = grid.reshape(grid.size)
    for c in range(g.shape[0]):
        g[c] = -1
    for i in range(flat.shape[0]):
        g[flat[i]] = 0
    count = 0
    for c in range(g.shape[0]):
        if g[c] == 0:
            g[c] = count
            count += 1
    return count


def _rank_loop(root, cells, flat, out):
    """out[i]: the rank among the roots (ascending) of the root of metaball i's cell (each root
    its set's lowest index: np.unique's inverse, in one pass)."""
    rank = np.empty(root.shape[0], np.int64)
    k = 0
    for c in range(root.shape[0]):
        if root[c] == c:
            rank[c] = k
            k += 1
        else:
            rank[c] = rank[root[c]]
    for i in range(flat.shape[0]):
        out[i] = rank[cells[flat[i]]]
    return out


def _number_numpy(flat, grid):
    mark = np.zeros(grid.shape, np.int64)
    mark.flat[flat] = 1
    count = np.cumsum(mark.ravel())
    grid[...] = np.where(mark > 0, count.reshape(grid.shape) - 1, -1)
    return int(count[-1])


def _rank_numpy(root, cells, flat, out):
    out[:] = np.unique(root, return_inverse=True)[1].ravel()[cells[flat]]
    return out


#: the most cells the pieces' labelling allocates (:func:`_touching`)
MAX_LABEL_CELLS = 2e7


def _cells_loop(centers, c, flat):
    """Bins the centres in cells of size c from the lowest (an empty cell on every side): each
    one's flat cell index into ``flat`` (left alone past MAX_LABEL_CELLS); returns the shape.
    The running least centre and greatest cell kept in registers (not in arrays)."""
    n = centers.shape[0]
    lo0 = lo1 = lo2 = np.inf
    for i in range(n):
        lo0, lo1, lo2 = min(lo0, centers[i, 0]), min(lo1, centers[i, 1]), min(lo2, centers[i, 2])
    cell = np.zeros((n, 3), np.int64)
    s0 = s1 = s2 = 0
    for i in range(n):
        x = int(math.floor((centers[i, 0] - lo0) / c)) + 1
        y = int(math.floor((centers[i, 1] - lo1) / c)) + 1
        z = int(math.floor((centers[i, 2] - lo2) / c)) + 1
        cell[i, 0], cell[i, 1], cell[i, 2] = x, y, z
        s0, s1, s2 = max(s0, x + 2), max(s1, y + 2), max(s2, z + 2)
    shape = np.array([s0, s1, s2], np.int64)
    if float(shape[0]) * shape[1] * shape[2] <= MAX_LABEL_CELLS:
        for i in range(n):
            flat[i] = (cell[i, 0] * shape[1] + cell[i, 1]) * shape[2] + cell[i, 2]
    return shape


def _label_loop(grid, offsets, root):
    """root[i]: the lowest index of the occupied cells connected to cell i (grid: each cell's
    index, -1 where empty, the border empty; offsets: the 13 forward steps, OFFSETS[13:], each
    pair of neighbours met once): union-find, each set's root its lowest index, the finds'
    paths halved (every pointer still to a lower index: the same roots)."""
    for i in range(root.shape[0]):
        root[i] = i
    nx, ny, nz = grid.shape
    for x in range(1, nx - 1):
        for y in range(1, ny - 1):
            for z in range(1, nz - 1):
                a = grid[x, y, z]
                if a < 0:
                    continue
                for d in range(offsets.shape[0]):
                    b = grid[x + offsets[d, 0], y + offsets[d, 1], z + offsets[d, 2]]
                    if b < 0:
                        continue
                    while root[a] != a:
                        root[a] = root[root[a]]
                        a = root[a]
                    while root[b] != b:
                        root[b] = root[root[b]]
                        b = root[b]
                    if a < b:
                        root[b] = a
                    elif b < a:
                        root[a] = b
                        a = b
    for i in range(root.shape[0]):  # roots are lower: one pass resolves every chain
        root[i] = root[root[i]]
    return root


def pieces(metaballs: Metaballs, model: MultipleScattering) -> list:
    """The metaballs' separate clouds (index arrays), each solved on its own grid: the connected
    pieces (:func:`_touching`), those whose 3 sigma boxes overlap merged (so no piece's grid
    holds another's cloud); one piece of all when more than ``max_pieces`` remain."""
    labels = _touching(metaballs) if model.max_pieces > 1 and len(metaballs) else None
    if labels is None or labels.max() == 0:
        return [np.arange(len(metaballs))]
    k = int(labels.max()) + 1
    lo, hi = _boxes(metaballs, labels, k)
    while k > 1:
        overlap = np.all((lo[:, None] < hi[None]) & (lo[None] < hi[:, None]), axis=2)
        merged = np.argmax(overlap, axis=1)  # each box's first overlapping box (itself at worst)
        if np.array_equal(merged, np.arange(k)):
            break
        while not np.array_equal(merged[merged], merged):
            merged = merged[merged]
        group = np.unique(merged, return_inverse=True)[1].ravel()
        k = int(group.max()) + 1
        lo, hi = _merged_boxes(lo, hi, group, k)
        labels = group[labels]
    if k > model.max_pieces:
        return [np.arange(len(metaballs))]
    return [np.flatnonzero(labels == i) for i in range(k)]


def _loop(fn):
    """``fn`` compiled by numba when that kernel is active, else its NumPy form (the same result
    to rounding; the plain-Python loop would take seconds on a 16^3 grid)."""
    if kernels.active() == "numba":
        _jit_helpers()
        compiled = kernels.compiled(fn)
        if compiled is not None:
            return compiled
    return _NUMPY_FORMS.get(fn.__name__, fn)


def _jit_helpers() -> None:
    """The loops' helpers made callable from compiled loops (once, whichever thread comes first;
    they stay plain functions)."""
    with _HELPERS_LOCK:
        if not _HELPERS_DONE:
            _register_helpers()
            _HELPERS_DONE.append(True)


_HELPERS_LOCK, _HELPERS_DONE = threading.Lock(), []


def _register_helpers() -> None:
    from numba.extending import register_jitable

    register_jitable(_outside)
    register_jitable(_entering)
    register_jitable(_beam_run)
    register_jitable(_beam_rows)
    register_jitable(_trilinear)
    register_jitable(_upwind_run)
    register_jitable(_upwind_rows)
    register_jitable(_transpose)
    register_jitable(_source)
    register_jitable(_moments)
    register_jitable(_moments_of)
    register_jitable(_sources_of)
    register_jitable(_fit_work)
    register_jitable(_fit_cell)


#: metaballs whose widths, windows and weights the splat takes together, before their adds
SPLAT_CHUNK = 256


def _splat_loop(centers, sigma, values, origin, h, out):
    """Adds values[i, k] x metaball i's Gaussian (sigma widened by half a cell) to out[..., k],
    the weights of each metaball summing to 1 (mass kept), per unit cell volume. Each axis's
    weights by recurrence from its first cell's (one exponential an axis and one a metaball,
    not one a cell; within 1e-14 of the weights taken one by one, :func:`_splat_numpy`).
    Chunks of SPLAT_CHUNK metaballs: their widths, windows, exponentials and weights each in a
    loop of its own, then their adds (one metaball's chain of square root, divisions, floors,
    exponentials and recurrence, taken alone, kept the CPU waiting). A window of at most 4 cells
    an axis (every metaball smaller than a cell: 3 or 4) is added as a fixed 4 x 4 x 4 block,
    its weights 0.0 in the cells beyond it (the block moved inside the grid at its faces): no
    trip count to mispredict, and x + 0.0 * v is x, so the same bits as its cells alone. A run
    of metaballs of one width (a look-dev sample has two widths) takes its first's exponential."""
    nk = out.shape[3]
    ny, nz = out.shape[1], out.shape[2]
    flat, unk = out.reshape(out.size), np.uint64(nk)  # out C-contiguous
    inv_vol = 1.0 / (h * h * h)
    n = centers.shape[0]
    se_c, inv_c, c2_c, f0_c = (np.empty(SPLAT_CHUNK), np.empty(SPLAT_CHUNK),
                               np.empty(SPLAT_CHUNK), np.empty(SPLAT_CHUNK))
    lo_c, cnt_c = np.empty((SPLAT_CHUNK, 3), np.int64), np.empty((SPLAT_CHUNK, 3), np.int64)
    base_c = np.empty((SPLAT_CHUNK, 3), np.int64)
    r_c = np.empty((SPLAT_CHUNK, 3))
    w4 = np.zeros((SPLAT_CHUNK, 3, 4))
    block = np.empty(SPLAT_CHUNK, np.bool_)
    w = np.zeros((3, 64))
    one = np.uint64(1)
    for start in range(0, n, SPLAT_CHUNK):
        m = min(SPLAT_CHUNK, n - start)
        for q in range(m):
            se2 = sigma[start + q] * sigma[start + q] + 0.25 * h * h
            se_c[q] = math.sqrt(se2)
            inv_c[q] = 0.5 / se2
        for q in range(m):  # the ratio of two successive cells' ratios
            if q > 0 and inv_c[q] == inv_c[q - 1]:
                c2_c[q] = c2_c[q - 1]
            else:
                c2_c[q] = math.exp(-2.0 * h * h * inv_c[q])
        for q in range(m):  # each axis's window and the exponent of its first ratio
            i = start + q
            se, inv = se_c[q], inv_c[q]
            fits = True
            for a in range(3):
                lo = max(int(math.floor((centers[i, a] - 2.0 * se - origin[a]) / h)), 0)
                hi = min(int(math.floor((centers[i, a] + 2.0 * se - origin[a]) / h)) + 1,
                         out.shape[a])
                c = min(max(hi - lo, 0), 64)
                lo_c[q, a], cnt_c[q, a] = lo, c
                fits = fits and c <= 4 and out.shape[a] >= 4
                # exp(-d_j^2 inv) over the first cell's (normalised below, so its factor
                # drops): cell j + 1 over cell j is r c2^j, r = exp(-(2 d_0 + h) h inv)
                d0 = origin[a] + (lo + 0.5) * h - centers[i, a]
                r_c[q, a] = -(2.0 * d0 + h) * h * inv
            block[q] = fits
        for q in range(m):
            for a in range(3):
                r_c[q, a] = math.exp(r_c[q, a])
        for q in range(m):  # the blocks' weights and normalisation
            if not block[q]:
                continue
            c2, norm = c2_c[q], 1.0
            for a in range(3):
                lo, k, r = lo_c[q, a], cnt_c[q, a], r_c[q, a]
                b = min(lo, out.shape[a] - 4)
                base_c[q, a] = b
                for j in range(4):
                    w4[q, a, j] = 0.0
                v, total = 1.0, 0.0
                for j in range(4):
                    if j < k:
                        w4[q, a, lo - b + j] = v
                        total += v
                    v *= r
                    r *= c2
                norm *= total
            f0_c[q] = inv_vol / norm if norm > 0.0 else 0.0
            if not norm > 0.0:  # nothing to add (an empty window)
                cnt_c[q, 0] = 0
        for q in range(m):
            i = start + q
            if block[q]:
                if cnt_c[q, 0] == 0:
                    continue
                f0, bx, by, bz = f0_c[q], base_c[q, 0], base_c[q, 1], base_c[q, 2]
                if nk == 1:  # one field (one albedo: _make_medium)
                    v0 = values[i, 0]
                    for x in range(4):
                        fx = f0 * w4[q, 0, x]
                        for y in range(4):
                            fxy = fx * w4[q, 1, y]
                            p = np.uint64(((bx + x) * ny + by + y) * nz + bz)
                            flat[p] += v0 * (fxy * w4[q, 2, 0])
                            flat[p + one] += v0 * (fxy * w4[q, 2, 1])
                            flat[p + np.uint64(2)] += v0 * (fxy * w4[q, 2, 2])
                            flat[p + np.uint64(3)] += v0 * (fxy * w4[q, 2, 3])
                elif nk == 2:  # extinction, scattering side by side
                    v0, v1 = values[i, 0], values[i, 1]
                    for x in range(4):
                        fx = f0 * w4[q, 0, x]
                        for y in range(4):
                            fxy = fx * w4[q, 1, y]
                            p = np.uint64((((bx + x) * ny + by + y) * nz + bz) * 2)
                            f = fxy * w4[q, 2, 0]
                            flat[p] += v0 * f
                            flat[p + one] += v1 * f
                            f = fxy * w4[q, 2, 1]
                            flat[p + np.uint64(2)] += v0 * f
                            flat[p + np.uint64(3)] += v1 * f
                            f = fxy * w4[q, 2, 2]
                            flat[p + np.uint64(4)] += v0 * f
                            flat[p + np.uint64(5)] += v1 * f
                            f = fxy * w4[q, 2, 3]
                            flat[p + np.uint64(6)] += v0 * f
                            flat[p + np.uint64(7)] += v1 * f
                else:
                    for x in range(4):
                        fx = f0 * w4[q, 0, x]
                        for y in range(4):
                            fxy = fx * w4[q, 1, y]
                            p = np.uint64((((bx + x) * ny + by + y) * nz + bz) * nk)
                            for z in range(np.uint64(4)):
                                f = fxy * w4[q, 2, z]
                                for k in range(unk):
                                    flat[p + z * unk + np.uint64(k)] += values[i, k] * f
                continue
            # a wider window (a metaball wider than a cell, or a grid under 4 cells an axis)
            c2, norm = c2_c[q], 1.0
            for a in range(3):
                r = r_c[q, a]
                v, total = 1.0, 0.0
                for j in range(cnt_c[q, a]):
                    w[a, j] = v
                    total += v
                    v *= r
                    r *= c2
                norm *= total
            if norm <= 0.0:
                continue
            f0 = inv_vol / norm
            lx, ly, lz = lo_c[q, 0], lo_c[q, 1], lo_c[q, 2]
            for x in range(cnt_c[q, 0]):
                fx = f0 * w[0, x]
                for y in range(cnt_c[q, 1]):
                    fxy = fx * w[1, y]
                    p = np.uint64((((lx + x) * ny + ly + y) * nz + lz) * nk)
                    for z in range(np.uint64(cnt_c[q, 2])):  # unsigned: no wraparound test
                        f = fxy * w[2, z]
                        for k in range(unk):
                            flat[p + z * unk + np.uint64(k)] += values[i, k] * f
    return out


def splat(metaballs: Metaballs, grid: Grid, values: np.ndarray) -> np.ndarray:
    """(nx, ny, nz, K): per-metaball amounts ``values`` (N, K) as densities on the grid."""
    out = np.zeros(grid.shape + (values.shape[1],))
    return _loop(_splat_loop)(np.ascontiguousarray(metaballs.centers, np.float64),
                              np.ascontiguousarray(metaballs.sigma, np.float64),
                              np.ascontiguousarray(values, np.float64), grid.origin, grid.h, out)


def _march_loop(sig, src, s, h, entering, out):
    """Radiance along the travel direction s through every cell: slab by slab along s's
    dominant axis, L = L_up T + (S_up + S) / 2 (1 - T) with T = exp(-(sig_up + sig) / 2 dt),
    the upwind point's L, S and sig bilinear in the previous slab; outside the grid, the
    current cell's ``entering`` (a field of the grid's shape: read on the upwind faces only).
    Flat cell indices from the axes' strides (every array C-contiguous), not a 3-index array
    written and read per cell and corner: the same arithmetic, 2-3x faster."""
    n = sig.shape
    ax = 0
    for a in range(3):
        if abs(s[a]) > abs(s[ax]):
            ax = a
    b1, b2 = (ax + 1) % 3, (ax + 2) % 3
    dt = h / abs(s[ax])
    step = 1 if s[ax] > 0 else -1
    q1, q2 = -s[b1] * dt / h, -s[b2] * dt / h
    strides = (n[1] * n[2], n[2], 1)
    sa, s1_, s2_ = strides[ax], strides[b1], strides[b2]
    na, n1, n2 = n[ax], n[b1], n[b2]
    sg, sr, en, ou = sig.reshape(sig.size), src.reshape(src.size), \
        entering.reshape(entering.size), out.reshape(out.size)
    for m in range(na):
        i = m if step > 0 else na - 1 - m
        iu = i - step
        up = 0 <= iu < na
        for j in range(n1):
            u1 = j + q1
            j0i = int(math.floor(u1))
            f1 = u1 - j0i
            for k in range(n2):
                c = i * sa + j * s1_ + k * s2_
                s1 = sg[c]
                j1 = sr[c]
                e1 = en[c]
                l0, s0, j0 = e1, s1, j1
                if up:
                    u2 = k + q2
                    k0i = int(math.floor(u2))
                    f2 = u2 - k0i
                    l0, s0, j0 = 0.0, 0.0, 0.0
                    for dj in range(2):
                        jj = j0i + dj
                        wj = f1 if dj else 1.0 - f1
                        for dk in range(2):
                            kk = k0i + dk
                            w = wj * (f2 if dk else 1.0 - f2)
                            if 0 <= jj < n1 and 0 <= kk < n2:
                                cu = iu * sa + jj * s1_ + kk * s2_
                                l0 += w * ou[cu]
                                s0 += w * sg[cu]
                                j0 += w * sr[cu]
                            else:
                                l0 += w * e1
                                s0 += w * s1
                                j0 += w * j1
                t = math.exp(-0.5 * (s0 + s1) * dt)
                ou[c] = l0 * t + 0.5 * (j0 + j1) * (1.0 - t)
    return out


def march(sig, src, direction, h, entering=0.0) -> np.ndarray:
    """Radiance along ``direction`` through every cell; ``entering``: what comes in from
    outside the grid (a number, or a field of the grid's shape, per cell it enters)."""
    sig = np.ascontiguousarray(sig)
    out = np.zeros_like(sig)
    entering = np.ascontiguousarray(np.broadcast_to(np.asarray(entering, np.float64), sig.shape))
    return _loop(_march_loop)(sig, np.ascontiguousarray(src),
                              np.asarray(direction, np.float64), float(h), entering, out)


def _upwind_rows(r, src, t, shape, ox, oy, oz):
    """r (flat, the grid's cells): one lattice step's upwind sweep of the source src, L = L_up t
    + (S_up + S) / 2 (1 - t) (outside: L 0 and S the cell's), in the order of the step's signs.
    A step across x: slab by slab, each x slab (contiguous) read only from the upwind one, in
    one branch-free loop, its cells with an upwind cell outside set after; else row by row along
    z the same way (a step along z alone: its row swept against itself, downward for -z). The
    same arithmetic per cell as the cell-by-cell sweep; unsigned indices (no wraparound test:
    numba vectorises the loops, 4x faster)."""
    nx, ny, nz = shape
    plane = ny * nz
    off = ox * plane + oy * nz + oz
    if ox != 0:
        shift = oy * nz + oz
        for a in range(nx):
            x = a if ox > 0 else nx - 1 - a
            base = x * plane
            if not 0 <= x - ox < nx:
                _outside(r, src, t, base, base + plane, 1)
                continue
            _upwind_run(r, src, t, base + max(shift, 0), base + plane + min(shift, 0), off)
            if oy != 0:  # the row whose upwind row is outside
                row = base + (0 if oy > 0 else ny - 1) * nz
                _outside(r, src, t, row, row + nz, 1)
            if oz != 0:  # the column whose upwind column is outside
                col = base + (0 if oz > 0 else nz - 1)
                _outside(r, src, t, col, col + plane, nz)
        return
    z_lo, z_hi = max(oz, 0), nz + min(oz, 0)  # the cells whose upwind z is inside
    for x in range(nx):
        for b in range(ny):
            y = b if oy >= 0 else ny - 1 - b
            row = (x * ny + y) * nz
            if not 0 <= y - oy < ny:
                _outside(r, src, t, row, row + nz, 1)
                continue
            _outside(r, src, t, row, row + z_lo, 1)
            _outside(r, src, t, row + z_hi, row + nz, 1)
            if oy == 0 and oz < 0:  # the row is its own upwind: downward
                for i in range(row + z_hi - 1, row + z_lo - 1, -1):
                    r[i] = r[i + 1] * t[i] + 0.5 * (src[i + 1] + src[i]) * (1.0 - t[i])
            else:
                _upwind_run(r, src, t, row + z_lo, row + z_hi, off)


def _upwind_run(r, src, t, start, stop, off):
    """The cells start .. stop - 1, each from the cell off before it (upwind, inside)."""
    uo = np.uint64(abs(off))
    for i in range(np.uint64(start), np.uint64(stop)):
        u = np.uint64(i)  # (plain Python's int - uint64 would be a float)
        j = u - uo if off > 0 else u + uo
        r[i] = r[j] * t[i] + 0.5 * (src[j] + src[i]) * (1.0 - t[i])


def _beam_rows(r, t, shape, ox, oy, oz):
    """r (flat, the grid's cells): one lattice step's unscattered beam, 1 where it enters: L =
    L_up t, and t where the upwind cell is outside; the cells and order of
    :func:`_upwind_rows` (its traversal written twice: one with the cell's rule as an argument
    cost the source iteration's sweeps 2-6 %, the same bits)."""
    nx, ny, nz = shape
    plane = ny * nz
    off = ox * plane + oy * nz + oz
    if ox != 0:
        shift = oy * nz + oz
        for a in range(nx):
            x = a if ox > 0 else nx - 1 - a
            base = x * plane
            if not 0 <= x - ox < nx:
                _entering(r, t, base, base + plane, 1)
                continue
            _beam_run(r, t, base + max(shift, 0), base + plane + min(shift, 0), off)
            if oy != 0:  # the row whose upwind row is outside
                row = base + (0 if oy > 0 else ny - 1) * nz
                _entering(r, t, row, row + nz, 1)
            if oz != 0:  # the column whose upwind column is outside
                col = base + (0 if oz > 0 else nz - 1)
                _entering(r, t, col, col + plane, nz)
        return
    z_lo, z_hi = max(oz, 0), nz + min(oz, 0)  # the cells whose upwind z is inside
    for x in range(nx):
        for b in range(ny):
            y = b if oy >= 0 else ny - 1 - b
            row = (x * ny + y) * nz
            if not 0 <= y - oy < ny:
                _entering(r, t, row, row + nz, 1)
                continue
            _entering(r, t, row, row + z_lo, 1)
            _entering(r, t, row + z_hi, row + nz, 1)
            if oy == 0 and oz < 0:  # the row is its own upwind: downward
                for i in range(row + z_hi - 1, row + z_lo - 1, -1):
                    r[i] = r[i + 1] * t[i]
            else:
                _beam_run(r, t, row + z_lo, row + z_hi, off)


def _beam_run(r, t, start, stop, off):
    """The cells start .. stop - 1 of :func:`_beam_rows`, each from the cell off before it."""
    uo = np.uint64(abs(off))
    for i in range(np.uint64(start), np.uint64(stop)):
        u = np.uint64(i)
        j = u - uo if off > 0 else u + uo
        r[i] = r[j] * t[i]


def _entering(r, t, start, stop, step):
    """The cells start, start + step, .. < stop of :func:`_beam_rows` whose upwind cell is
    outside: the beam 1 times the cell's step."""
    for i in range(np.uint64(start), np.uint64(stop), np.uint64(step)):
        r[i] = t[i]


def _outside(r, src, t, start, stop, step):
    """The cells start, start + step, .. < stop whose upwind cell is outside: L 0, S the cell's."""
    for i in range(np.uint64(start), np.uint64(stop), np.uint64(step)):
        r[i] = 0.0 * t[i] + 0.5 * (src[i] + src[i]) * (1.0 - t[i])


def _iterate_loop(trans, alb, qs, p_sun, dirs, omega, offsets, g3, iterations, mom, buf_l,
                  buf_s):
    """Source iteration: each iteration sweeps the 26 directions upwind with the previous
    iteration's moments in the source and gathers the new moments (fluence, flux) in mom (its
    moments on entry are the start; every array C-contiguous). The source's per-cell
    coefficients are taken once per iteration: albedo (phi + g3 F . w) / 4 pi = c0 + w . (c1,
    c2, c3); the sources of up to three steps of one layout in one pass (:func:`_sources_of`),
    each step's radiance one flat loop (:func:`_upwind_rows`), their moments added after their
    sweeps in one pass (:func:`_moments_of`: the iteration 0.83-0.90x; buf_l and buf_s are no
    longer used). The 8 steps that do not cross x (ox = 0) are swept on the grid laid out (y, z, x),
    where they cross its leading axis (slabs of whole planes) or run along its rows of nx cells
    (a step along z alone), not along rows of nz cells (one chain a row for z alone): those
    sweeps 4x faster for the transposes' cost.
    The same cells and arithmetic, each cell's moments added in the same order of directions
    (the layout changes only between two): the same bits."""
    nd = offsets.shape[0]
    n = alb.size
    inv4pi = 1.0 / (4.0 * math.pi)
    tr = trans.reshape(nd, n)
    al = alb.reshape(n)
    m = mom.reshape(4, n)
    rg = np.empty((3, n))  # the radiance of up to three steps whose moments are added at once
    sg = np.empty((3, n))  # and their sources, taken in one pass
    c = np.empty((4, n))
    nx, ny, nz = alb.shape
    # (y, z, x): the flat cells read as (nx, ny nz) transposed; there the coefficients, the
    # moments, the sun's source and the transmittances of the steps that do not cross x
    rows, cols = nx, ny * nz
    cp, mp = np.empty((4, n)), np.empty((4, n))
    q, qp = qs.reshape(n), np.empty(n)
    _transpose(q, qp, rows, cols)
    slot = np.full(nd, -1, np.int64)  # each such step's row of tp
    count = 0
    for d in range(nd):
        if offsets[d, 0] == 0:
            slot[d] = count
            count += 1
    tp = np.empty((count, n))
    for d in range(nd):
        if slot[d] >= 0:
            _transpose(tr[d], tp[slot[d]], rows, cols)
    for _ in range(iterations):
        for i in range(n):
            a = al[i] * inv4pi
            c[0, i] = a * m[0, i]
            c[1, i] = a * g3 * m[1, i]
            c[2, i] = a * g3 * m[2, i]
            c[3, i] = a * g3 * m[3, i]
            m[0, i] = m[1, i] = m[2, i] = m[3, i] = 0.0
        for k in range(4):
            _transpose(c[k], cp[k], rows, cols)
        laid = False  # the moments being added in mp
        d = 0
        while d < nd:
            if (offsets[d, 0] == 0) != laid:  # the moments to the other layout
                for k in range(4):
                    if laid:
                        _transpose(mp[k], m[k], cols, rows)
                    else:
                        _transpose(m[k], mp[k], rows, cols)
                laid = not laid
            e = d + 1  # the next steps of this layout, up to three, swept before their moments
            while e < nd and e - d < 3 and (offsets[e, 0] == 0) == laid:
                e += 1
            if laid:
                _sources_of(cp, qp, dirs, p_sun, d, e - d, sg)
            else:
                _sources_of(c, q, dirs, p_sun, d, e - d, sg)
            for g in range(e - d):
                ox, oy, oz = offsets[d + g, 0], offsets[d + g, 1], offsets[d + g, 2]
                if laid:
                    _upwind_rows(rg[g], sg[g], tp[slot[d + g]], (ny, nz, nx), oy, oz, 0)
                else:
                    _upwind_rows(rg[g], sg[g], tr[d + g], alb.shape, ox, oy, oz)
            _moments_of(mp if laid else m, rg, omega, dirs, d, e - d)
            d = e
        if laid:
            for k in range(4):
                _transpose(mp[k], m[k], cols, rows)
    return mom


def _source(c, q, w, ps, src):
    """src: one direction's source c0 + w . (c1, c2, c3) + q p'."""
    wx, wy, wz = w[0], w[1], w[2]
    for i in range(src.shape[0]):
        src[i] = c[0, i] + wx * c[1, i] + wy * c[2, i] + wz * c[3, i] + q[i] * ps


def _sources_of(c, q, dirs, p_sun, d, count, sg):
    """sg[g]: the source of step d + g (g < count <= 3), each cell's the bits of one
    :func:`_source` a step; the coefficients and q read once for up to three steps, not once a
    step."""
    if count == 1:
        _source(c, q, dirs[d], p_sun[d], sg[0])
        return
    ax, ay, az, pa = dirs[d, 0], dirs[d, 1], dirs[d, 2], p_sun[d]
    bx, by, bz, pb = dirs[d + 1, 0], dirs[d + 1, 1], dirs[d + 1, 2], p_sun[d + 1]
    s0, s1, c0, c1, c2, c3 = sg[0], sg[1], c[0], c[1], c[2], c[3]
    if count == 2:
        for i in range(q.shape[0]):
            s0[i] = c0[i] + ax * c1[i] + ay * c2[i] + az * c3[i] + q[i] * pa
            s1[i] = c0[i] + bx * c1[i] + by * c2[i] + bz * c3[i] + q[i] * pb
        return
    cx, cy, cz, pc = dirs[d + 2, 0], dirs[d + 2, 1], dirs[d + 2, 2], p_sun[d + 2]
    s2 = sg[2]
    for i in range(q.shape[0]):
        s0[i] = c0[i] + ax * c1[i] + ay * c2[i] + az * c3[i] + q[i] * pa
        s1[i] = c0[i] + bx * c1[i] + by * c2[i] + bz * c3[i] + q[i] * pb
        s2[i] = c0[i] + cx * c1[i] + cy * c2[i] + cz * c3[i] + q[i] * pc


def _moments(m, r, om, w):
    """Adds one direction's radiance r to the moments (one stream each: vectorised); a moment
    whose weight is 0 (a lattice step has none across its axis) is left as it is: a moment is
    never -0 (it starts at +0 and x + y is -0 only for two -0), so x + 0 r is x for every
    finite r, the same bits."""
    n = r.shape[0]
    for k in range(4):
        a = om if k == 0 else om * w[k - 1]
        if a == 0.0:
            continue
        mk = m[k]
        for i in range(n):
            mk[i] += a * r[i]


def _moments_of(m, rg, omega, dirs, d, count):
    """Adds the radiance rg[g] of steps d + g (g < count <= 3) to the moments, each cell's adds
    in the order of the steps (the bits of one :func:`_moments` a step): the moments read and
    written once for up to three steps, not once a step (the sweep's costliest streams). The
    steps whose weight is 0 for a moment are left out of its sum (:func:`_moments`: the same
    bits; 80 of the 104 terms of 26 steps remain)."""
    if count == 1:
        _moments(m, rg[0], omega[d], dirs[d])
        return
    n = rg.shape[1]
    for k in range(4):
        a0 = a1 = a2 = 0.0
        r0, r1, r2 = rg[0], rg[0], rg[0]
        terms = 0
        for g in range(count):  # the nonzero weights, in the steps' order
            a = omega[d + g] if k == 0 else omega[d + g] * dirs[d + g, k - 1]
            if a == 0.0:
                continue
            if terms == 0:
                a0, r0 = a, rg[g]
            elif terms == 1:
                a1, r1 = a, rg[g]
            else:
                a2, r2 = a, rg[g]
            terms += 1
        mk = m[k]
        if terms == 3:
            for i in range(n):
                mk[i] = mk[i] + a0 * r0[i] + a1 * r1[i] + a2 * r2[i]
        elif terms == 2:
            for i in range(n):
                mk[i] = mk[i] + a0 * r0[i] + a1 * r1[i]
        elif terms == 1:
            for i in range(n):
                mk[i] = mk[i] + a0 * r0[i]


def _transpose(a, out, rows, cols):
    """out: the flat a, read as (rows, cols), transposed (cols, rows)."""
    for i in range(rows):
        for j in range(cols):
            out[j * rows + i] = a[i * cols + j]


def _step_transmittance(sig, h) -> np.ndarray:
    """(26, ...) transmittance of each cell's upwind step per lattice direction (the cell's own
    extinction where the step starts outside the grid)."""
    out = np.empty((len(OFFSETS),) + sig.shape)
    return _loop(_transmittance_loop)(np.ascontiguousarray(sig, np.float64), float(h), OFFSETS,
                                      out)


def _transmittance_loop(sig, h, offsets, out):
    """out[d]: exp(-(sig_up + sig) / 2 x the step's length) per cell (sig_up = sig outside),
    as the product of the two cells' halves exp(-sig / 2 x length): three exponentials a cell
    (one per step length), not thirteen (one per pair of cells; within 1e-15 of the pair's own
    exponential, :func:`_transmittance_numpy`). An empty cell's half is 1.0 without a call."""
    nx, ny, nz = sig.shape
    half = np.empty((3, nx, ny, nz))  # per squared length 1, 2, 3
    for k in range(3):
        c = -0.5 * h * math.sqrt(k + 1.0)
        for x in range(nx):
            for y in range(ny):
                for z in range(nz):
                    s = sig[x, y, z]
                    half[k, x, y, z] = math.exp(s * c) if s != 0.0 else 1.0
    for d in range(offsets.shape[0]):
        ox, oy, oz = offsets[d, 0], offsets[d, 1], offsets[d, 2]
        k = ox * ox + oy * oy + oz * oz - 1
        if k < 0:
            continue
        for x in range(nx):
            ux = x - ox
            for y in range(ny):
                uy = y - oy
                inside = 0 <= ux < nx and 0 <= uy < ny
                for z in range(nz):
                    uz = z - oz
                    e = half[k, x, y, z]
                    if inside and 0 <= uz < nz:
                        out[d, x, y, z] = half[k, ux, uy, uz] * e
                    else:
                        out[d, x, y, z] = e * e
    return out


def sun_phase(direction, g_prime) -> np.ndarray:
    """p'(s . w) per lattice direction, normalised so that sum p' omega = 1 (the discrete
    phase scatters exactly the light it takes out of the beam)."""
    cos = DIRECTIONS @ np.asarray(direction, np.float64)
    p = henyey_greenstein(cos, g_prime)
    return p / float((p * solid_angles()).sum())


def _gather_loop(fields, origin, h, points, out):
    """Trilinear value of each cell-centred field at each point (0 outside the grid): each
    point's eight corner weights and cells taken once for all the fields (the same products
    and sums per field as :func:`_trilinear`: the same bits). A chunk of SPLAT_CHUNK points at a
    time: their cell units, corners and weights each in a loop of its own (vectorised, not one
    point's chain of division, floor and products at a time), then their sums (the solves' five
    fields' five sums side by side, each in its corners' order: 0.63x, not one field's chain of
    eight adds after another's); a point whose eight corners are not all inside takes them one
    by one."""
    nf, nx, ny, nz = fields.shape
    flat = fields.reshape(nf, nx * ny * nz)
    w = np.empty(8)
    cell = np.empty(8, np.int64)
    u = np.empty((3, SPLAT_CHUNK))
    lo = np.empty((3, SPLAT_CHUNK), np.int64)
    wc = np.empty((8, SPLAT_CHUNK))
    cc = np.empty((8, SPLAT_CHUNK), np.int64)
    inside = np.empty(SPLAT_CHUNK, np.bool_)
    plane = ny * nz
    for start in range(0, points.shape[0], SPLAT_CHUNK):
        m = min(SPLAT_CHUNK, points.shape[0] - start)
        for a in range(3):
            o = origin[a]
            for q in range(m):
                u[a, q] = (points[start + q, a] - o) / h - 0.5
            for q in range(m):
                lo[a, q] = int(math.floor(u[a, q]))
        for q in range(m):
            inside[q] = (0 <= lo[0, q] < nx - 1 and 0 <= lo[1, q] < ny - 1
                         and 0 <= lo[2, q] < nz - 1)
        for q in range(m):  # the corners in _trilinear's order: x, then y, then z
            f0, f1, f2 = u[0, q] - lo[0, q], u[1, q] - lo[1, q], u[2, q] - lo[2, q]
            g0, g1, g2 = 1.0 - f0, 1.0 - f1, 1.0 - f2
            a00, a01, a10, a11 = g0 * g1, g0 * f1, f0 * g1, f0 * f1
            wc[0, q], wc[1, q], wc[2, q], wc[3, q] = a00 * g2, a00 * f2, a01 * g2, a01 * f2
            wc[4, q], wc[5, q], wc[6, q], wc[7, q] = a10 * g2, a10 * f2, a11 * g2, a11 * f2
            c = (lo[0, q] * ny + lo[1, q]) * nz + lo[2, q]
            cc[0, q], cc[1, q], cc[2, q], cc[3, q] = c, c + 1, c + nz, c + nz + 1
            c += plane
            cc[4, q], cc[5, q], cc[6, q], cc[7, q] = c, c + 1, c + nz, c + nz + 1
        for q in range(m):
            i = start + q
            if inside[q] and nf == 5:  # the solves' five fields: five sums side by side
                v0 = v1 = v2 = v3 = v4 = 0.0
                for c in range(8):
                    wq, k = wc[c, q], cc[c, q]
                    v0 += wq * flat[0, k]
                    v1 += wq * flat[1, k]
                    v2 += wq * flat[2, k]
                    v3 += wq * flat[3, k]
                    v4 += wq * flat[4, k]
                out[i, 0] += v0
                out[i, 1] += v1
                out[i, 2] += v2
                out[i, 3] += v3
                out[i, 4] += v4
                continue
            if inside[q]:
                for f in range(nf):
                    value = 0.0
                    for c in range(8):
                        value += wc[c, q] * flat[f, cc[c, q]]
                    out[i, f] += value
                continue
            i0, j0, k0 = lo[0, q], lo[1, q], lo[2, q]
            f0, f1, f2 = u[0, q] - i0, u[1, q] - j0, u[2, q] - k0
            k = 0  # the corners inside the grid, in _trilinear's order
            for dx in range(2):
                x = i0 + dx
                wx = f0 if dx else 1.0 - f0
                for dy in range(2):
                    y = j0 + dy
                    wy = f1 if dy else 1.0 - f1
                    for dz in range(2):
                        z = k0 + dz
                        if x < 0 or y < 0 or z < 0 or x >= nx or y >= ny or z >= nz:
                            continue
                        w[k] = wx * wy * (f2 if dz else 1.0 - f2)
                        cell[k] = (x * ny + y) * nz + z
                        k += 1
            for f in range(nf):
                value = 0.0
                for c in range(k):
                    value += w[c] * flat[f, cell[c]]
                out[i, f] += value
    return out


def _trilinear(field, u0, u1, u2):
    """The trilinear value of a cell-centred field at (u0, u1, u2) in cell units from the first
    cell's centre (0 outside the grid)."""
    nx, ny, nz = field.shape
    i0, j0, k0 = int(math.floor(u0)), int(math.floor(u1)), int(math.floor(u2))
    f0, f1, f2 = u0 - i0, u1 - j0, u2 - k0
    value = 0.0
    for dx in range(2):
        x = i0 + dx
        wx = f0 if dx else 1.0 - f0
        for dy in range(2):
            y = j0 + dy
            wy = f1 if dy else 1.0 - f1
            for dz in range(2):
                z = k0 + dz
                if x < 0 or y < 0 or z < 0 or x >= nx or y >= ny or z >= nz:
                    continue
                value += wx * wy * (f2 if dz else 1.0 - f2) * field[x, y, z]
    return value


def gather(fields, grid: Grid, points) -> np.ndarray:
    """(N, F): the F cell-centred fields at the points."""
    stack = np.ascontiguousarray(np.stack(fields), np.float64)
    out = np.zeros((len(points), len(fields)))
    return _loop(_gather_loop)(stack, grid.origin, grid.h,
                               np.ascontiguousarray(points, np.float64), out)


def gaussian_mass(metaballs: Metaballs) -> np.ndarray:
    """Each metaball's extinction integrated over space: d (2 pi)^1.5 sigma^3."""
    return metaballs.density * (2 * math.pi) ** 1.5 * _cubes(metaballs.sigma)


def _cubes(x: np.ndarray) -> np.ndarray:
    """x ** 3 (N,), the power taken once per run of equal values where the runs are few (a
    look-dev sample's metaballs come in runs of two widths; libm's pow costs ~20 ns a value:
    0.53 of 0.58 ms for 24 000): each value the bits of its own power."""
    if len(x) < 2:
        return x ** 3
    change = x[1:] != x[:-1]
    if np.count_nonzero(change) > len(x) // 8:
        return x ** 3
    starts = np.flatnonzero(np.concatenate(([True], change)))
    return np.repeat(x[starts] ** 3, np.diff(np.append(starts, len(x))))


@dataclass(frozen=True)
class _Medium:
    """What the solve needs of one piece of the cloud alone (not of the sun): its metaballs,
    grid, reduced extinction and albedo per cell, each cell's upwind step transmittance per
    direction."""

    index: np.ndarray
    grid: Grid
    sig_t: np.ndarray
    albedo: np.ndarray
    trans: np.ndarray
    read: np.ndarray  # (M, 3) the cells the gathers at its metaballs read


#: the media of the last few clouds: a turned sun on an unchanged cloud splats nothing
_MEDIA = ValueCache(kept=4)


def _medium(metaballs: Metaballs, model: MultipleScattering) -> tuple:
    """The cloud's pieces' media (:func:`pieces`), kept by value."""
    key = (metaballs.centers, metaballs.sigma, metaballs.density, metaballs.albedo)
    scalars = medium_scalars(model)
    media = _MEDIA.get(key, scalars)
    if media is None:
        media = tuple(_make_medium(metaballs, index, model)
                      for index in pieces(metaballs, model))
        _MEDIA.put(key, scalars, media)
    return media


def medium_scalars(model: MultipleScattering) -> tuple:
    """The settings a cloud's media are kept under in ``_MEDIA`` (with its arrays' values)."""
    return (model.resolution, model.pad_cells, model.g, model.max_pieces, model.cell_depth)


def _make_medium(metaballs: Metaballs, index: np.ndarray, model: MultipleScattering) -> _Medium:
    part = metaballs if len(index) == len(metaballs) else metaballs.subset(index)
    box, f = _bounds(part), model.forward_share
    grid = make_grid(part, model, bounds=box)
    mass = gaussian_mass(part)
    one = len(part) > 0 and part.albedo.min() == part.albedo.max()  # splat the extinction alone
    amounts = mass[:, None] if one else np.stack([mass, mass * part.albedo], 1)
    ext, sca = _densities(part, grid, amounts)
    sig_t = ext - f * sca
    finer = depth_factor(sig_t, grid.h, model)
    if finer > 1.0:  # its densest cells too deep to resolve their shadow: splat once more
        grid = make_grid(part, model, finer, box)
        ext, sca = _densities(part, grid, amounts)
        sig_t = ext - f * sca
    albedo = (1.0 - f) * sca / np.maximum(sig_t, 1e-12)  # sigma_s' / sigma_t'
    for a in (index, sig_t, albedo):
        a.flags.writeable = False
    trans = _step_transmittance(sig_t, grid.h)
    read = _read_cells(grid, part.centers)
    for a in (trans, read):
        a.flags.writeable = False
    return _Medium(index, grid, sig_t, albedo, trans, read)


def _densities(part: Metaballs, grid: Grid, amounts: np.ndarray) -> tuple:
    """The extinction and scattering densities on the grid; ``amounts`` (N, 1): the extinction
    alone, the cloud of one albedo, whose scattering is then the extinction x that albedo
    (within 5e-15 of its own splat; one field's adds, not two: 0.2-0.35 ms less a splat at
    24 000 metaballs)."""
    fields = splat(part, grid, amounts)
    ext = fields[..., 0]
    if fields.shape[-1] == 1:
        return ext, part.albedo[0] * ext
    return ext, fields[..., 1]


def _cell_centres(grid: Grid, where: np.ndarray) -> np.ndarray:
    return grid.origin + (np.argwhere(where) + 0.5) * grid.h


def _shell(shape) -> np.ndarray:
    """The cells on a grid's faces (the only ones a march reads ``entering`` at)."""
    inner = np.zeros(shape, bool)
    inner[1:-1, 1:-1, 1:-1] = True
    return ~inner


def _depth_through(medium: _Medium, points: np.ndarray, toward: np.ndarray) -> np.ndarray:
    """Optical depth of ``medium``'s sigma_t' along each ray from ``points`` toward ``toward``
    (unit), by its cells' trilinear values every half cell where the ray crosses its box."""
    grid = medium.grid
    return _loop(_depth_loop)(np.ascontiguousarray(medium.sig_t), grid.origin, float(grid.h),
                              np.ascontiguousarray(points, np.float64),
                              np.asarray(toward, np.float64), np.zeros(len(points)))


def _depth_loop(sig, origin, h, points, toward, out):
    """out[i]: along points[i] + t toward, where it crosses the grid's box (t0 < t < t1, t >= 0),
    the sum of sig's trilinear values (0 outside) every half cell from t0 + dt / 2, x dt."""
    dt = 0.5 * h
    for i in range(points.shape[0]):
        t0, t1 = 0.0, math.inf
        for a in range(3):
            lo = (origin[a] - points[i, a])
            hi = (origin[a] + sig.shape[a] * h - points[i, a])
            if toward[a] != 0.0:
                ta, tb = lo / toward[a], hi / toward[a]
                t0, t1 = max(t0, min(ta, tb)), min(t1, max(ta, tb))
            elif lo > 0.0 or hi < 0.0:  # parallel to the slab, outside it
                t1 = -math.inf
        total = 0.0
        k = 0
        while t1 > t0:
            t = t0 + (k + 0.5) * dt
            if not t < t1:
                break
            k += 1
            u0 = (points[i, 0] + t * toward[0] - origin[0]) / h - 0.5
            u1 = (points[i, 1] + t * toward[1] - origin[1]) / h - 0.5
            u2 = (points[i, 2] + t * toward[2] - origin[2]) / h - 0.5
            total += _trilinear(sig, u0, u1, u2)
        out[i] = total * dt
    return out


def _depth_numpy(sig, origin, h, points, toward, out):
    lo = origin
    hi = lo + np.asarray(sig.shape) * h
    with np.errstate(divide="ignore", invalid="ignore"):
        t_a, t_b = (lo - points) / toward, (hi - points) / toward
    t_a = np.where(np.isnan(t_a), -np.inf, t_a)
    t_b = np.where(np.isnan(t_b), np.inf, t_b)
    t0 = np.maximum(np.minimum(t_a, t_b).max(1), 0.0)
    t1 = np.maximum(t_a, t_b).min(1)
    hit = np.flatnonzero(t1 > t0)
    if hit.size == 0:
        return out
    t0, t1, dt = t0[hit], t1[hit], 0.5 * h
    steps = int(np.ceil((t1 - t0).max() / dt))
    t = t0[:, None] + (np.arange(steps) + 0.5) * dt  # (hits, steps)
    inside = t < t1[:, None]
    at = points[hit, None] + t[..., None] * toward
    value = gather([sig], Grid(origin, h, sig.shape), at.reshape(-1, 3))[:, 0].reshape(t.shape)
    out[hit] = (value * inside).sum(1) * dt
    return out


def _entering_beam(media: tuple, i: int, s: np.ndarray):
    """D' entering piece i's grid from outside: 1, less the other pieces' shadows (their reduced
    extinction toward the sun from piece i's face cells)."""
    if len(media) == 1:
        return 1.0
    grid = media[i].grid
    shell = _shell(grid.shape)
    points = _cell_centres(grid, shell)
    depth = sum(_depth_through(m, points, -s) for j, m in enumerate(media) if j != i)
    out = np.ones(grid.shape)
    out[shell] = np.exp(-depth)
    return out


def solve_light(metaballs: Metaballs, light: DirectionalLight,
                model: MultipleScattering = MultipleScattering()) -> ScatteredLight:
    """The scattered light of one sun of unit irradiance, each piece of the cloud on its own grid
    (lit through the others' shadows; the light scattered from one piece into another is left
    out)."""
    model.check()
    media = _medium(metaballs, model)
    s = np.asarray(light.direction, np.float64)
    whole = len(media) == 1  # one piece: its index is every metaball, in order
    at = None if whole else np.zeros((len(metaballs), 5))
    solved = []
    for i, medium in enumerate(media):
        grid, sig_t, albedo = medium.grid, medium.sig_t, medium.albedo
        beam = march(sig_t, np.zeros_like(sig_t), s, grid.h, _entering_beam(media, i, s))
        sun = albedo * beam  # sigma_s' D' / sigma_t'
        mom = np.zeros((4,) + grid.shape)
        _loop(_iterate_loop)(medium.trans, albedo, sun, sun_phase(s, model.g_prime), DIRECTIONS,
                             solid_angles(), OFFSETS, 3.0 * model.g_prime, model.iterations, mom,
                             np.zeros(grid.shape), np.zeros(grid.shape))
        piece = PieceLight(medium.index, grid, sig_t, albedo, sun, mom)
        if model.lobe_fit is not None:
            piece.lobe = fit_lobe(piece, medium.trans, s, model, medium.read)
        values = gather([beam, *(mom if piece.lobe is None else piece.lobe)], grid,
                        metaballs.centers if whole else metaballs.centers[medium.index])
        if whole:
            at = values
        else:
            at[medium.index] = values
        solved.append(piece)
    return ScatteredLight(light, tuple(solved), at[:, 0], at[:, 1], _flux_of(at), model)


def _flux_of(at: np.ndarray) -> np.ndarray:
    """(N, 3) C-contiguous: columns 2-4 of the gathered (N, 5) values (a compiled copy: NumPy's
    copy of rows of 3 strided by 5 took 0.19-0.27 ms at 24 000 metaballs)."""
    return _loop(_columns_loop)(at, 2, np.empty((len(at), 3)))


def _columns_loop(a, first, out):
    """out[i, k] = a[i, first + k]."""
    for i in range(out.shape[0]):
        for k in range(out.shape[1]):
            out[i, k] = a[i, first + k]
    return out


#: the sky's scattered light of the last few clouds (:func:`solve_sky`): it does not depend on
#: the suns, so a turned sun solves only its own light
_SKIES = ValueCache(kept=4)


def sky_moments(medium: _Medium) -> np.ndarray:
    """(4, ...) the fluence and flux of an isotropic sky of unit strength (``Ambient`` intensity
    1: radiance 1 / 4 pi from every direction) on the piece's grid, unscattered: its reduced
    beam D' from every lattice direction (the product of the medium's step transmittances
    along it: :func:`_sky_beam_loop`), weighted by the direction's solid angle (the other
    pieces' shadows are left out)."""
    sig = np.ascontiguousarray(medium.sig_t)
    return _loop(_sky_beam_loop)(sig, float(medium.grid.h), medium.trans, DIRECTIONS,
                                 solid_angles() / (4 * math.pi), OFFSETS,
                                 np.zeros((4,) + sig.shape))


def _sky_beam_loop(sig, h, trans, dirs, weight, offsets, mom):
    """Adds to ``mom`` each lattice direction's unscattered beam, 1 where it enters the grid,
    times its ``weight`` (solid angle over 4 pi), and its flux: the beam cell by cell as the
    product of the steps' transmittances (``trans``, :func:`_step_transmittance`; within ~1e-14
    of the march's exponential a step, :func:`_sky_beam_numpy`, which reads sig and h
    instead), each direction one flat upwind loop (:func:`_beam_rows`), no exp (the 26
    marches took 5.6 ms of a compact 24k cloud's sky solve of 10.6; this loop 0.3)."""
    nd = offsets.shape[0]
    n = sig.size
    tr = trans.reshape(nd, n)
    m = mom.reshape(4, n)
    r = np.empty(n)
    for d in range(nd):
        _beam_rows(r, tr[d], sig.shape, offsets[d, 0], offsets[d, 1], offsets[d, 2])
        _moments(m, r, weight[d], dirs[d])
    return mom


def _sky_beam_numpy(sig, h, trans, dirs, weight, offsets, mom):
    """:func:`_sky_beam_loop` by a march a direction (its trilinear upwind point and
    exponential)."""
    zero = np.zeros_like(sig)
    for w, share in zip(dirs, weight, strict=True):
        beam = march(sig, zero, w, h, 1.0) * share
        mom[0] += beam
        mom[1:] += w[:, None, None, None] * beam
    return mom


def solve_sky(metaballs: Metaballs, model: MultipleScattering = MultipleScattering()
              ) -> ScatteredLight:
    """The light an isotropic sky of unit strength scatters inside the cloud, at each metaball
    (per unit ``Ambient.rgb``): the first pass's sky term is its light transmitted to each
    metaball and scattered once; this is the rest. Its source is the sky's unscattered light
    on the grid (:func:`sky_moments`) scattered by the truncated phase's P1 part, the same
    source iteration as the suns' (``model.iterations`` orders of scattering, summed one
    iteration at a time); the per-point fluence and flux are the solve's moments (no lobe fit).
    ``beam``: the sky's unscattered fluence at each metaball (the mean of D' over the sphere).
    Kept by value: a turned sun reuses it."""
    model.check()
    key = (metaballs.centers, metaballs.sigma, metaballs.density, metaballs.albedo)
    scalars = (model.resolution, model.pad_cells, model.g, model.max_pieces, model.iterations,
               model.cell_depth)
    kept = _SKIES.get(key, scalars)
    if kept is not None:
        return kept
    at = np.zeros((len(metaballs), 5))
    solved = []
    for medium in _medium(metaballs, model):
        order = sky_moments(medium)
        first = order[0].copy()
        total = np.zeros_like(order)
        zero = np.zeros(medium.grid.shape)
        for _ in range(model.iterations):  # the next order from the last, each added
            _loop(_iterate_loop)(medium.trans, medium.albedo, zero, np.zeros(len(OFFSETS)),
                                 DIRECTIONS, solid_angles(), OFFSETS, 3.0 * model.g_prime, 1,
                                 order, np.zeros(medium.grid.shape), np.zeros(medium.grid.shape))
            total += order
        solved.append(PieceLight(medium.index, medium.grid, medium.sig_t, medium.albedo, zero,
                                 total))
        at[medium.index] = gather([first, *total], medium.grid, metaballs.centers[medium.index])
    out = ScatteredLight(None, tuple(solved), at[:, 0], at[:, 1], _flux_of(at), model)
    _SKIES.put(key, scalars, out)
    return out


def _radiance_loop(trans, alb, qs, p_sun, dirs, offsets, g3, mom, rad):
    """rad[d]: the radiance along lattice direction d in every cell, one upwind sweep per
    direction of the source from the moments mom (the source iteration's sweep, kept); the
    sources of three directions at a time in one pass (the albedo, moments and q read once for
    three, each cell's source the same expression: the same bits)."""
    nd = offsets.shape[0]
    n = alb.size
    inv4pi = 1.0 / (4.0 * math.pi)
    tr, out = trans.reshape(nd, n), rad.reshape(nd, n)
    al, q = alb.reshape(n), qs.reshape(n)
    m0, m1, m2, m3 = mom[0].reshape(n), mom[1].reshape(n), mom[2].reshape(n), mom[3].reshape(n)
    sg = np.empty((3, n))
    for d in range(0, nd, 3):
        count = min(3, nd - d)
        if count < 3:  # the last one or two
            for g in range(count):
                wx, wy, wz, ps = dirs[d + g, 0], dirs[d + g, 1], dirs[d + g, 2], p_sun[d + g]
                sr = sg[g]
                for i in range(n):
                    sr[i] = al[i] * inv4pi * (m0[i] + g3 * (wx * m1[i] + wy * m2[i]
                                                            + wz * m3[i])) + q[i] * ps
        else:
            ax, ay, az, pa = dirs[d, 0], dirs[d, 1], dirs[d, 2], p_sun[d]
            bx, by, bz, pb = dirs[d + 1, 0], dirs[d + 1, 1], dirs[d + 1, 2], p_sun[d + 1]
            cx, cy, cz, pc = dirs[d + 2, 0], dirs[d + 2, 1], dirs[d + 2, 2], p_sun[d + 2]
            s0, s1, s2 = sg[0], sg[1], sg[2]
            for i in range(n):
                a = al[i] * inv4pi
                s0[i] = a * (m0[i] + g3 * (ax * m1[i] + ay * m2[i] + az * m3[i])) + q[i] * pa
                s1[i] = a * (m0[i] + g3 * (bx * m1[i] + by * m2[i] + bz * m3[i])) + q[i] * pb
                s2[i] = a * (m0[i] + g3 * (cx * m1[i] + cy * m2[i] + cz * m3[i])) + q[i] * pc
        for g in range(count):
            e = d + g
            _upwind_rows(out[e], sg[g], tr[e], alb.shape, offsets[e, 0], offsets[e, 1],
                         offsets[e, 2])
    return rad


def directional_radiance(piece: PieceLight, trans, sun_dir, g_prime) -> np.ndarray:
    """(26, ...) the scattered light's radiance along each lattice direction in every cell: one
    more sweep per direction on the solve's moments (the source iteration's own sweep);
    ``trans``: the piece's step transmittances (:func:`_step_transmittance`)."""
    out = np.empty((len(OFFSETS),) + piece.sig_t.shape)  # every cell swept
    return _loop(_radiance_loop)(trans, piece.albedo, piece.sun, sun_phase(sun_dir, g_prime),
                                 DIRECTIONS, OFFSETS, 3.0 * g_prime,
                                 np.ascontiguousarray(piece.moments), out)


#: the fitted lobe's candidate mean cosines |M| (0 .. MU_MAX) and the table's cosines; the
#: weights' floor: a direction's radiance counts as at least LOBE_FLOOR x the cell's mean (a dark
#: direction must not outweigh the rest under relative weights)
LOBE_MUS, LOBE_COSINES, LOBE_FLOOR = 20, 129, 0.02


@functools.lru_cache(maxsize=8)
def _lobe_table(f: float, g_prime: float) -> np.ndarray:
    """(LOBE_MUS, LOBE_COSINES) the shader's shape per unit fluence, f vMF(|M|, cos) + (1 - f)
    (1 + 3 g' |M| cos), on |M| = 0 .. MU_MAX and cos = -1 .. 1 (cloudmatrix.shading's MULTIPLE
    and :func:`lobe_radiance`)."""
    mus = np.linspace(0.0, MU_MAX, LOBE_MUS)
    cos = np.linspace(-1.0, 1.0, LOBE_COSINES)
    dirs = np.stack([np.sqrt(np.maximum(1 - cos * cos, 0.0)), 0.0 * cos, cos], 1)
    lobe = np.stack([lobe_radiance(m * dirs, np.array([0.0, 0.0, 1.0])) for m in mus])
    table = f * lobe + (1 - f) * (1 + 3 * g_prime * mus[:, None] * cos[None, :])
    table.flags.writeable = False
    return table


def _fit_lobe_loop(target, unit, cells, dirs, omega, power, table, mus, out):
    """Per listed cell: the (fluence, |M|) of the tabled shape nearest the target radiances
    (26, ...) in the weighted least squares (weights omega / max(target, LOBE_FLOOR x the
    cell's mean)^power), M along unit; table: LOBE_MUS candidates (a count fixed when compiled:
    its loops 12 % faster than over one read at run time)."""
    nd = dirs.shape[0]
    if table.shape[0] != LOBE_MUS:
        raise ValueError("_fit_lobe_loop: the table needs LOBE_MUS rows")
    t = np.empty(nd)
    work = _fit_work(nd, table)
    for q in range(cells.shape[0]):
        x, y, z = cells[q, 0], cells[q, 1], cells[q, 2]
        for d in range(nd):
            t[d] = target[d, x, y, z]
        _fit_cell(t, unit[0, x, y, z], unit[1, x, y, z], unit[2, x, y, z], dirs, omega, power,
                  mus, work, out, x, y, z)
    return out


def _fit_lobe_of_loop(radiance, mom, cells, dirs, omega, power, table, mus, f, gp, out):
    """:func:`_fit_lobe_loop` on the targets and unit flux of :func:`_fit_target_loop`, each
    cell's taken where it is fitted (the same expressions: the same bits), not written to a
    (26, ...) array and read back."""
    nd = dirs.shape[0]
    if table.shape[0] != LOBE_MUS:
        raise ValueError("_fit_lobe_of_loop: the table needs LOBE_MUS rows")
    a, b, c = 4 * math.pi * f, 1 - f, 3.0 * gp
    t = np.empty(nd)
    work = _fit_work(nd, table)
    for q in range(cells.shape[0]):
        x, y, z = cells[q, 0], cells[q, 1], cells[q, 2]
        m0, m1, m2, m3 = mom[0, x, y, z], mom[1, x, y, z], mom[2, x, y, z], mom[3, x, y, z]
        for d in range(nd):
            p1 = m0 + c * (dirs[d, 0] * m1 + dirs[d, 1] * m2 + dirs[d, 2] * m3)
            t[d] = max(a * radiance[d, x, y, z] + b * p1, 0.0)
        norm = math.sqrt(m1 * m1 + m2 * m2 + m3 * m3)
        ux = m1 / max(norm, 1e-300) if norm > 0 else 0.0
        uy = m2 / max(norm, 1e-300) if norm > 0 else 0.0
        uz = m3 / max(norm, 1e-300) if norm > 0 else 0.0
        _fit_cell(t, ux, uy, uz, dirs, omega, power, mus, work, out, x, y, z)
    return out


def _fit_work(nd, table):
    """The lobe fit's scratch: (weights, fractions, cosine rows, candidates side by side
    (cosines, |M|), their two sums, their gains)."""
    nm = LOBE_MUS
    return (np.empty(nd), np.empty(nd), np.empty(nd, np.int64),
            np.ascontiguousarray(table.T).ravel(), np.empty(nm), np.empty(nm), np.empty(nm))


def _fit_cell(t, ux, uy, uz, dirs, omega, power, mus, work, out, x, y, z):
    """One cell's fit (:func:`_fit_lobe_loop`): its targets t (26,), its unit flux (ux, uy,
    uz); out[:, x, y, z] the fluence and flux."""
    w, fr, j, tab, st, ss, gain = work
    nd, nm = dirs.shape[0], LOBE_MUS
    nc = tab.shape[0] // nm
    unm = np.uint64(nm)
    mean = 0.0
    for d in range(nd):
        c = dirs[d, 0] * ux + dirs[d, 1] * uy + dirs[d, 2] * uz
        u = (min(max(c, -1.0), 1.0) + 1.0) * 0.5 * (nc - 1)
        j[d] = min(int(u), nc - 2)
        fr[d] = u - j[d]
        mean += omega[d] * abs(t[d])
    floor = max(LOBE_FLOOR * mean / (4.0 * math.pi), 1e-300)
    if power == 1.0:  # x ** 1 is x: the shipped power without pow's cost (its own loop,
        for d in range(nd):  # the divisions side by side)
            w[d] = omega[d] / max(t[d], floor)
    else:
        for d in range(nd):
            w[d] = omega[d] / max(t[d], floor) ** power
    st[:] = 0.0
    ss[:] = 0.0
    for d in range(nd):  # every candidate at once (its sums in the same order; unsigned
        # indices: no wraparound test, the loop vectorised)
        lo, f, wd, td = np.uint64(j[d] * nm), fr[d], w[d], t[d]
        hi = lo + unm
        for i in range(unm):
            u = np.uint64(i)
            v = tab[lo + u] + f * (tab[hi + u] - tab[lo + u])
            st[i] += wd * v * td
            ss[i] += wd * v * v
    for i in range(nm):  # the residual's fall (sum w t^2 - gain), the divisions side by side
        gain[i] = st[i] * st[i] / max(ss[i], 1e-300)
    best, pick = -1.0, -1
    for i in range(nm):
        if gain[i] > best:
            best, pick = gain[i], i
    best_p, best_m = 0.0, 0.0
    if pick >= 0:
        best_p, best_m = st[pick] / max(ss[pick], 1e-300), mus[pick]
    out[0, x, y, z] = best_p
    out[1, x, y, z] = best_p * best_m * ux
    out[2, x, y, z] = best_p * best_m * uy
    out[3, x, y, z] = best_p * best_m * uz


_CORNERS = np.array([(i, j, k) for i in (0, 1) for j in (0, 1) for k in (0, 1)], np.int64)


def _read_cells(grid: Grid, points: np.ndarray) -> np.ndarray:
    """(M, 3) the cells a trilinear gather at the points reads (inside the grid)."""
    read = np.zeros(tuple(int(v) + 2 for v in grid.shape), np.bool_)  # one cell each side
    _loop(_mark_loop)(np.ascontiguousarray(points, np.float64), grid.origin, float(grid.h),
                      _CORNERS, read)
    return np.ascontiguousarray(np.argwhere(read[1:-1, 1:-1, 1:-1]), np.int64)


def _mark_loop(points, origin, h, corners, read):
    """Marks in read (the grid with a border cell each side) the 8 cells around each point
    (its lower corner clipped to the grid, +1 for the border; corners: _CORNERS, the eight
    taken unrolled)."""
    n0, n1, n2 = read.shape[0] - 2, read.shape[1] - 2, read.shape[2] - 2
    sy, sx = read.shape[2], read.shape[1] * read.shape[2]
    flat = read.reshape(read.size)
    for i in range(points.shape[0]):
        c0 = min(max(int(math.floor((points[i, 0] - origin[0]) / h + 0.5)), 0), n0)
        c1 = min(max(int(math.floor((points[i, 1] - origin[1]) / h + 0.5)), 0), n1)
        c2 = min(max(int(math.floor((points[i, 2] - origin[2]) / h + 0.5)), 0), n2)
        p = c0 * sx + c1 * sy + c2
        flat[p] = flat[p + 1] = flat[p + sy] = flat[p + sy + 1] = True
        p += sx
        flat[p] = flat[p + 1] = flat[p + sy] = flat[p + sy + 1] = True
    return read


def fit_lobe(piece: PieceLight, trans, sun_dir, model: MultipleScattering, cells) -> np.ndarray:
    """(4, ...) per cell a fluence phi and flux phi M (M along the solve's flux, |M| <= MU_MAX)
    whose shader shape phi (f vMF(M, w) + (1 - f)(1 + 3 g' M . w)) is nearest, over the 26
    lattice directions w, the solve's own in-scatter toward w, 4 pi f L(w) + (1 - f)(phi + 3 g'
    F . w) (what the march along w gives: :func:`toward_eye`), in least squares weighted by
    omega / target^lobe_fit. Moment matching gives the same fluence and flux but a lobe too
    bright at right angles to the flux (docs/evaluation.md item 9, "The lobe fitted to the
    solve's radiance"). Only ``cells`` (M, 3) are fitted (the gathers read no others)."""
    f, gp = model.forward_share, model.g_prime
    mom = piece.moments
    radiance = directional_radiance(piece, trans, sun_dir, gp)
    out = np.zeros_like(mom)
    return _loop(_fit_lobe_of_loop)(radiance, np.ascontiguousarray(mom), cells, DIRECTIONS,
                                    solid_angles(), float(model.lobe_fit), _lobe_table(f, gp),
                                    _LOBE_MUS_GRID, f, gp, out)


def _fit_target_loop(radiance, mom, cells, dirs, f, gp, target, unit):
    """At the listed cells: the fit's target radiances 4 pi f L(w) + (1 - f)(phi + 3 g' F . w)
    (>= 0) and the flux's unit direction (0 where it is 0)."""
    a, b, c = 4 * math.pi * f, 1 - f, 3.0 * gp
    for q in range(cells.shape[0]):
        x, y, z = cells[q, 0], cells[q, 1], cells[q, 2]
        m0, m1, m2, m3 = mom[0, x, y, z], mom[1, x, y, z], mom[2, x, y, z], mom[3, x, y, z]
        for d in range(dirs.shape[0]):
            p1 = m0 + c * (dirs[d, 0] * m1 + dirs[d, 1] * m2 + dirs[d, 2] * m3)
            target[d, x, y, z] = max(a * radiance[d, x, y, z] + b * p1, 0.0)
        norm = math.sqrt(m1 * m1 + m2 * m2 + m3 * m3)
        for k in range(3):
            unit[k, x, y, z] = mom[k + 1, x, y, z] / max(norm, 1e-300) if norm > 0 else 0.0
    return target


#: the error of a solve asked of a first pass without the unscattered beam
BEAM_NEEDED = ("multiple_scattering needs the first pass's unscattered beam: pass direct=True "
               "(or forward_fraction=0.0, whose light is the beam)")


def solve(metaballs: Metaballs, result, model: MultipleScattering) -> list:
    """Per light part of a first pass: its :class:`ScatteredLight` (suns) or None."""
    if result.parts and any(p.direct is None for p in result.parts) \
            and result.forward_fraction != 0.0:
        raise ValueError(BEAM_NEEDED)
    return solve_lights(metaballs, [p.light for p in result.parts], model)


def solve_lights(metaballs: Metaballs, lights, model: MultipleScattering) -> list:
    """Per light: its :class:`ScatteredLight` (suns) or None. The solves read the cloud and the
    lights' directions only, not the first pass's sweeps (first_pass runs them beside)."""
    return [solve_light(metaballs, light, model) if isinstance(light, DirectionalLight)
            else None for light in lights]


def toward_eye(scattered: ScatteredLight, metaballs: Metaballs, eye_dir, g_prime) -> tuple:
    """(L(e), phi + 3 g' F . e) at each metaball: L(e) marched through its piece's grid along e
    (the other pieces in front are left out)."""
    e = np.asarray(eye_dir, np.float64)
    cos = float(np.asarray(scattered.light.direction, np.float64) @ e)
    norm = float((henyey_greenstein(DIRECTIONS @ scattered.light.direction, g_prime)
                  * solid_angles()).sum())
    out = np.zeros((len(metaballs), 2))
    for piece in scattered.pieces:
        mom = piece.moments
        fe = np.tensordot(e, mom[1:], 1)
        src = (piece.albedo * (mom[0] + 3.0 * g_prime * fe) / (4 * math.pi)
               + piece.sun * float(henyey_greenstein(cos, g_prime)) / norm)
        radiance = march(piece.sig_t, src, e, piece.grid.h)
        out[piece.index] = gather([radiance, mom[0] + 3.0 * g_prime * fe], piece.grid,
                                  metaballs.centers[piece.index])
    return out[:, 0], out[:, 1]


def peak_lobe(cos, model: MultipleScattering):
    """HG(cos, peak_g) less delta-M's truncated lobe (1 - f) HG(cos, g'), >= 0."""
    f = model.forward_share
    return np.maximum(henyey_greenstein(cos, model.peak_g)
                      - (1 - f) * henyey_greenstein(cos, model.g_prime), 0.0)


#: Longest mean direction (flux / fluence) a point keeps: the lobe's kappa stays finite (~20).
MU_MAX = 0.95
#: the lobe fit's candidate |M| (the rows of :func:`_lobe_table`), made once
_LOBE_MUS_GRID = np.linspace(0.0, MU_MAX, LOBE_MUS)
_LOBE_MUS_GRID.flags.writeable = False
#: Forms of the scattered light's in-scatter toward the eye: "lobe" (per-point terms, shipped),
#: "march" (L(e) marched through the grid along e: the study's), "p1" (L(e) by its P1 part).
EYE_TERMS = ("lobe", "march", "p1")


def _limited(mean_dir):
    """Mean directions (N, 3) shortened to at most MU_MAX."""
    mu = np.linalg.norm(mean_dir, axis=-1, keepdims=True)
    return mean_dir * np.minimum(1.0, MU_MAX / np.maximum(mu, 1e-30))


def lobe_radiance(mean_dir, e):
    """4 pi L(e) / phi of a von Mises-Fisher lobe of mean direction mean_dir (N, 3) (flux /
    fluence, length mu = the mean cosine): kappa / sinh(kappa) exp(kappa m . e), kappa from mu by
    Banerjee et al.'s (2005) inverse of the Langevin function, mu (3 - mu^2) / (1 - mu^2)."""
    mean_dir = _limited(np.asarray(mean_dir, np.float64))
    mu = np.linalg.norm(mean_dir, axis=-1)
    kappa = mu * (3 - mu * mu) / (1 - mu * mu)
    k_cos = (mean_dir @ np.asarray(e, np.float64)) * (3 - mu * mu) / (1 - mu * mu)
    with np.errstate(invalid="ignore", divide="ignore"):
        shape = 2 * kappa * np.exp(k_cos - kappa) / -np.expm1(-2 * kappa)
    return np.where(kappa > 1e-12, shape, 1.0)


#: Forms of the beam's own in-scatter toward the eye: "peak" (shipped: D HG(g) + w peak(cos),
#: w = :func:`peak_weight`, the forward series matched in the forward direction), "excess" (the
#: model as first shipped: w = max(D' - D, 0), delta-M's excess beam), "series"
#: (:func:`forward_series` on the grid's optical depth at every angle; study only: a shader has
#: no per-point depth).
BEAM_TERMS = ("peak", "excess", "series")
#: Legendre orders the series sums (g^l < 1e-28 beyond: 0.85^400)
SERIES_ORDERS = 400


def _legendre(cos: float, orders: int) -> np.ndarray:
    """P_l(cos), l = 0 .. orders - 1 (Bonnet's recursion)."""
    p = np.zeros(orders)
    p[0] = 1.0
    if orders > 1:
        p[1] = cos
    for n in range(1, orders - 1):
        p[n + 1] = ((2 * n + 1) * cos * p[n] - n * p[n - 1]) / (n + 1)
    return p


def forward_series(tau, cos: float, model: MultipleScattering, albedo=1.0) -> np.ndarray:
    """The sun's beam and its forward peak scattered toward the eye (mean-1 phase, per unit
    irradiance) at optical depth ``tau`` (N,) toward the sun: every number n of delta-M's peak
    scatterings (Poisson, mean f albedo tau) and none of the wide ones, their directions the
    peak's phase convolved n times, then one scattering by HG(g) toward the eye. Convolution
    multiplies Legendre coefficients, so (HG's are g^l, the peak's (g^l - (1 - f) g'^l) / f):

        sum_l (2l + 1) P_l(cos) g^l exp(-tau (1 - albedo (g^l - (1 - f) g'^l)))

    (the straight-line picture of small-angle multiple scattering: no sideways spread). l = 0
    gives D' = exp(-(1 - f albedo) tau), large l the unscattered beam's exp(-tau) HG(cos, g)."""
    n = np.arange(SERIES_ORDERS)
    g_l, gp_l = model.g ** n, model.g_prime ** n
    rate = 1.0 - np.asarray(albedo, np.float64)[..., None] * (g_l - (1 - model.forward_share)
                                                              * gp_l)
    weight = (2 * n + 1) * _legendre(float(cos), SERIES_ORDERS) * g_l
    return np.exp(-np.asarray(tau, np.float64)[..., None] * rate) @ weight


def _grid_depth(scattered: ScatteredLight, metaballs: Metaballs, model) -> np.ndarray:
    """Optical depth toward the sun at each metaball from the grid's D' = exp(-(1 - f a) tau)."""
    reduced = 1.0 - model.forward_share * np.asarray(metaballs.albedo, np.float64)
    return -np.log(np.maximum(scattered.beam, 1e-300)) / reduced


#: the forward series' table (:func:`forward_peak`): optical depths 0 .. TABLE_TAU in
#: TABLE_STEPS steps, albedos 0 .. 1 in TABLE_ALBEDOS steps (linear in both; beyond TABLE_TAU the
#: series is below 1e-6 of its value at 0)
TABLE_TAU, TABLE_STEPS, TABLE_ALBEDOS = 64.0, 1024, 256


@functools.lru_cache(maxsize=256)
def _forward_row(g: float, peak_g: float, albedo_step: int) -> np.ndarray:
    """forward_series(tau, cos = 1) on the table's depths at albedo albedo_step / TABLE_ALBEDOS."""
    tau = np.linspace(0.0, TABLE_TAU, TABLE_STEPS + 1)
    model = MultipleScattering(g=g, peak_g=peak_g)
    row = forward_series(tau, 1.0, model, albedo_step / TABLE_ALBEDOS)
    row.flags.writeable = False
    return row


def forward_peak(tau, albedo, model: MultipleScattering) -> np.ndarray:
    """forward_series(tau, 1, model, albedo) per point, bilinear in a table (computed once per g
    and albedo step; each point's exact series would cost ~400 exponentials). The lookup is one
    compiled loop where numba is active (:func:`_forward_peak_loop`; NumPy's fancy indexing
    over the albedo steps took ~1.5 ms at 24 000 points, four calls a relight's point
    attributes); the same arithmetic, so the same values."""
    tau = np.clip(np.asarray(tau, np.float64), 0.0, TABLE_TAU)
    albedo = np.broadcast_to(np.clip(np.asarray(albedo, np.float64), 0.0, 1.0), tau.shape)
    steps = _albedo_steps(albedo)
    rows = np.stack([np.stack([_forward_row(model.g, model.peak_g, int(step) + k)
                               for k in (0, 1)]) for step in steps])
    row_of = np.full(TABLE_ALBEDOS, -1, np.int64)
    row_of[steps] = np.arange(len(steps))
    out = np.zeros(tau.shape)
    _loop(_forward_peak_loop)(tau.ravel(), np.ascontiguousarray(albedo).ravel(), rows, row_of,
                              out.reshape(-1))
    return out


def _albedo_steps(albedo) -> np.ndarray:
    """The table's albedo steps ``albedo`` (clipped to 0..1) falls in, sorted, each once (one
    without a sort where all points share an albedo: a cloud's usual case)."""
    if albedo.size and albedo.min() == albedo.max():
        albedo = albedo.reshape(-1)[:1]
    return np.unique(np.minimum(np.floor(albedo * TABLE_ALBEDOS).astype(np.int64),
                                TABLE_ALBEDOS - 1))


def _forward_peak_loop(tau, albedo, rows, row_of, out):
    """out[p]: the table bilinear at depth tau[p] (clipped) and albedo albedo[p] (clipped);
    ``rows`` (steps, 2, TABLE_STEPS + 1): each step's row and the next's, ``row_of`` each
    step's index in it."""
    scale = TABLE_STEPS / TABLE_TAU
    for p in range(tau.shape[0]):
        u = albedo[p] * TABLE_ALBEDOS
        lo = min(np.int64(np.floor(u)), TABLE_ALBEDOS - 1)
        frac = u - lo
        t = tau[p] * scale
        i = min(np.int64(np.floor(t)), TABLE_STEPS - 1)
        ft = t - i
        k = row_of[lo]
        below = rows[k, 0, i] + ft * (rows[k, 0, i + 1] - rows[k, 0, i])
        above = rows[k, 1, i] + ft * (rows[k, 1, i + 1] - rows[k, 1, i])
        out[p] = below + frac * (above - below)


def _forward_peak_numpy(tau, albedo, rows, row_of, out):
    u = albedo * TABLE_ALBEDOS
    lo = np.minimum(np.floor(u).astype(np.int64), TABLE_ALBEDOS - 1)
    frac = u - lo
    t = tau * (TABLE_STEPS / TABLE_TAU)  # the depths are evenly spaced: no search
    i = np.minimum(np.floor(t).astype(np.int64), TABLE_STEPS - 1)
    ft = t - i
    for step in np.flatnonzero(row_of >= 0):  # the steps forward_peak found (_albedo_steps)
        at = lo == step
        ia, fa = i[at], ft[at]
        below, above = ((row[ia] + fa * (row[ia + 1] - row[ia])) for row in rows[row_of[step]])
        out[at] = below + frac[at] * (above - below)
    return out


def peak_depth(tau, grid, start: float, end: float) -> np.ndarray:
    """The optical depth the forward peak's weight is taken on (docs/evaluation.md item 16 row
    7, item 17): the depth toward the sun ``tau``, but the solve's grid depth ``grid`` where tau
    is deep and the grid shallower (a dense core's back-lit light is wide multiple scattering
    that the scattered lobe does not carry; the grid's shallow depth lets the peak carry it):
    tau + s (min(grid, tau) - tau), s = clip((tau - start) / (end - start), 0, 1); start == end
    is the hard step (s = 1 where tau > start)."""
    tau = np.asarray(tau, np.float64)
    if end > start:
        s = np.clip((tau - start) / (end - start), 0.0, 1.0)
    else:
        s = (tau > start).astype(np.float64)
    return tau + s * (np.minimum(np.asarray(grid, np.float64), tau) - tau)


def _peak_on(depth, unit_beam, albedo, model) -> np.ndarray:
    """w = max(series(depth, 1) - D HG(1, g), 0) / peak(1), D = ``unit_beam``."""
    series = forward_peak(depth, albedo, model)
    single = unit_beam * float(henyey_greenstein(1.0, model.g))
    return np.maximum(series - single, 0.0) / float(peak_lobe(1.0, model))


def peak_weight(scattered: ScatteredLight, part, metaballs: Metaballs,
                model: MultipleScattering) -> np.ndarray:
    """(N,) the forward peak's weight w per unit irradiance (``beam_extra`` / rgb): pass two's
    beam terms D HG(cos, g) + w peak(cos) equal the forward series in the forward direction
    (cos = 1), w = max(series(tau_p, 1) - D HG(1, g), 0) / peak(1), with D the beam
    (:func:`unit_beam`). With the part's sun depth (``LightPart.sun_depth``, ``model.sun_depth``)
    tau_p is :func:`peak_depth` of it and the grid's depth, D = exp(-tau); else tau_p is the
    grid's depth and D the matrix's beam. One lobe at every depth (the shipped peak's, peak_g)
    but weighted by depth: near the lit side of a rim the peak's light is as sharp as the
    beam's, deep inside it has spread (docs/evaluation.md item 9, "Where the back-lit error
    comes from")."""
    if not model.forward_weight:
        return np.maximum(scattered.beam - unit_beam(part, model), 0.0)
    grid = _grid_depth(scattered, metaballs, model)
    depth = _part_depth(part, model)
    if depth is not None:
        grid = peak_depth(depth.tau, grid, model.peak_start, model.peak_end)
    return _peak_on(grid, unit_beam(part, model), metaballs.albedo, model)


def peak_log_slope(tau, albedo, model: MultipleScattering) -> np.ndarray:
    """d ln w / d tau of the peak's weight w(tau) = series(tau, 1) - exp(-tau) HG(1, g) (its
    depth and its beam on the same tau; docs/evaluation.md item 16 row 7: the peak's ramp is
    this times grad tau), by a difference over +-1e-3 (one-sided at 0)."""
    def log_w(t):
        return np.log(np.maximum(_peak_on(t, np.exp(-t), albedo, model), 1e-30))
    tau = np.asarray(tau, np.float64)
    lo, hi = np.maximum(tau - 1e-3, 0.0), tau + 1e-3
    return (log_w(hi) - log_w(lo)) / (hi - lo)


def _beam_weight(form, sc, part, metaballs, model) -> np.ndarray:
    """The peak lobe's weight per unit irradiance of beam form ``form`` ("peak" or "excess")."""
    if form == "excess":
        model = dataclasses.replace(model, forward_weight=False)
    return peak_weight(sc, part, metaballs, model)


def _part_depth(part, model):
    """The part's sun depth where this model's beam reads it (else None)."""
    depth = getattr(part, "sun_depth", None)
    return depth if depth is not None and model.sun_depth else None


def depth_read(part, scattered) -> bool:
    """Whether the part's beam and peak come from its sun depth (:func:`beam_terms`): a solved
    part (``scattered``, its ScatteredLight or None) with a depth its model reads."""
    return scattered is not None and _part_depth(part, scattered.model) is not None


def unit_beam(part, model: MultipleScattering | None = None) -> np.ndarray:
    """(N,) the beam D at each metaball per unit irradiance: exp(-tau) of the part's sun depth
    where ``model`` reads it (:attr:`MultipleScattering.sun_depth`), else the matrix's (its mean
    over the channels)."""
    depth = _part_depth(part, model or MultipleScattering())
    if depth is not None:
        return np.exp(-np.asarray(depth.tau, np.float64))
    beam = (part.direct if part.direct is not None else part.rgb).astype(np.float64)
    rgb = np.asarray(part.light.rgb, np.float64)
    return beam.mean(1) / max(float(rgb.mean()), 1e-12)


def peak_weights(metaballs: Metaballs, result) -> list:
    """Each part's :func:`peak_weight` with its solve's model (None where it was not solved),
    for :func:`point_terms`, :func:`beam_terms` and :func:`other_peaks` to share: a relight's
    point attributes asked each sun's twice (~2.5 ms a sun at 24 000 metaballs). Passed, not
    kept: a weight cached on its ScatteredLight was served stale where a part's depth changed
    (docs/performance.md, twentieth session)."""
    return [None if sc is None else peak_weight(sc, part, metaballs, sc.model)
            for part, sc in _solved_parts(result)]


def _solved_parts(result):
    return zip(result.parts, getattr(result, "scattering", None) or [None] * len(result.parts),
               strict=True)


def _weight_of(k, sc, part, metaballs, weights, model=None) -> np.ndarray:
    """Part k's peak weight: from ``weights`` (:func:`peak_weights`) where given, else its own."""
    if weights is not None:
        return weights[k]
    return peak_weight(sc, part, metaballs, model or sc.model)


def other_peaks(metaballs: Metaballs, result, weights=None) -> np.ndarray | None:
    """The peak weights' rgb sum (N, 3) of the solved parts whose beam does not come from their
    sun depth (what :func:`point_terms`' beam_extra holds beyond :func:`beam_terms`' w), None
    where there are none. ``weights``: :func:`peak_weights`, where the caller has them."""
    total = None
    for k, (part, sc) in enumerate(_solved_parts(result)):
        if sc is None or depth_read(part, sc):
            continue
        rgb = np.asarray(part.light.rgb, np.float64)
        weight = _weight_of(k, sc, part, metaballs, weights)[:, None] * rgb
        total = weight if total is None else total + weight
    return total


def beam_terms(metaballs: Metaballs, result, weights=None) -> tuple | None:
    """The beam and peak terms of the suns whose beam comes from their sun depth
    (:func:`unit_beam`): (D (N, 3), its log-gradient (N, 3), the peak weights' rgb sum (N, 3),
    its log-gradient (N, 3)), each sun's gradient weighted by its share of the luminance (the
    gradient of the log of the sum); None where no part has one. D = exp(-tau) rgb, its
    gradient -grad tau; the peak's w rgb, its gradient d ln w / d tau x grad tau
    (:func:`peak_log_slope`; docs/evaluation.md items 16-17). ``weights``: :func:`peak_weights`,
    where the caller has them."""
    n = len(metaballs)
    d, d_grad, w, w_grad = (np.zeros((3, n)) for _ in range(4))  # by channel (_by_point)
    d_lum, w_lum = np.zeros(n), np.zeros(n)
    found = False
    for k, (part, sc) in enumerate(_solved_parts(result)):
        if not depth_read(part, sc):
            continue
        depth = part.sun_depth
        found = True
        rgb = np.asarray(part.light.rgb, np.float64)
        lum = float(luminance(rgb))
        grad = np.asarray(depth.gradient, np.float64).T
        beam = unit_beam(part, sc.model)
        weight = _weight_of(k, sc, part, metaballs, weights)
        d += rgb[:, None] * beam
        w += rgb[:, None] * weight
        d_grad -= (beam * lum) * grad
        slope = peak_log_slope(depth.tau, metaballs.albedo, sc.model)
        w_grad += (weight * lum * slope) * grad
        d_lum += beam * lum
        w_lum += weight * lum
    if not found:
        return None
    return tuple(_by_point(a) for a in (d, d_grad / np.maximum(d_lum, 1e-300), w,
                                        w_grad / np.maximum(w_lum, 1e-300)))


def _by_point(by_channel, dtype=np.float64) -> np.ndarray:
    """(N, 3) C-ordered from a (3, N) sum. point_terms and beam_terms sum each channel as one
    contiguous row: a per-point column times an rgb, (N, 1) x (3,) into (N, 3), cost ~0.5 ms
    a term at 24 000 points against ~0.08 by row (the same products, so the same values)."""
    return np.ascontiguousarray(by_channel.T, dtype)


def point_terms(metaballs: Metaballs, result, model: MultipleScattering | None = None,
                weights=None) -> tuple:
    """(beam_extra, scattered, scattered_flux), each (N, 3) float32, summed over the sun parts
    (``cloudmatrix.PointAttributes``'s fields): the peak's weight (:func:`peak_weight`) x rgb,
    phi x rgb (with the sky's scattered light, ``result.sky_scattering``, where it was solved),
    and the mean direction sum F lum(rgb) / sum phi lum(rgb) (shortened to MU_MAX;
    0 where phi = 0). ``model``: the settings of the peak's weight (default: each solve's);
    ``weights``: :func:`peak_weights` (each solve's model), where the caller has them."""
    if weights is not None and model is not None:
        raise ValueError("point_terms: weights are each solve's own; pass model or weights")
    n = len(metaballs)
    beam_extra, scattered = np.zeros((3, n)), np.zeros((3, n))  # by channel (_by_point)
    flux, fluence = np.zeros((n, 3)), np.zeros(n)
    for k, (part, sc) in enumerate(_solved_parts(result)):
        if sc is None:
            continue
        rgb = np.asarray(part.light.rgb, np.float64)
        lum = float(luminance(rgb))
        phi, F = sc.fluence, sc.flux
        beam_extra += rgb[:, None] * _weight_of(k, sc, part, metaballs, weights, model)
        scattered += rgb[:, None] * phi
        flux += F * lum
        fluence += phi * lum
    sky = getattr(result, "sky_scattering", None)
    if sky is not None:  # the sky's scattered light (solve_sky), per unit Ambient.rgb
        rgb = np.asarray(sky.light.rgb, np.float64)
        lum = float(luminance(rgb))
        scattered += rgb[:, None] * sky.fluence
        flux += sky.flux * lum
        fluence += sky.fluence * lum
    return (_by_point(beam_extra, np.float32), _by_point(scattered, np.float32),
            mean_direction(flux, fluence).astype(np.float32))


def mean_direction(flux, fluence) -> np.ndarray:
    """(N, 3) the mean direction flux / fluence shortened to MU_MAX (:func:`_limited`), 0
    where the fluence is 0: one compiled loop where numba is active (NumPy's where, norm and
    broadcasts ~2 ms at 24 000 points), the same arithmetic."""
    out = np.empty((len(fluence), 3))
    _loop(_mean_direction_loop)(np.ascontiguousarray(flux, np.float64),
                                np.ascontiguousarray(fluence, np.float64), out)
    return out


def _mean_direction_loop(flux, fluence, out):
    """out[i]: :func:`_mean_direction_numpy`'s where, norm and shortening, point by point."""
    for i in range(fluence.shape[0]):
        m0 = m1 = m2 = 0.0
        if fluence[i] > 0:
            phi = max(fluence[i], 1e-300)
            m0, m1, m2 = flux[i, 0] / phi, flux[i, 1] / phi, flux[i, 2] / phi
        mu = math.sqrt(m0 * m0 + m1 * m1 + m2 * m2)
        shorten = min(1.0, MU_MAX / max(mu, 1e-30))
        out[i, 0], out[i, 1], out[i, 2] = m0 * shorten, m1 * shorten, m2 * shorten


def _mean_direction_numpy(flux, fluence, out):
    out[:] = _limited(np.where(fluence[:, None] > 0,
                               flux / np.maximum(fluence, 1e-300)[:, None], 0.0))
    return out


def _eye_term(form, sc, metaballs, e, model, cos=0.0) -> np.ndarray:
    """The scattered light's in-scatter toward e per metaball (mean-1 phase):
    4 pi f L(e) + (1 - f) (phi + 3 g' F . e), L(e) by ``form``; the shipped "lobe" times the
    shader's right-angle term 1 - shading.RIGHT_ANGLE (1 - cos^2) (cos: the light's travel . e)."""
    f, gp = model.forward_share, model.g_prime
    if form == "march":
        l_e, p1 = toward_eye(sc, metaballs, e, gp)
        return 4 * math.pi * f * l_e + (1 - f) * p1
    phi, F = sc.fluence, sc.flux
    if form == "p1":
        return phi + 3 * model.g * (F @ e)
    mean_dir = mean_direction(F, phi)
    right = 1.0 - shading.RIGHT_ANGLE * (1.0 - np.asarray(cos) ** 2)
    return phi * (f * lobe_radiance(mean_dir, e) + (1 - f) * (1 + 3 * gp * (mean_dir @ e))) * right


def colours(metaballs: Metaballs, result, eye_dir, model: MultipleScattering | None = None,
            eye_term: str = "lobe", beam_term: str = "peak"):
    """(N, 3) per-metaball radiance toward the unit direction ``eye_dir`` (toward the camera)
    for ``composite(..., colours=...)``: every sun part's beam and scattered light (the first
    pass must have run with ``multiple_scattering``), other parts' beam with HG(g). eye_term:
    one of EYE_TERMS (the shipped "lobe" is what ``composite(phase=MultipleScatteringPhase())``
    renders from the per-point terms, evaluated here per light part); beam_term: one of
    BEAM_TERMS (the shipped "peak" is what the shader renders; "series": each sun's beam by
    :func:`forward_series` on the grid's optical depth at the eye's angle, in place of the
    matrix's beam and the peak lobe; it needs that depth per point, which the shader's
    per-point terms do not carry: docs/evaluation.md item 9)."""
    scattering = getattr(result, "scattering", None)
    if scattering is None:
        raise ValueError("multiple_scattering.colours: run first_pass(..., "
                         "multiple_scattering=MultipleScattering()) first")
    if eye_term not in EYE_TERMS:
        raise ValueError(f"multiple_scattering.colours: eye_term = {eye_term!r}, expected one "
                         f"of {EYE_TERMS}")
    if beam_term not in BEAM_TERMS:
        raise ValueError(f"multiple_scattering.colours: beam_term = {beam_term!r}, expected "
                         f"one of {BEAM_TERMS}")
    model = model or MultipleScattering()
    e = np.asarray(eye_dir, np.float64)
    e = e / np.linalg.norm(e)
    out = np.zeros((len(metaballs), 3))
    for part, sc in zip(result.parts, scattering, strict=True):
        beam = (part.direct if part.direct is not None else part.rgb).astype(np.float64)
        if sc is not None and _part_depth(part, model) is not None:  # exp(-tau) x rgb
            beam = unit_beam(part, model)[:, None] * np.asarray(part.light.rgb, np.float64)
        travel = (np.asarray(part.light.direction, np.float64)
                  if isinstance(part.light, DirectionalLight)
                  else metaballs.centers - np.asarray(part.light.position, np.float64))
        travel = travel / np.linalg.norm(travel, axis=-1, keepdims=True)
        cos = travel @ e
        series = sc is not None and beam_term == "series"
        if not series:  # the matrix's beam, its single scattering
            out += beam * np.asarray(henyey_greenstein(cos, model.g))[..., None]
        if sc is None:
            continue
        rgb = np.asarray(part.light.rgb, np.float64)
        if series:  # the grid's beam with its forward peak, in place of the two beam terms
            own = forward_series(_grid_depth(sc, metaballs, model), float(cos), model,
                                 metaballs.albedo)
        else:
            own = _beam_weight(beam_term, sc, part, metaballs, model) * peak_lobe(float(cos), model)
        scattered = own + _eye_term(eye_term, sc, metaballs, e, model, cos)
        out += scattered[:, None] * rgb[None, :]
    return out * metaballs.albedo[:, None] / (4 * math.pi)


# --------------------------------------------------------------------------- the NumPy kernel
# The same steps as the loops above, array at a time, for the NumPy kernel (no numba: the plain
# loops take seconds per sun there). tests/core/test_multiple_scattering.py holds them equal.

def _splat_numpy(centers, sigma, values, origin, h, out, chunk=4096):
    nx, ny, nz, nk = out.shape
    n_cells = np.array([nx, ny, nz])
    se = np.sqrt(sigma * sigma + 0.25 * h * h)
    lo = np.maximum(np.floor((centers - 2.0 * se[:, None] - origin) / h).astype(np.int64), 0)
    hi = np.minimum(np.floor((centers + 2.0 * se[:, None] - origin) / h).astype(np.int64) + 1,
                    n_cells)
    cnt = np.clip(hi - lo, 0, 64)
    flat_out = out.reshape(-1, nk)
    for start in range(0, len(centers), chunk):
        sl = slice(start, start + chunk)
        ws, cells = [], []
        for a in range(3):
            j = np.arange(max(int(cnt[sl, a].max(initial=0)), 1))
            cell = lo[sl, a, None] + j
            d = origin[a] + (cell + 0.5) * h - centers[sl, a, None]
            w = np.exp(-d * d / (2.0 * se[sl, None] ** 2)) * (j < cnt[sl, a, None])
            ws.append(w)
            cells.append(np.minimum(cell, n_cells[a] - 1))
        norm = ws[0].sum(1) * ws[1].sum(1) * ws[2].sum(1)
        f0 = np.divide(1.0 / (h * h * h), norm, out=np.zeros_like(norm), where=norm > 0)
        weight = (ws[0][:, :, None, None] * ws[1][:, None, :, None] * ws[2][:, None, None, :]
                  * f0[:, None, None, None])
        flat = ((cells[0][:, :, None, None] * ny + cells[1][:, None, :, None]) * nz
                + cells[2][:, None, None, :])
        for k in range(nk):
            flat_out[:, k] += np.bincount(flat.ravel(), (weight * values[sl, k, None, None,
                                                                        None]).ravel(),
                                          minlength=len(flat_out))
    return out


def _march_numpy(sig, src, s, h, entering, out):
    ax = int(np.argmax(np.abs(s)))
    b1, b2 = (ax + 1) % 3, (ax + 2) % 3
    dt = h / abs(s[ax])
    step = 1 if s[ax] > 0 else -1
    q1, q2 = -s[b1] * dt / h, -s[b2] * dt / h
    c1, c2 = int(math.floor(q1)), int(math.floor(q2))  # j + q: the same whole shift for every j
    f1, f2 = q1 - c1, q2 - c2
    order = (ax, b1, b2)
    sig_m, src_m = np.transpose(sig, order), np.transpose(src, order)
    out_m = np.transpose(out, order)  # a view: writes land in out
    ent_m = np.transpose(entering, order)
    n = sig_m.shape
    for m in range(n[0]):
        i = m if step > 0 else n[0] - 1 - m
        iu = i - step
        s1, j1 = sig_m[i], src_m[i]
        if 0 <= iu < n[0]:
            l0, s0, j0 = np.zeros(n[1:]), np.zeros(n[1:]), np.zeros(n[1:])
            for dj in range(2):
                for dk in range(2):
                    w = (f1 if dj else 1.0 - f1) * (f2 if dk else 1.0 - f2)
                    up_l, up_s, up_j = (_shifted(a, c1 + dj, c2 + dk, fill)
                                        for a, fill in ((out_m[iu], ent_m[i]),
                                                        (sig_m[iu], s1), (src_m[iu], j1)))
                    l0 += w * up_l
                    s0 += w * up_s
                    j0 += w * up_j
        else:
            l0, s0, j0 = np.array(ent_m[i]), s1, j1
        t = np.exp(-0.5 * (s0 + s1) * dt)
        out_m[i] = l0 * t + 0.5 * (j0 + j1) * (1.0 - t)
    return out


def _shifted(a, dj, dk, fill):
    """b[j, k] = a[j + dj, k + dk] where that is inside a, else ``fill`` (a scalar or an array of
    a's shape, taken at [j, k])."""
    out = np.array(np.broadcast_to(fill, a.shape), dtype=np.float64)
    n1, n2 = a.shape
    j0, j1 = max(0, -dj), min(n1, n1 - dj)
    k0, k1 = max(0, -dk), min(n2, n2 - dk)
    if j0 < j1 and k0 < k1:
        out[j0:j1, k0:k1] = a[j0 + dj:j1 + dj, k0 + dk:k1 + dk]
    return out


def _iterate_numpy(trans, alb, qs, p_sun, dirs, omega, offsets, g3, iterations, mom, buf_l,
                   buf_s):
    a = alb / (4.0 * math.pi)
    for _ in range(iterations):
        coef = np.stack([a * mom[0], a * g3 * mom[1], a * g3 * mom[2], a * g3 * mom[3]])
        new = np.zeros_like(mom)
        for d in range(offsets.shape[0]):
            w = dirs[d]
            s1 = coef[0] + w[0] * coef[1] + w[1] * coef[2] + w[2] * coef[3] + qs * p_sun[d]
            lv = _upwind_sweep(offsets[d], s1, trans[d])
            new[0] += omega[d] * lv
            for k in range(3):
                new[k + 1] += omega[d] * w[k] * lv
        mom[:] = new
    return mom


def _upwind_sweep(o, s1, t):
    """L = L_up t + (S_up + S) / 2 (1 - t) along the lattice step o, slab by slab along an axis
    the step crosses (the upwind cell is in the previous slab); outside: L 0 and S the cell's."""
    ax = int(np.flatnonzero(o)[0])
    rest = [b for b in range(3) if b != ax]
    order = (ax, *rest)
    s1_m, t_m = np.transpose(s1, order), np.transpose(t, order)
    out = np.zeros_like(s1_m)
    n = s1_m.shape[0]
    for m in range(n):
        i = m if o[ax] > 0 else n - 1 - m
        iu = i - o[ax]
        if 0 <= iu < n:
            l0 = _shifted(out[iu], -o[rest[0]], -o[rest[1]], 0.0)
            s0 = _shifted(s1_m[iu], -o[rest[0]], -o[rest[1]], s1_m[i])
        else:
            l0, s0 = 0.0, s1_m[i]
        out[i] = l0 * t_m[i] + 0.5 * (s0 + s1_m[i]) * (1.0 - t_m[i])
    return np.transpose(out, np.argsort(order))


def _gather_numpy(fields, origin, h, points, out):
    nf, nx, ny, nz = fields.shape
    u = (points - origin) / h - 0.5
    i0 = np.floor(u).astype(np.int64)
    f = u - i0
    n_cells = np.array([nx, ny, nz])
    for dx in range(2):
        for dy in range(2):
            for dz in range(2):
                corner = i0 + (dx, dy, dz)
                inside = np.all((corner >= 0) & (corner < n_cells), axis=1)
                w = ((f[:, 0] if dx else 1.0 - f[:, 0]) * (f[:, 1] if dy else 1.0 - f[:, 1])
                     * (f[:, 2] if dz else 1.0 - f[:, 2])) * inside
                c = np.minimum(np.maximum(corner, 0), n_cells - 1)
                out += w[:, None] * fields[:, c[:, 0], c[:, 1], c[:, 2]].T
    return out


def _radiance_numpy(trans, alb, qs, p_sun, dirs, offsets, g3, mom, rad):
    a = alb / (4.0 * math.pi)
    for d in range(offsets.shape[0]):
        w = dirs[d]
        s1 = a * (mom[0] + g3 * (w[0] * mom[1] + w[1] * mom[2] + w[2] * mom[3])) + qs * p_sun[d]
        rad[d] = _upwind_sweep(offsets[d], s1, trans[d])
    return rad


def _fit_target_numpy(radiance, mom, cells, dirs, f, gp, target, unit):
    p1 = mom[0][None] + 3.0 * gp * np.tensordot(dirs, mom[1:], 1)
    target[:] = np.maximum(4 * math.pi * f * radiance + (1 - f) * p1, 0.0)
    norm = np.linalg.norm(mom[1:], axis=0)
    unit[:] = np.where(norm > 0, mom[1:] / np.maximum(norm, 1e-300), 0.0)
    return target


def _fit_lobe_of_numpy(radiance, mom, cells, dirs, omega, power, table, mus, f, gp, out):
    target, unit = np.empty(radiance.shape), np.empty((3,) + mom.shape[1:])
    _fit_target_numpy(radiance, mom, cells, dirs, f, gp, target, unit)
    return _fit_lobe_numpy(target, unit, cells, dirs, omega, power, table, mus, out)


def _fit_lobe_numpy(target, unit, cells, dirs, omega, power, table, mus, out):
    x, y, z = cells.T
    t = target[:, x, y, z]                                  # (26, M)
    c = np.clip(dirs @ unit[:, x, y, z], -1.0, 1.0)         # (26, M)
    nc = table.shape[1]
    u = (c + 1.0) * 0.5 * (nc - 1)
    j = np.minimum(u.astype(np.int64), nc - 2)
    v = table[:, j] + (u - j) * (table[:, j + 1] - table[:, j])  # (m, 26, M)
    floor = np.maximum(LOBE_FLOOR * (omega[:, None] * np.abs(t)).sum(0) / (4.0 * math.pi),
                       1e-300)
    w = omega[:, None] / np.maximum(t, floor) ** power
    st, ss = (w * v * t).sum(1), (w * v * v).sum(1)          # (m, M)
    gain = st * st / np.maximum(ss, 1e-300)
    i = np.argmax(gain, 0)  # the first of equals, as the loop's strict >
    best_p = (st / np.maximum(ss, 1e-300))[i, np.arange(len(i))]
    out[0, x, y, z] = best_p
    out[1:, x, y, z] = best_p * mus[i] * unit[:, x, y, z]
    return out


def _transmittance_numpy(sig, h, offsets, out):
    n = np.array(sig.shape)
    idx = np.indices(sig.shape)
    for d, o in enumerate(offsets):
        up = idx - o[:, None, None, None]
        inside = np.all((up >= 0) & (up < n[:, None, None, None]), 0)
        sig_up = sig[tuple(np.clip(up[a], 0, n[a] - 1) for a in range(3))]
        out[d] = np.exp(-0.5 * (np.where(inside, sig_up, sig) + sig) * h * np.linalg.norm(o))
    return out


def _mark_numpy(points, origin, h, corners, read):
    shape = np.asarray(read.shape)
    i0 = np.clip(np.floor((points - origin) / h + 0.5).astype(np.int64), 0, shape - 2)
    strides = np.array([shape[1] * shape[2], shape[2], 1])
    flat = np.unique(i0 @ strides)
    marks = read.reshape(-1)  # a view: read is C-contiguous
    for corner in corners:
        marks[flat + corner @ strides] = True
    return read


def _cells_numpy(centers, c, flat):
    cell = np.floor((centers - centers.min(0)) / c).astype(np.int64) + 1
    shape = cell.max(0) + 2
    if np.prod(shape, dtype=np.float64) <= MAX_LABEL_CELLS:
        flat[:] = np.ravel_multi_index(cell.T, tuple(int(v) for v in shape))
    return shape


def _label_numpy(grid, offsets, root):
    """Each occupied cell takes its neighbourhood's lowest index until none moves (the steps
    both ways: the loop's are the forward half)."""
    big = np.iinfo(np.int64).max
    occupied = grid >= 0
    label = np.where(occupied, grid, big)
    while True:
        low = label.copy()
        for o in np.concatenate([offsets, -offsets]):
            np.minimum(low, np.roll(label, tuple(o), (0, 1, 2)), out=low)
        low[~occupied] = big
        if np.array_equal(low, label):
            break
        label = low
    root[grid[occupied]] = label[occupied]
    return root


#: the loops' NumPy forms (:func:`_loop`)
def _columns_numpy(a, first, out):
    out[:] = a[:, first:first + out.shape[1]]
    return out


_NUMPY_FORMS = {"_columns_loop": _columns_numpy, "_splat_loop": _splat_numpy, "_march_loop": _march_numpy,
                "_iterate_loop": _iterate_numpy, "_gather_loop": _gather_numpy,
                "_cells_loop": _cells_numpy, "_label_loop": _label_numpy,
                "_fit_lobe_loop": _fit_lobe_numpy, "_fit_lobe_of_loop": _fit_lobe_of_numpy, "_radiance_loop": _radiance_numpy,
                "_transmittance_loop": _transmittance_numpy, "_fit_target_loop": _fit_target_numpy,
                "_mark_loop": _mark_numpy, "_depth_loop": _depth_numpy,
                "_bounds_loop": _bounds_numpy, "_number_loop": _number_numpy,
                "_rank_loop": _rank_numpy, "_sky_beam_loop": _sky_beam_numpy,
                "_forward_peak_loop": _forward_peak_numpy,
                "_mean_direction_loop": _mean_direction_numpy}
