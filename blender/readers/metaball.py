"""Metaball objects -> the field Blender polygonises, filled on a lattice (or one per element).

The field is ``cloudmatrix.fill.metaball_field``: every element type (ball, capsule, plane,
ellipsoid, cube) with its size_x/y/z, rotation, radius, stiffness and sign, as in Blender's
``mball_tessellate.cc``. Hidden elements are left out, as Blender does.
"""

from __future__ import annotations

import numpy as np

from ...cloudmatrix import fill
from . import Extent, Sample, SourceError, evaluated, matrix, mean_scale, xform

#: converting a metaball object with more elements than this defaults to ELEMENTS mode
FILL_MAX_ELEMENTS = 500


def elements_count(src) -> int:
    return len(src.data.elements) if src.type == "META" else 0


def _floats(els, name: str, width: int) -> np.ndarray:
    out = np.zeros(len(els) * width, np.float32)
    els.foreach_get(name, out)
    return out.reshape(-1, width).astype(np.float64) if width > 1 else out.astype(np.float64)


def elements(src, depsgraph=None) -> tuple[fill.MetaElements, np.ndarray]:
    """(the evaluated metaball's visible elements in object space, its world matrix 4 x 4)."""
    ev = evaluated(src, depsgraph)
    mb = ev.data
    els = mb.elements
    if not len(els):
        raise SourceError(f"Metaball '{src.name}' has no elements")
    n = len(els)
    neg = np.zeros(n, bool)
    hide = np.zeros(n, bool)
    els.foreach_get("use_negative", neg)
    els.foreach_get("hide", hide)
    types = np.array([fill.ELEMENT_TYPES.index(e.type) for e in els], np.int64)
    el = fill.MetaElements(
        co=_floats(els, "co", 3),
        radius=_floats(els, "radius", 1),
        stiffness=_floats(els, "stiffness", 1),
        negative=neg,
        types=types,
        size=np.column_stack([_floats(els, f"size_{a}", 1) for a in "xyz"]),
        rotation=fill.quaternion_matrices(_floats(els, "rotation", 4)),
        threshold=float(mb.threshold),
    ).subset(~hide)
    if not (~el.negative).any():
        raise SourceError(f"Metaball '{src.name}' has no visible positive element")
    return el, matrix(ev.matrix_world)


def measure(src, depsgraph, props) -> Extent:
    el, m = elements(src, depsgraph)
    scale = mean_scale(m)
    lo, hi = el.bounds()
    corners = xform(m, np.concatenate([lo, hi]))
    vol = fill.metaball_volume(el) * scale**3
    return Extent(corners.min(0), corners.max(0), max(vol, 1e-12))


def read(src, depsgraph, props, frame: int) -> Sample:
    el, m = elements(src, depsgraph)
    scale = mean_scale(m)
    if props.metaball_mode == "ELEMENTS" or props.resolved_spacing <= 0:
        pos = el.subset(~el.negative)
        rad = fill.element_radius(pos) * scale * props.radius_scale
        return Sample(xform(m, pos.co), rad, np.ones(len(pos)), "METABALL")
    sp = props.resolved_spacing
    # the lattice lives in the object's space, anchored at its origin
    pts = fill.fill_metaball(el, sp / max(scale, 1e-30))
    if not len(pts):
        raise SourceError(
            f"Metaball '{src.name}': its field never reaches the threshold {el.threshold:g}"
        )
    pts = xform(m, pts)
    return Sample(pts, np.full(len(pts), sp * props.radius_scale), np.ones(len(pts)), "METABALL")
