"""What an artist would use: the same density field as an OpenVDB Volume in Blender 5.0, rendered
with Cycles volume path tracing and with EEVEE volumetrics.

Unit mapping (checked against Cycles' ``svm_node_principled_volume``, and by rendering):

* VDB float grid ``density`` = sigma_t in 1/world unit, sampled at voxel centres exactly like the
  Mitsuba grid (voxel = min sigma / 2.5). OpenVDB index (i, j, k) is a voxel centre; the grid's
  linear transform puts it at ``origin + (ijk + 0.5) * voxel``.
* Principled Volume: Density = 1 (x the ``density`` attribute), Color = (albedo, albedo, albedo),
  Absorption Color = black, Anisotropy = g. Cycles then uses sigma_s = density * Color and
  sigma_t = density * (Color + (1 - Color) * (1 - sqrt(AbsorptionColor))) = density, so
  extinction = the grid value and single-scattering albedo = Color = 0.99, HG phase with g.
* Sun lamp: strength 1 (W/m^2 = irradiance on a perpendicular surface, same as Mitsuba's
  ``directional`` irradiance 1), angle 0 (a delta light), its -Z axis = light travel.
* World black (or a constant colour = the sky radiance), film transparent so A = 1 - transmittance
  and RGB excludes the background, exactly like Mitsuba's ``hide_emitters`` + rgba.
* Cycles: unbiased volumes (``volume_biased`` False), volume_bounces = max_bounces = 64, no clamping,
  no denoising, no adaptive sampling, box pixel filter of width 1, light threshold 0.
* Output: OpenEXR float (linear, Standard view transform), read back with OpenEXR 3.5.

Run in its own process (bpy and Mitsuba bundle different native libraries):

    .venv-bench/bin/python -m benchmarks.refs.cycles_ref --clouds cumulus_a --suns all --spp 256
    .venv-bench/bin/python -m benchmarks.refs.cycles_ref --engine eevee --preset low,high
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time

import numpy as np

from . import cache, scene
from .clouds import CLOUD_NAMES, CUMULUS, Cloud, Grid, make_cloud, voxelize

RENDERER_VERSION = 1

EEVEE_PRESETS = {
    # Render samples, volumetric tile size (px), froxel depth samples, shadow samples, ray depth.
    "low": dict(taa_render_samples=16, volumetric_tile_size="8", volumetric_samples=64,
                volumetric_shadow_samples=16, volumetric_ray_depth=16),
    "high": dict(taa_render_samples=32, volumetric_tile_size="4", volumetric_samples=128,
                 volumetric_shadow_samples=32, volumetric_ray_depth=16),
}


def _bpy():
    os.environ.setdefault("BLENDER_USER_RESOURCES", os.path.join(tempfile.gettempdir(), "cm_bl_user"))
    import bpy

    return bpy


def _openvdb():
    bpy = _bpy()
    p = os.path.join(os.path.dirname(bpy.utils.system_resource("SCRIPTS")), "python/lib/python3.11/site-packages")
    if p not in sys.path:
        sys.path.append(p)
    import openvdb

    return openvdb


def write_vdb(grid: Grid, path: str) -> str:
    """Write the voxel grid as a VDB float grid named 'density' (index ijk = voxel centre)."""
    vdb = _openvdb()
    g = vdb.FloatGrid()
    arr = np.ascontiguousarray(np.transpose(grid.values, (2, 1, 0)), dtype=np.float32)  # [x, y, z]
    g.copyFromArray(arr, ijk=(0, 0, 0), tolerance=0.0)
    h = grid.voxel
    m = [[h, 0, 0, 0], [0, h, 0, 0], [0, 0, h, 0],
         [*(grid.origin + 0.5 * h).tolist(), 1.0]]  # translation in the last row
    g.transform = vdb.createLinearTransform(m)
    g.name = "density"
    g.gridClass = vdb.GridClass.FOG_VOLUME
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    vdb.write(path, grids=[g])
    return path


def _look_rotation(cam: scene.Camera):
    from mathutils import Matrix

    f, r, u = cam.basis()
    m = Matrix(((r[0], u[0], -f[0]), (r[1], u[1], -f[1]), (r[2], u[2], -f[2])))
    return m.to_euler()


def add_volume_medium(scene, vdb_path, name: str, *, albedo=0.99, g=0.85, density=1.0,
                      matrix=None):
    """A Volume object ``name`` reading ``vdb_path`` with a Principled Volume (the unit mapping
    above): extinction = ``density`` x the grid ``density``, single-scattering albedo, HG ``g``.
    Linked to ``scene`` (at ``matrix``, a world matrix, if given); returns the object. Shared
    with ``tools/lookdev.py``."""
    import bpy  # the caller has imported it (here: _bpy)

    vol = bpy.data.volumes.new(name)
    vol.filepath = str(vdb_path)
    vol.render.precision = "FULL"
    vol.render.clipping = 0.0
    ob = bpy.data.objects.new(name, vol)
    if matrix is not None:
        ob.matrix_world = matrix
    scene.collection.objects.link(ob)
    mat = bpy.data.materials.new(name)
    if mat.node_tree is None:  # 5.0 materials always have a tree; use_nodes is deprecated
        mat.use_nodes = True
    nt = mat.node_tree
    nt.nodes.clear()
    pv = nt.nodes.new("ShaderNodeVolumePrincipled")
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    nt.links.new(pv.outputs["Volume"], out.inputs["Volume"])
    pv.inputs["Color"].default_value = (albedo, albedo, albedo, 1.0)
    pv.inputs["Absorption Color"].default_value = (0.0, 0.0, 0.0, 1.0)
    pv.inputs["Density"].default_value = float(density)
    pv.inputs["Density Attribute"].default_value = "density"
    pv.inputs["Anisotropy"].default_value = float(g)
    vol.materials.append(mat)
    return ob


def build_scene(vdb_path: str, sun_dir, cam: scene.Camera, *, albedo=0.99, g=0.85, sky=None,
                sun_strength=1.0, clip=(0.01, 1e4)):
    bpy = _bpy()
    from mathutils import Vector

    bpy.ops.wm.read_factory_settings(use_empty=True)
    sc = bpy.context.scene
    # world
    world = bpy.data.worlds.new("World")
    sc.world = world
    world.use_nodes = True
    bg = world.node_tree.nodes["Background"]
    bg.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
    bg.inputs["Strength"].default_value = float(sky or 0.0)
    add_volume_medium(sc, vdb_path, "cloud", albedo=albedo, g=g)
    # sun
    ld = bpy.data.lights.new("sun", "SUN")
    ld.energy = float(sun_strength)
    ld.angle = 0.0
    ld.use_shadow = True
    lo = bpy.data.objects.new("sun", ld)
    lo.rotation_euler = Vector((-np.asarray(sun_dir, dtype=float)).tolist()).to_track_quat("Z", "Y").to_euler()
    sc.collection.objects.link(lo)
    # camera
    cd = bpy.data.cameras.new("cam")
    cd.sensor_fit = "HORIZONTAL"
    if cam.is_ortho:
        cd.type = "ORTHO"
        cd.ortho_scale = cam.ortho_width
    else:
        cd.type = "PERSP"
        cd.lens_unit = "FOV"
        cd.angle = math.radians(cam.fov_deg)
    cd.clip_start, cd.clip_end = clip
    co = bpy.data.objects.new("cam", cd)
    co.location = cam.position
    co.rotation_euler = _look_rotation(cam)
    sc.collection.objects.link(co)
    sc.camera = co
    # output
    r = sc.render
    r.resolution_x, r.resolution_y, r.resolution_percentage = cam.width, cam.height, 100
    r.film_transparent = True
    r.image_settings.file_format = "OPEN_EXR"
    r.image_settings.color_depth = "32"
    r.image_settings.color_mode = "RGBA"
    sc.view_settings.view_transform = "Standard"
    sc.view_settings.look = "None"
    sc.view_settings.exposure = 0.0
    sc.view_settings.gamma = 1.0
    return sc


def configure_unbiased_cycles(sc, spp, seed, max_bounces=64):
    """Cycles as the truth: CPU, unbiased volumes, ``max_bounces`` (volume) bounces, no clamping,
    denoising, adaptive sampling or light threshold. Shared with ``tools/lookdev.py``."""
    sc.render.engine = "CYCLES"
    c = sc.cycles
    c.device = "CPU"
    c.samples = int(spp)
    c.use_adaptive_sampling = False
    c.use_denoising = False
    c.seed = int(seed)
    c.max_bounces = int(max_bounces)
    c.volume_bounces = int(max_bounces)
    c.transparent_max_bounces = 64
    c.sample_clamp_direct = 0.0
    c.sample_clamp_indirect = 0.0
    c.light_sampling_threshold = 0.0
    c.volume_biased = False


def _configure_cycles(sc, spp, seed, max_bounces):
    """The study's Cycles: the unbiased settings, a box pixel filter of width 1, volume
    bounces only, no glossy blur or volume guiding."""
    configure_unbiased_cycles(sc, spp, seed, max_bounces)
    c = sc.cycles
    c.pixel_filter_type = "BOX"
    c.filter_width = 1.0
    c.diffuse_bounces = c.glossy_bounces = c.transmission_bounces = 0
    c.blur_glossy = 0.0
    c.use_volume_guiding = False
    sc.render.threads_mode = "AUTO"


def _configure_eevee(sc, preset: dict, sun_obj_name="sun"):
    sc.render.engine = "BLENDER_EEVEE"
    e = sc.eevee
    e.use_shadows = True
    e.use_volumetric_shadows = True
    for k, v in preset.items():
        setattr(e, k, v)
    e.volumetric_start = 0.1
    e.volumetric_end = 100.0
    e.use_volume_custom_range = False
    e.clamp_volume_direct = 0.0
    e.clamp_volume_indirect = 0.0
    e.volumetric_light_clamp = 0.0


EEVEE_ORTHO_DISTANCE = 400.0


def eevee_camera(cloud: Cloud, cam: scene.Camera):
    """Camera and clip range used for EEVEE.

    EEVEE's volumetric sun shadows come out black with an orthographic camera in bpy 5.0.1
    (checked here: RGB exactly 0 with shadows on, correct alpha), so an orthographic study view is
    replaced by a pinhole camera 400 units away with the same frame at the cloud's centre plane
    (the cloud is ~7 units deep, so magnification varies by < 1 % front to back). The clip range
    is fitted to the cloud so EEVEE's froxel slices are spent on it.
    """
    lo, hi = cloud.bounds(3.0)
    radius = float(np.linalg.norm(hi - lo)) / 2
    f, _, _ = cam.basis()
    if cam.is_ortho:
        D = EEVEE_ORTHO_DISTANCE
        tgt = np.asarray(cam.look_at, dtype=float)
        pos = tuple((tgt - D * f).tolist())
        fov = math.degrees(2 * math.atan(cam.ortho_width / 2 / D))
        cam = scene.Camera(pos, cam.look_at, cam.up, cam.width, cam.height, None, fov)
    dist = float(np.dot((lo + hi) / 2 - np.asarray(cam.position), f))
    return cam, (max(dist - radius, 0.01), dist + radius)


def _render_to_array(sc) -> np.ndarray:
    bpy = _bpy()
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "r.exr")
        sc.render.filepath = path
        bpy.ops.render.render(write_still=True)
        return scene.load_exr(path)


def render(cloud: Cloud, sun_dir, cam: scene.Camera, *, engine="cycles", spp=64, seed=0,
           preset="low", max_bounces=64, grid: Grid | None = None, vdb_path=None, **kw):
    """Render (H, W, 4) linear RGBA. Returns (rgba, seconds of bpy.ops.render.render)."""
    grid = grid or voxelize(cloud)
    tmp = None
    if vdb_path is None:
        tmp = tempfile.TemporaryDirectory()
        vdb_path = write_vdb(grid, os.path.join(tmp.name, "cloud.vdb"))
    if engine == "eevee":
        cam, kw["clip"] = eevee_camera(cloud, cam)
    sc = build_scene(vdb_path, sun_dir, cam, **kw)
    if engine == "cycles":
        _configure_cycles(sc, spp, seed, max_bounces)
    elif engine == "eevee":
        _configure_eevee(sc, EEVEE_PRESETS[preset] if isinstance(preset, str) else preset)
    else:
        raise ValueError(engine)
    t, c0 = time.perf_counter(), time.process_time()
    img = _render_to_array(sc)
    dt = time.perf_counter() - t
    render.last_cpu_s = time.process_time() - c0
    if tmp is not None:
        tmp.cleanup()
    return img, dt


def reference(cloud_name: str, sun="above", *, engine="cycles", camera="ortho", width=256, spp=256,
              preset="low", albedo=0.99, g=0.85, sky=None, max_bounces=64, two_seeds=True,
              use_cache=True, out_dir=None, verbose=True) -> dict:
    """Cached Cycles (two half-spp seeds, averaged, with noise) or EEVEE (one render) image."""
    bpy = _bpy()
    cloud = make_cloud(cloud_name)
    sun_dir = scene.sun_direction(sun)
    sun_name = sun if isinstance(sun, str) else "custom"
    cam = scene.study_camera(cloud, width=width, kind=camera)
    spec = {"renderer": engine, "version": RENDERER_VERSION, "blender": bpy.app.version_string,
            "cloud": cloud_name, "digest": cloud.digest(), "sun_name": sun_name, "sun": sun_dir,
            "camera": cam.key(), "albedo": albedo, "g": g, "sky": sky}
    if engine == "cycles":
        spec.update(spp=spp, max_bounces=max_bounces, two_seeds=two_seeds)
    else:
        spec.update(preset=EEVEE_PRESETS[preset] if isinstance(preset, str) else preset)
    hit = cache.load(engine, spec) if use_cache else None
    if hit is not None:
        arrays, meta = hit
        res = dict(rgba=arrays["rgba"], meta=meta, **{k: arrays[k] for k in ("half_a", "half_b") if k in arrays})
    else:
        grid = voxelize(cloud)
        with tempfile.TemporaryDirectory() as d:
            vdb = write_vdb(grid, os.path.join(d, "cloud.vdb"))
            kw = dict(grid=grid, vdb_path=vdb, albedo=albedo, g=g, sky=sky)
            meta = {"cloud": cloud_name, "sun_name": sun_name, "sun": sun_dir.tolist(), "camera": cam.key(),
                    "engine": engine, "voxel": grid.voxel, "grid_xyz": list(grid.shape_xyz)}
            arrays = {}
            if engine == "cycles" and two_seeds:
                a, ta = render(cloud, sun_dir, cam, engine="cycles", spp=spp // 2, seed=1,
                               max_bounces=max_bounces, **kw)
                ca = render.last_cpu_s
                b, tb = render(cloud, sun_dir, cam, engine="cycles", spp=spp // 2, seed=2,
                               max_bounces=max_bounces, **kw)
                rgba = 0.5 * (a + b)
                arrays.update(half_a=a, half_b=b)
                meta.update(spp=spp, time_render_s=ta + tb, noise=scene.two_seed_noise(a, b))
                meta["cpu_render_s"] = ca + render.last_cpu_s
            elif engine == "cycles":
                rgba, t = render(cloud, sun_dir, cam, engine="cycles", spp=spp, seed=1,
                                 max_bounces=max_bounces, **kw)
                meta.update(spp=spp, time_render_s=t, cpu_render_s=render.last_cpu_s)
            else:
                rgba, t = render(cloud, sun_dir, cam, engine="eevee", preset=preset, **kw)
                meta.update(preset=preset, time_render_s=t, cpu_render_s=render.last_cpu_s)
            meta["load_avg_1min"] = os.getloadavg()[0]
        arrays["rgba"] = rgba
        cache.store(engine, spec, arrays, meta)
        res = dict(meta=meta, **arrays)
    if out_dir:
        tag = f"{spp}spp" if engine == "cycles" else preset
        stem = os.path.join(out_dir, f"{engine}_{cloud_name}_{sun_name}_{camera}_{tag}")
        scene.save_exr(stem + ".exr", res["rgba"])
        scene.save_png(stem + ".png", res["rgba"])
    if verbose:
        m = res["meta"]
        nz = m.get("noise", {}).get("combined_rms_rel")
        print(f"{engine} {cloud_name:10s} {sun_name:6s} {camera:5s} "
              f"{'spp=' + str(spp) if engine == 'cycles' else preset} t={m['time_render_s']:.1f}s "
              + (f"noise={nz:.4f} " if nz is not None else "")
              + f"mean={float(res['rgba'][..., :3].mean()):.4f}" + (" [cache]" if hit else ""), flush=True)
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--engine", default="cycles", choices=["cycles", "eevee"])
    ap.add_argument("--clouds", default="cumulus")
    ap.add_argument("--suns", default="all")
    ap.add_argument("--camera", default="ortho", choices=["ortho", "persp"])
    ap.add_argument("--spp", default="256", help="comma list (Cycles)")
    ap.add_argument("--preset", default="low,high", help="comma list of " + ",".join(EEVEE_PRESETS))
    ap.add_argument("--width", type=int, default=256)
    ap.add_argument("--one-seed", action="store_true", help="Cycles: one render, no noise estimate")
    ap.add_argument("--sky", type=float, default=None)
    ap.add_argument("--no-cache", action="store_true")
    ap.add_argument("--out", default="out/refs")
    args = ap.parse_args(argv)
    clouds = {"cumulus": CUMULUS, "all": CLOUD_NAMES}.get(args.clouds, tuple(args.clouds.split(",")))
    suns = tuple(scene.SUNS) if args.suns == "all" else tuple(args.suns.split(","))
    settings = ([int(s) for s in args.spp.split(",")] if args.engine == "cycles"
                else args.preset.split(","))
    summary = []
    for c in clouds:
        for s in suns:
            for st in settings:
                kw = dict(spp=st) if args.engine == "cycles" else dict(preset=st)
                r = reference(c, s, engine=args.engine, camera=args.camera, width=args.width, sky=args.sky,
                              two_seeds=not args.one_seed, use_cache=not args.no_cache, out_dir=args.out, **kw)
                summary.append(r["meta"])
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, f"{args.engine}_summary.json"), "w") as f:
        json.dump(summary, f, indent=1)


if __name__ == "__main__":
    main()
