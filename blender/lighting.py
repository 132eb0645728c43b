"""Lights and ambient from the scene -> ``cm`` lights; the first pass; per-point attributes.

:func:`update_cloud` is the one entry point (operators, frame handler, live relight, bake): it reads
the bake cache when valid, otherwise samples the source and runs ``cm.first_pass`` -- each step only
when its inputs changed, so a camera-only move costs a few hashes and no first pass.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import time
from dataclasses import dataclass

import bpy
import numpy as np

from .. import cloudmatrix as cm
from ..cloudmatrix import budget, optics, volume_optics
from . import bake, material_optics, nodes, properties, sources
from .sources import SourceError

#: Cycles stops at this many transparent surfaces; a cloud stacks many billboards per pixel
MIN_TRANSPARENT_BOUNCES = 64
#: runtime statistics per cloud name (not saved): count, matrix, ms, status, frame
STATS: dict[str, dict] = {}
#: what each cloud was last computed from, per cloud session_uid
_STATE: dict[int, dict] = {}


def _digest(vals) -> str:
    return hashlib.blake2b(repr(vals).encode(), digest_size=12).hexdigest()


def _r(v, n=6):
    return tuple(round(float(x), n) for x in v)


# --------------------------------------------------------------------------- lights


def _evaluated(ob, depsgraph):
    return ob.evaluated_get(depsgraph) if depsgraph is not None else ob


#: The core's phase functions average 1 over the sphere (cm.shade: a light of irradiance E gives a
#: metaball albedo * E * phase), while a medium scatters E * p with p integrating to 1, i.e.
#: phase / (4 pi) (benchmarks/evaluate.py compares the core's images / 4 pi with path tracing).
#: A light enters the core as E / (4 pi); sky light needs no factor (a uniform sky of radiance L
#: scatters albedo * L). Measured against Cycles on a converted Quick Smoke: docs/sources.md.
PHASE_SPHERE = 4.0 * math.pi


def gather_lights(scene, depsgraph=None):
    """([cm light], signature) for the Sun and Point lights that count (``use_light``, renderable).

    Sun: direction = light travel (local -Z), strength E = irradiance (W/m^2).
    Point: power P, irradiance P / (4 pi d^2) at distance d, as in Blender.
    Each enters the core divided by PHASE_SPHERE (see there), so the cloud is as bright as
    Cycles renders the same medium. Spot and Area lights are skipped (listed in the panel as not
    supported).
    """
    rows = _light_rows(scene, depsgraph)
    return _cm_lights(rows), _lights_signature(rows)


def _light_rows(scene, depsgraph):
    """(type, name, direction or position, intensity, colour) of each light that counts, as
    :func:`gather_lights` reads them (a baked frame needs only their signature)."""
    rows = []
    for ob in sorted(scene.objects, key=lambda o: o.name):
        if ob.type != "LIGHT" or not ob.cloudmatrix.use_light or ob.hide_render:
            continue
        ev = _evaluated(ob, depsgraph)
        data = ev.data
        m = np.array(ev.matrix_world, dtype=np.float64)
        color = tuple(float(c) for c in data.color)
        if data.type == "SUN":
            d = -m[:3, 2]
            d = d / max(np.linalg.norm(d), 1e-12)
            rows.append(("SUN", ob.name, d, float(data.energy) / PHASE_SPHERE, color))
        elif data.type == "POINT":
            inten = float(data.energy) / (4.0 * math.pi) / PHASE_SPHERE
            rows.append(("POINT", ob.name, m[:3, 3], inten, color))
    return rows


def _cm_lights(rows) -> list:
    return [cm.DirectionalLight(direction=tuple(v), intensity=i, color=c) if kind == "SUN"
            else cm.PointLight(position=tuple(v), intensity=i, color=c)
            for kind, _name, v, i, c in rows]


def _lights_signature(rows) -> tuple:
    return tuple((kind, name, _r(v), round(i, 6), _r(c)) for kind, name, v, i, c in rows)


def world_ambient(scene):
    """(colour RGB, strength) of the world background: Background node if unlinked, else world.color."""
    w = scene.world
    if w is None:
        return (0.0, 0.0, 0.0), 0.0
    col, strength = tuple(w.color), 1.0
    nt = w.node_tree
    if nt is not None:
        for n in nt.nodes:
            if n.type == "BACKGROUND" and n.outputs[0].is_linked:
                if not n.inputs["Color"].is_linked:
                    col = tuple(n.inputs["Color"].default_value)[:3]
                if not n.inputs["Strength"].is_linked:
                    strength = float(n.inputs["Strength"].default_value)
                break
    return col, strength


def gather_ambient(scene):
    """(cm.Ambient or None, signature)."""
    row = _ambient_row(scene)
    return _cm_ambient(row), _ambient_signature(row)


def _ambient_row(scene):
    """(colour, intensity) of the sky light, or None."""
    sp = scene.cloudmatrix
    if sp.ambient_mode == "NONE" or sp.ambient_strength <= 0:
        return None
    if sp.ambient_mode == "CUSTOM":
        col, strength = tuple(sp.ambient_color), 1.0
    else:
        col, strength = world_ambient(scene)
    inten = strength * sp.ambient_strength
    if inten <= 0 or max(col) <= 0:
        return None
    return col, inten


def _cm_ambient(row):
    return None if row is None else cm.Ambient(intensity=row[1],
                                               color=tuple(float(c) for c in row[0]))


def _ambient_signature(row) -> tuple:
    return ("NONE",) if row is None else (_r(row[0]), round(row[1], 6))


def source_optics(props):
    """The optics a volume or fluid cloud takes from its source's material (a
    ``volume_optics.VolumeOptics``), or None where it uses its own settings."""
    if props.source is None or props.source_kind not in ("AUTO", "VOLUME", "FLUID"):
        return None
    if sources.detect_kind(props.source, props.source_kind) not in ("VOLUME", "FLUID"):
        return None
    return material_optics.cloud_optics(props)[0]


def cloud_albedo(props) -> float:
    """The cloud's grey albedo (what the first pass scatters on): its source material's where it
    takes the material's optics, else the luminance of its Color (Albedo for a cloud saved
    before Color)."""
    opt = source_optics(props)
    if opt is not None:
        return float(opt.albedo)
    if properties.uses_density(props):
        return optics.albedo_and_tint(props.color)[0]
    return float(props.albedo)


def cloud_tint(props) -> np.ndarray:
    """(3,) the colour of the cloud's albedo at luminance 1 (``cm.optics.albedo_and_tint``): the
    light a metaball scatters is tinted by it, the first pass itself carries the grey albedo
    (docs/sources.md, *Density and Color*). White for a cloud saved before Color."""
    if not properties.uses_density(props):
        return np.ones(3)
    return _albedo_tint(props)[1]


def _albedo_tint(props) -> tuple[float, np.ndarray]:
    """(:func:`cloud_albedo`, :func:`cloud_tint`) of a cloud that uses Density and Color, its
    source's optics and its Color read once."""
    opt = source_optics(props)
    if opt is not None:
        return float(opt.albedo), np.asarray(opt.tint, np.float64)
    return optics.albedo_and_tint(props.color)


