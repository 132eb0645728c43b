"""How many metaballs a cloud gets: the one place that decides it (bpy-free).

A cloud's budget has two inputs: the most metaballs a frame may have (``cap``: the fixed budget,
or the auto budget's maximum) and, in Auto mode, the smallest metaball worth drawing
(``min_radius``: ``min_pixels`` render pixels at the cloud's distance from the camera). From them:

- fill sources (volume, mesh, metaball object) get a lattice *spacing*: the source's volume shared
  among ``min(cap, volume / min_radius^3)`` metaballs, never finer than ``min_radius``; volumes
  and fluid domains are filled on two levels (:func:`adaptive_block`), their finest side on a
  fixed ladder as fine as keeps the frame's count within the cap;
- particles get one metaball per alive particle, up to :func:`particle_cap`; above it a fixed,
  hash-ranked subset of the alive particles, each grown to keep their total volume
  (:func:`particle_subset`), decided again on every frame from the particles alive then.

For a camera given as a ``cm.Camera`` (scripts, benchmarks), :func:`pixel_size_at` and
:func:`choose_scale` give the matrix element size and scaling factor the camera can resolve;
:func:`matrix_pixel_size` makes the matrix finer where the metaballs are smaller than it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .optics import density_from_extinction
from .volume_optics import gaussian_peak

#: a frame of an evolving volume may exceed the cap by this much before its lattice coarsens
CAP_TOLERANCE = 1.1
#: coarsening ladder of an evolving volume: spacing steps of 2^(1/9) (the lattice changes only
#: when the volume has grown noticeably, and then by a small step)
CAP_STEP = 2.0 ** (1.0 / 9.0)


@dataclass(frozen=True)
class Budget:
    """cap: most metaballs a frame may have. min_radius: smallest useful metaball radius (world
    units; None in Fixed mode or without a camera)."""

    cap: int
    min_radius: float | None = None


def make_budget(mode: str, fixed: int, max_count: int, min_pixels: float,
                pixel_size: float | None) -> Budget:
    """The budget of a cloud from its settings: ``mode`` FIXED (``fixed`` metaballs) or AUTO (at
    most ``max_count``, none smaller than ``min_pixels`` pixels of ``pixel_size`` world units)."""
    if mode == "FIXED":
        return Budget(max(1, int(fixed)))
    r_min = min_pixels * pixel_size if pixel_size else None
    return Budget(max(1, int(max_count)), r_min)


def fill_count(volume: float, budget: Budget) -> int:
    """Metaballs for a fill of ``volume`` (world units^3)."""
    if budget.min_radius:
        return int(min(budget.cap, max(1, volume / budget.min_radius**3)))
    return budget.cap


def fill_spacing(volume: float, budget: Budget) -> float:
    """World lattice spacing of a fill of ``volume``: ``fill_count`` metaballs' share, never
    finer than ``min_radius``."""
    s = (max(volume, 1e-30) / max(fill_count(volume, budget), 1)) ** (1.0 / 3.0)
    return max(s, budget.min_radius) if budget.min_radius else s


def volume_block(base_vox: float, active_voxels: int, cap: int) -> float:
    """Lattice step in voxels for one frame of a volume with ``active_voxels`` above the
    threshold: the smallest step on a fixed ladder (CAP_STEP^j voxels) whose count stays under
    ``cap`` x CAP_TOLERANCE, and never finer than ``base_vox`` (Auto's smallest useful metaball;
    0: none). The ladder does not depend on any earlier frame, so every frame is decided alone
    (any process renders it the same) and the lattice changes only when the count crosses a rung.
    """
    k = base_vox if base_vox > 0 else 1.0
    ratio = max(active_voxels, 1) / k**3 / (CAP_TOLERANCE * cap)
    j = math.ceil(math.log(ratio) / (3.0 * math.log(CAP_STEP)) - 1e-9)
    return k * CAP_STEP ** (max(j, 0) if base_vox > 0 else j)


def adaptive_block(base_vox: float, active_voxels: int, cap: int) -> float:
    """Where the multi-level fill (``fill.fill_volume_adaptive``) starts its search for the
    finest block side: the uniform lattice's rung (:func:`volume_block`), from which it steps on
    the same ladder (finer while the count stays within ``cap`` x CAP_TOLERANCE, never finer than
    ``base_vox``; coarser while above). The rung found depends only on the frame's own field."""
    return max(volume_block(base_vox, active_voxels, cap), base_vox)


