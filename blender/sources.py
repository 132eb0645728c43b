"""Scene sources -> metaball arrays for ``cm.Metaballs``: the budget glue and the reader table.

The readers (one module per source kind) are in ``blender/readers/``; the fills and budget rules
they use are the bpy-free ``cloudmatrix.fill`` and ``cloudmatrix.budget``. Every reader returns a
:class:`Sample` in *world space* and raises :class:`SourceError` (a ``ValueError``) whose message
names the object and the problem. Sources are only read, never changed.

How many metaballs ("budget"): :func:`measure` reads what the budget needs of the source (its
volume; for particles the particle count and size, which do not depend on the frame) and the
camera's view width at the source once -- at convert and refit -- and stores them on the cloud;
:func:`resolve` turns those stored numbers and the settings into the cloud's *cap* (most metaballs
a frame may have) and a world-space *spacing*, through ``cloudmatrix.budget``. A settings change
resolves again from the stored measurement, never from the source at whatever frame is current.
Particles and volumes then follow each frame's own content (alive particles, active voxels) up to
the cap, so a saved .blend gives every frame the same metaballs in any process, whichever frame
was current at convert.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from collections import Counter

import numpy as np

from ..cloudmatrix import budget
from . import fluid as fluid_reader
from . import properties, readers
from .readers import HIDDEN_IN_RENDER, Sample, SourceError, evaluated, input_key, is_animated
from .readers import mesh as mesh_reader
from .readers import metaball as metaball_reader
from .readers import particles as particle_reader
from .readers import volume as volume_reader
from .readers.metaball import FILL_MAX_ELEMENTS
from .readers.metaball import elements_count as metaball_elements_count
from .readers.volume import import_openvdb

__all__ = [
    "FILL_MAX_ELEMENTS",
    "HIDDEN_IN_RENDER",
    "READERS",
    "Sample",
    "SourceError",
    "detect_kind",
    "evaluated",
    "import_openvdb",
    "is_animated",
    "measure",
    "metaball_elements_count",
    "resolve",
    "sample",
]

#: source kind -> reader module (``measure`` and ``read``); a new kind adds a line here
READERS = {
    "PARTICLES": particle_reader,
    "VOLUME": volume_reader,
    "FLUID": fluid_reader,
    "METABALL": metaball_reader,
    "MESH": mesh_reader,
}


def detect_kind(obj, requested: str = "AUTO") -> str:
    if requested != "AUTO":
        return requested
    if fluid_reader.domain_settings(obj) is not None:  # a smoke / fire domain: its cache
        return "FLUID"
    if obj.type == "MESH" and len(obj.particle_systems):
        return "PARTICLES"
    kind = {"VOLUME": "VOLUME", "META": "METABALL", "MESH": "MESH"}.get(obj.type)
    if kind is None:
        raise SourceError(
            f"Object '{obj.name}' ({obj.type}) cannot become a cloud: "
            "use particles, a volume, a metaball or a mesh"
        )
    return kind


# --------------------------------------------------------------------------- camera / budget


def _render_res(scene) -> float:
    r = scene.render
    return max(r.resolution_x, r.resolution_y) * r.resolution_percentage / 100.0


def view_width(scene, point, depsgraph=None) -> float | None:
    """World width of the render's larger side at ``point`` (None without a camera)."""
    cam = scene.camera
    if cam is None or cam.type != "CAMERA":
        return None
    cam = evaluated(cam, depsgraph)
    if cam.data.type == "ORTHO":
        return float(cam.data.ortho_scale)
    m = np.linalg.inv(readers.matrix(cam.matrix_world))
    depth = max(-float(readers.xform(m, np.asarray(point, float)[None])[0, 2]), 1e-6)
    return 2.0 * depth * math.tan(cam.data.angle / 2.0)


def pixel_world_size(scene, point, depsgraph=None) -> float | None:
    """World size of one render pixel at ``point`` (None without a camera)."""
    w, res = view_width(scene, point, depsgraph), _render_res(scene)
    return w / res if w and res > 0 else None


def resolve_signature(props, scene) -> str:
    """Hash of everything that decides the budget (not the camera: moving it needs no resample)."""
    r = scene.render
    vals = (
        props.source.name if props.source else "",
        props.source_kind,
        props.particle_system,
        props.density_grid,
        props.metaball_mode,
        props.budget_mode,
        props.budget,
        round(props.min_pixels, 6),
        props.max_metaballs,
        props.matrix_mode,
        r.resolution_x,
        r.resolution_y,
        r.resolution_percentage,
    )
    return hashlib.blake2b(repr(vals).encode(), digest_size=8).hexdigest()


def _particle_settings(props) -> tuple:
    """(count, size) of the cloud's particle system settings: a change measures again."""
    src = props.source
    systems = getattr(src, "particle_systems", None)
    if not systems:
        return ()
    psys = systems.get(props.particle_system) if props.particle_system else systems[0]
    return () if psys is None else (psys.settings.count, round(psys.settings.particle_size, 6))


