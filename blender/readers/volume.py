"""Volume objects (OpenVDB) -> metaballs on a lattice in the grid's own index space.

Fluid domains (``blender/fluid.py``) read their cache files with :func:`read_grid_file` and fill
them with :func:`fill_grid`, as Volume objects do; the source's volume material sets the optics
(``blender/material_optics.py``).
"""

from __future__ import annotations

import os
import sys

import bpy
import numpy as np

from ...cloudmatrix import budget, fill
from .. import material_optics
from . import Extent, Sample, SourceError, evaluated, input_key, matrix, mean_scale, xform


def import_openvdb():
    """Blender's bundled ``openvdb`` module (OpenVDB 12, nanobind)."""
    try:
        import openvdb
    except ImportError:
        scripts = bpy.utils.system_resource("SCRIPTS")
        py = f"python{sys.version_info.major}.{sys.version_info.minor}"
        path = os.path.join(os.path.dirname(scripts), "python", "lib", py, "site-packages")
        if path not in sys.path:
            sys.path.append(path)
        import openvdb
    return openvdb


def volume_filepath(src, depsgraph) -> str:
    """Absolute path of the VDB file shown at the current frame (sequences resolved by Blender)."""
    vol = src.data
    ev = evaluated(src, depsgraph).data
    path = ""
    try:
        path = ev.grids.frame_filepath
    except (AttributeError, RuntimeError):
        path = ""
    if not path:
        path = vol.filepath
    if not path:
        raise SourceError(f"Volume '{src.name}' has no OpenVDB file")
    return bpy.path.abspath(path, library=vol.library)



_density_cache: dict = {}


def read_density(src, depsgraph, grid_name: str):
    """(density [i, j, k] float32, index of arr[0, 0, 0], index->world 4x4, key) of a volume's grid.

    Indices are the grid's own (absolute) voxel indices, so a lattice anchored on them stays put
    from frame to frame. Cached per object, file, modification time and grid.
    """
    path = volume_filepath(src, depsgraph)
    if not os.path.isfile(path):
        raise SourceError(f"Volume '{src.name}': file not found: {path}")
    mw = matrix(evaluated(src, depsgraph).matrix_world)
    arr, origin, local, key = read_grid_file(path, grid_name, f"Volume '{src.name}'", src.name)
    return arr, origin, mw @ local, key


def read_grid_file(path: str, grid_name: str, who: str, cache_key: str):
    """(values [i, j, k] float32, index of arr[0, 0, 0], index -> file space 4x4, key) of one
    float grid of a VDB file, cached under ``cache_key`` by path, modification time and grid;
    ``who`` names the source in errors."""
    key = (path, os.path.getmtime(path), grid_name)
    hit = _density_cache.get(cache_key)
    if hit is None or hit[0] != key:
        vdb = import_openvdb()
        try:
            metas = vdb.readAllGridMetadata(path)
        except Exception as e:  # openvdb raises its own types
            raise SourceError(f"{who}: cannot read {path}: {e}") from e
        names = [g.name for g in metas]
        if grid_name not in names:
            raise SourceError(
                f"{who} has no '{grid_name}' grid (grids: {', '.join(names) or 'none'}; "
                "pick one with Grid)"
            )
        grid = vdb.read(path, grid_name)
        lo, hi = grid.evalActiveVoxelBoundingBox()
        lo, hi = np.array(lo), np.array(hi)
        if np.any(hi < lo):
            raise SourceError(f"{who}: grid '{grid_name}' is empty")
        arr = np.zeros(tuple(hi - lo + 1), np.float32)
        try:
            grid.copyToArray(arr, ijk=tuple(int(v) for v in lo))
        except TypeError as e:
            raise SourceError(f"{who}: grid '{grid_name}' is not a float grid") from e
        t = grid.transform
        o = np.array(t.indexToWorld((0.0, 0.0, 0.0)))
        axes = [np.array(t.indexToWorld(tuple(float(v) for v in e))) - o for e in np.eye(3)]
        local = np.eye(4)
        local[:3, :3] = np.stack(axes, axis=1)
        local[:3, 3] = o  # absolute index -> volume object space
        _density_cache[cache_key] = hit = (key, arr, lo.astype(np.int64), local)
    _, arr, origin, local = hit
    return arr, origin, local, key