def finest_rung(count_of, start: float, cap: float, step: float, floor: float = 0.0,
                max_steps: int = 64, jump=None):
    """The finest lattice side on the ladder ``start`` x ``step``^j (j integer) whose fill stays
    within ``cap`` metaballs: coarser from ``start`` while over the cap, finer while the next
    rung is still within it and not below ``floor``. ``count_of(side)`` makes the fill and
    returns (count, fill). ``jump(count)``: how many rungs finer the fill of that count is
    guessed to stay within the cap (0: stop there), so that fewer fills are made; without it
    one rung at a time. Returns (side, fill). Every fill's count is decided here."""
    side = start
    n, res = count_of(side)
    if n > cap:
        for _ in range(max_steps):
            side *= step
            n, res = count_of(side)
            if n <= cap:
                break
        return side, res
    rungs = [start]  # rungs[j]: j rungs finer than start (divided one rung at a time)
    ok, bad = 0, max_steps + 1  # the finest rung within the cap, the coarsest over it
    for _ in range(max_steps):
        j = min(ok + (1 if jump is None else jump(n)), bad - 1)
        while len(rungs) <= j:
            rungs.append(rungs[-1] / step)
        while j > ok and rungs[j] < floor * (1.0 - 1e-9):
            j -= 1
        if j <= ok:
            break
        n_j, res_j = count_of(rungs[j])
        if n_j > cap:
            bad = j
        else:
            ok, n, res = j, n_j, res_j
    return rungs[ok], res


#: a hard surface's skin side in render pixels: the fill's edge ramps from alpha 0.05 to 0.5 over
#: about 0.4 x its finest side (docs/algorithm.md, *the coarse edge's frontier*), so at 2.5
#: pixels that ramp is one pixel wide
SKIN_PIXELS = 2.5
#: the skin's ladder (world units): sides 2^(j / 3), so the skin changes only at a rung
SKIN_STEP = 2.0 ** (1.0 / 3.0)


def skin_side(pixel_size: float) -> float:
    """The side of a hard surface's skin metaballs for a camera whose pixel is ``pixel_size``
    world units at the source: the coarsest rung of 2^(j / 3) at or below SKIN_PIXELS pixels.
    Set by the camera, not by the budget, so two budgets that both afford it draw the same
    surface (docs/algorithm.md, *a skin set by the camera*)."""
    return SKIN_STEP ** math.floor(math.log(SKIN_PIXELS * pixel_size, SKIN_STEP) + 1e-9)


#: the smallest budget a hard surface keeps its look above: its skin is the finest a fill of
#: SKIN_BUDGET metaballs (x CAP_TOLERANCE) holds, so every budget from it up draws the same skin,
#: whatever the camera (docs/algorithm.md, *a skin no budget sets*)
SKIN_BUDGET = 1000


def surface_skin(count_of, volume: float, floor: float = 0.0) -> tuple[float, int]:
    """The skin side of a hard surface of ``volume`` (world units^3): the finest rung of
    :data:`SKIN_STEP`'s ladder whose skin fill is within CAP_TOLERANCE x SKIN_BUDGET metaballs,
    not below ``floor`` (Auto's Min Radius; 0: none). Neither the budget nor the camera sets it:
    the camera's skin (:func:`skin_side`) was used where coarser, and a small or far surface then
    got a few dozen metaballs at any budget (24 at a budget of 4 000 on a flat ellipsoid seen at
    64 x 48, its silhouette out of the surface). ``count_of(side)`` makes the skin fill, returns
    (count, fill). Returns (side, that fill's count): a budget under the count cannot hold it."""
    guess = (max(volume, 1e-30) / SKIN_BUDGET) ** (1.0 / 3.0)  # about the count's spacing
    start = SKIN_STEP ** round(math.log(guess, SKIN_STEP))
    if floor > 0.0:  # the floor's rung, at or above it: the ladder stays 2^(j / 3)
        start = max(start, SKIN_STEP ** math.ceil(math.log(floor, SKIN_STEP) - 1e-9))
    counted = {}

    def count(side):
        counted[side] = count_of(side)
        return counted[side]

    side, _res = finest_rung(count, start, CAP_TOLERANCE * SKIN_BUDGET, SKIN_STEP, floor)
    return side, counted[side][0]


