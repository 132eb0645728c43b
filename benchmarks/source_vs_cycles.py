"""Converted sources in EEVEE against Cycles renders of the sources themselves (issue 9, item 3).

    .venv/bin/python benchmarks/source_vs_cycles.py [--samples 256] [--size 160x120] [--quick]

Three cases at the same camera, sun and uniform sky, each rendered twice: Cycles path tracing of
the *source* (the Quick Smoke domain or the fog Volume object with its own material; volume and
total bounces 64, not Cycles' default of 0 volume bounces) and EEVEE of the CloudMatrix cloud
converted from it with default settings (the material drives the optics):

- ``smoke``: Quick Smoke on a sphere, baked (Modular cache, resolution 48), frame 30; the
  material as Quick Smoke makes it (Principled Volume, density 5, colour 0.5, anisotropy 0);
- ``smoke_d1``: the same frame with the material's density set to 1;
- ``fog``: a fog VDB (the smoke sample's puff, sample_scenes/smoke.py) with a Principled Volume
  (density 1, colour 0.8, anisotropy 0.3).

Figures (film transparent, linear light): coverage = share of pixels with alpha > 0.05; mean
brightness = mean Rec. 709 luminance of the premultiplied RGB over the frame. Writes
``docs/images/source_vs_cycles_<case>.png`` (Cycles left, CloudMatrix right, over the sky colour)
and ``docs/source_vs_cycles.json``; docs/sources.md shows them.

Mantaflow cannot bake in the PyPI bpy module as shipped: this script applies the test-only
workaround of tests/blender/mantaflow_workaround.py (Blender internals; never in the add-on) and
leaves with ``os._exit`` because a process that ran a fluid domain aborts at exit.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "blender"))

from sample_scenes import _common as common  # noqa: E402  (sets the private user folder, bpy)

# isort: split
import bpy  # noqa: E402
import numpy as np  # noqa: E402

SKY = (0.16, 0.2, 0.28)
SUN = dict(azimuth_deg=50.0, elevation_deg=35.0, energy=3.0)
LUMA = np.array([0.2126, 0.7152, 0.0722])
#: the cloud as shipped, and as the add-on lit it before its 4 pi fix (the sun's strength x 4 pi;
#: blender/lighting.PHASE_SPHERE, docs/sources.md)
SUN_SCALES = {"shipped": 1.0, "before_fix": 4.0 * np.pi}


def base_scene(name: str, target, distance: float, lens=50.0):
    scene = common.empty_scene(name)
    cam_loc = (target[0], target[1] - distance, target[2] + 0.15 * distance)
    common.add_camera(scene, cam_loc, target, lens=lens)
    sun = common.add_sun(scene, **SUN)
    sun.data.use_shadow = True  # Cycles: the volume shadows itself (billboards cast none anyway)
    world = bpy.data.worlds.new("Sky")
    world.color = SKY
    nt = world.node_tree
    if nt is not None:
        bg = next(n for n in nt.nodes if n.type == "BACKGROUND")
        bg.inputs["Color"].default_value = (*SKY, 1.0)
        bg.inputs["Strength"].default_value = 1.0
    scene.world = world
    scene.cloudmatrix.ambient_mode = "WORLD"
    return scene


def smoke_source(scene, workdir: Path, frame: int, res: int):
    bpy.ops.mesh.primitive_uv_sphere_add(radius=0.5, location=(0.0, 0.0, 0.0))
    emitter = bpy.context.active_object
    bpy.ops.object.quick_smoke()
    domain = next(o for o in bpy.data.objects if o.modifiers.get("Fluid") and o is not emitter)
    ds = domain.modifiers["Fluid"].domain_settings
    ds.resolution_max = res
    ds.cache_directory = str(workdir / "smoke_cache")
    ds.cache_type = "MODULAR"
    ds.cache_frame_start, ds.cache_frame_end = 1, frame
    with bpy.context.temp_override(object=domain, active_object=domain):
        assert bpy.ops.fluid.bake_data() == {"FINISHED"}
    emitter.hide_render = True  # Quick Smoke leaves the emitter visible: keep it out of both
    scene.frame_set(frame)
    return domain


def fog_source(scene, workdir: Path):
    from sample_scenes import smoke as smoke_sample

    path = smoke_sample.write_vdb_sequence(workdir / "fog", [1])[0]
    vol = bpy.data.volumes.new("Fog")
    vol.filepath = str(path)
    ob = bpy.data.objects.new("Fog", vol)
    scene.collection.objects.link(ob)
    mat = bpy.data.materials.new("Fog Material")
    tree = mat.node_tree
    tree.nodes.clear()
    out = tree.nodes.new("ShaderNodeOutputMaterial")
    pv = tree.nodes.new("ShaderNodeVolumePrincipled")
    pv.inputs["Density"].default_value = 1.0
    pv.inputs["Color"].default_value = (0.8, 0.8, 0.8, 1.0)
    pv.inputs["Anisotropy"].default_value = 0.3
    tree.links.new(pv.outputs["Volume"], out.inputs["Volume"])
    vol.materials.append(mat)
    bpy.context.view_layer.update()
    return ob


def settings(scene, size, engine: str, samples: int) -> None:
    r = scene.render
    r.engine = engine
    r.resolution_x, r.resolution_y = size
    r.resolution_percentage = 100
    r.film_transparent = True
    r.image_settings.file_format = "OPEN_EXR"
    r.image_settings.color_depth = "32"
    scene.view_settings.view_transform = "Standard"
    if engine == "CYCLES":
        c = scene.cycles
        c.device = "CPU"
        c.samples = samples
        c.use_adaptive_sampling = False
        c.use_denoising = False
        c.seed = 1
        c.volume_bounces = 64  # Cycles' default 0 is single scattering only
        c.max_bounces = 64
        c.transparent_max_bounces = 64
    else:
        scene.eevee.taa_render_samples = samples
        scene.eevee.use_shadows = False


def render(scene, path: Path) -> np.ndarray:
    import OpenEXR

    scene.render.filepath = str(path)
    bpy.ops.render.render(write_still=True)
    return np.array(OpenEXR.File(str(path)).channels()["RGBA"].pixels, np.float64)


def figures(img: np.ndarray) -> dict:
    return {
        "coverage": float((img[..., 3] > 0.05).mean()),
        "brightness": float((img[..., :3] @ LUMA).mean()),
        "alpha_sum": float(img[..., 3].sum()),
    }


def show(img: np.ndarray) -> np.ndarray:
    """Premultiplied linear RGBA over the sky colour, sRGB-encoded 8-bit."""
    rgb = img[..., :3] + (1.0 - img[..., 3:4]) * np.asarray(SKY)
    rgb = np.clip(rgb, 0.0, 1.0)
    srgb = np.where(rgb <= 0.0031308, 12.92 * rgb, 1.055 * rgb ** (1 / 2.4) - 0.055)
    return (srgb * 255 + 0.5).astype(np.uint8)


def side_by_side(images, path: Path, title: str) -> None:
    from PIL import Image, ImageDraw

    labels = ("Cycles: source", "CloudMatrix", "CloudMatrix before the 4 pi fix")
    h, w = images[0].shape[:2]
    scale, gap = 2, 6
    sheet = Image.new("RGB", (len(images) * (w * scale + gap) - gap, h * scale + 18), (255,) * 3)
    for i, (img, label) in enumerate(zip(images, labels, strict=False)):
        tile = Image.fromarray(show(img)).resize((w * scale, h * scale), Image.NEAREST)
        sheet.paste(tile, (i * (w * scale + gap), 18))
        ImageDraw.Draw(sheet).text((i * (w * scale + gap) + 4, 3), f"{label} ({title})",
                                   fill=(0, 0, 0))
    path.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(path)


def compare(scene, source, cloud, size, samples, eevee_samples, work: Path, case: str) -> dict:
    """Cycles of the source (cloud hidden) and EEVEE of the cloud (source hidden), same camera;
    the cloud once as shipped and once as before the 4 pi fix (see SUN_SCALES)."""
    cloud.hide_render = True
    set_rays(source, True)
    settings(scene, size, "CYCLES", samples)
    t = time.perf_counter()
    ref = render(scene, work / f"{case}_cycles.exr")
    out = {"cycles": figures(ref) | {"seconds": round(time.perf_counter() - t, 1)}}
    images = [ref]
    cloud.hide_render = False
    set_rays(source, False)
    settings(scene, size, "BLENDER_EEVEE", eevee_samples)
    sun = scene.objects["Sun"].data
    energy = sun.energy
    for label, scale in SUN_SCALES.items():
        sun.energy = energy * scale
        t = time.perf_counter()
        img = render(scene, work / f"{case}_eevee_{label}.exr")
        f = figures(img) | {"seconds": round(time.perf_counter() - t, 1)}
        f["coverage_rel_diff"] = f["coverage"] / max(out["cycles"]["coverage"], 1e-12) - 1.0
        f["brightness_rel_diff"] = f["brightness"] / max(out["cycles"]["brightness"], 1e-12) - 1.0
        out[label] = f
        images.append(img)
    sun.energy = energy
    out["core_alpha"] = core_alpha(scene, cloud, size)
    out["core_alpha"]["coverage_rel_diff"] = (out["core_alpha"]["coverage"]
                                              / max(out["cycles"]["coverage"], 1e-12) - 1.0)
    out["images"] = images
    return out


def cloud_points(cloud):
    """The cloud's metaballs as it stores them: world centres, ``cm_radius``, ``cm_tau``."""
    me = cloud.data
    n = len(me.vertices)
    co = np.zeros(n * 3, np.float32)
    me.vertices.foreach_get("co", co)
    m = np.array(cloud.matrix_world)
    centres = co.reshape(n, 3).astype(np.float64) @ m[:3, :3].T + m[:3, 3]
    radius, tau = (np.zeros(n, np.float32) for _ in range(2))
    me.attributes["cm_radius"].data.foreach_get("value", radius)
    me.attributes["cm_tau"].data.foreach_get("value", tau)
    return centres, radius, tau