def measure_signature(props) -> str:
    """Hash of what the stored measurement of the source depends on (not the frame)."""
    vals = (
        props.source.name if props.source else "",
        props.source_kind,
        props.particle_system,
        props.density_grid,
        round(props.density_threshold, 6),
        round(props.radius_scale, 6),
        _particle_settings(props),
    )
    return hashlib.blake2b(repr(vals).encode(), digest_size=8).hexdigest()


def needs_resolve(props, scene) -> bool:
    """A budget input changed since the last resolve (the camera and the frame are not inputs)."""
    if props.resolved_cap <= 0 or props.resolved_for != resolve_signature(props, scene):
        return True  # (no cap: a file from before the cap was stored)
    return bool(props.measured_for) and props.measured_for != measure_signature(props)


def measure(props, scene, depsgraph) -> None:
    """Read the source and the camera, and store what the budget needs."""
    src = props.source
    kind = detect_kind(src, props.source_kind)
    ext = READERS[kind].measure(src, depsgraph, props)
    props.measured_volume = ext.volume
    props.measured_count = ext.count
    props.measured_radius = ext.radius
    props.measured_view = view_width(scene, (ext.lo + ext.hi) / 2, depsgraph) or 0.0
    props.measured_extent = float(np.max(ext.hi - ext.lo)) if np.all(ext.hi >= ext.lo) else 1.0
    props.measured_for = measure_signature(props)


def cloud_budget(props, scene) -> budget.Budget:
    """The cloud's budget from its settings and the stored camera measurement."""
    res = _render_res(scene)
    px = props.measured_view / res if props.measured_view > 0 and res > 0 else None
    return budget.make_budget(
        props.budget_mode, props.budget, props.max_metaballs, props.min_pixels, px
    )


def resolve(props, scene, depsgraph, *, remeasure: bool = False) -> None:
    """Fix the cap, spacing and the matrix element size for this cloud.

    The source and camera are read only when ``remeasure`` (convert, refit) or when what the stored
    measurement depends on changed (another source, grid, threshold); otherwise this is a pure
    function of the stored measurement and the settings, whatever the current frame.
    """
    if remeasure or props.measured_for != measure_signature(props):
        measure(props, scene, depsgraph)
    kind = detect_kind(props.source, props.source_kind)
    b = cloud_budget(props, scene)
    props.resolved_cap = b.cap
    # the radius that keeps the cloud's extinction ratio (budget.detail_weights)
    props.resolved_ref_radius = budget.reference_radius(props.measured_volume, props.radius_scale)
    if kind == "PARTICLES":
        props.resolved_cap = budget.particle_cap(b, props.measured_count, props.measured_radius)
        props.resolved_spacing = 0.0
        props.resolved_ref_radius = props.measured_radius  # one metaball per particle: as set
    elif kind in ("VOLUME", "FLUID"):  # each frame picks its step (budget.volume_block)
        props.resolved_spacing = b.min_radius or 0.0
    else:
        props.resolved_spacing = budget.fill_spacing(props.measured_volume, b)
    res = _render_res(scene)
    px = props.measured_view / res if props.measured_view > 0 and res > 0 else None
    props.resolved_pixel_size = px if px else max(props.measured_extent, 1e-6) / 256.0
    props.resolved_for = resolve_signature(props, scene)


# --------------------------------------------------------------------------- sampling

#: per cloud (its ``session_uid``): (the key of what its sample depends on, the Sample); one entry
#: per cloud, dropped by :func:`forget` (lighting.forget: undo, bake) and on file load
_SAMPLES: dict[int, tuple[bytes, Sample]] = {}
#: source reads (reader ``read`` calls) per kind since the add-on loaded; tests check that a relight
#: where only a light moved reads nothing
READS: Counter = Counter()


#: cloud settings no reader uses (lighting, shader, bake, visibility): changing them reads nothing
NOT_READ_SETTINGS = frozenset((
    "hide_source", "live", "albedo", "extinction", "color", "phase_model", "direct_g", "diffuse_g",
    "diffuse_gain", "sample_depth", "phase_weight", "scale", "matrix_resolution",
    "cache_dir", "bake_start", "bake_end", "use_scene_range", "baked_start", "baked_end",
    "baked_settings", "baked_source", "bake_stale",
))


def _props_key(props) -> tuple:
    """The cloud's stored settings but :data:`NOT_READ_SETTINGS` (a new setting counts until it
    is listed there: a reader may use it): a change of one reads the source again."""
    out = []
    for p in props.bl_rna.properties:
        if p.identifier in NOT_READ_SETTINGS or p.type in ("POINTER", "COLLECTION"):
            continue
        v = getattr(props, p.identifier)
        out.append((p.identifier, tuple(v) if getattr(p, "is_array", False) else v))
    return tuple(out)