def multiple_scattering_model():
    """The first-pass preset's multiple-scattering model (``cm.presets.PHYSICAL_FIRST_PASS``'s
    ``multiple_scattering``), or None while the preset is the split model."""
    return cm.presets.PHYSICAL_FIRST_PASS.get("multiple_scattering")


_NEUTRAL_PHASE = {"split": 0.0, "multiple": 0.0, "direct_g": 0.0, "diffuse_g": 0.0,
                  "diffuse_gain": 0.0, "peak_g": 0.0, "sample_depth": 1.0, "phase_weight": 0.0}


def phase_settings(props) -> dict:
    """Pass-two settings of a cloud: the phase model and what it uses (unused ones neutral, so
    a change there neither relights nor invalidates a bake). A source material's anisotropy
    sets the split model's lobes (``volume_optics.split_lobes``). The Physical model is the
    preset's: multiple scattering (``multiple`` 1, the medium's g = ``direct_g``, the
    solve's too) once the preset has it, else the split model."""
    if props.phase_model != "SPLIT":
        return {**_NEUTRAL_PHASE, "phase_weight": float(props.phase_weight)}
    direct_g, diffuse_g = float(props.direct_g), float(props.diffuse_g)
    opt = source_optics(props)
    if opt is not None:
        direct_g, diffuse_g = volume_optics.split_lobes(
            opt.g, properties.SPLIT_DIRECT_G, properties.SPLIT_DIFFUSE_G)
    physical = {**_NEUTRAL_PHASE, "split": 1.0, "direct_g": direct_g,
                "sample_depth": float(props.sample_depth)}
    ms = multiple_scattering_model()
    if ms is None:
        return {**physical, "diffuse_g": diffuse_g, "diffuse_gain": float(props.diffuse_gain)}
    return {**physical, "multiple": 1.0, "peak_g": float(ms.peak_g)}