def core_alpha(scene, cloud, size) -> dict:
    """Coverage and summed alpha of the cloud's own attributes (positions, cm_radius, cm_tau)
    composited by the core (``cm.composite``) at the scene camera: what EEVEE should draw."""
    from types import SimpleNamespace

    import cloudmatrix as cm

    centres, radius, tau = cloud_points(cloud)
    r = radius.astype(np.float64)
    mb = cm.Metaballs(centres, r, density=tau / (0.5 * r * np.sqrt(2.0 * np.pi)))
    cam_ob = scene.camera
    cam_m = np.array(cam_ob.matrix_world)
    pos = cam_m[:3, 3]
    fov = np.degrees(2.0 * np.arctan(0.5 * cam_ob.data.sensor_width / cam_ob.data.lens))
    cam = cm.Camera(pos, pos - cam_m[:3, 2], up=cam_m[:3, 1], fov_deg=fov, width=size[0],
                    height=size[1])
    zeros = np.zeros((len(centres), 3))
    img = cm.composite(mb, SimpleNamespace(intensity=zeros), cam, colours=zeros, gradients=zeros)
    return {"coverage": float((img[..., 3] > 0.05).mean()), "alpha_sum": float(img[..., 3].sum())}


RAYS = ("visible_camera", "visible_shadow", "visible_diffuse", "visible_glossy",
        "visible_transmission", "visible_volume_scatter")


