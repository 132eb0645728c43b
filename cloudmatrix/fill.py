"""Sources -> metaball positions: the metaball-object field, lattices, volume and mesh fills.

Pure NumPy (no bpy): the Blender readers in ``blender/readers/`` turn scene objects into the plain
arrays these functions take. How many metaballs a fill gets (its spacing) is decided in
:mod:`cloudmatrix.budget`.

Lattices are anchored at whole multiples of the spacing in the source's own space (the object's
origin, or the volume grid's index origin), never at the source's bounds: a source that grows at
one end keeps its lattice points elsewhere, so a fill does not swim from frame to frame.

Volumes, fluid domains, meshes and metaball objects are filled on two levels of such a lattice
(:func:`adaptive_blocks`): small metaballs at the boundary and where the density changes fast,
twice as large inside where they are hidden, each carrying its block's mass.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import budget, kernels

#: levels of the multi-level fills (factor 2 each): metaballs of 1x and 2x the finest side
ADAPTIVE_LEVELS = 2
#: refinement band on a block's score (see :func:`_refine_score`): below the band the block stays
#: whole, above it splits, inside it does both with the mass shared linearly. Low enough that the
#: blocks next to the boundary split: a coarse block just under the fine layer showed through it
#: as a dot on the coarse lattice at [0.25, 0.5] (docs/algorithm.md, "The coarse lattice")
REFINE_BAND = (0.15, 0.35)
#: the band of the inside/outside fills (meshes, metaball objects: uniform inside, no dots seen):
#: the first band, since the lower one splits more and a metaball object's fill, whose ladder
#: goes at most 2x finer, then kept only 0.63 of a fixed budget
OCCUPANCY_BAND = (0.25, 0.5)
#: a child with less than this share of its heaviest sibling's mean is folded into it
LIGHT_CHILD = 0.25
#: a density fill's boundary: a full-width Gaussian (sigma = side / 2, the mass-keeping one) blurs
#: the field's edge outward by about side^2 / 6 voxels^2 more than its block holds, so the
#: silhouette grew with the block size. Narrowing every finest-level metaball (0.7) kept the
#: silhouette, but a lattice of sigma 0.35 x spacing ripples ~9 % in optical depth: the demo and
#: the smoke rendered as rows of dots (0.85: a faint grid, the smoke 4.7 % too wide). So only the
#: finest blocks at the boundary (:func:`edge_shape`) are corrected, by moving them inward, and
#: every metaball keeps its full width (docs/sources.md, *The fill's edge*).
#: EDGE_WIDTH: the boundary metaballs' width over the full width (1: not narrowed; 0.9 with a
#: shift of 0.18 measured about as sharp, with 1.4x the ripple and more frame-to-frame change)
EDGE_WIDTH = 1.0
#: how far a boundary block moves inward, in finest sides, along the field's gradient, where the
#: fill does not know the optical depth (a fill of plain values)
EDGE_SHIFT = 0.3
#: the same where it does (:func:`edge_shift`): EDGE_DEPTH_SHIFT[0] + EDGE_DEPTH_SHIFT[1] x
#: ln(tau / EDGE_DEPTH_REF) finest sides, clipped to [EDGE_SHIFT, EDGE_SHIFT_MAX], tau the
#: block's column optical depth through its centre. A Gaussian's tail is seen out to sigma
#: sqrt(2 ln(tau / 0.05)), so a dense boundary blurs the silhouette out further than a thin one
#: at the same block size: one shift for all over-filled the coarse fill of a dense fog
#: (docs/algorithm.md, "The fill's edge and the optical depth")
EDGE_DEPTH_SHIFT = (0.7, 0.2)
EDGE_DEPTH_REF = 0.3
EDGE_SHIFT_MAX = 1.0
#: a finest block is at the boundary by 1 - (its thinnest face neighbour's mean) / (its own):
#: below the band it is an inside block (at its centre), above it fully a boundary one, linear
#: in between (continuous in the field: no popping from frame to frame)
EDGE_BAND = (0.7, 1.0)
#: the shift is scaled down where the gradient is under this share of the block's mean (a wisp
#: thinner than a block, empty on both sides, has no inward direction to move along)
EDGE_GRADIENT = 0.5
#: the eight children of a block (offsets in quarter sides) and its six face neighbours
_OCTANTS = np.array([(x, y, z) for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
_FACES = np.concatenate([np.eye(3), -np.eye(3)])

# --------------------------------------------------------------------------- metaball elements

#: Blender's metaball element types (``MetaElement.type``), in the order of the codes used here
ELEMENT_TYPES = ("BALL", "CAPSULE", "PLANE", "ELLIPSOID", "CUBE")
#: Blender clamps an element's stiffness to this before polygonising (mball_tessellate.cc)
MAX_STIFFNESS = 10.0
#: most (point, element) pairs evaluated at once by :func:`metaball_field` (bounds its memory)
FIELD_CHUNK = 1 << 20
#: lattice points used to measure a metaball object's filled volume (once, at convert / refit)
VOLUME_SAMPLES = 32_768


def quaternion_matrices(quats) -> np.ndarray:
    """(N, 3, 3) rotation matrices of (N, 4) unit quaternions (w, x, y, z)."""
    q = np.asarray(quats, np.float64).reshape(-1, 4)
    q = q / np.maximum(np.linalg.norm(q, axis=1), 1e-30)[:, None]
    w, x, y, z = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=1,
    )


@dataclass
class MetaElements:
    """A metaball object's elements in its own (object) space, as Blender polygonises them.

    co: (N, 3) centres. radius: (N,) > 0. stiffness: (N,) > 0 (clamped to MAX_STIFFNESS).
    negative: (N,) bool, the element subtracts. types: (N,) codes into ELEMENT_TYPES.
    size: (N, 3) the elements' size_x/y/z. rotation: (N, 3, 3) element space -> object space (the
    element's rotation; for an element of another object of the metaball's family, that object's
    transform too, which may scale it).
    threshold: the object's threshold: the surface is where the summed field equals it.
    """

    co: np.ndarray
    radius: np.ndarray
    stiffness: np.ndarray
    negative: np.ndarray
    types: np.ndarray
    size: np.ndarray
    rotation: np.ndarray
    threshold: float

    @classmethod
    def balls(cls, co, radius, stiffness=2.0, negative=False, threshold=0.6) -> MetaElements:
        """Ball elements, unrotated (the default element)."""
        co = np.asarray(co, np.float64).reshape(-1, 3)
        n = len(co)
        return cls(
            co,
            np.broadcast_to(np.asarray(radius, np.float64), (n,)).copy(),
            np.broadcast_to(np.asarray(stiffness, np.float64), (n,)).copy(),
            np.broadcast_to(np.asarray(negative, bool), (n,)).copy(),
            np.zeros(n, np.int64),
            np.ones((n, 3)),
            np.tile(np.eye(3), (n, 1, 1)),
            float(threshold),
        )

    def __post_init__(self):
        self.stiffness = np.minimum(np.asarray(self.stiffness, np.float64), MAX_STIFFNESS)

    def __len__(self) -> int:
        return len(self.radius)

    def signed_stiffness(self) -> np.ndarray:
        return np.where(self.negative, -self.stiffness, self.stiffness)

    def shape_terms(self) -> tuple[np.ndarray, np.ndarray]:
        """(expand, stretch), each (N, 3), in element space: the field of a point v is that of a
        ball at ``max(|v| - expand, 0) / stretch`` (per axis). Capsule, plane and cube are balls
        swept along x, xy and xyz by size_x/y/z; an ellipsoid is a ball scaled by them."""
        t = self.types
        expand = np.zeros((len(t), 3))
        stretch = np.ones((len(t), 3))
        swept = {1: (True, False, False), 2: (True, True, False), 4: (True, True, True)}
        for code, axes in swept.items():
            sel = t == code
            expand[sel] = self.size[sel] * np.array(axes)
        ell = t == 3
        stretch[ell] = self.size[ell]
        return expand, np.maximum(stretch, 1e-30)

    def half_extents(self) -> np.ndarray:
        """(N, 3) half size of each element's field box in element space (Blender's box)."""
        expand, stretch = self.shape_terms()
        return self.radius[:, None] * stretch + expand

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi), each (N, 3): object-space box of each element's field (rotation included)."""
        half = np.einsum("nij,nj->ni", np.abs(self.rotation), self.half_extents())
        return self.co - half, self.co + half

    def lone_surface(self) -> np.ndarray:
        """(N,) distance from the centre, in radii, where a lone element's field reaches the
        threshold: (1 - d^2)^3 stiffness = threshold (0 where it never does)."""
        ratio = np.clip(self.threshold / np.maximum(self.stiffness, 1e-30), 0.0, 1.0)
        return np.sqrt(1.0 - np.cbrt(ratio))

    def subset(self, sel) -> MetaElements:
        return MetaElements(
            self.co[sel], self.radius[sel], self.stiffness[sel], self.negative[sel],
            self.types[sel], self.size[sel], self.rotation[sel], self.threshold,
        )