def settings_signature(props) -> tuple:
    ph = phase_settings(props)
    # Density and Color enter only for clouds that use them: an older file keeps its signature
    # (and with it its baked frames)
    new = ()
    if properties.uses_density(props):
        albedo, tint = _albedo_tint(props)
        new = ((props.optics_version, round(props.density, 6), _r(tint), round(albedo, 6)),)
    return new + (
        round(props.albedo, 6),
        round(props.extinction, 6),
        props.phase_model,
        tuple(round(ph[k], 6) for k in sorted(ph)),
        round(props.scale, 6),
        props.matrix_mode,
        props.matrix_resolution,
        round(props.resolved_pixel_size, 9),
    )


# --------------------------------------------------------------------------- attributes


#: (width, foreach key) of the point attribute types written
_TYPES = {"FLOAT": (1, "value"), "FLOAT_VECTOR": (3, "vector"), "FLOAT_COLOR": (4, "color")}


def _set_attr(mesh, name: str, arr: np.ndarray, dtype: str) -> None:
    _write_attr(mesh.attributes, len(mesh.vertices), name, arr, dtype)


def _write_attr(attrs, n: int, name: str, arr: np.ndarray, dtype: str) -> None:
    """``arr`` as the point attribute ``name`` of ``dtype`` (one of another type or domain is
    replaced) of a mesh of ``n`` vertices whose ``attributes`` are ``attrs``."""
    arr = np.ascontiguousarray(arr, dtype=np.float32)
    width, key = _TYPES[dtype]
    if arr.size != n * width:
        raise ValueError(f"attribute {name}: expected {n} x {width} values, got shape {arr.shape}")
    a = attrs.get(name)
    if a is None or a.data_type != dtype or a.domain != "POINT":
        if a is not None:
            attrs.remove(a)
        a = attrs.new(name, dtype, "POINT")
    a.data.foreach_set(key, arr.reshape(-1))


def get_attr(mesh, name: str, width: int) -> np.ndarray:
    n = len(mesh.vertices)
    a = mesh.attributes.get(name)
    out = np.zeros(n * width, np.float32)
    if a is not None and n:
        a.data.foreach_get("value" if width == 1 else "vector", out)
    return out.reshape(n, width) if width > 1 else out


def _cloud_matrix(cloud, depsgraph=None, inverted=False) -> np.ndarray:
    """The cloud's world matrix as evaluated (an animation render does not update the original),
    or its inverse (mathutils': numpy's 4x4 inverse cost milliseconds on a busy machine)."""
    m = _evaluated(cloud, depsgraph).matrix_world
    return np.array(m.inverted_safe() if inverted else m, dtype=np.float64)


def _positions(mesh):
    """The mesh's ``position`` attribute: its ``foreach_set/get`` is a plain copy, while
    ``mesh.vertices.foreach_set("co")`` goes vertex by vertex (14 ms against 0.02 ms at 24k)."""
    return mesh.attributes["position"].data


def cloud_constants(props) -> dict:
    """The per-cloud constants of the shader (``nodes.CLOUD_CONSTANTS``) from a cloud's settings."""
    ph = phase_settings(props)
    return {
        "cm_albedo": cloud_albedo(props),
        "cm_phase": ph["phase_weight"],
        "cm_split": ph["split"],
        "cm_multiple": ph["multiple"],
        "cm_g_direct": ph["direct_g"],
        "cm_g_diffuse": ph["diffuse_g"],
        "cm_diffuse_gain": ph["diffuse_gain"],
        "cm_peak_g": ph["peak_g"],
    }