def measure(src, depsgraph, props) -> Extent:
    arr, origin, i2w, _ = read_density(src, depsgraph, props.density_grid)
    return grid_extent(arr, origin, i2w, props, f"Volume '{src.name}'")


def grid_extent(arr, origin, i2w, props, who: str) -> Extent:
    """What the budget needs of a grid (``arr`` from index ``origin``, ``i2w`` index -> world)."""
    active = arr > props.density_threshold
    if not active.any():
        raise SourceError(
            f"{who}: grid '{props.density_grid}' has no value above {props.density_threshold:g}"
        )
    vox = mean_scale(i2w)
    w = xform(i2w, (np.argwhere(active) + origin).astype(float))
    return Extent(w.min(0) - vox, w.max(0) + vox, float(active.sum()) * vox**3)


def fill_key(src, depsgraph, props, frame: int) -> bytes:
    """Hash of what :func:`read` depends on in the scene: the frame's file (path, modification
    time), the grid, its placement in the world and the source material's optics. The cloud's
    settings (threshold, spacing, cap, density reference) are added by ``sources.sample``."""
    _arr, _origin, i2w, key = read_density(src, depsgraph, props.density_grid)
    return input_key(key, i2w, optics_key(props))


def optics_key(props) -> str:
    """What a fill takes from the source's material (its optics, or none)."""
    return repr(material_optics.cloud_optics(props)[0])


def read(src, depsgraph, props, frame: int) -> Sample:
    """This frame's density on a lattice whose step follows the frame's own active volume
    (``budget.volume_block``: the resolved spacing, coarsened on a fixed ladder above the cap),
    so a volume that grows fills in and never exceeds the cap."""
    arr, origin, i2w, _ = read_density(src, depsgraph, props.density_grid)
    return fill_grid(arr, origin, i2w, props, frame, f"Volume '{src.name}'", "VOLUME")


def fill_grid(arr, origin, i2w, props, frame: int, who: str, kind: str) -> Sample:
    """Metaballs on a two-level lattice over one grid (``fill.fill_volume_adaptive``: small ones
    at the boundary and where the density changes fast, twice as large inside), each weighted by
    the grid's mean value in its block (times the grid multiplier), so each carries its block's
    mass; the source material's optics where the cloud takes them."""
    thr = props.density_threshold
    vox = mean_scale(i2w)
    active = arr > thr
    if not active.any():
        raise SourceError(
            f"{who}: grid '{props.density_grid}' has no value above {thr:g} at frame {frame}"
        )
    cap = props.resolved_cap
    base = props.resolved_spacing / vox
    k = budget.adaptive_block(base, int(active.sum()), cap)
    ijk, dens, side, _k = fill.fill_volume_adaptive(arr, origin, k, budget.CAP_TOLERANCE * cap,
                                                    thr, budget.CAP_STEP, k_floor=max(base, 0.5),
                                                    depth_per_value=_depth_per_value(props, vox))
    centers = xform(i2w, ijk)
    radii = vox * side * props.radius_scale
    values = dens * props.grid_multiplier
    smp = Sample(centers, radii, values / props.density_reference, kind)
    return material_optics.apply(smp, props, values, vox * side)


def _depth_per_value(props, vox: float) -> float | None:
    """The fill's optical depth scale (``fill.column_depth_per_value``): from the source
    material's density or the cloud's Density, per grid value x Multiplier; None for a cloud
    saved before Density (its boundary moves as it did)."""
    opt, _ = material_optics.cloud_optics(props)
    if opt is not None:
        ext = opt.density
    elif props.optics_version >= 1:  # properties.uses_density (properties imports this module)
        ext = props.density
    else:
        return None
    return fill.column_depth_per_value(ext * props.grid_multiplier, vox, props.radius_scale)


def clear_cache() -> None:
    _density_cache.clear()
