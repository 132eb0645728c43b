"""Fluid (gas) domains as cloud sources: the baked OpenVDB cache, one file a frame (issue 9, item 1).

Why the cache files and not the domain's evaluated grids (``domain_settings.density_grid``): the
evaluated grids exist only after Mantaflow has loaded the frame, which runs Mantaflow's Python
scripts inside Blender -- broken in the PyPI ``bpy`` module (docs/sources.md) and a full solver
state per frame elsewhere. The cache files are read with Blender's bundled ``openvdb`` module, the
same reader as Volume objects, in any process: the UI, ``blender -b``, a farm node, the bpy module.

A gas domain writes ``<cache>/data/fluid_data_####.vdb`` (Cache > Format Volumes: OpenVDB) with one
float grid per field (density, flame, fuel, heat / temperature, react, shadow, ...). Grid index
``i`` of the domain's base resolution ``res`` is the cell centred at
``bbox_min + (i + 1/2) * bbox_size / res`` in the domain object's space (its mesh's bounding box,
as Blender's texture space for smoke), so the cloud moves, turns and scales with the domain.
"""

from __future__ import annotations

import os

import bpy
import numpy as np

from .readers import Extent, Sample, SourceError, evaluated, input_key
from .readers.volume import fill_grid, grid_extent, import_openvdb, optics_key, read_grid_file

HOW_TO_BAKE = "Physics > Fluid > Cache > Bake Data (cache type Modular or All)"


def domain_settings(ob):
    """The FluidDomainSettings of ``ob``'s Fluid modifier of type Domain, else None."""
    if ob is None or ob.type != "MESH":
        return None
    for mod in ob.modifiers:
        if mod.type == "FLUID" and mod.fluid_type == "DOMAIN":
            return mod.domain_settings
    return None


def _checked_settings(src):
    ds = domain_settings(src)
    if ds is None:
        raise SourceError(f"Object '{src.name}' has no Fluid modifier of type Domain")
    if ds.domain_type != "GAS":
        raise SourceError(
            f"Fluid domain '{src.name}' is a liquid domain: only gas (smoke, fire) domains "
            "can become a cloud"
        )
    if ds.use_adaptive_domain:
        raise SourceError(
            f"Fluid domain '{src.name}' uses an adaptive domain, which CloudMatrix does not "
            "read yet: turn off Physics > Fluid > Settings > Adaptive Domain and bake again"
        )
    if ds.cache_data_format != "OPENVDB":
        raise SourceError(
            f"Fluid domain '{src.name}' caches in {ds.cache_data_format} format: set Physics > "
            "Fluid > Cache > Format Volumes to OpenVDB and bake again"
        )
    return ds


def cache_frame(src, depsgraph=None) -> int:
    """The scene frame the domain is shown at (the render's frame in a render)."""
    if depsgraph is not None:
        return int(depsgraph.scene_eval.frame_current)
    return int(bpy.context.scene.frame_current)


def _data_dir(src, ds) -> str:
    lib = src.library
    return os.path.join(bpy.path.abspath(ds.cache_directory, library=lib), "data")


def cache_file(src, frame: int) -> str:
    """Absolute path of the domain's data file for ``frame``; SourceError saying how to bake if
    there is none."""
    ds = _checked_settings(src)
    path = os.path.join(_data_dir(src, ds), f"fluid_data_{frame:04d}.vdb")
    if os.path.isfile(path):
        return path
    start, end = ds.cache_frame_start, ds.cache_frame_end
    if not start <= frame <= end:
        raise SourceError(
            f"Fluid domain '{src.name}': frame {frame} is outside the cache's frames "
            f"{start}-{end} (Physics > Fluid > Cache > Frame Start / End)"
        )
    if not any_baked(src):
        raise SourceError(f"Fluid domain '{src.name}': the cache is not baked; {HOW_TO_BAKE}")
    raise SourceError(
        f"Fluid domain '{src.name}': the cache has no data for frame {frame} (baked only in "
        f"part, or freed); {HOW_TO_BAKE}"
    )