def sync_constants() -> None:
    """Every cloud's modifier inputs from its settings (on load, and after a group rebuild: an
    input it had no old value for starts at its socket default). Changes nothing where they
    already agree."""
    for ob in bpy.data.objects:
        if ob.type == "MESH" and ob.cloudmatrix.is_cloud and not ob.library:
            nodes.set_constants(ob, cloud_constants(ob.cloudmatrix))


def write_cloud(cloud, arrays: dict, depsgraph=None) -> None:
    """Write a full cloud state: the positions and every ``nodes.POINT_*`` attribute; the
    per-cloud constants go to the modifier (``nodes.set_constants``). Positions are ``P`` (N, 3)
    in world space, or where there is no ``P`` (a baked frame) ``co``, float32 in the cloud's
    space as the mesh holds them; from ``P`` the written ``co`` is added to ``arrays`` (what a
    bake stores). A baked frame's ``view`` and packs (``bake.view_packs``: what the group stored
    at the bake, for that view) are written too and the modifier told the view
    (``nodes.set_baked_view``); without them any packs left on the mesh are removed. The mark
    of the billboards a render culls (``nodes.HIDDEN``, the old points') is removed: the next
    render's frame finds them again (``culling``)."""
    mesh = cloud.data
    attrs = mesh.attributes
    for name in (*nodes.OBSOLETE_POINT_FLOATS, nodes.HIDDEN):  # a version-2 file's per-point
        if name in attrs:  # constants; the culled billboards of the points written before
            attrs.remove(attrs[name])
    if "P" in arrays:
        pw = np.asarray(arrays["P"], np.float64).reshape(-1, 3)
        inv = _cloud_matrix(cloud, depsgraph, inverted=True)
        arrays["co"] = (pw @ inv[:3, :3].T + inv[:3, 3]).astype(np.float32)
    local = np.ascontiguousarray(arrays["co"], np.float32).reshape(-1, 3)
    n = len(local)
    if len(mesh.vertices) != n:
        mesh.clear_geometry()
        mesh.vertices.add(n)
    if n:  # an empty mesh has no position attribute
        attrs["position"].data.foreach_set("vector", local.reshape(-1))
    for name, dtype in _POINT_TYPES:
        _write_attr(attrs, n, name, arrays[name], dtype)
    view = arrays.get("view")
    for name in nodes.PACKS:  # a baked frame's (bake.view_packs: RGBA), else none
        if view is not None:
            _write_attr(attrs, n, name, arrays[name], "FLOAT_COLOR")
        elif name in attrs:
            attrs.remove(attrs[name])
    _set_modifier(cloud, view)
    mesh.update()


_POINT_TYPES = ([(name, "FLOAT") for name in nodes.POINT_FLOATS]
                + [(name, "FLOAT_VECTOR") for name in nodes.POINT_VECTORS])


def _set_modifier(cloud, view) -> None:
    """The modifier's constants (``nodes.set_constants``) and the view of the packs the points
    carry (``nodes.set_baked_view``; None: the group evaluates them). Each frame of a playback
    asks the same: they are set again only where the constants, the view, the modifier or its
    group differ from what was last set on it here (:func:`forget`, on undo and load, forgets)."""
    consts = cloud_constants(cloud.cloudmatrix)
    state = _STATE.setdefault(cloud.session_uid, {})
    if state.get("modifier") == _modifier_key(cloud, consts, view):
        return
    nodes.set_constants(cloud, consts)
    nodes.set_baked_view(cloud, None if view is None else (view[:3], view[3:]))
    state["modifier"] = _modifier_key(cloud, consts, view)
    _resync_after_rebuild()


#: the group build (``nodes.group_builds``) every cloud's constants were last set for
_SYNCED_BUILD = [0]


