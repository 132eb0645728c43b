"""Shared by the sample scenes and ``tools/render.py``: a private Blender user folder, the add-on
enabled, and small scene builders (camera, sun, sky, render settings, sources).

Import this module *before* ``bpy`` when you want the private user folder: Blender reads
``BLENDER_USER_RESOURCES`` once, when ``bpy`` is first imported.
"""

from __future__ import annotations

import atexit
import math
import os
import shutil
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EXT_ID = "cloudmatrix"
EXT_MODULE = f"bl_ext.user_default.{EXT_ID}"
#: marks an extension folder that ``ensure_addon`` copied from the source tree (refreshed each run)
SOURCE_MARK = ".cloudmatrix_source_copy"

#: the throwaway user folder made here (None: the caller chose its own, which is kept)
OWN_USER_DIR = None


def remove_own_user_folder() -> None:
    """Delete the user folder this module made (also call it before an ``os._exit``)."""
    if OWN_USER_DIR:
        shutil.rmtree(OWN_USER_DIR, ignore_errors=True)


if "BLENDER_USER_RESOURCES" not in os.environ and "bpy" not in sys.modules:
    # keep installs out of ~/.config/blender; a caller may set its own folder first
    OWN_USER_DIR = os.environ["BLENDER_USER_RESOURCES"] = tempfile.mkdtemp(prefix="cloudmatrix-user-")
    atexit.register(remove_own_user_folder)

import bpy  # noqa: E402
import numpy as np  # noqa: E402

if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import extension_files  # noqa: E402

# --------------------------------------------------------------------------- the add-on


def _copy_source(dst: Path) -> None:
    """The working tree's extension code into ``dst`` (a manifest without wheels: the venv that
    runs bpy already has OpenEXR)."""
    if dst.exists():
        shutil.rmtree(dst)
    dst.mkdir(parents=True)
    extension_files.copy_code(dst)
    text = (ROOT / "blender_manifest.toml").read_text()
    manifest = extension_files.manifest_text(text, [extension_files.host_platform()], [])
    (dst / "blender_manifest.toml").write_text(manifest)
    (dst / SOURCE_MARK).write_text(str(ROOT))


def ensure_addon(zip_path: str | os.PathLike | None = None):
    """Enable the CloudMatrix extension and return its module.

    - already enabled: nothing to do;
    - ``zip_path`` given: install that extension zip into the user folder's ``user_default`` repo;
    - installed in the user folder (e.g. from a zip earlier): enable it;
    - otherwise: copy the extension code of this working tree into the user folder and enable it.
    """
    import addon_utils

    if EXT_MODULE in sys.modules and hasattr(bpy.types.Object, "cloudmatrix"):
        return sys.modules[EXT_MODULE]
    repo = Path(bpy.utils.user_resource("EXTENSIONS", path="user_default", create=True))
    dst = repo / EXT_ID
    if zip_path is not None:
        res = bpy.ops.extensions.package_install_files(
            filepath=str(zip_path), repo="user_default", enable_on_install=True)
        if res != {"FINISHED"}:
            raise RuntimeError(f"installing {zip_path} failed: {res}")
    else:
        if not (dst / "blender_manifest.toml").is_file() or (dst / SOURCE_MARK).is_file():
            _copy_source(dst)
        addon_utils.enable(EXT_MODULE, default_set=True, handle_error=_raise)
    if EXT_MODULE not in sys.modules or not hasattr(bpy.types.Object, "cloudmatrix"):
        raise RuntimeError(f"the CloudMatrix extension did not register ({EXT_MODULE})")
    return sys.modules[EXT_MODULE]


def _raise(ex):
    raise ex


# --------------------------------------------------------------------------- scene builders


def empty_scene(name: str):
    """A fresh file with one empty scene called ``name`` (no default cube, camera or light)."""
    bpy.ops.wm.read_homefile(app_template="", use_empty=True)
    scene = bpy.context.scene
    scene.name = name
    for ob in list(bpy.data.objects):
        bpy.data.objects.remove(ob)
    return scene