def particle_cap(budget: Budget, total: int, radius: float) -> int:
    """Most metaballs of a particle system of ``total`` particles of ``radius`` (the settings'
    size x radius scale; neither depends on the frame): the budget's cap, and in Auto mode no
    more than the particles' whole volume makes in metaballs of ``min_radius`` (particles
    smaller than the camera can show are merged, not drawn one by one)."""
    n = min(budget.cap, max(int(total), 1))
    if budget.min_radius and 0 < radius < budget.min_radius:
        n = min(n, max(1, int(total * (radius / budget.min_radius) ** 3)))
    return max(1, n)


def _rank(ids: np.ndarray) -> np.ndarray:
    """A fixed pseudo-random rank in [0, 1) per particle index (splitmix64 finaliser): the same
    in any process, and unrelated to the emission order."""
    x = (np.asarray(ids, np.uint64) + np.uint64(0x9E3779B97F4A7C15)) & np.uint64(2**64 - 1)
    with np.errstate(over="ignore"):
        x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        x = x ^ (x >> np.uint64(31))
    return (x >> np.uint64(11)).astype(np.float64) / float(2**53)


#: how much the edge is kept first (:func:`particle_subset` with ``points``): a particle's rank is
#: scaled by 1 - EDGE_FIRST x its edge score (docs/algorithm.md, *a skin set by the camera*)
EDGE_FIRST = 1.0


def particle_subset(ids: np.ndarray, radii: np.ndarray, cap: int,
                    points: np.ndarray | None = None, lattice=None) -> tuple[np.ndarray, float]:
    """Which alive particles become metaballs this frame, and their radius factor.

    ids: (N,) indices of the alive particles; radii: (N,). All of them up to ``cap``; above, the
    ``cap`` with the lowest fixed rank, each radius grown by a common factor that keeps the total
    volume (sum of r^3). A particle kept at some count stays kept while the count falls, and
    births replace members one at a time, so the subset changes smoothly over an animation.
    With ``points`` (N, 3) the rank is scaled by 1 - EDGE_FIRST x :func:`edge_score`: more of
    the cloud's edge is kept, whose metaballs set its look (the kept set then also changes, one
    particle at a time, as the particles move). Returns (positions into ids, sorted; factor).
    """
    n = len(ids)
    if n <= cap:
        return np.arange(n), 1.0
    rank = _rank(ids)
    if points is not None:
        width = edge_width(radii, n, cap)
        rank = rank * (1.0 - EDGE_FIRST * edge_score(points, radii, width, lattice))
    keep = np.sort(np.argpartition(rank, cap - 1)[:cap])
    kept = float(np.sum(radii[keep] ** 3))
    factor = (float(np.sum(radii**3)) / kept) ** (1.0 / 3.0) if kept > 0 else 1.0
    return keep, factor


#: the kernel of :func:`subset_centres`, in units of the extra reach sqrt(grown^2 - r^2) the
#: grown radius adds: a kept particle is drawn at the mean of the particles within about that
#: distance (measured on the budget test's 8 000 particles kept at 1 000: 1.0 x grown radius, the
#: coverage -4.4 % -> -1.9 %; 1.5 x: +0.9 %, but the light 6 % darker, the cloud too dense at
#: its edge; docs/algorithm.md, "Which particles above the cap")
SUBSET_GATHER = 1.15