def _resync_after_rebuild() -> None:
    """After a group rebuild set every cloud's constants from its settings. The rebuild carries
    each modifier's values itself (``nodes.ensure_group``), so this changes nothing (and tags
    nothing) but where an input had no old value to carry (new or renamed in this version,
    deleted by the user: ``nodes.REBUILD_NOTES``), which got the socket's default; only the
    cloud's settings know its value there. The baked views are not carried: the group evaluates
    the packs until each cloud's next write sets its view anew."""
    if _SYNCED_BUILD[0] != nodes.group_builds():
        _SYNCED_BUILD[0] = nodes.group_builds()
        sync_constants()


def _modifier_key(cloud, consts: dict, view) -> tuple:
    mod = cloud.modifiers.get(nodes.MODIFIER_NAME)
    group = None if mod is None else mod.node_group
    return (tuple(consts.values()), None if view is None else tuple(float(v) for v in view),
            None if mod is None else mod.as_pointer(), None if group is None else group.as_pointer(),
            nodes.group_builds())


def read_cloud(cloud, depsgraph=None) -> dict:
    """The cloud's current state as arrays (inverse of :func:`write_cloud`): ``P`` in world
    space and ``co`` as the mesh holds it."""
    mesh = cloud.data
    n = len(mesh.vertices)
    co = np.zeros(n * 3, np.float32)
    if n:
        _positions(mesh).foreach_get("vector", co)
    m = _cloud_matrix(cloud, depsgraph)
    co = co.reshape(n, 3)
    out = {"P": (co.astype(np.float64) @ m[:3, :3].T + m[:3, 3]).astype(np.float32), "co": co}
    for name in nodes.POINT_FLOATS:
        out[name] = get_attr(mesh, name, 1)
    for name in nodes.POINT_VECTORS:
        out[name] = get_attr(mesh, name, 3)
    return out


def empty_arrays() -> dict:
    """A cloud state with no points (particles not born yet)."""
    out = {"P": np.zeros((0, 3))}
    out.update({name: np.zeros(0) for name in nodes.POINT_FLOATS})
    out.update({name: np.zeros((0, 3)) for name in nodes.POINT_VECTORS})
    return out


# --------------------------------------------------------------------------- first pass


def pixel_size_for(props, centers, radii, extent: float | None = None) -> float:
    """The matrix pixel size; ``extent`` (the metaballs' largest box side) when known."""
    if extent is None:
        lo = (centers - radii[:, None]).min(0)
        hi = (centers + radii[:, None]).max(0)
        extent = float(np.max(hi - lo))
    extent = max(extent, 1e-9)
    if props.matrix_mode == "CUSTOM" or props.resolved_pixel_size <= 0:
        px = extent / props.matrix_resolution
    else:  # the camera's pixel, finer where the metaballs are smaller than the matrix's element
        px = budget.matrix_pixel_size(props.resolved_pixel_size, props.scale, radii)
    return max(px, extent * props.scale / 4096.0)  # keep the matrix at most 4096 elements wide


def first_pass_inputs(props, smp: sources.Sample) -> tuple[cm.Metaballs, dict]:
    """(metaballs, keyword arguments of ``cm.first_pass``) for a cloud's sample, as the add-on
    lights it (benchmarks run the core's reference loop on the same inputs)."""
    w = np.clip(smp.weights, 0.0, None)
    albedo = cloud_albedo(props) if smp.albedo is None else smp.albedo  # the source's material
    mb = cm.Metaballs(smp.centers, smp.radii, extinction=props.extinction, albedo=albedo)
    if smp.density is not None:  # extinction per unit from the source's material
        mb = cm.Metaballs(smp.centers, smp.radii, density=smp.density, albedo=albedo)
    elif np.any(w != 1.0):  # weighted (volumes): optical depth scales with the density
        mb = cm.Metaballs(smp.centers, smp.radii, density=mb.density * w, albedo=albedo)
    ph = phase_settings(props)
    # the physical model's first pass (cm.presets) with the cloud's sample depth; Rayleigh: the
    # paper's plain first pass
    model = cm.presets.PHYSICAL_FIRST_PASS if ph["split"] > 0 else {"direct": False}
    kwargs = {
        **model,
        "pixel_size": pixel_size_for(props, smp.centers, smp.radii, smp.extent()),
        "scale": props.scale,
        "sample_depth": ph["sample_depth"],
    }
    if ph["multiple"] > 0:  # the solve scatters with the cloud's anisotropy, as its shader
        kwargs["multiple_scattering"] = dataclasses.replace(kwargs["multiple_scattering"],
                                                            g=ph["direct_g"])
    return mb, kwargs


