"""Look-dev check of a sample (or any .blend) against path tracing.

    .venv/bin/python -m tools.lookdev SAMPLE_OR_BLEND [--out out/lookdev] [--size 200x150]
        [--spp 256] [--fast-spp 16] [--frame N] [--medium cloud|source] [--quick]
    .venv/bin/python -m tools.lookdev [SAMPLE_OR_BLEND] --reference-from RUN_FOLDER [--out ...]
    .venv/bin/python -m tools.lookdev --table [--out out/lookdev]   # the table of every run
    .venv/bin/python -m tools.lookdev --convergence RUN_FOLDER...    # FLIP against each half

For the scene at one frame:

1. CloudMatrix renders in EEVEE (the file's own settings, film transparent) at ``--size``; timed
   as the fastest of two renders after a first (which compiles EEVEE's shaders, once per process).
2. The medium is written as a VDB: ``cloud`` (default) is the clouds' own Gaussian metaballs
   (``cloudmatrix.shapes.splat`` of the positions, radii and optical depths the add-on drew), so
   both renders see the same medium; ``source`` uses each Volume source's own VDB, scaled by the
   cloud's density reference (what an artist's volume looks like; includes the fill's blur).
3. Cycles renders that volume with the same optics: Principled Volume with density = extinction
   per unit, colour = the cloud's albedo colour, anisotropy = its direct g, 64 volume bounces; same camera,
   sun and lights, their shadows on (the samples' are off, for EEVEE); the world a constant colour = the clouds' ambient sky radiance in both
   renders. "Converged" is two renders of ``--spp``/2 samples with different seeds, averaged;
   their FLIP against each other says how converged. Then Cycles at ``--fast-spp`` samples,
   timed as the fastest of two renders (as CloudMatrix: the machine's speed wanders).
4. Writes ``OUT/NAME/``: the PNGs (through the file's view transform, over the sky colour), a
   side by side (converged | CloudMatrix | Cycles fast | FLIP map of CloudMatrix), ``lookdev.json``
   and a Markdown row: mean FLIP (NVIDIA FLIP, LDR) against converged Cycles, the 8x8 block error
   of docs/evaluation.md (``benchmarks.refs.scene.block_error``, linear light), coverage (share of
   pixels with alpha >= 0.5, and the intersection over union of those masks) and times.

``--reference-from RUN_FOLDER`` reuses an earlier run's Cycles renders (a 512-spp reference costs
~26 min here) when, and only when, they saw this medium: the run's frame, size, camera, lights
(transform, strength, colour, size), sky and optics must equal this file's (a run from before these
were recorded in ``lookdev.json`` gets them from its own ``scene/*.blend``), and today's clouds,
relit and splatted as a full run would, must give its ``medium.vdb`` to float rounding. Anything
else stops with an error listing what differs. Then CloudMatrix renders and is scored as in a
full run (the Cycles seconds are the run's, and ``lookdev.json`` names it).

FLIP is PyPI ``flip-evaluator`` (pinned in requirements.txt):
``.venv/bin/pip install flip-evaluator==1.7``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from benchmarks.refs import cycles_ref  # noqa: E402
from benchmarks.refs import scene as refscene  # noqa: E402
from sample_scenes import SCENES  # noqa: E402
from sample_scenes import _common as common  # noqa: E402
from tools import render as trender  # noqa: E402

bpy = common.bpy
FLIP_HINT = "NVIDIA FLIP is missing: .venv/bin/pip install flip-evaluator==1.7 (requirements.txt)"


def flip_module():
    try:
        import flip_evaluator
    except ImportError:
        raise SystemExit(FLIP_HINT) from None
    return flip_evaluator


# --------------------------------------------------------------------------- the scene


def sky_radiance(scene) -> np.ndarray:
    """The uniform sky radiance the clouds are lit with (their ambient term), linear RGB."""
    sp = scene.cloudmatrix
    if sp.ambient_mode == "NONE":
        return np.zeros(3)
    if sp.ambient_mode == "CUSTOM":
        return np.asarray(sp.ambient_color, dtype=float) * sp.ambient_strength
    return np.asarray(scene.world.color if scene.world else (0, 0, 0), dtype=float) * sp.ambient_strength


def constant_world(scene, rgb) -> None:
    """The scene's world replaced by a constant ``rgb`` sky, at the light-probe resolution of the
    world it replaces (a new world's default, 1024, cost the demo's frame about a second more in
    EEVEE than the sample's own 128, and lights nothing: the billboards are emission)."""
    world = bpy.data.worlds.new("Lookdev Sky")
    if scene.world is not None:
        world.probe_resolution = scene.world.probe_resolution
    nt = world.node_tree
    bg = nt.nodes.get("Background") or nt.nodes.new("ShaderNodeBackground")
    bg.inputs["Color"].default_value = (*[float(v) for v in rgb], 1.0)
    bg.inputs["Strength"].default_value = 1.0
    scene.world = world


def shadowing_lights(scene) -> list:
    """Turn shadows on for every light, for Cycles; returns the lights. The samples' lights have
    ``use_shadow`` off (EEVEE: billboards need no shadow maps), and a Cycles light without shadows
    is not attenuated by the medium either: every point deep in the cloud then gets the full sun
    (the demo rendered 2.3x a white Lambertian surface's radiance, peaks 16x)."""
    lights = [ob for ob in scene.objects if ob.type == "LIGHT"]
    for ob in lights:
        ob.data.use_shadow = True
    return lights


def white_radiance(scene) -> float:
    """Luminance of a white Lambertian surface facing each sun, summed over the suns that light
    the render: E / pi each (Cycles' sun strength is irradiance, W/m^2). A dense cloud of albedo
    < 1 seen from the side or with the sun at the back is no brighter than this on average; its
    silver lining (looking towards the sun) can be. 0 when there is no sun."""
    total = 0.0
    for ob in scene.objects:
        if ob.type == "LIGHT" and ob.data.type == "SUN" and not ob.hide_render:
            total += float(ob.data.energy) * luminance(np.asarray(ob.data.color, float)) / math.pi
    return total


def luminance(rgb) -> np.ndarray:
    """Rec. 709 luminance of linear RGB (the last axis)."""
    rgb = np.asarray(rgb)
    return 0.2126 * rgb[..., 0] + 0.7152 * rgb[..., 1] + 0.0722 * rgb[..., 2]


def mean_radiance(rgba) -> float:
    """Mean luminance of the cloud's pixels (alpha >= 0.5), linear; 0 without any."""
    mask = rgba[..., 3] >= 0.5
    return float(luminance(rgba[..., :3])[mask].mean()) if mask.any() else 0.0


ALPHA_BANDS = ((0.2, 0.6), (0.6, 0.9), (0.97, 1.01))  # thin rim, edge, inside


def radiance_by_alpha(rgba, ref) -> list[dict]:
    """Mean radiance per unit opacity (luminance / alpha, linear) of ``rgba`` and of ``ref`` in
    the pixels of each of ``ALPHA_BANDS`` of the reference's alpha: a rim too bright or too dark
    against the inside shows here."""
    out = []
    for lo, hi in ALPHA_BANDS:
        mask = (ref[..., 3] >= lo) & (ref[..., 3] < hi) & (rgba[..., 3] > 0.05)
        if not mask.any():
            continue
        own = (luminance(rgba[..., :3]) / np.maximum(rgba[..., 3], 1e-3))[mask].mean()
        truth = (luminance(ref[..., :3]) / np.maximum(ref[..., 3], 1e-3))[mask].mean()
        out.append({"alpha": [lo, hi], "pixels": int(mask.sum()), "radiance": float(own),
                    "radiance_ref": float(truth)})
    return out


def clouds(scene) -> list:
    return [ob for ob in scene.objects if ob.type == "MESH" and ob.cloudmatrix.is_cloud]


def _attr(mesh, name, width=1) -> np.ndarray:
    att = mesh.attributes[name]
    out = np.zeros(len(att.data) * width, np.float32)
    att.data.foreach_get("vector" if width == 3 else "value", out)
    return out.reshape(-1, width) if width > 1 else out


def cloud_metaballs(cloud):
    """The metaballs the add-on drew for ``cloud`` (world space) as ``cm.Metaballs``."""
    import cloudmatrix as cm

    me = cloud.data  # the point attributes the add-on wrote (the modifier turns them into quads)
    n = len(me.vertices)
    co = np.zeros(n * 3, np.float32)
    me.vertices.foreach_get("co", co)
    m = np.array(cloud.matrix_world)
    p = co.reshape(n, 3).astype(float) @ m[:3, :3].T + m[:3, 3]
    r = _attr(me, "cm_radius").astype(float) * float(np.cbrt(abs(np.linalg.det(m[:3, :3]))))
    tau = _attr(me, "cm_tau").astype(float)
    dens = tau / (0.5 * r * math.sqrt(2 * math.pi))
    props = cloud.cloudmatrix  # the grey albedo the first pass used: Color's luminance
    albedo = cm.optics.albedo_and_tint(props.color)[0] if props.optics_version else props.albedo
    return cm.Metaballs(p, r, density=dens, albedo=albedo)


def merged_metaballs(mbs):
    """One ``cm.Metaballs`` of several clouds' (their densities; the albedo is the medium's)."""
    import cloudmatrix as cm

    return cm.Metaballs(np.concatenate([m.centers for m in mbs]),
                        np.concatenate([m.radii for m in mbs]),
                        density=np.concatenate([m.density for m in mbs]))


#: how many sigmas out each metaball's Gaussian is splatted into the look-dev medium (a cube of
#: that half side; ``cm.shapes.splat``'s default). The billboards draw out to where the optical
#: depth falls to TAU_CUTOFF, up to 4 sigma, so a dense metaball's outer ring (3-4 sigma, optical
#: depth 1e-2 - 3e-4 of its peak) is drawn by EEVEE and not in Cycles (``--splat-cutoff``)
SPLAT_CUTOFF = 3.0


def medium_from_clouds(scene, folder: Path, max_voxels=6e6, cutoff=SPLAT_CUTOFF):
    """One VDB with every cloud's Gaussian field, each cut ``cutoff`` sigmas out; returns (path,
    voxel)."""
    import cloudmatrix as cm

    mb = merged_metaballs([cloud_metaballs(c) for c in clouds(scene)])
    lo = (mb.centers - 1.5 * mb.radii[:, None]).min(0)
    hi = (mb.centers + 1.5 * mb.radii[:, None]).max(0)
    voxel = max(float(np.median(mb.radii)) / 3.0, float(np.prod(hi - lo) / max_voxels) ** (1 / 3))
    values, origin = cm.shapes.splat(mb, voxel, pad_sigmas=max(3.0, cutoff), cutoff=cutoff)
    return common.write_vdb(folder / "medium.vdb", values, origin, voxel), voxel


def add_medium(scene, vdb_path, color, g, density=1.0, matrix=None):
    """The Cycles medium: the benchmarks' Principled Volume (the same unit mapping), its Color the
    cloud's scattering albedo ``color`` (RGB, or one grey value)."""
    ob = cycles_ref.add_volume_medium(scene, vdb_path, "Lookdev Medium", albedo=1.0, g=g,
                                      density=density, matrix=matrix)
    rgb = np.broadcast_to(np.asarray(color, dtype=float), (3,))
    principled = ob.data.materials[0].node_tree.nodes["Principled Volume"]
    principled.inputs["Color"].default_value = (*rgb.tolist(), 1.0)
    return ob


def cycles_optics(cloud) -> tuple[np.ndarray, float]:
    """(albedo colour RGB, HG g) of ``cloud`` as its first pass and shader use them: the add-on's
    grey albedo x tint (its Color, or its source material's optics; Albedo for a cloud saved
    before Color) and the direct lobe's g. The cloud's Albedo property alone is wrong for a cloud
    with Color: a sample's Color 0.9 rendered in Cycles at the default Albedo 0.99."""
    lighting = sys.modules[common.EXT_MODULE].blender.lighting
    props = cloud.cloudmatrix
    rgb = lighting.cloud_albedo(props) * np.asarray(lighting.cloud_tint(props), dtype=float)
    g = lighting.phase_settings(props)["direct_g"] if props.phase_model == "SPLIT" else 0.0
    return rgb, float(g)


def source_media(scene):
    """``--medium source``: each Volume-sourced cloud's own VDB, its density scaled to the
    extinction the cloud gives it: its Density (extinction per unit, Cycles' meaning); for a
    cloud saved before Density, what its extinction ratio gives at its lattice spacing."""
    out = []
    for c in clouds(scene):
        src = c.cloudmatrix.source
        if src is None or src.type != "VOLUME":
            raise SystemExit(f"--medium source: cloud '{c.name}' is not made from a Volume")
        if c.cloudmatrix.optics_version >= 1:
            out.append((src, c.cloudmatrix.density))
            continue
        import cloudmatrix as cm

        spacing = float(np.median(common.cloud_radii(c))) / max(c.cloudmatrix.radius_scale, 1e-9)
        peak = float(cm.optics.density_from_extinction(c.cloudmatrix.extinction, spacing))
        scale = cm.shapes.LATTICE_SUM * peak
        out.append((src, scale / c.cloudmatrix.density_reference))
    return out


def configure_cycles(scene, spp: int, seed: int) -> None:
    """Cycles as the truth: unbiased, 64 volume bounces, no clamping, denoising or adaptivity
    (the benchmarks' settings, benchmarks/refs/cycles_ref.py)."""
    cycles_ref.configure_unbiased_cycles(scene, spp, seed)


def render_rgba(scene, path: Path) -> tuple[np.ndarray, float]:
    scene.render.filepath = str(path)
    t = time.perf_counter()
    bpy.ops.render.render(write_still=True)
    return refscene.load_exr(str(path)), time.perf_counter() - t


#: timed renders of CloudMatrix and of the fast Cycles render: the fastest counts (the machine's
#: speed wanders several times over minutes; both sides get the same chance)
TIMED_RENDERS = 2


def warm_first_pass(ext, scene, names) -> float:
    """Milliseconds of the clouds' first pass at this frame, relit once more (the same result):
    a process's first relight compiles the kernels (minutes on a busy machine where the .blend
    was built elsewhere), which is not what a frame costs."""
    lighting = ext.blender.lighting
    depsgraph = bpy.context.evaluated_depsgraph_get()
    total = 0.0
    for n in names:
        lighting.update_cloud(bpy.data.objects[n], scene, depsgraph, force=True, use_cache=False)
        total += float(lighting.STATS[n]["ms"])
    return total


def fastest_render(scene, path: Path) -> tuple[np.ndarray, float, list[float]]:
    """The image, the fastest of TIMED_RENDERS renders' seconds, and every run's [seconds, CPU
    seconds of this process (all its threads), load average (1 minute) when it ended]."""
    runs = []
    for _ in range(TIMED_RENDERS):
        cpu = time.process_time()
        img, dt = render_rgba(scene, path)
        runs.append([round(dt, 3), round(time.process_time() - cpu, 3),
                     round(os.getloadavg()[0], 2)])
    return img, min(run[0] for run in runs), runs


def to_png(scene, rgba, sky, path: Path) -> np.ndarray:
    """Over the sky colour, through the file's view transform, as PNG; returns it (H, W, 3) in
    [0, 1] for FLIP."""
    from PIL import Image

    over = rgba.copy()
    over[..., :3] = rgba[..., :3] + (1.0 - rgba[..., 3:4]) * np.asarray(sky, np.float32)
    over[..., 3] = 1.0
    exr = path.with_suffix(".over.exr")
    refscene.save_exr(str(exr), over)
    trender.exr_to_png(scene, exr, path)
    exr.unlink()
    return np.asarray(Image.open(path).convert("RGB"), np.float32) / 255.0


# --------------------------------------------------------------------------- metrics


def coverage(rgba, ref) -> dict:
    a, b = rgba[..., 3] >= 0.5, ref[..., 3] >= 0.5
    union = (a | b).sum()
    return {"coverage": float(a.mean()), "coverage_ref": float(b.mean()),
            "coverage_iou": float((a & b).sum() / union) if union else 1.0}


def edge_width(rgba) -> float:
    """How soft the silhouette is: the pixels of the alpha ramp (0.1 < alpha < 0.9) per pixel
    of the outline (the alpha >= 0.5 mask's pixels with a 4-neighbour outside it), in pixels; 0
    without an outline."""
    alpha = rgba[..., 3]
    mask = np.pad(alpha >= 0.5, 1)
    inner = mask[1:-1, 1:-1] & mask[:-2, 1:-1] & mask[2:, 1:-1] & mask[1:-1, :-2] & mask[1:-1, 2:]
    outline = int((mask[1:-1, 1:-1] & ~inner).sum())
    ramp = int(((alpha > 0.1) & (alpha < 0.9)).sum())
    return ramp / outline if outline else 0.0


def side_by_side(images, labels, path: Path) -> None:
    from PIL import Image, ImageDraw

    h, w = images[0].shape[:2]
    sheet = Image.new("RGB", (w * len(images), h + 14), (20, 20, 20))
    draw = ImageDraw.Draw(sheet)
    for i, (im, label) in enumerate(zip(images, labels, strict=True)):
        arr = (np.clip(im[..., :3], 0, 1) * 255 + 0.5).astype(np.uint8)
        sheet.paste(Image.fromarray(arr), (i * w, 14))
        draw.text((i * w + 3, 1), label, fill=(235, 235, 235))
    sheet.save(path, optimize=True)


# --------------------------------------------------------------------------- main


def open_scene(blend: Path, size, frame=None):
    """The .blend opened at ``frame`` (its first by default), its world replaced by the constant
    sky, film transparent at ``size``, EXR output; returns (scene, sky radiance)."""
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    scene = bpy.context.scene
    scene.frame_set(frame if frame is not None else scene.frame_start)
    sky = sky_radiance(scene)
    constant_world(scene, sky)
    r = scene.render
    r.resolution_x, r.resolution_y = size
    r.resolution_percentage = 100
    r.film_transparent = True
    trender.exr_settings(scene)
    if not clouds(scene):
        raise SystemExit(f"{blend}: no CloudMatrix cloud in scene '{scene.name}'")
    return scene, sky


def render_cloudmatrix(scene, out: Path) -> dict:
    """CloudMatrix in EEVEE: a warm-up render (EEVEE compiles its shaders once), the first pass
    of the frame relit warm, then the timed renders."""
    ext = sys.modules[common.EXT_MODULE]
    names = [c.name for c in clouds(scene)]
    render_rgba(scene, out / "cloudmatrix.exr")
    first_ms = warm_first_pass(ext, scene, names)
    rgba, secs, runs = fastest_render(scene, out / "cloudmatrix.exr")
    return {"rgba": rgba, "s": secs, "runs": runs, "first_ms": first_ms,
            "metaballs": sum(len(bpy.data.objects[n].data.vertices) for n in names)}


def render_cycles(scene, out: Path, *, spp, fast_spp, medium, color, g,
                  splat_cutoff=SPLAT_CUTOFF) -> dict:
    """The medium written and rendered in Cycles: two converged halves and the fast render."""
    names = [c.name for c in clouds(scene)]
    if medium == "cloud":
        vdb, voxel = medium_from_clouds(scene, out, cutoff=splat_cutoff)
        add_medium(scene, vdb, color, g)
    else:
        voxel = None
        for src, scale in source_media(scene):
            add_medium(scene, bpy.path.abspath(src.data.filepath), color, g, density=scale,
                       matrix=src.matrix_world.copy())
    for n in names:
        common.invisible_in_render(bpy.data.objects[n])
    shadowing_lights(scene)
    configure_cycles(scene, spp // 2, 1)
    half_a, ta = render_rgba(scene, out / "cycles_half_a.exr")
    configure_cycles(scene, spp // 2, 2)
    half_b, tb = render_rgba(scene, out / "cycles_half_b.exr")
    configure_cycles(scene, fast_spp, 3)
    fast, tf, fast_runs = fastest_render(scene, out / f"cycles_{fast_spp}.exr")
    return {"half_a": half_a, "half_b": half_b, "fast": fast, "fast_s": tf, "fast_runs": fast_runs,
            "converged_s": ta + tb, "voxel": voxel, "spp": spp, "fast_spp": fast_spp}


def lookdev(blend: Path, out: Path, *, size, spp, fast_spp, frame=None, medium="cloud",
            reference_from: Path | None = None, splat_cutoff=SPLAT_CUTOFF) -> dict:
    """One look-dev run of ``blend`` into ``out``; with ``reference_from`` (an earlier run's
    folder) its Cycles renders are reused, after checking they saw this medium and setup
    (:func:`reuse_cycles`), and only CloudMatrix is rendered."""
    flip_module()
    if reference_from is not None:
        ref_res, ref_setup = reference_of(Path(reference_from), out)
        size, frame, medium = tuple(ref_res["size"]), ref_res["frame"], ref_res["medium"]
        splat_cutoff = ref_res.get("splat_cutoff", SPLAT_CUTOFF)
    out.mkdir(parents=True, exist_ok=True)
    scene, sky = open_scene(blend, size, frame)
    color, g = cycles_optics(clouds(scene)[0])  # one medium: the first cloud's optics
    setup = setup_of(scene, sky, color, g)
    if reference_from is not None:
        check_same(ref_setup, setup, "the setup", reference_from)
        warm_first_pass(sys.modules[common.EXT_MODULE], scene, [c.name for c in clouds(scene)])
        check_same_medium(scene, out, Path(reference_from), ref_res, splat_cutoff)
    cm = render_cloudmatrix(scene, out)
    if reference_from is None:
        cy = render_cycles(scene, out, spp=spp, fast_spp=fast_spp, medium=medium, color=color, g=g,
                           splat_cutoff=splat_cutoff)
    else:
        cy = reuse_cycles(Path(reference_from), out, ref_res)
    res = score(scene, out, sky, cm, cy)
    res.update({"blend": str(blend), "frame": scene.frame_current, "size": list(size),
                "medium": medium, "splat_cutoff": splat_cutoff, "metaballs": cm["metaballs"], "albedo": float(luminance(color)),
                "color": color.tolist(), "g": g, "sky": sky.tolist(), "shadowed_lights": True,
                "world_probe": scene.world.probe_resolution, "setup": setup})
    if reference_from is not None:
        res["reference_from"] = str(Path(reference_from).resolve())
    (out / "lookdev.json").write_text(json.dumps(res, indent=1))
    return res


def score(scene, out: Path, sky, cm: dict, cy: dict) -> dict:
    """The PNGs, the side by side and every figure of one run."""
    flip = flip_module()
    spp, fast_spp = cy["spp"], cy["fast_spp"]
    half_a, half_b, fast, cm_rgba = cy["half_a"], cy["half_b"], cy["fast"], cm["rgba"]
    ref = 0.5 * (half_a + half_b)
    pngs = {k: to_png(scene, img, sky, out / f"{k}.png") for k, img in
            (("cycles_converged", ref), ("cloudmatrix", cm_rgba), (f"cycles_{fast_spp}", fast),
             ("cycles_half_a", half_a), ("cycles_half_b", half_b))}
    fl_cm_map, fl_cm, _ = flip.evaluate(pngs["cycles_converged"], pngs["cloudmatrix"], "LDR")
    _, fl_fast, _ = flip.evaluate(pngs["cycles_converged"], pngs[f"cycles_{fast_spp}"], "LDR")
    _, fl_halves, _ = flip.evaluate(pngs["cycles_half_a"], pngs["cycles_half_b"], "LDR")
    cm_total = cm["s"] + cm["first_ms"] / 1e3
    side_by_side([pngs["cycles_converged"], pngs["cloudmatrix"], pngs[f"cycles_{fast_spp}"],
                  np.asarray(fl_cm_map, np.float32)],
                 [f"Cycles {spp} spp", f"CloudMatrix {cm_total:.1f} s",
                  f"Cycles {fast_spp} spp {cy['fast_s']:.1f} s", f"FLIP {fl_cm:.3f}"],
                 out / "side_by_side.png")
    return {
        "voxel": cy["voxel"], "white_radiance": white_radiance(scene),
        "radiance_cloudmatrix": mean_radiance(cm_rgba),
        "radiance_cycles": mean_radiance(ref), "radiance_by_alpha": radiance_by_alpha(cm_rgba, ref),
        "flip_cloudmatrix": float(fl_cm), f"flip_cycles_{fast_spp}": float(fl_fast),
        "flip_halves": float(fl_halves),
        "block_cloudmatrix": refscene.block_error(cm_rgba, ref),
        f"block_cycles_{fast_spp}": refscene.block_error(fast, ref),
        "block_noise_converged": refscene.two_seed_noise(half_a, half_b),
        **coverage(cm_rgba, ref),
        "time_cloudmatrix_s": cm_total, "time_first_pass_ms": cm["first_ms"],
        "time_eevee_s": cm["s"], f"time_cycles_{fast_spp}_s": cy["fast_s"],
        "time_cycles_converged_s": cy["converged_s"], "spp": spp, "fast_spp": fast_spp,
        "runs_eevee_s_cpu_load": cm["runs"], f"runs_cycles_{fast_spp}_s_cpu_load": cy["fast_runs"],
    }


# --------------------------------------------------------------------------- a run's Cycles again


def _matrix(ob) -> list:
    return [round(float(v), 6) for row in ob.matrix_world for v in row]


def setup_of(scene, sky, color, g) -> dict:
    """What the Cycles renders saw besides the medium: frame, size, camera, lights (as the file
    has them, before the look-dev turns their shadows on), the sky and the medium's optics."""
    cam = scene.camera
    r = scene.render
    camera = {"matrix": _matrix(cam)}
    for key in ("type", "lens", "sensor_width", "sensor_height", "sensor_fit", "shift_x",
                "shift_y", "ortho_scale", "clip_start", "clip_end"):
        v = getattr(cam.data, key)
        camera[key] = v if isinstance(v, str) else round(float(v), 6)
    lights = {}
    for ob in scene.objects:
        if ob.type != "LIGHT" or ob.hide_render:
            continue
        d = ob.data
        lights[ob.name] = {"type": d.type, "matrix": _matrix(ob), "energy": round(float(d.energy), 6),
                           "color": [round(float(v), 6) for v in d.color],
                           "size": round(float(getattr(d, "angle" if d.type == "SUN"
                                                       else "shadow_soft_size")), 6)}
    return {"frame": scene.frame_current, "size": [r.resolution_x, r.resolution_y],
            "pixel_aspect": [r.pixel_aspect_x, r.pixel_aspect_y], "camera": camera,
            "lights": lights, "sky": [round(float(v), 6) for v in sky],
            "color": [round(float(v), 6) for v in np.broadcast_to(color, (3,))],
            "g": round(float(g), 6)}


def differences(a, b, where="") -> list[str]:
    """Where two setups differ ("camera.lens 50 -> 35"); numbers to 1e-5 relative."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = [f"{where}{k}: only in the reference" for k in a if k not in b]
        out += [f"{where}{k}: not in the reference" for k in b if k not in a]
        for k in a:
            if k in b:
                out += differences(a[k], b[k], f"{where}{k}.")
        return out
    if isinstance(a, list | tuple) and isinstance(b, list | tuple) and len(a) == len(b):
        if all(isinstance(v, int | float) for v in (*a, *b)):
            same = np.allclose(a, b, rtol=1e-5, atol=1e-5)
        else:
            return [d for i, (u, v) in enumerate(zip(a, b, strict=True))
                    for d in differences(u, v, f"{where}{i}.")]
    elif isinstance(a, int | float) and isinstance(b, int | float):
        same = math.isclose(a, b, rel_tol=1e-5, abs_tol=1e-5)
    else:
        same = a == b
    return [] if same else [f"{where.rstrip('.')}: {a} -> {b}"]


def check_same(ref: dict, now: dict, what: str, folder) -> None:
    diff = differences(ref, now)
    if diff:
        raise SystemExit(f"--reference-from {folder}: {what} differs from the run's, so its "
                         f"Cycles renders do not apply (run the full look-dev):\n  "
                         + "\n  ".join(diff[:12]) + (f"\n  ... {len(diff) - 12} more"
                                                     if len(diff) > 12 else ""))


REUSED = ("cycles_half_a.exr", "cycles_half_b.exr", "medium.vdb")


def reference_of(folder: Path, out: Path) -> tuple[dict, dict]:
    """(lookdev.json, setup) of an earlier run ``folder``. A run from before ``setup`` was
    recorded gets it from its own scene .blend, opened at its frame and size."""
    folder = folder.resolve()
    if folder == out.resolve():
        raise SystemExit(f"--reference-from {folder}: write the new run elsewhere (--out), the "
                         "reference's renders are read from there")
    try:
        res = json.loads((folder / "lookdev.json").read_text())
    except FileNotFoundError:
        raise SystemExit(f"--reference-from {folder}: no lookdev.json (not a look-dev run)") from None
    need = [*REUSED, f"cycles_{res['fast_spp']}.exr"]
    missing = [n for n in need if not (folder / n).is_file()]
    if missing:
        raise SystemExit(f"--reference-from {folder}: missing {', '.join(missing)}")
    if res["medium"] != "cloud":
        raise SystemExit(f"--reference-from {folder}: a --medium {res['medium']} run; only the "
                         "clouds' own medium (medium.vdb) can be checked and reused")
    if "setup" in res:
        return res, res["setup"]
    blends = sorted((folder / "scene").glob("*.blend"))
    if len(blends) != 1:
        raise SystemExit(f"--reference-from {folder}: no setup recorded and not one scene/*.blend "
                         f"to read it from ({len(blends)} found)")
    scene, sky = open_scene(blends[0], tuple(res["size"]), res["frame"])
    color, g = cycles_optics(clouds(scene)[0])
    return res, setup_of(scene, sky, color, g)


def read_vdb(path: Path) -> tuple[np.ndarray, np.ndarray, float]:
    """(values over the active voxels' box, the box's first voxel centre, voxel size) of a
    ``write_vdb`` file's density grid."""
    vdb = common.openvdb()
    grid = vdb.read(str(path), "density")
    lo, hi = grid.evalActiveVoxelBoundingBox()
    values = np.zeros([h - lo_ + 1 for lo_, h in zip(lo, hi, strict=True)], np.float32)
    grid.copyToArray(values, ijk=lo)
    voxel = float(grid.transform.voxelSize()[0])
    return values, np.asarray(grid.transform.indexToWorld(lo), float), voxel


#: the largest voxel difference (over the peak density) two media may differ by and be the same:
#: float32 rounding of the same metaballs splatted again, far under a visible change
MEDIUM_TOLERANCE = 1e-4


def medium_differences(ref: Path, now: Path) -> list[str]:
    """What differs between two look-dev media (VDBs): voxel, box, density."""
    a, a_lo, a_vox = read_vdb(ref)
    b, b_lo, b_vox = read_vdb(now)
    out = []
    if not math.isclose(a_vox, b_vox, rel_tol=1e-5):
        out.append(f"voxel {a_vox:.6g} -> {b_vox:.6g}")
    if a.shape != b.shape or not np.allclose(a_lo, b_lo, atol=1e-3 * a_vox):
        out.append(f"box {a.shape} voxels from {np.round(a_lo, 3).tolist()} -> {b.shape} from "
                   f"{np.round(b_lo, 3).tolist()}")
    peak = max(float(a.max()), 1e-12)
    mass = (float(b.sum()) * b_vox**3) / max(float(a.sum()) * a_vox**3, 1e-12) - 1.0
    if out:
        out.append(f"density peak {peak:.4g} -> {float(b.max()):.4g}, mass {mass:+.2%}")
        return out
    worst = float(np.abs(a - b).max()) / peak
    if worst > MEDIUM_TOLERANCE:
        out.append(f"density differs by up to {worst:.2%} of the peak {peak:.4g} "
                   f"(mean {float(np.abs(a - b).mean()) / peak:.2e}), mass {mass:+.2%}")
    return out


def check_same_medium(scene, out: Path, folder: Path, ref_res: dict,
                      cutoff=SPLAT_CUTOFF) -> None:
    """Today's clouds splatted as a full run would (``OUT/medium.vdb``) against the run's
    ``medium.vdb``: the same voxels or a clear error saying what differs."""
    _, voxel = medium_from_clouds(scene, out, cutoff=cutoff)
    n = sum(len(c.data.vertices) for c in clouds(scene))
    diff = medium_differences(folder / "medium.vdb", out / "medium.vdb")
    if diff and n != ref_res["metaballs"]:
        diff.insert(0, f"metaballs {ref_res['metaballs']} -> {n}")
    if diff:
        check_same({"medium": "the run's"}, {"medium": "; ".join(diff)}, "the medium", folder)


def reuse_cycles(folder: Path, out: Path, ref_res: dict) -> dict:
    """The run's Cycles renders, copied into ``out``, with their recorded seconds."""
    import shutil

    fast_spp = ref_res["fast_spp"]
    imgs = {}
    for key, name in (("half_a", "cycles_half_a"), ("half_b", "cycles_half_b"),
                      ("fast", f"cycles_{fast_spp}")):
        if (folder / f"{name}.exr").resolve() != (out / f"{name}.exr").resolve():
            shutil.copyfile(folder / f"{name}.exr", out / f"{name}.exr")
        imgs[key] = refscene.load_exr(str(out / f"{name}.exr"))
    return {**imgs, "fast_s": ref_res[f"time_cycles_{fast_spp}_s"],
            "fast_runs": ref_res.get(f"runs_cycles_{fast_spp}_s_cpu_load", []),
            "converged_s": ref_res["time_cycles_converged_s"], "voxel": ref_res["voxel"],
            "spp": ref_res["spp"], "fast_spp": fast_spp}


def markdown_row(name: str, res: dict) -> str:
    f = res["fast_spp"]
    speed = res[f"time_cycles_{f}_s"] / max(res["time_cloudmatrix_s"], 1e-9)
    # Cycles' seconds from an earlier sitting (--reference-from) compare with no CloudMatrix time
    ratio = "its run's" if "reference_from" in res else f"{speed:.1f}x"
    return (f"| {name} | {res['metaballs']} | {res['flip_cloudmatrix']:.3f} | "
            f"{res[f'flip_cycles_{f}']:.3f} | {res['flip_halves']:.3f} | "
            f"{res['block_cloudmatrix']['mae_rel']:.3f} ({res['block_cloudmatrix']['bias_rel']:+.2f}) | "
            f"{res[f'block_cycles_{f}']['mae_rel']:.3f} | "
            f"{res['coverage']:.3f} / {res['coverage_ref']:.3f} ({res['coverage_iou']:.2f}) | "
            f"{res['time_cloudmatrix_s']:.1f} | {res[f'time_cycles_{f}_s']:.1f} ({ratio}) | "
            f"{res['time_cycles_converged_s']:.0f} | {res['spp']} | {radiance_cell(res)} |")


def radiance_cell(res: dict) -> str:
    """Mean radiance of CloudMatrix / of Cycles, and Cycles' over a white Lambertian surface's
    facing the sun ("-" for a run from before these were recorded)."""
    if "radiance_cycles" not in res:
        return "-"
    white = res["white_radiance"]
    ratio = f" ({res['radiance_cycles'] / white:.2f})" if white > 0 else ""
    return f"{res['radiance_cloudmatrix']:.2f} / {res['radiance_cycles']:.2f}{ratio}"


HEADER = ("| sample | metaballs | FLIP CloudMatrix | FLIP Cycles-16 | FLIP halves | block MAE CM "
          "(bias) | block MAE Cycles-16 | coverage CM / ref (IoU) | CM s | Cycles-16 s (x CM) | "
          "converged s | spp | radiance CM / Cycles (/ white) |\n"
          "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")


def table(out: Path) -> str:
    """The Markdown table of every ``out/NAME/lookdev.json``, samples in SCENES order first."""
    runs = {p.parent.name: json.loads(p.read_text()) for p in sorted(out.glob("*/lookdev.json"))}
    order = [n for n in SCENES if n in runs] + sorted(set(runs) - set(SCENES))
    return "\n".join([HEADER, *(markdown_row(n, runs[n]) for n in order)])


def convergence(folder: Path) -> list[tuple[str, float, float]]:
    """(reference, FLIP of CloudMatrix, FLIP of Cycles fast) of one run against each of its two
    halves (``spp``/2 samples each) and against their mean (``spp``): how the figures move as
    the reference converges (a smooth image pays for the reference's grain, a noisy one partly
    matches it)."""
    from PIL import Image

    flip = flip_module()
    res = json.loads((folder / "lookdev.json").read_text())
    spp, fast = res["spp"], res["fast_spp"]

    def png(name):
        return np.asarray(Image.open(folder / f"{name}.png").convert("RGB"), np.float32) / 255.0

    cm, quick = png("cloudmatrix"), png(f"cycles_{fast}")
    rows = []
    for label, ref in ((f"half a ({spp // 2} spp)", "cycles_half_a"),
                       (f"half b ({spp // 2} spp)", "cycles_half_b"),
                       (f"both ({spp} spp)", "cycles_converged")):
        r = png(ref)
        rows.append((label, float(flip.evaluate(r, cm, "LDR")[1]),
                     float(flip.evaluate(r, quick, "LDR")[1])))
    return rows


def convergence_table(folders) -> str:
    lines = ["| run | reference | FLIP CloudMatrix | FLIP Cycles fast |", "|---|---|---:|---:|"]
    for f in folders:
        lines += [f"| {f} | {label} | {a:.4f} | {b:.4f} |" for label, a, b in convergence(Path(f))]
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene", nargs="?", help=f"a sample ({', '.join(SCENES)}) or a .blend")
    ap.add_argument("--out", type=Path, default=Path("out/lookdev"))
    ap.add_argument("--size", type=trender.parse_size, default=(200, 150))
    ap.add_argument("--spp", type=int, default=256, help="converged Cycles: two halves of spp/2")
    ap.add_argument("--fast-spp", type=int, default=16)
    ap.add_argument("--frame", type=int)
    ap.add_argument("--medium", choices=("cloud", "source"), default="cloud")
    ap.add_argument("--splat-cutoff", type=float, default=SPLAT_CUTOFF, metavar="SIGMAS",
                    help="each metaball's Gaussian splatted this many sigmas out (--medium cloud)")
    ap.add_argument("--quick", action="store_true", help="the sample's --quick build")
    ap.add_argument("--reference-from", type=Path, metavar="RUN_FOLDER",
                    help="reuse this run's Cycles renders (same medium, camera, lights and optics "
                         "checked first); SCENE defaults to the run's scene/*.blend")
    ap.add_argument("--table", action="store_true",
                    help="only print the Markdown table of every OUT/*/lookdev.json")
    ap.add_argument("--convergence", nargs="+", type=Path, metavar="RUN_FOLDER",
                    help="only print FLIP against each half and the mean of these runs")
    args = ap.parse_args(argv)
    if args.table:
        print(table(args.out))
        return
    if args.convergence:
        print(convergence_table(args.convergence))
        return
    if args.scene is None and args.reference_from is not None:
        blends = sorted((args.reference_from / "scene").glob("*.blend"))
        if len(blends) != 1:
            ap.error(f"{args.reference_from}: give the scene (no single scene/*.blend there)")
        args.scene = str(blends[0])
    if args.scene is None:
        ap.error("give a sample or a .blend (or --table)")
    flip_module()  # fail early, before the renders
    common.ensure_addon()
    name = Path(args.scene).stem
    out = args.out / name
    if args.scene in SCENES:
        blend = trender.build_sample(args.scene, out / "scene", args.quick)
    else:
        blend = Path(args.scene).resolve()
    res = lookdev(blend, out, size=args.size, spp=args.spp, fast_spp=args.fast_spp,
                  frame=args.frame, medium=args.medium, reference_from=args.reference_from,
                  splat_cutoff=args.splat_cutoff)
    row = markdown_row(name, res)
    (out / "row.md").write_text(HEADER + "\n" + row + "\n")
    print(HEADER)
    print(row)
    print(f"side by side: {out / 'side_by_side.png'}")


if __name__ == "__main__":
    main()
