"""Closed meshes -> lattice points inside (ray parity through Blender's BVH tree)."""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from ...cloudmatrix import budget, fill
from .. import properties
from . import Extent, Sample, SourceError, evaluated, input_key, matrix, xform

_fill_cache: dict = {}


def mesh_local(src, depsgraph):
    """Object-space vertices (nv, 3), triangles (nt, 3) and the world matrix (4 x 4) of the
    evaluated mesh."""
    ev = evaluated(src, depsgraph)
    me = ev.to_mesh()
    try:
        me.calc_loop_triangles()
        nv, nt = len(me.vertices), len(me.loop_triangles)
        if nt == 0:
            raise SourceError(f"Mesh '{src.name}' has no faces to fill")
        co = np.zeros(nv * 3, np.float32)
        me.vertices.foreach_get("co", co)
        tris = np.zeros(nt * 3, np.int32)
        me.loop_triangles.foreach_get("vertices", tris)
    finally:
        ev.to_mesh_clear()
    return co.reshape(nv, 3).astype(np.float64), tris.reshape(nt, 3), matrix(ev.matrix_world)


def inside_mesh(verts, tris, pts_xy, zs) -> np.ndarray:
    """Inside test by ray parity along +z, one ray column per (x, y): (len(pts_xy), len(zs)) bool.

    Uses Blender's BVH tree (mathutils); a column is cast until it leaves the mesh, so the cost is
    columns x crossings, not points.
    """
    from mathutils import Vector
    from mathutils.bvhtree import BVHTree

    bvh = BVHTree.FromPolygons([tuple(v) for v in verts], [tuple(t) for t in tris.tolist()])
    lo, hi = verts.min(0), verts.max(0)
    span = float(np.max(hi - lo))
    eps = 1e-6 * span
    z0 = lo[2] - 0.01 * span
    out = np.zeros((len(pts_xy), len(zs)), bool)
    up = Vector((0.0, 0.0, 1.0))
    for i, (x, y) in enumerate(pts_xy):
        hits = []
        o = Vector((x, y, z0))
        while True:
            loc, _n, _idx, _d = bvh.ray_cast(o, up)
            if loc is None or len(hits) > 1000:
                break
            hits.append(loc.z)
            o = Vector((x, y, loc.z + eps))
        if len(hits) >= 2:
            crossings = np.searchsorted(np.array(hits), zs)
            out[i] = crossings % 2 == 1
    return out


def measure(src, depsgraph, props) -> Extent:
    local, tris, mat = mesh_local(src, depsgraph)
    verts = xform(mat, local)
    vol = fill.signed_volume(verts, tris)
    lo, hi = verts.min(0), verts.max(0)
    if vol <= 1e-9 * max(float(np.prod(np.maximum(hi - lo, 1e-9))), 1e-30):
        raise SourceError(f"Mesh '{src.name}' encloses no volume (is it closed?)")
    return Extent(lo, hi, vol)


def read(src, depsgraph, props, frame: int) -> Sample:
    local, tris, mat = mesh_local(src, depsgraph)
    world = xform(mat, local)
    key = input_key(world, tris, props.resolved_spacing, props.radius_scale, fill_cap(props),
                    detail_floor(props))
    fit = properties.uses_density(props)  # a cloud saved before Density keeps its look
    # the fill asks only whether there is a skin (its side is budget.surface_skin's): a camera
    # move that changes the camera's skin side alone fills nothing again
    key = input_key(key, fit, round(props.density, 9) if fit else 0.0, bool(skin_side(props)))
    hit = _fill_cache.get(src.name)
    if hit is not None and hit[0] == key:  # unchanged mesh: no BVH, no ray casts
        return hit[1]
    smp = _fill(src, local, world, tris, mat, props, fit)
    if fit:
        smp = fit_sample_to_surface(smp, world, tris, props.density, props.radius_scale)
    _fill_cache[src.name] = (key, smp)
    return smp


def fit_sample_to_surface(smp: Sample, world, tris, density: float, radius_scale: float):
    """The sample with its metaballs kept inside the mesh's surface (``fill.fit_to_surface``):
    a hard surface's silhouette then sits on the surface at any budget, not a blur of the
    lattice's spacing beyond it. Each moved metaball keeps its mass: the share grows by 1 / f^3
    where its radius shrinks by f. Distances and directions from Blender's BVH tree (world
    space)."""
    from mathutils import Vector
    from mathutils.bvhtree import BVHTree

    sigma = smp.radii / 2.0
    peak = budget.cell_peak_density(density * smp.weights, smp.radii, radius_scale)
    tau = peak * sigma * np.sqrt(2.0 * np.pi)
    limit = fill.visible_reach(sigma, tau)  # deeper than this: nothing to do
    bvh = BVHTree.FromPolygons([tuple(v) for v in world], [tuple(t) for t in tris.tolist()])
    near = np.full((len(sigma), 3), np.nan)
    normal = np.zeros((len(sigma), 3))
    for i, (p, lim) in enumerate(zip(smp.centers, limit, strict=True)):
        loc, nrm, _idx, _d = bvh.find_nearest(Vector(p), float(lim))
        if loc is not None:
            near[i], normal[i] = loc, nrm
    hit = ~np.isnan(near[:, 0])
    if not hit.any():
        return smp
    # the fill's points are inside by ray parity, whichever way the faces point: the direction
    # to the nearest surface point is outward (the face normal only where they touch)
    to_surface = near[hit] - smp.centers[hit]
    dist = np.linalg.norm(to_surface, axis=1)
    outward = np.where((dist > 1e-9 * sigma[hit])[:, None],
                       to_surface / np.maximum(dist, 1e-300)[:, None], normal[hit])
    depth, f = fill.fit_to_surface(dist, sigma[hit], tau[hit])
    centers, radii, share = smp.centers.copy(), smp.radii.copy(), smp.weights.copy()
    centers[hit] = near[hit] - outward * depth[:, None]
    radii[hit] *= f
    share[hit] /= f**3
    return dataclasses.replace(smp, centers=centers, radii=radii, weights=share)