def look_at(ob, target) -> None:
    from mathutils import Vector

    d = Vector(target) - ob.location
    ob.rotation_euler = d.to_track_quat("-Z", "Y").to_euler()


def add_camera(scene, location, target, lens=35.0, clip_end=1000.0):
    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    cam.data.lens = lens
    cam.data.clip_end = clip_end
    cam.location = location
    look_at(cam, target)
    scene.collection.objects.link(cam)
    scene.camera = cam
    return cam


def sun_rotation(azimuth_deg: float, elevation_deg: float):
    """Euler rotation of a Sun light that shines *from* this azimuth (0 = from -Y, the camera side
    of the samples; 90 = from +X) and elevation above the horizon."""
    from mathutils import Vector

    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    to_sun = Vector((math.sin(az) * math.cos(el), -math.cos(az) * math.cos(el), math.sin(el)))
    return to_sun.to_track_quat("Z", "Y").to_euler()


def add_sun(scene, azimuth_deg, elevation_deg, energy=1.0, color=(1.0, 1.0, 1.0), name="Sun"):
    """A Sun light of strength ``energy`` (W/m^2, as Cycles reads it). The samples' strengths are
    4 pi times the ones they were tuned with before lights entered the core divided by 4 pi
    (blender/lighting.PHASE_SPHERE), so they look as they did."""
    data = bpy.data.lights.new(name, "SUN")
    data.energy = energy
    data.color = color
    data.use_shadow = False
    ob = bpy.data.objects.new(name, data)
    ob.rotation_euler = sun_rotation(azimuth_deg, elevation_deg)
    scene.collection.objects.link(ob)
    return ob


#: the world's light probe resolution (EEVEE's smallest): nothing in the samples is lit by it
WORLD_PROBE = "128"


def set_sky(scene, zenith, horizon, ambient=None, ambient_strength=1.0):
    """World: a vertical gradient from ``horizon`` to ``zenith`` (linear RGB). The clouds' ambient
    term is set explicitly (CUSTOM) to ``ambient`` (default: the mean of the two colours), because
    a node-driven world colour cannot be read back as one colour."""
    world = bpy.data.worlds.new(f"{scene.name} Sky")
    scene.world = world
    # EEVEE extracts the world's light probe again at every render (at the default 1024, 3 of
    # the demo frame's 20 CPU seconds); the billboards are emission only and the sky behind them
    # is drawn from this shader, so the smallest probe renders the same image (docs/lookdev.md)
    world.probe_resolution = WORLD_PROBE
    nt = world.node_tree
    nt.nodes.clear()
    coord = nt.nodes.new("ShaderNodeTexCoord")
    sep = nt.nodes.new("ShaderNodeSeparateXYZ")
    ramp = nt.nodes.new("ShaderNodeValToRGB")
    bg = nt.nodes.new("ShaderNodeBackground")
    out = nt.nodes.new("ShaderNodeOutputWorld")
    nt.links.new(coord.outputs["Generated"], sep.inputs[0])
    nt.links.new(sep.outputs["Z"], ramp.inputs["Fac"])
    el = ramp.color_ramp.elements
    el[0].position, el[0].color = 0.0, (*horizon, 1.0)
    el[1].position, el[1].color = 0.55, (*zenith, 1.0)
    nt.links.new(ramp.outputs["Color"], bg.inputs["Color"])
    nt.links.new(bg.outputs["Background"], out.inputs["Surface"])
    world.color = tuple(0.5 * (np.asarray(zenith) + np.asarray(horizon)))
    sp = scene.cloudmatrix
    sp.ambient_mode = "CUSTOM"
    sp.ambient_color = tuple(ambient) if ambient is not None else tuple(world.color)
    sp.ambient_strength = ambient_strength
    return world