def subset_centres(points: np.ndarray, radii: np.ndarray, keep: np.ndarray,
                   factor: float) -> np.ndarray:
    """Where the kept particles of :func:`particle_subset` are drawn: each at the mean position
    of the alive particles around it (all ``points`` (N, 3), weighted by their volume ``radii``^3),
    over a kernel as wide as the reach the grown radius adds (SUBSET_GATHER x r sqrt(factor^2
    - 1), r the median radius). A kept particle stands for its dropped neighbours: inside the
    cloud their mean is where it is, at the edge it lies inward, which takes back the blur of the
    grown Gaussians there (the silhouette of 1 000 kept particles was 4 % wider than that of all
    8 000). The kernel is a tent splat onto a lattice of that width (anchored at world multiples
    of it) read back by the same tent, so the centres move continuously with the particles, and
    not at all at ``factor`` 1 (every particle kept)."""
    points = np.asarray(points, np.float64)
    kept = points[keep]
    if factor <= 1.0 or not len(kept):
        return kept.copy()
    h = SUBSET_GATHER * float(np.median(radii)) * math.sqrt(factor * factor - 1.0)
    if not h > 0.0:
        return kept.copy()
    weight = np.asarray(radii, np.float64) ** 3
    lo = np.floor(points.min(0) / h)
    dims = (np.floor(points.max(0) / h) - lo).astype(np.int64) + 2
    cells = float(np.prod(dims.astype(np.float64)))
    if cells > 2.0**62:
        return kept.copy()  # particles spread over more kernels than an index can count
    flat, corner_w = _tent_corners(points / h - lo, dims)
    k_flat, k_w = _tent_corners(kept / h - lo, dims)
    if cells > max(8.0 * len(points), float(1 << 22)):  # sparse: only the occupied corners
        table, slot = np.unique(flat.ravel(), return_inverse=True)
        flat, size = slot.reshape(flat.shape), len(table)
        at = np.clip(np.searchsorted(table, k_flat), 0, size - 1)
        k_w = np.where(table[at] == k_flat, k_w, 0.0)  # every kept corner is in the table
        k_flat = at
    else:
        size = int(cells)
    sums = [np.bincount(flat.ravel(), (corner_w * (weight * v)[:, None]).ravel(), size)
            for v in (np.ones(len(points)), *points.T)]
    mass = (k_w * sums[0][k_flat]).sum(1)
    mean = np.stack([(k_w * s[k_flat]).sum(1) for s in sums[1:]], 1)
    return np.where((mass > 0)[:, None], mean / np.maximum(mass, 1e-300)[:, None], kept)


def _tent_lattice(points: np.ndarray, width: float):
    """(flat corner indices (N, 8), tent weights (N, 8), lattice size) of a tent splat of
    ``points`` on a lattice ``width`` apart, or None where that lattice is too large to hold
    (particles spread far apart: the callers then keep the plain subset)."""
    if not width > 0.0:
        return None
    lo = np.floor(points.min(0) / width) - 1
    dims = (np.floor(points.max(0) / width) - lo).astype(np.int64) + 3
    size = float(np.prod(dims.astype(np.float64)))
    if size > max(8.0 * len(points), float(1 << 22)):
        return None
    flat, tent = _tent_corners(points / width - lo, dims)
    return flat, tent, int(size)


def edge_width(radii: np.ndarray, n: int, cap: int) -> float:
    """The tent lattice's width of :func:`edge_score` and :func:`subset_volumes` for ``n``
    alive particles kept at ``cap``: twice the grown radius, the median of ``radii`` x (n /
    cap)^(1/3)."""
    return 2.0 * float(np.median(radii)) * (max(n, 1) / max(cap, 1)) ** (1.0 / 3.0)


def kept_particles(ids: np.ndarray, radii: np.ndarray, cap: int, points: np.ndarray):
    """The particle reader's subset: :func:`particle_subset` with the edge kept first and each
    kept particle grown to its own share of the volume (:func:`subset_volumes`), both on one
    tent lattice :func:`edge_width` apart (built once a frame). Returns (positions into ids,
    sorted; the common factor, which :func:`subset_centres` takes; each kept particle's radius
    factor (K,))."""
    n = len(ids)
    if n <= cap:
        return np.arange(n), 1.0, np.ones(n)
    points = np.asarray(points, np.float64)
    width = edge_width(radii, n, cap)
    lat = _tent_lattice(points, width)
    keep, factor = particle_subset(ids, radii, cap, points, lat)
    vol = subset_volumes(points, radii, keep, width, lat) if lat and factor > 1.0 else None
    return keep, factor, (np.cbrt(vol) if vol is not None else np.full(len(keep), factor))