def light_cloud(props, smp: sources.Sample, lights, ambient, timings=None) -> tuple[dict, object]:
    """Run the first pass on a sample: (arrays for :func:`write_cloud`, cm result).

    ``timings`` (a dict, optional) gets ``first_pass_ms`` and ``pack_ms``.
    """
    t0 = time.perf_counter()
    mb, kwargs = first_pass_inputs(props, smp)
    res = cm.first_pass(mb, lights, ambient=ambient, **kwargs)
    t1 = time.perf_counter()
    pa = cm.point_attributes(res, mb)
    tint = cloud_tint(props).astype(np.float32)  # albedo x tint = the cloud's Color
    arrays = {
        "P": smp.centers,
        "cm_radius": pa.radius,
        "cm_tau": pa.tau,
        "cm_light": pa.light * tint,
        "cm_direct": pa.direct * tint,
        "cm_light_dir": pa.light_dir,
        "cm_ambient": pa.ambient * tint,
        "cm_light_grad": pa.light_grad,
        "cm_beam_extra": pa.beam_extra * tint,
        "cm_scattered": pa.scattered * tint,
        "cm_scattered_flux": pa.scattered_flux,  # a mean direction: its length counts, no tint
        "cm_beam_grad": pa.beam_grad,  # a log gradient: no tint
        "cm_peak_grad": pa.peak_grad,  # the forward peak's log gradient: no tint
    }
    if timings is not None:
        timings["first_pass_ms"] = (t1 - t0) * 1e3
        timings["pack_ms"] = (time.perf_counter() - t1) * 1e3
    return arrays, res


# --------------------------------------------------------------------------- orchestration


class CloudError(ValueError):
    """A cloud that cannot be updated; the message names the cloud and the problem."""


@dataclass
class CloudUpdate:
    """What :func:`update_cloud` did: ``outcome`` 'cache' (read the bake), 'relit' (first pass) or
    'skipped' (nothing changed); ``signature`` the frame signature (:func:`frame_signature`);
    ``arrays`` the cloud state the mesh holds now (:func:`write_cloud`'s input, with ``co``;
    world ``P`` only where relit; None when skipped); ``first_pass_ms`` what the first pass took (0 unless relit)."""

    outcome: str
    signature: str
    arrays: dict | None = None
    first_pass_ms: float = 0.0


def frame_signature(cloud, scene, depsgraph):
    """(lights, ambient, signature string) that decides whether a cached frame is valid."""
    rows, sky, sig = frame_key(cloud, scene, depsgraph)
    return _cm_lights(rows), _cm_ambient(sky), sig


def frame_key(cloud, scene, depsgraph):
    """(light rows, sky row, :func:`frame_signature`'s signature): the lights as read, the core's
    lights built from them only where the frame is relit (:func:`_cm_lights`, :func:`_cm_ambient`)."""
    props = cloud.cloudmatrix
    rows, sky = _light_rows(scene, depsgraph), _ambient_row(scene)
    lsig, asig = _lights_signature(rows), _ambient_signature(sky)
    src = props.source.name if props.source else ""
    sig = _digest(
        (
            src,
            sources.resolve_signature(props, scene),
            settings_signature(props),
            round(props.radius_scale, 6),
            round(props.density_reference, 6),
            round(props.density_threshold, 6),
            (round(props.grid_multiplier, 6), source_optics(props)),  # a bake follows the material
            lsig,
            asig,
            _r(_cloud_matrix(cloud, depsgraph).ravel()),
        )
    )
    return rows, sky, sig


def _live_status(cloud, lights) -> str:
    stale = bake.PROBLEMS.get(cloud.name)
    if stale:
        return stale
    return "ok" if lights else "no Sun/Point light counts: ambient only"


