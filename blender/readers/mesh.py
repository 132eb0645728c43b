"""Closed meshes -> lattice points inside (ray parity through Blender's BVH tree)."""

from __future__ import annotations

import numpy as np

from ...cloudmatrix import fill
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
    key = input_key(world, tris, props.resolved_spacing, props.radius_scale)
    hit = _fill_cache.get(src.name)
    if hit is not None and hit[0] == key:  # unchanged mesh: no BVH, no ray casts
        return hit[1]
    smp = _fill(src, local, world, tris, mat, props)
    _fill_cache[src.name] = (key, smp)
    return smp


def _fill(src, local, world, tris, mat, props) -> Sample:
    """Lattice points inside the mesh, ``resolved_spacing`` apart in world units. The lattice
    lives in the object's space (it moves, turns and scales with the object) and is anchored at
    its origin, not at its bounds."""
    span = float(np.max(world.max(0) - world.min(0)))
    sp = props.resolved_spacing if props.resolved_spacing > 0 else span / 16
    axis_scale = np.maximum(np.linalg.norm(mat[:3, :3], axis=0), 1e-30)
    cols, zs = fill.mesh_lattice(local, sp / axis_scale)  # object-space spacing per axis
    ci, zi = np.nonzero(inside_mesh(local, tris, cols, zs))
    if not len(ci):
        raise SourceError(f"Mesh '{src.name}' encloses no volume at this spacing ({sp:g})")
    pts = xform(mat, np.column_stack([cols[ci], zs[zi]]))
    return Sample(pts, np.full(len(pts), sp * props.radius_scale), np.ones(len(pts)), "MESH")


def clear_cache() -> None:
    _fill_cache.clear()