def edge_score(points: np.ndarray, radii: np.ndarray, width: float,
               lattice=None) -> np.ndarray:
    """Per particle, 1 - its volume density (the particles' r^3 splatted by tents ``width``
    apart, read back at it) over the median's, clipped to [0, 1]: 0 inside, about 1/2 on a face
    of the cloud; 0 everywhere where the lattice is too large to hold. ``lattice``: that
    lattice's ``_tent_lattice`` if built already."""
    points = np.asarray(points, np.float64)
    lat = lattice if lattice is not None else _tent_lattice(points, width)
    if lat is None:
        return np.zeros(len(points))
    flat, tent, size = lat
    w = np.asarray(radii, np.float64) ** 3
    rho = (tent * np.bincount(flat.ravel(), (tent * w[:, None]).ravel(), size)[flat]).sum(1)
    return np.clip(1.0 - rho / max(float(np.median(rho)), 1e-300), 0.0, 1.0)


def subset_volumes(points: np.ndarray, radii: np.ndarray, keep: np.ndarray,
                   width: float, lattice=None) -> np.ndarray | None:
    """Each kept particle's volume over its own: the alive particles' volumes (r^3) shared
    among the kept ones around them by a partition of unity (tent kernels ``width`` apart),
    scaled so the total is kept. Where :func:`particle_subset` keeps more of the edge, its kept
    particles stand for fewer and grow less. None where the lattice is too large to hold.
    ``lattice``: as :func:`edge_score` takes it."""
    points = np.asarray(points, np.float64)
    lat = lattice if lattice is not None else _tent_lattice(points, width)
    if lat is None:
        return None
    flat, tent, size = lat
    w = np.asarray(radii, np.float64) ** 3
    k_flat, k_tent = flat[keep], tent[keep]
    reach = (tent * np.bincount(k_flat.ravel(), k_tent.ravel(), size)[flat]).sum(1)
    share = np.where(reach > 1e-12, w / np.maximum(reach, 1e-300), 0.0)
    field = np.bincount(flat.ravel(), (tent * share[:, None]).ravel(), size)
    mass = (k_tent * field[k_flat]).sum(1)
    return mass * w.sum() / max(float(mass.sum()), 1e-300) / w[keep]