def update_cloud(cloud, scene, depsgraph=None, *, force=False, use_cache=True,
                 refit=False) -> CloudUpdate:
    """Bring one cloud up to date for the scene's current frame.

    Returns what was done and written (:class:`CloudUpdate`). Raises :class:`CloudError` naming
    the cloud.
    """
    props = cloud.cloudmatrix
    frame = scene.frame_current
    stats = STATS.setdefault(cloud.name, {})
    t0 = time.perf_counter()
    try:
        if props.source is None:
            raise SourceError("its source object was deleted or never set")
        if refit or sources.needs_resolve(props, scene):
            sources.resolve(props, scene, depsgraph, remeasure=refit)
        rows, sky, sig = frame_key(cloud, scene, depsgraph)
        state = _STATE.setdefault(cloud.session_uid, {})
        if force:  # a relight sets the modifier anew (and rebuilds a group a user broke)
            state.pop("modifier", None)

        bake.PROBLEMS.pop(cloud.name, None)
        if use_cache:
            arrays = bake.read_frame(cloud, frame, sig)
            if arrays is not None:
                if force or state.get("key") != ("cache", frame, sig):
                    write_cloud(cloud, arrays, depsgraph)
                    state["key"] = ("cache", frame, sig)
                stats.update(
                    count=len(arrays["co"]),
                    status=f"baked frame {frame}",
                    frame=frame,
                    cache_ms=(time.perf_counter() - t0) * 1e3,
                )
                return CloudUpdate("cache", sig, arrays)

        t_src = time.perf_counter()
        timings = {}  # source_cached: the sample of the last relight, reused (sources.sample)
        smp = sources.sample(props, depsgraph, frame, timings)
        key = (smp.key(), sig)
        if not force and state.get("key") == key:
            return CloudUpdate("skipped", sig)
        timings["source_ms"] = (time.perf_counter() - t_src) * 1e3
        if not len(smp):  # particles not born yet: an empty cloud until they are
            arrays = empty_arrays()
            write_cloud(cloud, arrays, depsgraph)
            state["key"] = key
            stats.update(count=0, matrix="-", ms=0.0, status=f"no particles alive at frame "
                         f"{frame}", frame=frame)
            return CloudUpdate("relit", sig, arrays)
        lights = _cm_lights(rows)
        arrays, res = light_cloud(props, smp, lights, _cm_ambient(sky), timings)
        t_write = time.perf_counter()
        write_cloud(cloud, arrays, depsgraph)
        timings["write_ms"] = (time.perf_counter() - t_write) * 1e3
        state["key"] = key
        ms = float(res.timings.get("total", timings["first_pass_ms"]))
        stats.update(
            count=len(smp),
            note=smp.note,
            matrix="x".join(str(v) for v in res.matrix_shape),
            ms=ms,
            kernel=res.kernel,
            status=_live_status(cloud, lights),
            frame=frame,
            total_ms=(time.perf_counter() - t0) * 1e3,
            **timings,
        )
        return CloudUpdate("relit", sig, arrays, ms)
    except (SourceError, ValueError) as e:
        msg = f"Cloud '{cloud.name}': {e}"
        stats.update(status=msg, frame=frame)
        raise CloudError(msg) from e


def clouds(scene):
    return [ob for ob in scene.objects if ob.type == "MESH" and ob.cloudmatrix.is_cloud]


def forget(cloud=None) -> None:
    """Drop cached state (all clouds, or one) so the next update recomputes."""
    if cloud is None:
        _STATE.clear()
    else:
        _STATE.pop(cloud.session_uid, None)
    sources.forget(cloud)  # the cached source samples too


def set_default_optics(props, depsgraph=None, frame: int = 1) -> None:
    """A new cloud's Density and Color: its source's volume material's where it has a readable
    one (particles: none), else the Density that gives a metaball at the reference detail
    (``budget.reference_radius``; a particle or metaball element at its own size) the extinction
    ratio of the former defaults (``budget.default_density``): it looks as Convert made it before,
    now at any detail."""
    kind = sources.detect_kind(props.source, props.source_kind)
    opt = None
    if kind != "PARTICLES":
        opt = material_optics.optics_of(material_optics.source_material(props.source))[0]
    if opt is not None:
        props.density = opt.density
        props.color = tuple(np.clip(opt.albedo * np.asarray(opt.tint), 0.0, 1.0))
        return
    ref = props.resolved_ref_radius
    if sources.one_per_element(props, kind):  # the elements' own size
        ref = float(np.median(sources.sample(props, depsgraph, frame).radii))
    props.density = budget.default_density(ref, props.radius_scale, sources.medium_cell(props, kind))