def _sample_key(reader, src, depsgraph, props, frame: int) -> bytes | None:
    """Hash of everything the cloud's sample depends on, or None (a reader without ``fill_key``:
    its read is the data, nothing to save)."""
    fill_key = getattr(reader, "fill_key", None)
    if fill_key is None:
        return None
    return input_key(fill_key(src, depsgraph, props, frame), src.name, _props_key(props))


def sample(props, depsgraph, frame: int, info: dict | None = None) -> Sample:
    """Read the cloud's source at the current (evaluated) frame; particles may give none.

    A reader with ``fill_key`` (metaball objects, volumes) is read only when that key or a cloud
    setting changed since the cloud's last sample: a relight where only a light moved reuses it.
    ``info`` (a dict, optional) gets ``source_cached`` (bool).
    """
    src = props.source
    if src is None:
        raise SourceError("has no source object (was it deleted?)")
    kind = detect_kind(src, props.source_kind)
    reader = READERS[kind]
    uid = props.id_data.session_uid
    key = _sample_key(reader, src, depsgraph, props, frame)
    hit = _SAMPLES.get(uid)
    cached = key is not None and hit is not None and hit[0] == key
    if info is not None:
        info["source_cached"] = cached
    if cached:
        return hit[1]
    _SAMPLES.pop(uid, None)
    smp = _read(reader, kind, src, depsgraph, props, frame)
    if key is not None:
        _SAMPLES[uid] = (key, smp)
    return smp


def _read(reader, kind, src, depsgraph, props, frame: int) -> Sample:
    READS[kind] += 1
    smp = reader.read(src, depsgraph, props, frame)
    if not len(smp):
        if kind == "PARTICLES":  # none alive yet: an empty cloud, filled as they are born
            return smp
        raise SourceError(f"Source '{src.name}' gives no metaballs at frame {frame}")
    bad = ~(smp.radii > 0)
    if bad.all():
        raise SourceError(
            f"Source '{src.name}' gives a zero-size cloud (all radii are 0; check the "
            "particle size or Radius Scale)"
        )
    if bad.any():  # drop zero-size particles, keep the rest
        smp = smp.subset(~bad)
    if properties.uses_density(props):
        return _per_unit_density(smp, kind, props)
    # a new Sample below: readers cache theirs
    if props.same_look_at_any_detail and not one_per_element(props, kind):
        w = smp.weights * budget.detail_weights(smp.radii, props.resolved_ref_radius)
        smp = dataclasses.replace(smp, weights=w)
    return smp


def one_per_element(props, kind: str) -> bool:
    """A metaball source drawn one metaball per element (no detail setting)."""
    return kind == "METABALL" and props.metaball_mode == "ELEMENTS"


def medium_cell(props, kind: str) -> str:
    """What each metaball of a cloud stands for (``budget.CELL_*``): a ball of its own size for
    a particle or metaball element, its lattice block for a fill."""
    if kind == "PARTICLES" or one_per_element(props, kind):
        return budget.CELL_BALL
    return budget.CELL_CUBE


def _per_unit_density(smp: Sample, kind: str, props) -> Sample:
    """The sample with each metaball's peak extinction from Density (extinction per unit) and the
    medium the metaball stands for: its lattice block, or for a particle or metaball element the
    ball of its size (``budget.cell_peak_density``), so the cloud's optical mass is Density x
    its volume at any budget. A sample with its material's optics has them already."""
    if smp.density is not None:
        return smp
    values = smp.weights  # the grid's values x Multiplier, 1 for the other kinds
    if kind in ("VOLUME", "FLUID"):  # the readers divide by Density Reference (older clouds')
        values = values * props.density_reference
    dens = budget.cell_peak_density(props.density * values, smp.radii, props.radius_scale,
                                    medium_cell(props, kind))
    return dataclasses.replace(smp, density=dens)  # a new Sample: readers cache theirs


def forget(cloud=None) -> None:
    """Drop the cached samples (every cloud's, or one cloud's)."""
    if cloud is None:
        _SAMPLES.clear()
    else:
        _SAMPLES.pop(cloud.session_uid, None)


def trigger_names(scene, srcs) -> set[str]:
    """Names of the objects whose change should relight clouds of ``srcs``: the sources, and
    the other members of a metaball source's family (Blender joins them into its surface)."""
    names = {s.name for s in srcs if s is not None}
    families = {metaball_reader.family_name(s.name) for s in srcs if s is not None and
                s.type == "META"}
    if families:
        names |= {o.name for o in scene.objects
                  if o.type == "META" and metaball_reader.family_name(o.name) in families}
    return names


def clear_caches() -> None:
    """Forget cached samples, VDB reads and mesh fills (on file load)."""
    forget()
    volume_reader.clear_cache()
    mesh_reader.clear_cache()