def _tent_corners(u: np.ndarray, dims: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(flat indices (N, 8) into a lattice of ``dims``, weights (N, 8)) of the eight lattice
    corners around points ``u`` (lattice units, >= 0) with their trilinear weights."""
    base = np.floor(u)
    t = u - base
    base = base.astype(np.int64)
    pair = np.stack([1.0 - t, t], 2)  # (N, 3, 2): each axis' weights of its two corners
    weights = (pair[:, 0, :, None, None] * pair[:, 1, None, :, None]
               * pair[:, 2, None, None, :]).reshape(-1, 8)
    bits = np.array([(x, y, z) for x in (0, 1) for y in (0, 1) for z in (0, 1)], np.int64)
    offsets = (bits[:, 0] * dims[1] + bits[:, 1]) * dims[2] + bits[:, 2]
    flat = (base[:, 0] * dims[1] + base[:, 1]) * dims[2] + base[:, 2]
    return flat[:, None] + offsets[None, :], weights


#: the detail at which a fill's metaballs have exactly the cloud's extinction ratio: a fill of
#: this many metaballs (the default fixed budget); coarser fills get proportionally more
REFERENCE_COUNT = 5000
#: the extinction ratio of one metaball that the cloud defaults gave before Density existed
DEFAULT_EXTINCTION = 0.3
#: what a metaball stands for: the lattice block of a fill (a cube of side radius / radius scale)
#: or a particle / metaball element (a ball of radius radius / radius scale)
CELL_CUBE, CELL_BALL = "CUBE", "BALL"


def reference_radius(volume: float, radius_scale: float = 1.0) -> float:
    """Radius of a metaball in a REFERENCE_COUNT fill of ``volume`` (independent of the budget)."""
    return (max(volume, 1e-30) / REFERENCE_COUNT) ** (1.0 / 3.0) * radius_scale


def cell_volume(radii, radius_scale: float, cell: str = CELL_CUBE) -> np.ndarray:
    """Volume of the medium each metaball of ``radii`` stands for (world units^3): Radius Scale
    widens a metaball without adding medium, so the cell's size is radius / radius_scale."""
    side = np.asarray(radii, np.float64) / max(float(radius_scale), 1e-12)
    return side**3 if cell == CELL_CUBE else (4.0 * math.pi / 3.0) * side**3


def cell_peak_density(extinction, radii, radius_scale: float, cell: str = CELL_CUBE):
    """Peak extinction coefficient (1 / unit) of Gaussian metaballs (sigma = radius / 2) each
    carrying the optical mass of its cell filled with ``extinction`` per unit (Cycles' Density
    times the grid's value): peak x (2 pi)^(3/2) sigma^3 = extinction x cell volume. The total
    optical mass is then extinction x the filled volume at any budget."""
    mass = np.asarray(extinction, np.float64) * cell_volume(radii, radius_scale, cell)
    return gaussian_peak(mass, radii)


def default_density(ref_radius: float, radius_scale: float, cell: str = CELL_CUBE,
                    extinction: float = DEFAULT_EXTINCTION) -> float:
    """Extinction per unit that gives a metaball of ``ref_radius`` (a REFERENCE_COUNT fill's, or
    a particle's at its set size) the extinction ratio ``extinction``: with DEFAULT_EXTINCTION a
    new cloud without a material looks as the defaults made it before Density, now at any
    detail; with a cloud's saved Extinction and its metaballs' size, it keeps its look."""
    if ref_radius <= 0:
        return 1.0
    peak = float(density_from_extinction(min(extinction, 0.999), ref_radius))
    unit = float(cell_peak_density(1.0, ref_radius, radius_scale, cell))
    return peak / unit


def detail_weights(radii: np.ndarray, ref_radius: float) -> np.ndarray:
    """Optical-depth multipliers that make the look independent of the detail setting (clouds
    saved before Density, with Same Look at Any Detail on; new clouds use
    :func:`cell_peak_density`).

    A metaball stands for the medium around it, so its peak optical depth should grow with its
    size (tau ~ extinction coefficient x path length ~ r) rather than stay at the extinction
    ratio's: then the total optical mass, sum of tau r^2 ~ sum of r^3 ~ the filled volume, is the
    same at any budget. ``ref_radius``: the radius that keeps the cloud's own extinction ratio;
    0 (files resolved before this rule): no change.
    """
    if ref_radius <= 0:
        return np.ones(len(radii))
    return np.asarray(radii, np.float64) / ref_radius


# --------------------------------------------------------------------------- matrix from a camera


def pixel_size_at(centers, camera) -> float:
    """World size of one pixel of ``camera`` (a ``cm.Camera``) at the median depth of the
    ``centers`` (N, 3) in front of it."""
    _, _, depth, scale = camera.project(np.asarray(centers, np.float64))
    visible = (depth > 0) & np.isfinite(scale)
    if not visible.any():
        raise ValueError("no metaball is in front of the camera")
    return float(1.0 / np.median(scale[visible]))


#: a metaball's footprint on the light's matrix is at least this many elements in radius (the
#: median metaball's): a matrix coarser than the metaballs cannot carry the light through the
#: gaps between them, so a fine fill of small metaballs was lit darker than a coarse one of the
#: same medium (8 000 particles of 0.37 elements: the beam half the exact; docs/sources.md,
#: "The same cloud at budgets 1 000 and 8 000")
MIN_FOOTPRINT = 1.5


def matrix_pixel_size(pixel_size: float, scale: float, radii) -> float:
    """The pixel size for the first pass (its element is ``pixel_size / scale``): the camera's
    ``pixel_size``, made finer where the median metaball of ``radii`` would cover fewer than
    MIN_FOOTPRINT elements in radius (at Scale Factor 0.5: metaballs under 3 pixels). Screen-sized
    metaballs (the paper's ~10 pixels) keep the screen's matrix."""
    radii = np.asarray(radii, np.float64)
    median = float(np.median(radii)) if len(radii) else 0.0
    if median <= 0.0:
        return pixel_size
    return min(pixel_size, median * scale / MIN_FOOTPRINT)


def choose_scale(radii, pixel_size: float, target_elements: float = 5.0) -> float:
    """Scaling factor giving the median footprint ``target_elements`` elements in radius, never
    finer than the screen (scale <= 1: finer than a pixel adds nothing the camera can show)."""
    median_px = float(np.median(radii)) / pixel_size
    return float(min(1.0, target_elements / max(median_px, 1e-9)))
