"""Metaball objects -> the field Blender polygonises, filled on a lattice (or one per element).

The field is ``cloudmatrix.fill.metaball_field``: every element type (ball, capsule, plane,
ellipsoid, cube) with its size_x/y/z, rotation, radius, stiffness and sign, as in Blender's
``mball_tessellate.cc``. Hidden elements are left out, as Blender does.
"""

from __future__ import annotations

import numpy as np

from ...cloudmatrix import fill
from .. import properties
from . import Extent, Sample, SourceError, evaluated, input_key, matrix, mean_scale, xform
from .mesh import detail_floor, fill_cap, skin_side

#: converting a metaball object with more elements than this defaults to ELEMENTS mode
FILL_MAX_ELEMENTS = 500


def elements_count(src) -> int:
    return len(src.data.elements) if src.type == "META" else 0


def _floats(els, name: str, width: int) -> np.ndarray:
    out = np.zeros(len(els) * width, np.float32)
    els.foreach_get(name, out)
    return out.reshape(-1, width).astype(np.float64) if width > 1 else out.astype(np.float64)


def family_name(name: str) -> str:
    """Blender's family of a metaball object: its name without a trailing '.NNN'."""
    base, dot, num = name.rpartition(".")
    return base if dot and num.isdigit() else name


def is_basis(ob) -> bool:
    """Blender polygonises a family in its basis object: the one whose name ends in no digit."""
    return not ob.name[-1:].isdigit()


def _family(src, depsgraph) -> list:
    """The visible metaball objects of ``src``'s family other than itself (evaluated)."""
    import bpy

    pool = depsgraph.objects if depsgraph is not None else bpy.context.scene.objects
    fam = family_name(src.name)
    out = []
    for ob in pool:
        orig = getattr(ob, "original", ob)
        if ob.type != "META" or orig == src or family_name(orig.name) != fam:
            continue
        if depsgraph is None and not ob.visible_get():
            continue
        out.append(ob)
    return out


def _object_elements(ob, to_basis: np.ndarray) -> fill.MetaElements | None:
    """The visible elements of one metaball object, mapped by ``to_basis`` (4 x 4) into the
    basis object's space."""
    els = ob.data.elements
    n = len(els)
    if not n:
        return None
    neg = np.zeros(n, bool)
    hide = np.zeros(n, bool)
    els.foreach_get("use_negative", neg)
    els.foreach_get("hide", hide)
    lin = to_basis[:3, :3]
    el = fill.MetaElements(
        co=xform(to_basis, _floats(els, "co", 3)),
        radius=_floats(els, "radius", 1),
        stiffness=_floats(els, "stiffness", 1),
        negative=neg,
        types=np.array([fill.ELEMENT_TYPES.index(e.type) for e in els], np.int64),
        size=np.column_stack([_floats(els, f"size_{a}", 1) for a in "xyz"]),
        rotation=lin[None] @ fill.quaternion_matrices(_floats(els, "rotation", 4)),
        threshold=0.0,
    )
    return el.subset(~hide)


def elements(src, depsgraph=None) -> tuple[fill.MetaElements, np.ndarray]:
    """(the elements Blender polygonises for the evaluated metaball ``src``, in its object space:
    its own visible elements and, for a family's basis, those of the other visible members;
    its world matrix 4 x 4)."""
    ev = evaluated(src, depsgraph)
    m = matrix(ev.matrix_world)
    members = _family(src, depsgraph) if is_basis(src) else []
    if not is_basis(src) and any(is_basis(o) for o in _family(src, depsgraph)):
        raise SourceError(
            f"Metaball '{src.name}' is drawn as part of '{family_name(src.name)}' (Blender joins "
            "metaball objects named Meta, Meta.001, ... into the first one): convert that one"
        )
    inv = np.linalg.inv(m)
    parts = [_object_elements(ev, np.eye(4))]
    parts += [_object_elements(ob, inv @ matrix(ob.matrix_world)) for ob in members]
    parts = [p for p in parts if p is not None and len(p)]
    if not parts:
        raise SourceError(f"Metaball '{src.name}' has no elements")
    el = fill.MetaElements(
        *(np.concatenate([getattr(p, f) for p in parts]) for f in
          ("co", "radius", "stiffness", "negative", "types", "size", "rotation")),
        threshold=float(ev.data.threshold),
    )
    if not (~el.negative).any():
        raise SourceError(f"Metaball '{src.name}' has no visible positive element")
    return el, m


def measure(src, depsgraph, props) -> Extent:
    el, m = elements(src, depsgraph)
    scale = mean_scale(m)
    lo, hi = el.bounds()
    corners = xform(m, np.concatenate([lo, hi]))
    vol = fill.metaball_volume(el) * scale**3
    return Extent(corners.min(0), corners.max(0), max(vol, 1e-12))


def fill_key(src, depsgraph, props, frame: int) -> bytes:
    """Hash of what :func:`read` depends on in the scene: the evaluated elements Blender joins
    (co, radius, type, size, rotation, stiffness, sign; hidden ones left out), the world matrix
    and the threshold (not the frame: an unanimated metaball is the same on every frame). The
    cloud's settings are added by ``sources.sample``."""
    el, m = elements(src, depsgraph)
    return input_key(el.co, el.radius, el.stiffness, el.negative, el.types, el.size, el.rotation,
                     el.threshold, m)


def read(src, depsgraph, props, frame: int) -> Sample:
    el, m = elements(src, depsgraph)
    scale = mean_scale(m)
    if props.metaball_mode == "ELEMENTS" or props.resolved_spacing <= 0:
        pos = el.subset(~el.negative)
        rad = fill.element_radius(pos) * scale * props.radius_scale
        return Sample(xform(m, pos.co), rad, np.ones(len(pos)), "METABALL")
    # a two-level lattice in the object's space, anchored at its origin, its finest spacing as
    # fine as the budget allows (never coarser than the uniform lattice's resolved spacing); a
    # cloud with Density fills it as a hard surface, as a mesh (``fill.fill_metaball_surface``)
    obj = max(scale, 1e-30)
    sp, floor, note = props.resolved_spacing / obj, detail_floor(props) / obj, ""
    if properties.uses_density(props):
        pts, share, side, n_under = fill.fill_metaball_surface(
            el, sp, fill_cap(props), floor, bool(skin_side(props)), props.density,
            props.radius_scale, scale)
        if n_under:
            note = (f"Budget under the {n_under} metaballs of the surface's skin: the look "
                    "changes with the budget")
    else:  # a cloud saved before Density keeps its fill
        pts, share, side = fill.fill_metaball_adaptive(el, sp, fill_cap(props), floor)
    if not len(pts):
        raise SourceError(
            f"Metaball '{src.name}': its field never reaches the threshold {el.threshold:g}"
        )
    radii = side * scale * props.radius_scale
    return Sample(xform(m, pts), radii, share, "METABALL", note=note)