def baked_files(src) -> list[str]:
    """The domain's data files, in frame order (none if not baked)."""
    ds = domain_settings(src)
    if ds is None:
        return []
    folder = _data_dir(src, ds)
    if not os.path.isdir(folder):
        return []
    names = sorted(n for n in os.listdir(folder) if n.startswith("fluid_data_") and n.endswith(".vdb"))
    return [os.path.join(folder, n) for n in names]


def any_baked(src) -> bool:
    return bool(baked_files(src))


_GRID_NAMES: dict[str, tuple] = {}  # path -> (mtime, names): the panel asks on every redraw


def float_grids(path: str) -> list[str]:
    """Names of the float grids in a VDB file (its metadata only), in the file's order."""
    try:
        mtime = os.path.getmtime(path)
    except OSError:
        return []
    hit = _GRID_NAMES.get(path)
    if hit is not None and hit[0] == mtime:
        return list(hit[1])
    try:
        metas = import_openvdb().readAllGridMetadata(path)
    except Exception:  # an unreadable file offers no grid; reading it reports the error
        return []
    names = [g.name for g in metas if type(g).__name__ in ("FloatGrid", "DoubleGrid")]
    _GRID_NAMES[path] = (mtime, tuple(names))
    return names


def _base_resolution(path: str, grid_name: str, ds) -> np.ndarray:
    for g in import_openvdb().readAllGridMetadata(path):
        if g.name == grid_name and "file_base_resolution" in g.metadata:
            return np.array(g.metadata["file_base_resolution"], np.float64)
    res = np.array(tuple(ds.domain_resolution), np.float64)
    if res.min() > 0:
        return res
    raise SourceError(f"cannot tell the resolution of the fluid cache file {path}")


def _index_to_object(src, res: np.ndarray) -> np.ndarray:
    """4x4 from a cache grid index to the domain object's space (cell centres)."""
    n = len(src.data.vertices)
    co = np.zeros(n * 3, np.float32)
    src.data.vertices.foreach_get("co", co)
    co = co.reshape(n, 3).astype(np.float64)
    lo, hi = co.min(0), co.max(0)
    cell = (hi - lo) / res
    m = np.eye(4)
    m[:3, :3] = np.diag(cell)
    m[:3, 3] = lo + 0.5 * cell
    return m


def measure(src, depsgraph, props) -> Extent:
    """What the budget needs of the domain's cache at the current frame."""
    arr, origin, i2w, _ = read_grid(src, depsgraph, props.density_grid)
    return grid_extent(arr, origin, i2w, props, f"Fluid domain '{src.name}'")


def fill_key(src, depsgraph, props, frame: int) -> bytes:
    """Hash of what :func:`read` depends on: the frame's cache file, the grid, the domain's
    placement and the source material's optics (``sources.sample`` adds the cloud's settings)."""
    _arr, _origin, i2w, key = read_grid(src, depsgraph, props.density_grid)
    return input_key(key, i2w, optics_key(props))


def read(src, depsgraph, props, frame: int) -> Sample:
    """The cache's grid at the current frame, filled as a Volume object's."""
    arr, origin, i2w, _ = read_grid(src, depsgraph, props.density_grid)
    return fill_grid(arr, origin, i2w, props, frame, f"Fluid domain '{src.name}'", "FLUID")


def read_grid(src, depsgraph, grid_name: str):
    """(values [i, j, k] float32, index of arr[0, 0, 0], index -> world 4x4, key) of one float
    grid of the domain's cache at the current frame."""
    frame = cache_frame(src, depsgraph)
    path = cache_file(src, frame)
    ds = domain_settings(src)
    who = f"Fluid domain '{src.name}' (frame {frame})"
    arr, origin, _, key = read_grid_file(path, grid_name, who, src.name)
    local = _index_to_object(src, _base_resolution(path, grid_name, ds))
    mw = np.array(evaluated(src, depsgraph).matrix_world, dtype=np.float64)
    return arr, origin, mw @ local, key


def any_file(src) -> str | None:
    """A data file to list the grids from: the current frame's, else the first baked one."""
    if domain_settings(src) is None:
        return None
    try:
        return cache_file(src, cache_frame(src))
    except SourceError:
        files = baked_files(src)
        return files[0] if files else None