def skin_side(props) -> float:
    """The camera's skin side (world units, ``budget.skin_side``: 2.5 pixels at the source): a
    hard surface gets a skin (``budget.surface_skin``, the finest a budget of
    ``budget.SKIN_BUDGET`` holds) where this is not 0; 0 without a camera or where Auto's Min
    Radius is as coarse (the budget's fill is then set by the camera already)."""
    if props.measured_view <= 0 or props.resolved_pixel_size <= 0:
        return 0.0
    skin = budget.skin_side(props.resolved_pixel_size)
    return skin if skin > detail_floor(props) else 0.0


def _coarse_key(axis_scale, points, spacing):
    """The coarse block (2 x 2 x 2 cells) of the mesh lattice at ``spacing`` (world units)
    holding each object-space point: the lattice's points sit at (k + 1/2) x step + jitter."""
    step = spacing / axis_scale
    jitter = fill.mesh_lattice_jitter(step)
    return np.floor((points - jitter) / (2.0 * step)).astype(np.int64)


def detail_floor(props) -> float:
    """Smallest metaball spacing the cloud's budget allows (world units): Auto's Min Radius
    (``min_pixels`` pixels at the source), 0 in Fixed mode or without a camera."""
    if props.budget_mode != "AUTO" or props.measured_view <= 0:
        return 0.0
    return props.min_pixels * props.resolved_pixel_size


def fill_cap(props) -> float:
    """Most metaballs of a two-level mesh or metaball fill: what the uniform lattice at the
    resolved spacing would have (``budget.fill_count``'s share), with the volumes' tolerance."""
    sp = max(props.resolved_spacing, 1e-30)
    n = min(props.resolved_cap, max(1.0, props.measured_volume / sp**3))
    return budget.CAP_TOLERANCE * n


def _fill(src, local, world, tris, mat, props, fit: bool = False) -> Sample:
    """A two-level lattice inside the mesh (``fill.occupancy_blocks``: lattice cells at the
    surface, blocks of 2 x 2 x 2 inside), the finest spacing as fine as the budget allows from
    ``resolved_spacing`` (world units). A cloud with Density seen by a camera (``fit``) gets a
    skin no budget sets (``budget.surface_skin``: the finest a budget of SKIN_BUDGET holds) and
    the rest of the budget inside (``fill.skin_fill``); a budget under the
    skin gets its own fill and a note saying so. The
    lattice lives in the object's space (it moves, turns and scales with the object) and is
    anchored at its origin, not at its bounds."""
    span = float(np.max(world.max(0) - world.min(0)))
    sp = props.resolved_spacing if props.resolved_spacing > 0 else span / 16
    axis_scale = np.maximum(np.linalg.norm(mat[:3, :3], axis=0), 1e-30)

    def blocks(spacing):
        step = spacing / axis_scale  # object-space spacing per axis
        cols, zs = fill.mesh_lattice(local, step)
        inside = inside_mesh(local, tris, cols, zs).reshape(-1, len(zs))
        nx = len(np.unique(cols[:, 0]))
        inside = inside.reshape(nx, -1, len(zs))
        i0 = fill.mesh_index0(local, step)
        c, v, s = fill.occupancy_blocks(inside, i0)
        first = np.array([cols[0, 0], cols[0, 1], zs[0]])  # the lattice's jittered first point
        obj = (c - i0) * step + first
        return len(v), (obj, v, s * spacing)

    blocks = fill.built_once(blocks)
    res, note = None, ""
    if skin_side(props) and fit:
        skin, n_skin = budget.surface_skin(blocks, fill.signed_volume(world, tris),
                                           detail_floor(props))
        res = fill.skin_fill(blocks, functools.partial(_coarse_key, axis_scale), skin, sp,
                             fill_cap(props), detail_floor(props))
        if res is None:
            note = (f"Budget under the {n_skin} metaballs of the surface's skin: the look "
                    "changes with the budget")
    if res is None:  # no camera, Min Radius, a cloud saved before Density, a skin over the cap
        res = fill.finer_fill(blocks, sp, fill_cap(props), detail_floor(props))
    obj, share, side = res
    if not len(share):
        raise SourceError(f"Mesh '{src.name}' encloses no volume at this spacing ({sp:g})")
    pts = xform(mat, obj)
    return Sample(pts, side * props.radius_scale, share, "MESH", note=note)


def clear_cache() -> None:
    _fill_cache.clear()