def render_settings(scene, size=(480, 270), samples=4, exposure=0.0, look="AgX - Base Contrast"):
    """EEVEE with few samples and no shadows: billboards need neither (they cast no shadow and
    their self-shading comes from the first pass)."""
    r = scene.render
    r.engine = "BLENDER_EEVEE"
    r.resolution_x, r.resolution_y = size
    r.resolution_percentage = 100
    r.film_transparent = False
    r.use_persistent_data = False
    scene.eevee.taa_render_samples = samples
    scene.eevee.taa_samples = max(samples, 8)
    scene.eevee.use_shadows = False
    scene.view_settings.view_transform = "AgX"
    try:
        scene.view_settings.look = look
    except TypeError:
        pass
    scene.view_settings.exposure = exposure
    # Cycles as a check renders the same billboards: give it enough transparent bounces
    scene.cycles.transparent_max_bounces = 256
    scene.cycles.samples = max(samples, 16)


#: ``--quick`` builds a tenth of the metaballs, each ten times the volume (the same cloud, coarser)
QUICK_FEWER = 10


def sample_size(n: int, radius: float, quick: bool) -> tuple[int, float]:
    """Metaball count and mean radius of a sample cloud, thinned for ``--quick``."""
    return (n // QUICK_FEWER, radius * QUICK_FEWER ** (1 / 3)) if quick else (n, radius)


def sample_render(scene, quick: bool, *, animated: bool) -> None:
    """The samples' render settings: stills 640 x 360 and animations 480 x 270, both at 2 EEVEE
    samples (the sunset's FLIP against converged Cycles 0.0309 at 2 against 0.0310 at 4, 0.0338
    at 1: its small clouds' edges alias; docs/lookdev.md); ``--quick`` 96 x 54 at 1."""
    size, samples = ((480, 270), 2) if animated else ((640, 360), 2)
    render_settings(scene, size=(96, 54) if quick else size, samples=1 if quick else samples)


def metaball_object(scene, name, centers, radii, *, resolution=2.0, hidden=True):
    """A Blender metaball object with one ball element per row of ``centers`` (world space, at
    the object origin). ``radii`` are the *element* radii. ``hidden``: not drawn or rendered as
    itself (a coarse polygonisation only, for picking it in the viewport)."""
    mb = bpy.data.metaballs.new(name)
    mb.resolution = resolution
    mb.render_resolution = resolution
    for c, r in zip(np.asarray(centers, float), np.asarray(radii, float), strict=True):
        el = mb.elements.new()
        el.co = tuple(c)
        el.radius = float(r)
    ob = bpy.data.objects.new(name, mb)
    scene.collection.objects.link(ob)
    if hidden:
        ob.hide_render = True
        ob.display_type = "BOUNDS"
    return ob


def invisible_in_render(ob) -> None:
    """Keep ``ob`` in the render's dependency graph (its animation is evaluated there) but let no
    ray see it. "Disable in Renders" (``hide_render``) would drop it from the render's graph."""
    for attr in ("visible_camera", "visible_shadow", "visible_diffuse", "visible_glossy",
                 "visible_transmission", "visible_volume_scatter"):
        setattr(ob, attr, False)


def linear_keys(*ids) -> None:
    """Linear interpolation on every keyframe of these IDs' actions (and their data's)."""
    for id_ in ids:
        for owner in (id_, getattr(id_, "data", None)):
            ad = getattr(owner, "animation_data", None)
            if ad is None or ad.action is None:
                continue
            for fc in _fcurves(ad):
                for kp in fc.keyframe_points:
                    kp.interpolation = "LINEAR"


def _fcurves(ad):
    """F-curves of an animation's action, for layered (5.0) and legacy actions."""
    act = ad.action
    if hasattr(act, "layers") and len(act.layers):
        slot = ad.action_slot
        for layer in act.layers:
            for strip in layer.strips:
                bag = strip.channelbag(slot) if slot is not None else None
                if bag is not None:
                    yield from bag.fcurves
    else:
        yield from getattr(act, "fcurves", ())


def elements_cloud(scene, name, centers, radii, **settings):
    """A metaball object with one element per metaball, converted in ELEMENTS mode (one billboard
    per element, radius ``0.6 x`` the element radius, so elements get ``radii / 0.6``).

    Converted with its first element only, then filled: ``cloudmatrix.convert`` takes no settings
    and its default FILL mode samples the metaball field at cost (grid points x elements), which
    for 24 000 elements takes minutes and gigabytes.
    """
    centers, radii = np.asarray(centers, float), np.asarray(radii, float) / 0.6
    lo, hi = centers.min(0), centers.max(0)
    # a stand-in element as big as the cloud: cheap to fill, then made the first metaball
    src = metaball_object(scene, name, [(lo + hi) / 2], [float(np.max(hi - lo)) / 2])
    cloud = convert(src)
    els = src.data.elements
    els[0].co, els[0].radius = tuple(centers[0]), float(radii[0])
    for ctr, r in zip(centers[1:], radii[1:], strict=True):
        el = els.new()
        el.co = tuple(ctr)
        el.radius = float(r)
    settings = {"source_kind": "METABALL", "metaball_mode": "ELEMENTS", **settings}
    relight(cloud, **settings)
    return src, cloud


def relight(cloud, **settings):
    for k, v in settings.items():
        setattr(cloud.cloudmatrix, k, v)
    for ob in bpy.context.view_layer.objects:
        ob.select_set(ob == cloud)
    bpy.context.view_layer.objects.active = cloud
    if bpy.ops.cloudmatrix.relight(refit=True) != {"FINISHED"}:
        raise RuntimeError(f"relight {cloud.name} failed")


#: the optics settings of clouds saved before Density, which some samples still give: an
#: extinction ratio per metaball at the sample's own budget
LEGACY_OPTICS = ("extinction", "albedo", "density_reference")


def convert(source, **settings):
    """``cloudmatrix.convert`` on ``source``; then set cloud properties and relight once.
    :data:`LEGACY_OPTICS` are set on the cloud as a file saved before Density reads them and
    turned into Density and Color by *Use Density and Color* (the same look at this budget)."""
    res = bpy.ops.cloudmatrix.convert(source=source.name)
    if res != {"FINISHED"}:
        raise RuntimeError(f"convert {source.name}: {res}")
    cloud = bpy.data.objects[f"{source.name} Cloud"]
    legacy = any(k in settings for k in LEGACY_OPTICS)
    if legacy:
        settings = {"optics_version": 0, **settings}
    if settings:
        relight(cloud, **settings)
    if legacy and bpy.ops.cloudmatrix.use_density() != {"FINISHED"}:
        raise RuntimeError(f"Use Density and Color on {cloud.name} failed")
    return cloud


# --------------------------------------------------------------------------- clouds from fields


def openvdb():
    """Blender's bundled ``openvdb`` module (OpenVDB 12; see /work BLENDER_FACTS "Volumes")."""
    try:
        import openvdb as vdb
    except ImportError:
        scripts = bpy.utils.system_resource("SCRIPTS")
        py = f"python{sys.version_info.major}.{sys.version_info.minor}"
        sys.path.append(os.path.join(os.path.dirname(scripts), "python", "lib", py, "site-packages"))
        import openvdb as vdb
    return vdb


def write_vdb(path, values, origin, voxel: float, name: str = "density") -> Path:
    """A float grid ``values`` [x, y, z] as a VDB file; voxel ijk is centred at
    ``origin + ijk * voxel`` (world units)."""
    vdb = openvdb()
    grid = vdb.FloatGrid()
    grid.copyFromArray(np.ascontiguousarray(values, dtype=np.float32), ijk=(0, 0, 0),
                       tolerance=0.0)
    grid.name = name
    grid.gridClass = vdb.GridClass.FOG_VOLUME
    m = np.eye(4) * voxel
    m[3, :] = (*np.asarray(origin, dtype=float), 1.0)  # openvdb: translation in the last row
    grid.transform = vdb.createLinearTransform(m.tolist())
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    vdb.write(str(path), grids=[grid])
    return path


def field_volume(scene, name, shape, out_dir, *, voxel: float, frames=None):
    """A Volume object ``name`` reading ``shape``'s density (a ``cloudmatrix.shapes`` field, in
    extinction per world unit) from VDB files next to the .blend: one file, or with ``frames``
    (first, last) one file a frame, the field at t = frame - first. Hidden from rays."""
    out_dir = Path(out_dir).resolve()
    folder = out_dir / f"{name.lower().replace(' ', '_')}_vdb"
    ts = [0.0] if frames is None else [float(f - frames[0]) for f in range(frames[0], frames[1] + 1)]
    lo = hi = None
    if frames is not None:  # one box for every frame, so the voxels stay put
        boxes = [shape.bounds(t) for t in ts]
        lo, hi = np.min([b[0] for b in boxes], 0), np.max([b[1] for b in boxes], 0)
    paths = []
    for i, t in enumerate(ts):
        values, origin = shape.grid(voxel, t, lo, hi)
        f = (frames[0] + i) if frames is not None else 1
        paths.append(write_vdb(folder / f"{folder.name}_{f:04d}.vdb", values, origin, voxel))
    vol = bpy.data.volumes.new(name)
    vol.filepath = str(paths[0])
    if frames is not None:
        vol.is_sequence = True
        vol.frame_start = frames[0]
        vol.frame_duration = frames[1] - frames[0] + 1
    ob = bpy.data.objects.new(name, vol)
    scene.collection.objects.link(ob)
    invisible_in_render(ob)
    return ob


def field_cloud(scene, name, shape, out_dir, *, voxel, budget, albedo=0.99, frames=None,
                convert_frame=None, **settings):
    """``shape`` as a VDB-backed Volume converted to a cloud of about ``budget`` metaballs whose
    extinction is the field's: the VDB holds sigma_t per world unit, so Density 1 (Cycles'
    meaning, at any budget). ``convert_frame``: the frame whose volume sets the lattice spacing
    (the largest, so the fixed budget holds on every frame)."""
    ob = field_volume(scene, name, shape, out_dir, voxel=voxel, frames=frames)
    scene.frame_set(convert_frame or scene.frame_current)
    settings.pop("extinction", None)  # (an extinction ratio: Density 1 replaces it)
    cloud = convert(ob, budget_mode="FIXED", budget=budget, density=1.0,
                    color=(albedo, albedo, albedo), density_threshold=0.02, **settings)
    scene.frame_set(scene.frame_start)
    return cloud


def cloud_radii(cloud) -> np.ndarray:
    att = cloud.data.attributes["cm_radius"]
    out = np.zeros(len(att.data), np.float32)
    att.data.foreach_get("value", out)
    return out


def save(out_dir, name: str) -> Path:
    out = Path(out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{name}.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path), compress=True, relative_remap=True)
    return path


def main(module, argv=None) -> Path:
    """CLI shared by the scene scripts: ``python -m sample_scenes.NAME OUT_DIR [--quick]``."""
    import argparse

    ap = argparse.ArgumentParser(description=module.TITLE)
    ap.add_argument("out_dir", type=Path, help="folder for the .blend (and its side files)")
    ap.add_argument("--quick", action="store_true", help="few metaballs, tiny image (tests)")
    ap.add_argument("--zip", help="install this extension zip instead of the source tree")
    args = ap.parse_args(argv)
    ensure_addon(args.zip)
    path = module.build(args.out_dir, quick=args.quick)
    print(f"saved {path}")
    return path