def set_rays(source, visible: bool) -> None:
    """Show or hide the source from every ray (Convert's Hide Source): it stays evaluated, so the
    cloud still reads it in the render."""
    for name in RAYS:
        setattr(source, name, visible)


def set_budget(cloud, min_pixels) -> None:
    if min_pixels is not None:
        cloud.cloudmatrix.min_pixels = min_pixels
        cloud.cloudmatrix.max_metaballs = 200_000


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--samples", type=int, default=256, help="Cycles samples per pixel")
    ap.add_argument("--eevee-samples", type=int, default=16)
    ap.add_argument("--size", default="160x120")
    ap.add_argument("--res", type=int, default=48, help="Quick Smoke domain resolution")
    ap.add_argument("--frame", type=int, default=30, help="smoke frame (baked 1..frame)")
    ap.add_argument("--images", type=Path, default=ROOT / "docs" / "images")
    ap.add_argument("--json", type=Path, default=ROOT / "docs" / "source_vs_cycles.json")
    ap.add_argument("--quick", action="store_true", help="16 Cycles samples, 80x60 (a dry run)")
    ap.add_argument("--keep-renders", action="store_true",
                    help="keep the work folder (the EXRs and the baked caches) instead of deleting it")
    ap.add_argument("--min-pixels", type=float, default=None,
                    help="the clouds' Min Radius (px) budget setting (default: the add-on's)")
    args = ap.parse_args(argv)
    size = tuple(int(v) for v in args.size.lower().split("x"))
    if args.quick:
        args.samples, size = 16, (80, 60)
    import mantaflow_workaround

    ext = common.ensure_addon()
    mantaflow_workaround.apply()
    work = Path(tempfile.mkdtemp(prefix="cloudmatrix-src-vs-cycles-"))
    results = {}

    scene = base_scene("smoke", target=(0.0, 0.0, 1.3), distance=7.0)
    settings(scene, size, "BLENDER_EEVEE", args.eevee_samples)  # the budget follows the size
    domain = smoke_source(scene, work, args.frame, args.res)
    assert bpy.ops.cloudmatrix.convert(source=domain.name) == {"FINISHED"}
    cloud = bpy.data.objects[f"{domain.name} Cloud"]
    set_budget(cloud, args.min_pixels)
    results["smoke"] = compare(scene, domain, cloud, size, args.samples, args.eevee_samples, work,
                               "smoke")
    pv = domain.active_material.node_tree.nodes["Principled Volume"]
    pv.inputs["Density"].default_value = 1.0
    ext.blender.lighting.update_cloud(cloud, scene, bpy.context.evaluated_depsgraph_get(),
                                      force=True)
    results["smoke_d1"] = compare(scene, domain, cloud, size, args.samples, args.eevee_samples,
                                  work, "smoke_d1")

    scene = base_scene("fog", target=(0.0, 0.0, 3.4), distance=16.0)
    settings(scene, size, "BLENDER_EEVEE", args.eevee_samples)
    fog = fog_source(scene, work)
    assert bpy.ops.cloudmatrix.convert(source=fog.name) == {"FINISHED"}
    cloud = bpy.data.objects[f"{fog.name} Cloud"]
    set_budget(cloud, args.min_pixels)
    results["fog"] = compare(scene, fog, cloud, size, args.samples, args.eevee_samples, work, "fog")

    for case, res in results.items():
        side_by_side(res.pop("images"), args.images / f"source_vs_cycles_{case}.png", case)
    d5, d1 = results["smoke"], results["smoke_d1"]
    results["density_5_vs_1"] = {
        eng: {k: d5[eng][k] / max(d1[eng][k], 1e-12) for k in ("coverage", "brightness")}
        for eng in ("cycles", *SUN_SCALES)
    }
    results["settings"] = {"cycles_samples": args.samples, "eevee_samples": args.eevee_samples,
                           "size": list(size), "smoke_resolution": args.res,
                           "smoke_frame": args.frame, "volume_bounces": 64,
                           "min_pixels": args.min_pixels}
    args.json.write_text(json.dumps(results, indent=2) + "\n")
    for case in ("smoke", "smoke_d1", "fog"):
        r = results[case]
        print(f"{case:9s} Cycles coverage {r['cycles']['coverage']:.3f} brightness "
              f"{r['cycles']['brightness']:.4f}; the cloud's attributes in cm.composite: coverage "
              f"{r['core_alpha']['coverage']:.3f} ({100 * r['core_alpha']['coverage_rel_diff']:+.1f} %)")
        for label in SUN_SCALES:
            f = r[label]
            print(f"  {label:13s} coverage {f['coverage']:.3f} ({100 * f['coverage_rel_diff']:+.1f} %)"
                  f"  brightness {f['brightness']:.4f} ({100 * f['brightness_rel_diff']:+.1f} %)")
    print("density 5 / 1:", json.dumps(results["density_5_vs_1"]))
    sys.stdout.flush()
    if args.keep_renders:
        print("renders kept in", work)
    else:
        shutil.rmtree(work, ignore_errors=True)  # os._exit skips atexit: the caches go now
    common.remove_own_user_folder()
    os._exit(0)  # a process that ran a fluid domain aborts at exit (Mantaflow's grid cache)


if __name__ == "__main__":
    main()