def switch_to_density(cloud) -> None:
    """Give a cloud saved before Density (``optics_version`` 0) Density and Color with the look it
    has at its current detail: Color its grey Albedo; Density the extinction per unit whose
    metaballs of today's size (the median ``cm_radius``; with Same Look at Any Detail its
    reference radius) have its Extinction ratio, divided by a volume's Density Reference. No
    change for a cloud that has them already."""
    props = cloud.cloudmatrix
    if properties.uses_density(props):
        return
    kind = sources.detect_kind(props.source, props.source_kind)
    radii = get_attr(cloud.data, "cm_radius", 1)
    ref = props.resolved_ref_radius
    same_look = props.same_look_at_any_detail and not sources.one_per_element(props, kind)
    if not (same_look and ref > 0) and len(radii):
        ref = float(np.median(radii))
    density = budget.default_density(ref, props.radius_scale, sources.medium_cell(props, kind),
                                     props.extinction)
    if kind in ("VOLUME", "FLUID"):
        density /= props.density_reference
    props.density = density
    props.color = (props.albedo,) * 3
    props.optics_version = properties.OPTICS_VERSION


def make_cloud(
    context,
    source,
    kind: str,
    particle_system: str = "",
    metaball_mode: str = "AUTO",
    hide_source: bool = False,
    settings: dict | None = None,
) -> bpy.types.Object:
    """Create a cloud object for ``source``, set up and lit; raises CloudError.

    ``metaball_mode`` (metaball sources): FILL, ELEMENTS, or AUTO (ELEMENTS above
    ``sources.FILL_MAX_ELEMENTS`` elements). ``hide_source``: the cloud's *Hide Source* on
    (``source_visibility``: every engine and the viewport, reversible; it stays evaluated).
    """
    scene = context.scene
    kind = sources.detect_kind(source, kind)
    mesh = bpy.data.meshes.new(f"{source.name} Cloud")
    cloud = bpy.data.objects.new(f"{source.name} Cloud", mesh)
    colls = source.users_collection
    coll = colls[0] if colls and not colls[0].library else scene.collection
    coll.objects.link(cloud)
    props = cloud.cloudmatrix
    props.is_cloud = True
    props.source = source
    props.source_kind = kind
    props.particle_system = particle_system
    if metaball_mode == "AUTO":
        many = sources.metaball_elements_count(source) > sources.FILL_MAX_ELEMENTS
        metaball_mode = "ELEMENTS" if many else "FILL"
    props.metaball_mode = metaball_mode
    for name, value in (settings or {}).items():  # e.g. the grid, multiplier, material toggle
        setattr(props, name, value)
    props.bake_start, props.bake_end = scene.frame_start, scene.frame_end
    cloud.visible_shadow = False
    mesh.materials.append(nodes.ensure_material())
    nodes.ensure_modifier(cloud)
    cycles = getattr(scene, "cycles", None)
    if cycles is not None and cycles.transparent_max_bounces < MIN_TRANSPARENT_BOUNCES:
        cycles.transparent_max_bounces = MIN_TRANSPARENT_BOUNCES  # deep billboard stacks
    depsgraph = context.evaluated_depsgraph_get()
    try:
        props.optics_version = properties.OPTICS_VERSION  # Density and Color
        sources.resolve(props, scene, depsgraph, remeasure=True)
        set_default_optics(props, depsgraph, scene.frame_current)
        update_cloud(cloud, scene, depsgraph, force=True)
    except SourceError as e:
        name = cloud.name
        bpy.data.objects.remove(cloud)
        bpy.data.meshes.remove(mesh)
        raise CloudError(f"Cloud '{name}': {e}") from e
    except CloudError:
        bpy.data.objects.remove(cloud)
        bpy.data.meshes.remove(mesh)
        raise
    props.hide_source = hide_source
    return cloud
