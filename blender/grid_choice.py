"""The grid a Volume object or fluid domain cloud reads: enum items from the grids actually present.

The saved choice is the cloud's ``density_grid`` string (a grid keeps its name whatever else the
file holds); the enums here are views on it, listing the float grids of the source's current file.
Blender keeps only references to enum item strings, so the item lists are held in ``_ITEMS``.
"""

from __future__ import annotations

import os

import bpy

from . import fluid, material_optics

_ITEMS: dict[str, list] = {}  # (file, mtime, current) -> items, kept alive for Blender
AUTO = "AUTO"


def source_file(src) -> str | None:
    """The VDB file whose grids a source offers (None if it has none yet)."""
    if src is None:
        return None
    if fluid.domain_settings(src) is not None:
        return fluid.any_file(src)
    if src.type == "VOLUME":
        from .readers import SourceError
        from .readers.volume import volume_filepath

        try:
            path = volume_filepath(src, None)
        except SourceError:
            return None
        return path if os.path.isfile(path) else None
    return None


def grids_of(src) -> list[str]:
    """Float grids of the source's file, density first when present."""
    path = source_file(src)
    names = fluid.float_grids(path) if path else []
    return sorted(names, key=lambda n: (n != "density", names.index(n)))


def _items(names: list[str], extra: str = "", auto: bool = False) -> list:
    key = repr((names, extra, auto))
    if key not in _ITEMS:
        items = []
        if auto:
            items.append((AUTO, "Auto", "The material's Density Attribute if present, else density"))
        for n in names:
            items.append((n, n, f"The '{n}' grid"))
        if extra and extra not in names:
            items.append((extra, f"{extra} (missing)", f"'{extra}' is not in the current file"))
        if not items:
            items.append(("density", "density", "No grid found (not baked or no file yet)"))
        _ITEMS[key] = [(*it, i) for i, it in enumerate(items)]
    return _ITEMS[key]


def cloud_grid_items(self, context):
    return _items(grids_of(self.source), self.density_grid)


def get_cloud_grid(self) -> int:
    for it in cloud_grid_items(self, bpy.context):
        if it[0] == self.density_grid:
            return it[3]
    return 0


def set_cloud_grid(self, value: int) -> None:
    for it in cloud_grid_items(self, bpy.context):
        if it[3] == value:
            self.density_grid = it[0]
            return


def operator_grid_items(self, context):
    src = bpy.data.objects.get(self.source) if self.source else context.active_object
    return _items(grids_of(src), auto=True)


def default_grid(src) -> str:
    """The grid a new cloud reads: the material's Density Attribute if the file has it, else
    density (a file without it is reported with its grids: the Grid option picks one)."""
    opt, _ = material_optics.optics_of(material_optics.source_material(src))
    if opt is not None and opt.grid and opt.grid in grids_of(src):
        return opt.grid
    return "density"