def _ball_field(pc, cc, inv_r2, sign) -> np.ndarray:
    """Field of unrotated ball elements at points ``pc``: one matrix product per chunk."""
    acc = np.zeros(len(pc))
    p2 = (pc**2).sum(1)[:, None]
    c2 = (cc**2).sum(1)
    step = max(1, FIELD_CHUNK // max(len(pc), 1))
    for e0 in range(0, len(cc), step):
        sl = slice(e0, e0 + step)
        d2 = p2 + c2[None, sl] - 2.0 * pc @ cc[sl].T
        t = np.clip(1.0 - d2 * inv_r2[None, sl], 0.0, None)
        acc += (t * t * t) @ sign[sl]
    return acc


def _shaped_field(pc, cc, inv_r2, sign, inv_map, expand, stretch) -> np.ndarray:
    """Field of rotated / swept / stretched elements at points ``pc`` (Blender's densfunc);
    ``inv_map``: (K, 3, 3) object space -> element space."""
    acc = np.zeros(len(pc))
    step = max(1, FIELD_CHUNK // max(len(pc), 1))
    for e0 in range(0, len(cc), step):
        sl = slice(e0, e0 + step)
        d = pc[:, None, :] - cc[None, sl, :]
        v = np.einsum("mkj,kij->mki", d, inv_map[sl])  # into element space
        v = np.maximum(np.abs(v) - expand[None, sl], 0.0) / stretch[None, sl]
        t = np.clip(1.0 - (v**2).sum(-1) * inv_r2[None, sl], 0.0, None)
        acc += (t * t * t) @ sign[sl]
    return acc


def metaball_field(points, el: MetaElements, cells: list[np.ndarray] | None = None) -> np.ndarray:
    """Blender's metaball field at object-space ``points`` (M, 3): the sum over elements of
    +-stiffness * (1 - d^2 / R^2)^3 where d is measured in the element's own shape (ball,
    ellipsoid, capsule, plane, cube), 0 beyond R. The surface is where it equals the threshold.

    Points are grouped into cells of a spatial hash; each cell only sees the elements whose box
    reaches it, in chunks of at most FIELD_CHUNK pairs: the time is about (points x elements near
    them) and the memory is bounded whatever the element count. ``cells`` (lists of point
    indices, each a compact group) replaces the hash where the caller knows the points' layout
    (:func:`fill_metaball`'s lattice blocks).
    """
    points = np.asarray(points, np.float64)
    f = np.zeros(len(points))
    if not len(points) or not len(el):
        return f
    sign = el.signed_stiffness()
    inv_r2 = 1.0 / np.maximum(el.radius, 1e-30) ** 2
    expand, stretch = el.shape_terms()
    gram = np.einsum("nji,njk->nik", el.rotation, el.rotation)
    rigid = np.all(np.abs(gram - np.eye(3)) < 1e-9, axis=(1, 2))
    plain = (el.types == 0) & rigid  # a ball under a rotation: nothing to apply
    inv_map = np.linalg.inv(el.rotation)
    elo, ehi = el.bounds()
    if cells is None:
        cells = _hash_cells(points, _typical_extent(el))
    for grp in cells:
        p = points[grp]
        glo, ghi = p.min(0), p.max(0)
        near = np.all((ehi >= glo) & (elo <= ghi), axis=1)
        if not near.any():
            continue
        mid = (glo + ghi) / 2
        pc = p - mid
        b = np.flatnonzero(near & plain)
        s = np.flatnonzero(near & ~plain)
        acc = _ball_field(pc, el.co[b] - mid, inv_r2[b], sign[b]) if len(b) else 0.0
        if len(s):
            acc = acc + _shaped_field(
                pc, el.co[s] - mid, inv_r2[s], sign[s], inv_map[s], expand[s],
                stretch[s],
            )
        f[grp] = acc
    return f


def _typical_extent(el: MetaElements) -> float:
    """The elements' median half extent: a field cell is not made much smaller."""
    return float(np.median(el.half_extents().max(1)))


def _lattice_blocks(shape: tuple[int, int, int], side: int) -> list[np.ndarray]:
    """Flat (C-order) indices of a lattice of ``shape``, in blocks of ``side`` points a side."""
    nx, ny, nz = shape
    out = []
    for x0 in range(0, nx, side):
        ix = np.arange(x0, min(x0 + side, nx))[:, None, None] * (ny * nz)
        for y0 in range(0, ny, side):
            ixy = ix + np.arange(y0, min(y0 + side, ny))[None, :, None] * nz
            for z0 in range(0, nz, side):
                out.append((ixy + np.arange(z0, min(z0 + side, nz))[None, None, :]).ravel())
    return out


def _hash_cells(points: np.ndarray, typical: float) -> list[np.ndarray]:
    """Point indices grouped into cells of ~4096 points, not much smaller than ``typical``."""
    plo, phi = points.min(0), points.max(0)
    span = np.maximum(phi - plo, 1e-12)
    h = max(float(np.prod(span) * 4096 / len(points)) ** (1 / 3), typical, 1e-9)
    cell = np.floor((points - plo) / h).astype(np.int64)
    dims = cell.max(0) + 1
    flat = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
    order = np.argsort(flat, kind="stable")
    return np.split(order, np.flatnonzero(np.diff(flat[order])) + 1)


def positive_bounds(el: MetaElements) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) object-space box of the positive elements' fields (where a surface can be)."""
    pos = ~el.negative
    lo, hi = el.bounds()
    return lo[pos].min(0), hi[pos].max(0)


def metaball_volume(el: MetaElements) -> float:
    """Object-space volume where the field reaches the threshold, counted on a lattice of about
    VOLUME_SAMPLES points over the positive elements' boxes: overlapping elements count once, and
    their summed fields (which reach beyond each element's own surface) are included."""
    pos = ~el.negative
    if not pos.any():
        return 0.0
    lo, hi = positive_bounds(el)
    span = np.maximum(hi - lo, 1e-12)
    h = float(np.prod(span) / VOLUME_SAMPLES) ** (1.0 / 3.0)
    n = np.maximum(np.ceil(span / h).astype(np.int64), 2)
    step = span / n
    axes = [lo[i] + (np.arange(n[i]) + 0.5) * step[i] for i in range(3)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    inside = int((metaball_field(pts, el) >= el.threshold).sum())
    if inside == 0:  # thinner than the lattice: the lone elements' own volumes
        return float(np.sum(4.0 / 3.0 * math.pi * element_radius(el.subset(pos)) ** 3))
    return inside * float(np.prod(step))


def element_radius(el: MetaElements) -> np.ndarray:
    """(N,) radius of a sphere of about the volume of each lone element's surface (object
    space): one metaball per element (Elements mode)."""
    expand, stretch = el.shape_terms()
    half = (el.radius * el.lone_surface())[:, None] * stretch + expand
    return np.cbrt(np.prod(half, axis=1))


def drop_isolated(inside: np.ndarray) -> np.ndarray:
    """``inside`` (3D bool) without cells that have no inside neighbour (26-connected)."""
    p = np.pad(inside, 1)
    nb = np.zeros(inside.shape, np.int16)
    nx, ny, nz = inside.shape
    for dx in (0, 1, 2):
        for dy in (0, 1, 2):
            for dz in (0, 1, 2):
                if (dx, dy, dz) != (1, 1, 1):
                    nb += p[dx : dx + nx, dy : dy + ny, dz : dz + nz]
    kept = inside & (nb > 0)
    return kept if kept.any() else inside


def metaball_occupancy(el: MetaElements, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """(inside (nx, ny, nz) bool, index of inside[0, 0, 0]) on the lattice of points
    (index + 1/2) x ``spacing`` (anchored at the origin) over the positive elements' box: where
    the field reaches the threshold, without lone points (all False if it never does)."""
    lo, hi = positive_bounds(el)
    i0, i1 = np.floor(lo / spacing).astype(np.int64), np.ceil(hi / spacing).astype(np.int64)
    axes = [(np.arange(a, b) + 0.5) * spacing for a, b in zip(i0, i1, strict=True)]
    shape = tuple(len(a) for a in axes)
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    # the lattice's own blocks as field cells (16 points a side, no smaller than the elements):
    # the same cells a spatial hash would find, without hashing 10^5 points
    side = max(16, math.ceil(_typical_extent(el) / spacing))
    cells = _lattice_blocks(shape, side)
    inside = (metaball_field(pts, el, cells) >= el.threshold).reshape(shape)
    if inside.any():
        inside = drop_isolated(inside)  # a lone lattice point shows as a speck
    return inside, i0


def fill_metaball(el: MetaElements, spacing: float) -> np.ndarray:
    """(M, 3) object-space lattice points (``spacing`` apart, anchored at the origin) where the
    field reaches the threshold, without lone points; empty if it never does."""
    inside, i0 = metaball_occupancy(el, spacing)
    return (np.argwhere(inside) + i0 + 0.5) * spacing


def fill_metaball_adaptive(el: MetaElements, spacing: float, cap: float, floor: float = 0.0):
    """Two-level fill of a metaball object's field (:func:`occupancy_blocks`) whose finest
    spacing is the finest rung at or below ``spacing`` (steps of 2^(1/3), at most 2x finer,
    not below ``floor``) that keeps the count within ``cap``. Returns (object-space centres
    (M, 3), value (M,) the filled share of each block, radius (M,) block side), empty if the
    field never reaches the threshold."""

    return finer_fill(lambda sp: metaball_blocks(el, sp), spacing, cap, floor)


def metaball_blocks(el: MetaElements, spacing: float):
    """The two-level occupancy fill of a metaball object's field at ``spacing`` (object space):
    (count, (centres (M, 3), share (M,), side (M,))), as :func:`finer_fill` takes it."""
    inside, i0 = metaball_occupancy(el, spacing)
    c, v, s = occupancy_blocks(inside, i0)
    return len(v), ((c + 0.5) * spacing, v, s * spacing)


def metaball_coarse_key(points: np.ndarray, spacing: float) -> np.ndarray:
    """The coarse block (2 x 2 x 2 cells) of :func:`metaball_blocks`' lattice at ``spacing``
    holding each point (its points sit at (k + 1/2) x spacing), as :func:`skin_fill` takes it."""
    return np.floor(np.asarray(points) / (2.0 * spacing)).astype(np.int64)


def fill_metaball_surface(el: MetaElements, spacing: float, cap: float, floor: float,
                          skin: bool, extinction: float, radius_scale: float = 1.0,
                          scale: float = 1.0):
    """A metaball object's fill as a hard surface (its density is a step at the threshold, as a
    mesh's): with ``skin`` (a cloud seen by a camera) a skin no budget sets
    (:func:`budget.surface_skin`) and the rest of the budget inside (:func:`skin_fill`), else
    the budget's fill (:func:`finer_fill`); then kept inside the surface
    (:func:`fit_metaball_to_surface`, each moved metaball keeping its mass). ``spacing``,
    ``floor``: object units; ``extinction``: per world unit; ``scale``: the object's mean
    scale. Returns (centres, share, side, n_skin): n_skin the skin's count where the budget is
    under it (the fill is then the budget's own), else 0."""
    blocks = built_once(lambda sp: metaball_blocks(el, sp))
    res, n_under = None, 0
    if skin:
        side, n_skin = budget.surface_skin(blocks, metaball_volume(el), floor)
        res = skin_fill(blocks, metaball_coarse_key, side, spacing, cap, floor)
        n_under = n_skin if res is None else 0
    if res is None:
        res = finer_fill(blocks, spacing, cap, floor)
    c, v, s = res
    if not len(v):
        return c, v, s, n_under
    sigma = s * radius_scale / 2.0
    world = s * scale * radius_scale
    tau = budget.cell_peak_density(extinction * v, world, radius_scale) * world / 2.0 \
        * math.sqrt(2.0 * math.pi)
    c, f = fit_metaball_to_surface(el, c, sigma, tau)
    return c, v / f**3, s * f, n_under


def built_once(blocks):
    """``blocks(spacing)`` that builds each spacing's lattice once (the skin's search and the
    skin fill ask for the same sides; the mesh reader's ray casts too)."""
    built = {}

    def once(spacing):
        if spacing not in built:
            built[spacing] = blocks(spacing)
        return built[spacing]

    return once


def metaball_surface_depth(el: MetaElements, points, limit) -> tuple[np.ndarray, np.ndarray]:
    """(depth (M,), outward (M, 3)) of object-space ``points`` inside a metaball object's
    surface: the distance along the field's steepest descent (central differences) to where it
    falls to the threshold, bisected within ``limit`` (M,); depth inf where the surface is
    farther along it, or the field is flat there."""
    p = np.asarray(points, np.float64)
    limit = np.broadcast_to(np.asarray(limit, np.float64), (len(p),))
    eps = 1e-4 * max(float(np.max(limit, initial=0.0)), 1e-12)
    grad = np.stack([metaball_field(p + e, el) - metaball_field(p - e, el)
                     for e in np.eye(3) * eps], 1)
    norm = np.linalg.norm(grad, axis=1)
    out = -grad / np.maximum(norm, 1e-300)[:, None]
    depth = np.full(len(p), np.inf)
    ok = (norm > 0) & (metaball_field(p + out * limit[:, None], el) < el.threshold)
    lo, hi = np.zeros(ok.sum()), limit[ok].copy()
    q, n = p[ok], out[ok]
    for _ in range(30):  # the field falls along n through the surface: bisect the crossing
        mid = (lo + hi) / 2.0
        inside = metaball_field(q + n * mid[:, None], el) >= el.threshold
        lo, hi = np.where(inside, mid, lo), np.where(inside, hi, mid)
    depth[ok] = (lo + hi) / 2.0
    return depth, out


def fit_metaball_to_surface(el: MetaElements, centres, sigma, peak_tau):
    """:func:`fit_to_surface` for a metaball object's fill (object space): each metaball whose
    visible reach passes the field's surface is made smaller and, where that is not enough,
    moved inward along the field's descent (:func:`metaball_surface_depth`). Returns (centres,
    radius factor f): its share grows by 1 / f^3 to keep its mass."""
    centres = np.asarray(centres, np.float64)
    depth, out = metaball_surface_depth(el, centres, visible_reach(sigma, peak_tau))
    hit = np.isfinite(depth)
    f = np.ones(len(centres))
    if hit.any():
        new, f[hit] = fit_to_surface(depth[hit], np.asarray(sigma)[hit], np.asarray(peak_tau)[hit])
        centres = centres.copy()
        centres[hit] += out[hit] * (depth[hit] - new)[:, None]
    return centres, f


def finer_fill(blocks, spacing: float, cap: float, floor: float):
    """``blocks`` at the finest of ``spacing`` x 2^(-j/3), j = 0..3, within ``cap`` (via
    :func:`cloudmatrix.budget.finest_rung`; coarser than ``spacing`` only if it is over)."""
    step = 2.0 ** (1.0 / 3.0)
    _sp, res = budget.finest_rung(blocks, spacing, cap, step, max(floor, spacing / 2.0))
    return res


def skin_fill(blocks, coarse_key, skin: float, spacing: float, cap: float, floor: float = 0.0):
    """A hard surface's fill whose skin does not depend on the budget: the finest cells of
    ``blocks(skin)`` (a two-level occupancy fill, as :func:`finer_fill` takes it) at the surface,
    and inside each of its coarse blocks the elements of ``blocks(side)`` whose centres fall in
    it, their shares scaled to keep that block's mass (exact: each coarse block's mass is kept,
    the skin's cells are the skin fill's own). ``side`` is the finest rung of skin x
    2^(-j/3) (j >= 1, searched from the rung nearest ``spacing``, not below ``floor``) that
    keeps the count within ``cap``: the budget is spent inside, where it does not change the
    look. Where no
    finer inside fits, the skin fill alone (its coarse blocks inside); where even the skin fill
    is over ``cap``, None (the caller fills as the budget allows). ``coarse_key(points, skin)``:
    integer (M, 3) index of the skin lattice's coarse block holding each point. Returns
    (centres, share, side) as ``blocks`` does."""
    n_skin, outer = blocks(skin)
    if n_skin > cap:
        return None
    step = budget.SKIN_STEP  # the inside's sides on the skin's own ladder

    def count_of(side):
        if side >= skin * (1.0 - 1e-9):
            return n_skin, outer
        res = _skin_over(outer, blocks(side)[1], coarse_key, skin)
        return len(res[1]), res

    j0 = max(1, round(math.log(skin / max(spacing, 1e-30), step)))
    j_max = j0 + 6  # at most 4 x finer than the first guess, never finer than Auto's Min Radius
    if floor > 0.0:
        j_max = min(j_max, math.floor(math.log(skin / floor, step) + 1e-9))
    if j_max < 1:
        return outer
    n_cells = int(np.sum(outer[2] < 1.5 * outer[2].min()))

    def jump(n):  # the count inside ~ side^-3: one rung a factor 2
        return math.floor(math.log2(max(cap - n_cells, 1) / max(n - n_cells, 1)) + 1e-9)

    j0 = min(j0, j_max)  # coarser than the skin, count_of gives the skin fill alone
    return budget.finest_rung(count_of, skin / step**j0, cap, step, skin / step**j_max,
                              jump=jump)[1]


def _skin_over(outer, inner, coarse_key, skin: float):
    """:func:`skin_fill`'s merge: ``outer``'s finest cells, ``inner``'s elements inside
    ``outer``'s coarse blocks carrying those blocks' masses, and the coarse blocks holding no
    inner element as they are."""
    c, v, s = outer
    ci, vi, si = inner
    coarse = s > 1.5 * s.min()
    n_coarse = int(coarse.sum())
    keys = np.concatenate([coarse_key(c[coarse], skin), coarse_key(ci, skin)])
    _u, idx = np.unique(keys, axis=0, return_inverse=True)
    idx = idx.ravel()
    kb, ki = idx[:n_coarse], idx[n_coarse:]
    want = np.bincount(kb, v[coarse] * s[coarse] ** 3, len(_u))
    inside = (np.bincount(kb, minlength=len(_u)) > 0)[ki]
    have = np.bincount(ki[inside], vi[inside] * si[inside] ** 3, len(_u))
    scale = np.where(have > 0, want / np.maximum(have, 1e-300), 0.0)
    alone = coarse.copy()
    alone[coarse] = have[kb] <= 0  # a coarse block no inner element falls in stays itself
    keep = ~coarse | alone
    return (np.concatenate([c[keep], ci[inside]]),
            np.concatenate([v[keep], vi[inside] * scale[ki[inside]]]),
            np.concatenate([s[keep], si[inside]]))


def occupancy_blocks(inside: np.ndarray, index0, levels: int = ADAPTIVE_LEVELS):
    """:func:`adaptive_blocks` of a lattice's inside/outside mask (``index0``: the lattice
    index of inside[0, 0, 0]) with the lattice cell as the finest block: a coarse block where
    its cells and its neighbours are all inside, the cells themselves at the surface. Returns (centres
    in lattice index units (M, 3), filled share (M,), side (M,) cells)."""
    if not inside.any():
        return np.zeros((0, 3)), np.zeros(0), np.zeros(0)
    return adaptive_blocks(inside.astype(np.float64), np.asarray(index0, float), 1.0, levels,
                           OCCUPANCY_BAND, light=0.0)


# --------------------------------------------------------------------------- volumes


def trilinear(a: np.ndarray, u: np.ndarray, ap: np.ndarray | None = None) -> np.ndarray:
    """Trilinear interpolation of ``a`` (values at integer nodes) at points ``u`` (M, 3), 0 outside.
    ``ap``: ``a`` already padded by one (to reuse; ``a`` is then not read)."""
    ap = np.pad(a, 1) if ap is None else ap
    u = u + 1.0
    i0 = np.floor(u).astype(np.int64)
    t = u - i0
    lim = np.array(ap.shape) - 1
    out = np.zeros(len(u))
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                idx = np.minimum(np.maximum(i0 + (dx, dy, dz), 0), lim)
                w = (
                    (t[:, 0] if dx else 1 - t[:, 0])
                    * (t[:, 1] if dy else 1 - t[:, 1])
                    * (t[:, 2] if dz else 1 - t[:, 2])
                )
                out += w * ap[idx[:, 0], idx[:, 1], idx[:, 2]]
    return out


def box_mean(arr: np.ndarray, centres: np.ndarray, k: float) -> np.ndarray:
    """Exact mean of voxel density (piecewise constant, voxel i spans [i - 1/2, i + 1/2]) over
    cubes of side ``k`` voxels centred at ``centres`` (array index units); 0 outside the array."""
    return _BoxSums(arr).mean(centres, k)


def volume_lattice(arr, origin, alo, ahi, k: float, thr: float):
    """Lattice points at whole multiples of ``k`` in the grid's own index space (anchored to the
    volume, so the lattice does not move when the density's bounding box changes from frame to
    frame) between ``alo`` and ``ahi``: (index into arr, absolute index, density above thr)."""
    axes = [
        np.arange(math.ceil(a / k), math.floor(b / k) + 1) * k
        for a, b in zip(alo, ahi, strict=True)
    ]
    if any(len(a) == 0 for a in axes):
        axes = [np.array([(a + b) / 2.0]) for a, b in zip(alo, ahi, strict=True)]
    ijk = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    rel = ijk - origin
    # point samples: the count follows the volume (volume / spacing^3)
    return rel, ijk, trilinear(arr, rel) > thr


def fill_volume(arr, origin, k: float, cap: float, thr: float, step: float):
    """Metaball sites of a density grid ``arr`` (origin: absolute index of arr[0, 0, 0]) on a
    lattice ``k`` voxels apart, coarsened by ``step`` until at most ``cap`` sites remain.

    Returns (absolute index (M, 3), mean density of the k-cube around each (M,), final k); at
    least the densest voxel where the lattice misses a thin wisp.
    """
    nz = np.argwhere(arr > thr)
    alo, ahi = nz.min(0) + origin - 1, nz.max(0) + origin + 1
    for _ in range(64):  # the ladder's estimate is a volume ratio: check the actual count
        rel, ijk, sel = volume_lattice(arr, origin, alo, ahi, k, thr)
        if sel.sum() <= cap:
            break
        k *= step
    if not sel.any():  # a wisp thinner than the lattice: take its densest voxel
        rel = np.array([np.unravel_index(np.argmax(arr), arr.shape)], float)
        ijk = rel + origin
        sel = np.array([True])
    rel, ijk = rel[sel], ijk[sel]
    w = box_mean(arr, rel, k) if k >= 1.0 else trilinear(arr, rel)
    keep = w > 0
    return ijk[keep], w[keep], k


# --------------------------------------------------------------------------- meshes


def signed_volume(verts, tris) -> float:
    """Enclosed volume of a closed triangle mesh (absolute value)."""
    a, b, c = verts[tris[:, 0]], verts[tris[:, 1]], verts[tris[:, 2]]
    return abs(float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum()) / 6.0)


def anchored_axis(lo: float, hi: float, s: float) -> np.ndarray:
    """Lattice coordinates (k + 1/2) s inside [lo, hi], k integer: anchored at the object's
    origin, so a deforming mesh keeps the points of its unchanged parts; the middle if none."""
    k = np.arange(np.ceil(lo / s - 0.5), np.floor(hi / s - 0.5) + 1)
    return (k + 0.5) * s if len(k) else np.array([(lo + hi) / 2])


def mesh_index0(local: np.ndarray, step: np.ndarray) -> np.ndarray:
    """Lattice index of the first point of :func:`mesh_lattice`'s axes ((k + 1/2) step)."""
    lo = local.min(0)
    return np.ceil(lo / step - 0.5)


def mesh_lattice_jitter(step) -> np.ndarray:
    """The tiny offset of :func:`mesh_lattice`'s points from (k + 1/2) x ``step``."""
    return np.asarray(step, np.float64) * 1e-3 * np.array([0.7071, 0.5773, 0.0])


def mesh_lattice(local: np.ndarray, step: np.ndarray):
    """Ray columns and heights of the fill lattice of a mesh with object-space vertices
    ``local``: (cols (C, 2) x, y; zs (Z,)), ``step`` (3,) apart. A tiny irrational offset keeps
    columns off the edges and vertices of axis-aligned meshes."""
    lo, hi = local.min(0), local.max(0)
    jitter = mesh_lattice_jitter(step)
    xs, ys, zs = (anchored_axis(lo[i], hi[i], step[i]) + jitter[i] for i in range(3))
    cols = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)
    return cols, zs


#: optical depth of a pixel seen as covered (alpha 0.05: source_vs_cycles' coverage)
VISIBLE_TAU = -math.log(0.95)
#: a hard surface's metaballs overlap along a ray grazing the surface: their summed tail is
#: about this many times one metaball's (measured: 2 puts a sphere's silhouette within 3 % of
#: the surface at 900 and 5 000 metaballs; docs/algorithm.md, *Hard surfaces*)
SURFACE_OVERLAP = 2.0
#: a metaball near a hard surface is made at most this much smaller (radius factor): smaller
#: ones, sigma < 0.35 x the spacing, would show the lattice as lumps
SURFACE_SHRINK = 0.7


def visible_reach(sigma, peak_tau, overlap: float = SURFACE_OVERLAP) -> np.ndarray:
    """Distance from a Gaussian metaball's centre (``sigma``, column optical depth ``peak_tau``
    through its centre) where ``overlap`` times its column depth falls to VISIBLE_TAU."""
    ratio = np.maximum(overlap * np.asarray(peak_tau, np.float64) / VISIBLE_TAU, 1.0)
    return np.asarray(sigma, np.float64) * np.sqrt(2.0 * np.log(ratio))


def fit_to_surface(depth, sigma, peak_tau, shrink: float = SURFACE_SHRINK,
                   overlap: float = SURFACE_OVERLAP) -> tuple[np.ndarray, np.ndarray]:
    """Keep Gaussian metaballs of a hard surface (a mesh: the density is a step) from showing
    beyond it, so its silhouette sits on the surface whatever the spacing.

    ``depth`` (M,): distance of each centre inside the surface; ``sigma``, ``peak_tau``: its
    Gaussian and column optical depth (its mass is kept: peak_tau x sigma^2 is constant). A
    metaball whose visible reach (:func:`visible_reach`) passes the surface is made smaller, by
    the largest factor f in [``shrink``, 1] that keeps it inside, and where even f = shrink does
    not, moved inward until it does. Returns (new depth, f); metaballs deeper than their reach
    keep both. Continuous in ``depth``: a deforming mesh changes its fill smoothly, no state."""
    depth = np.asarray(depth, np.float64)
    sigma = np.asarray(sigma, np.float64)
    peak_tau = np.asarray(peak_tau, np.float64)

    def reach(f):
        return visible_reach(f * sigma, peak_tau / f**2, overlap)

    lo, hi = np.full(len(depth), shrink), np.ones(len(depth))
    for _ in range(24):  # reach(f) grows with f: bisect for the largest f inside
        mid = (lo + hi) / 2.0
        inside = reach(mid) <= depth
        lo, hi = np.where(inside, mid, lo), np.where(inside, hi, mid)
    f = np.where(reach(1.0) <= depth, 1.0, lo)
    return np.maximum(depth, reach(f)), f


# --------------------------------------------------------------------------- multi-level fills

class _BoxSums:
    """Exact means of a piecewise-constant voxel array (voxel i spans [i - 1/2, i + 1/2]) over
    axis-aligned cubes, from one integral image (0 outside the array; one float64 array of the
    grid's size plus a border is kept)."""

    #: how far beyond a voxel's centre its value reaches (voxel units)
    REACH = 0.5

    def __init__(self, arr: np.ndarray):
        self.shape = np.array(arr.shape)
        # the integral image with a zero border of one (what trilinear pads it with)
        self.padded = np.zeros(tuple(self.shape + 3))
        self.padded[2:-1, 2:-1, 2:-1] = arr.astype(np.float64).cumsum(0).cumsum(1).cumsum(2)

    def mean(self, centres: np.ndarray, side) -> np.ndarray:
        """Mean over cubes of ``side`` (scalar or (M,)) voxels centred at ``centres`` (M, 3)."""
        half = np.asarray(side, np.float64).reshape(-1, 1) / 2.0
        lo = np.clip(centres + 0.5 - half, 0, self.shape)
        hi = np.clip(centres + 0.5 + half, 0, self.shape)
        total = np.zeros(len(centres))
        loop = kernels.compiled(_box_totals_loop) if kernels.active() == "numba" else None
        if loop is not None:  # the same sums in the same order, without the temporaries
            loop(self.padded, np.ascontiguousarray(lo, np.float64),
                 np.ascontiguousarray(hi, np.float64), total)
        else:
            for bits in range(8):  # the integral image is trilinear inside a voxel: exact
                corner = np.where([(bits >> a) & 1 for a in range(3)], hi, lo)
                total += (-1) ** (3 - bin(bits).count("1")) * trilinear(None, corner, self.padded)
        return total / np.asarray(side, np.float64) ** 3


def _box_totals_loop(padded, lo, hi, out):
    """:meth:`_BoxSums.mean`'s inclusion-exclusion over the cube corners (``lo`` / ``hi`` (M, 3))
    of the padded integral image, point by point: the same operations in the same order as the
    NumPy path (:func:`trilinear`), so the results are identical."""
    lim0, lim1, lim2 = padded.shape[0] - 1, padded.shape[1] - 1, padded.shape[2] - 1
    for m in range(lo.shape[0]):
        total = 0.0
        for bits in range(8):
            ux = (hi[m, 0] if bits & 1 else lo[m, 0]) + 1.0
            uy = (hi[m, 1] if bits & 2 else lo[m, 1]) + 1.0
            uz = (hi[m, 2] if bits & 4 else lo[m, 2]) + 1.0
            ix, iy, iz = np.floor(ux), np.floor(uy), np.floor(uz)
            tx, ty, tz = ux - ix, uy - iy, uz - iz
            value = 0.0
            for dx in range(2):
                x = min(max(int(ix) + dx, 0), lim0)
                wx = tx if dx else 1 - tx
                for dy in range(2):
                    y = min(max(int(iy) + dy, 0), lim1)
                    wy = ty if dy else 1 - ty
                    for dz in range(2):
                        z = min(max(int(iz) + dz, 0), lim2)
                        wz = tz if dz else 1 - tz
                        value += wx * wy * wz * padded[x, y, z]
            ones = (bits & 1) + ((bits >> 1) & 1) + ((bits >> 2) & 1)
            total += (1.0 if (3 - ones) % 2 == 0 else -1.0) * value
        out[m] = total


def box_means_warm_up() -> None:
    """Compile (or load from numba's cache) the box-mean loop on a tiny array."""
    _BoxSums(np.ones((2, 2, 2))).mean(np.zeros((1, 3)), 1.0)
    _TentSums(np.ones((2, 2, 2))).mean(np.zeros((1, 3)), 1.0)


class _TentSums(_BoxSums):
    """Exact means of the trilinear interpolation of a voxel array (value i at index i; Cycles
    renders a VDB as this field, measured: the field reaches the next voxel's centre, one
    voxel beyond the last voxel) over axis-aligned cubes. The integral of a piecewise-linear
    function is the quadratic B-spline of its running sums (weights (1 - t)^2 / 2,
    1/2 + t - t^2, t^2 / 2 at the sums up to voxels n - 1, n, n + 1, x = n + t), so each cube
    corner is 27 taps of one integral image. _BoxSums's means treat voxels as boxes, which
    ends the field half a voxel short: a fill of fine blocks then converged to a silhouette
    3.4 % smaller than Cycles' on the plume fog."""

    REACH = 1.0

    def __init__(self, arr: np.ndarray):
        self.shape = np.array(arr.shape)
        running = np.asarray(arr, np.float64).cumsum(0).cumsum(1).cumsum(2)
        # two zero sums before index 0 (taps n - 1 at x >= -1), the totals repeated after
        self.padded = np.pad(np.pad(running, [(2, 0)] * 3), [(0, 2)] * 3, mode="edge")

    def mean(self, centres: np.ndarray, side) -> np.ndarray:
        half = np.asarray(side, np.float64).reshape(-1, 1) / 2.0
        lo = np.clip(centres - half, -1.0, self.shape.astype(np.float64))  # the field's reach
        hi = np.clip(centres + half, -1.0, self.shape.astype(np.float64))
        total = np.zeros(len(centres))
        loop = kernels.compiled(_tent_totals_loop) if kernels.active() == "numba" else None
        if loop is not None:
            loop(self.padded, np.ascontiguousarray(lo, np.float64),
                 np.ascontiguousarray(hi, np.float64), total)
        else:
            for bits in range(8):
                corner = np.where([(bits >> a) & 1 for a in range(3)], hi, lo)
                total += (-1) ** (3 - bin(bits).count("1")) * self._running(corner)
        return total / np.asarray(side, np.float64) ** 3

    def _running(self, x: np.ndarray) -> np.ndarray:
        """The integral of the trilinear field over (-inf, x] per axis, at points ``x`` (M, 3)."""
        n = np.floor(x)
        t = x - n
        base = n.astype(np.int64) + 1  # tap n - 1 in the padded array
        w = np.stack([(1.0 - t) ** 2 / 2.0, 0.5 + t - t * t, t * t / 2.0])  # (3, M, 3)
        out = np.zeros(len(x))
        for dx in range(3):
            for dy in range(3):
                for dz in range(3):
                    out += (w[dx, :, 0] * w[dy, :, 1] * w[dz, :, 2]
                            * self.padded[base[:, 0] + dx, base[:, 1] + dy, base[:, 2] + dz])
        return out


def _tent_totals_loop(padded, lo, hi, out):
    """:meth:`_TentSums.mean`'s totals point by point (the NumPy path's sums, compiled)."""
    for m in range(lo.shape[0]):
        total = 0.0
        for bits in range(8):
            x = hi[m, 0] if bits & 1 else lo[m, 0]
            y = hi[m, 1] if bits & 2 else lo[m, 1]
            z = hi[m, 2] if bits & 4 else lo[m, 2]
            nx, ny, nz = np.floor(x), np.floor(y), np.floor(z)
            tx, ty, tz = x - nx, y - ny, z - nz
            bx, by, bz = int(nx) + 1, int(ny) + 1, int(nz) + 1
            value = 0.0
            for dx in range(3):
                wx = (1.0 - tx) ** 2 / 2.0 if dx == 0 else (
                    0.5 + tx - tx * tx if dx == 1 else tx * tx / 2.0)
                for dy in range(3):
                    wy = (1.0 - ty) ** 2 / 2.0 if dy == 0 else (
                        0.5 + ty - ty * ty if dy == 1 else ty * ty / 2.0)
                    wxy = wx * wy
                    for dz in range(3):
                        wz = (1.0 - tz) ** 2 / 2.0 if dz == 0 else (
                            0.5 + tz - tz * tz if dz == 1 else tz * tz / 2.0)
                        value += wxy * wz * padded[bx + dx, by + dy, bz + dz]
            ones = (bits & 1) + ((bits >> 1) & 1) + ((bits >> 2) & 1)
            total += (1.0 if (3 - ones) % 2 == 0 else -1.0) * value
        out[m] = total


def _block_centroids(a: np.ndarray, centres: np.ndarray, side: np.ndarray,
                    sums: _BoxSums) -> np.ndarray:
    """Centre of mass of ``a`` inside each cube (``centres`` (M, 3) in a's index space, ``side``
    (M,) voxels): a block at the edge of the field is drawn where its mass is, not half a block
    out in empty space. The moments' integral images are made one at a time (memory)."""
    total = np.maximum(sums.mean(centres, side), 1e-300)
    out = centres.copy()
    for axis, n in enumerate(a.shape):
        index = np.arange(n, dtype=np.float64).reshape([-1 if b == axis else 1 for b in range(3)])
        out[:, axis] = type(sums)(a * index).mean(centres, side) / total
    return out


def fold_light_children(kid_mean: np.ndarray, light: float) -> np.ndarray:
    """(B, 8) children means with the light ones folded into their siblings, the sum kept: a
    block at the fringe of the field does not spend metaballs on specks of a few percent of its
    mass. A child of r = mean / the heaviest sibling's gives up the share clip((2 light - r) /
    light, 0, 1) of its mass (all of it below ``light``, none above twice that), shared among
    the siblings as they keep theirs: continuous in the field, so it cannot pop."""
    top = kid_mean.max(1, keepdims=True)
    ratio = kid_mean / np.maximum(top, 1e-300)
    give = np.clip((2.0 * light - ratio) / max(light, 1e-12), 0.0, 1.0) if light > 0 else 0.0
    kept = kid_mean * (1.0 - give)
    folded = (kid_mean - kept).sum(1, keepdims=True)
    return kept * (1.0 + folded / np.maximum(kept.sum(1, keepdims=True), 1e-300))


def _refine_score(mean: np.ndarray, kids: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """How much a block needs its children: the contrast (max - min) / max of its eight
    children's means ``kids`` (B, 8) (where the density changes fast across it), or, at the
    boundary, 1 - 2 min / mean of its six face neighbours' means ``faces`` (B, 6) (1 next to
    empty space: its whole Gaussian would blur the silhouette; 0 for neighbours of at least half
    its density). ``mean`` (B,) > 0: the block's own."""
    top = kids.max(1)
    contrast = (top - kids.min(1)) / np.maximum(top, 1e-300)
    edge = 1.0 - 2.0 * faces.min(1) / np.maximum(mean, 1e-300)
    return np.clip(np.maximum(contrast, edge), 0.0, 1.0)


def adaptive_blocks(a: np.ndarray, origin, k: float, levels: int = ADAPTIVE_LEVELS,
                    band: tuple[float, float] = REFINE_BAND, sums: _BoxSums | None = None,
                    centroid: bool = True, light: float = LIGHT_CHILD):
    """Blocks of a multi-level lattice over the field ``a`` (voxel values >= 0, ``origin``: the
    absolute index of a[0, 0, 0]): the finest blocks ``k`` voxels a side, the coarsest
    K = k 2^(levels - 1). The coarse lattice is fixed in the grid's own index space (block edges
    at whole multiples of K, less half a voxel), so it does not move when the field does.

    A block splits into its eight children where :func:`_refine_score` (the field changes fast
    across it, or it borders empty space) is above ``band[1]``; it stays whole below
    ``band[0]``; inside the band both are kept, the children carrying the share t = (contrast - lo) / (hi - lo) of its
    mass. So a field that changes a little changes the weights a little: no block pops between
    whole and split from one frame to the next, and every frame is decided alone.

    Returns (centres (M, 3) absolute index, value (M,), side (M,) voxels): a block's mass is
    value x side^3, and the masses sum to a.sum() exactly (each level's means partition the
    parent's). Blocks of value 0 are left out.
    """
    a = np.asarray(a, np.float64)
    origin = np.asarray(origin, np.float64)
    sums = _BoxSums(a) if sums is None else sums
    c, v, s = _refined_blocks(a, origin, k, levels, band, sums, light)
    if centroid and len(v):
        c = _block_centroids(a, c, s, sums)
    return c + origin, v, s


def _refined_blocks(a, origin, k, levels, band, sums: _BoxSums, light):
    """:func:`adaptive_blocks` before the centres move to the blocks' centres of mass: centres
    in ``a``'s index space (the caller adds ``origin``)."""
    big = k * 2.0 ** (levels - 1)
    nz = np.argwhere(a > 0)
    if not len(nz):
        return np.zeros((0, 3)), np.zeros(0), np.zeros(0)
    lo, hi = nz.min(0) + origin - sums.REACH, nz.max(0) + origin + sums.REACH
    # block M spans [M K - 1/2, (M + 1) K - 1/2]: the first holds the field's first reach (voxel
    # lo's edge for boxes, the voxel before lo's centre for the trilinear field), the last hi's
    axes = [np.arange(math.floor((lo[i] + 0.5) / big), math.floor((hi[i] + 0.5) / big) + 1)
            for i in range(3)]
    cells = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    centre = cells * big - 0.5 + big / 2.0 - origin  # into arr's index space
    floor = 1e-9 * float(a.max())  # box sums of empty space are 0 to rounding, not exactly
    mean = sums.mean(centre, big)
    keep = mean > floor
    centre, mean = centre[keep], mean[keep]
    share = np.ones(len(mean))
    side = big
    out_c, out_v, out_s = [], [], []
    for level in range(levels):
        if level == levels - 1:
            t = np.zeros(len(mean))
        else:
            kids = (centre[:, None, :] + _OCTANTS * (side / 4.0)).reshape(-1, 3)
            kid_mean = sums.mean(kids, side / 2.0).reshape(-1, 8)
            nb = sums.mean((centre[:, None, :] + _FACES * side).reshape(-1, 3), side)
            score = _refine_score(mean, kid_mean, nb.reshape(-1, 6))
            t = np.clip((score - band[0]) / (band[1] - band[0]), 0.0, 1.0)
        whole = t < 1.0
        out_c.append(centre[whole])
        out_v.append((mean * share * (1.0 - t))[whole])
        out_s.append(np.full(int(whole.sum()), side))
        split = t > 0.0
        if level == levels - 1 or not split.any():
            break
        kid_share = np.repeat(share[split] * t[split], 8)
        kid_mean = fold_light_children(kid_mean[split], light)
        centre, mean = kids.reshape(-1, 8, 3)[split].reshape(-1, 3), kid_mean.ravel()
        keep = mean > floor
        centre, mean, share = centre[keep], mean[keep], kid_share[keep]
        side /= 2.0
    c, v, s = np.concatenate(out_c), np.concatenate(out_v), np.concatenate(out_s)
    keep = v > 0
    return c[keep], v[keep], s[keep]


def fill_volume_adaptive(arr, origin, k: float, cap: float, thr: float, step: float,
                         k_floor: float = 1.0, levels: int = ADAPTIVE_LEVELS,
                         depth_per_value: float | None = None):
    """Multi-level fill of a density grid (see :func:`adaptive_blocks`; voxels at or below
    ``thr`` count as empty) with the finest side on the ladder ``k`` x ``step``^j: the finest rung
    not below ``k_floor`` whose block count stays within ``cap``, searched from ``k``.

    The field is the grid's trilinear interpolation (:class:`_TentSums`, as Cycles renders a
    VDB). Blocks stay at their centres (centres of mass pulled the silhouette in at fine sizes
    and still let it out at coarse ones), except the finest blocks at the boundary, which
    :func:`edge_shape` moves a little inward: they keep the silhouette where the field puts it
    at any block size, and every metaball keeps its full width, so the lattice does not show
    (docs/sources.md, *The fill's edge*).

    ``depth_per_value``: the column optical depth through the centre of a metaball of value 1
    and side 1 voxel (:func:`column_depth_per_value`); with it the boundary blocks move in by
    their own optical depth (:func:`edge_shift`), without it by EDGE_SHIFT.

    Returns (absolute index (M, 3), value (M,), side (M,) voxels, finest side): ``side`` is the
    metaball's size (its radius / voxel; the cube of the same mass), so the masses
    (value x side^3) sum to the grid's mass above ``thr``; at least the densest voxel where the
    lattice finds nothing."""
    a = np.where(arr > thr, np.asarray(arr, np.float64), 0.0)
    sums = _TentSums(a)

    origin = np.asarray(origin, np.float64)

    def blocks(kk):
        res = _refined_blocks(a, origin, kk, levels, REFINE_BAND, sums, LIGHT_CHILD)
        return len(res[1]), res

    k, (c, v, s) = budget.finest_rung(blocks, k, cap, step, k_floor)
    if not len(v):  # nothing above the threshold: the densest voxel
        ijk = np.array([np.unravel_index(np.argmax(arr), arr.shape)], float) + origin
        return ijk, np.array([float(np.max(arr))]), np.ones(1), k
    width, shift = edge_shape(c, s, k, sums, depth_per_value)
    return c + shift + origin, v / width**3, s * width, k


def column_depth_per_value(extinction: float, voxel: float, radius_scale: float = 1.0) -> float:
    """The column optical depth through the centre of a density fill's metaball of value 1 and
    side 1 voxel: its block's optical mass (``extinction`` per unit and value x the cube of
    ``voxel``) spread as a Gaussian of sigma = radius / 2, radius = side x ``radius_scale``
    (``budget.cell_peak_density``): mass / (2 pi sigma^2)."""
    sigma = 0.5 * voxel * radius_scale
    return float(extinction) * voxel**3 / (2.0 * math.pi * sigma**2)


def edge_shift(tau: np.ndarray) -> np.ndarray:
    """How far (in finest sides) a boundary block of column optical depth ``tau`` moves inward:
    EDGE_DEPTH_SHIFT's log law, clipped to [EDGE_SHIFT, EDGE_SHIFT_MAX]. The blur of a Gaussian
    of sigma = side / 2 is seen (alpha 0.05) out to sigma sqrt(2 ln(tau / 0.05)): dense blocks'
    tails reach further, so they move further; a thin one moves as without the optical depth
    (the move that fits Cycles' thin smoke)."""
    a, b = EDGE_DEPTH_SHIFT
    ratio = np.maximum(np.asarray(tau, np.float64), 1e-30) / EDGE_DEPTH_REF
    return np.clip(a + b * np.log(ratio), EDGE_SHIFT, EDGE_SHIFT_MAX)


def edge_shape(centres: np.ndarray, side: np.ndarray, k: float, sums: _BoxSums,
               depth_per_value: float | None = None):
    """(width (M,), shift (M, 3)) of a density fill's metaballs (``centres`` in the field's index
    space, ``side`` their blocks', ``k`` the finest side): the finest blocks at the boundary of
    the filled region, by how empty their thinnest face neighbour is (EDGE_BAND), move up to
    EDGE_SHIFT x k inward along the field's gradient (central differences of the face
    neighbours' means) and are drawn EDGE_WIDTH as wide; every other block keeps its full width
    and its centre. With ``depth_per_value`` (see :func:`fill_volume_adaptive`) the move is
    :func:`edge_shift` of the block's own column optical depth instead of EDGE_SHIFT. The
    silhouette is made at the boundary only, and a lattice of full-width Gaussians sums
    smoothly: narrowing them all drew the lattice as rows of dots."""
    width, shift = np.ones(len(side)), np.zeros_like(centres)
    fine = np.flatnonzero(side < k * 1.5)
    if not len(fine):
        return width, shift
    c = centres[fine]
    own = np.maximum(sums.mean(c, k), 1e-300)
    nb = sums.mean((c[:, None, :] + _FACES * k).reshape(-1, 3), k).reshape(-1, 6)
    score = 1.0 - nb.min(1) / own
    t = np.clip((score - EDGE_BAND[0]) / (EDGE_BAND[1] - EDGE_BAND[0]), 0.0, 1.0)
    grad = (nb[:, :3] - nb[:, 3:]) / 2.0  # per block side, towards the denser side
    norm = np.maximum(np.linalg.norm(grad, axis=1), EDGE_GRADIENT * own)
    move = EDGE_SHIFT if depth_per_value is None else edge_shift(depth_per_value * own * k)
    width[fine] = 1.0 - (1.0 - EDGE_WIDTH) * t
    shift[fine] = (move * k * t / norm)[:, None] * grad
    return width, shift
