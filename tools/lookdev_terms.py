"""Where a look-dev's brightness gap comes from, term by term (after ``tools.lookdev NAME``).

    .venv/bin/python -m tools.lookdev_terms NAME [--out out/lookdev] [--spp 32]
    .venv/bin/python -m tools.lookdev_terms NAME --regions   # each cloud on screen, no renders

CloudMatrix's side: the cloud's attributes as the add-on wrote them for the look-dev's frame,
shaded by the core's steps of the material's formula (``cloudmatrix.shading``) and composited by
the core (``cm.composite``, with the written light and beam gradients, as the material ramps
them), once with every term and once
with each term alone: the beam (``cm_direct`` with the medium's lobe), the forward peak
(``cm_beam_extra``), the scattered light (``cm_scattered``) and the sky (``cm_ambient``). The
whole core image is compared with the run's EEVEE render (``cloudmatrix.exr``): the material
against the core compositor on the same frame.

Cycles' side: the run's medium (``medium.vdb``) rendered again with the sun alone (world black)
at 0 volume bounces (single scattering: the beam's counterpart) and at 64, and with the sky
alone (suns off). Every figure is the mean linear luminance over the pixels where the run's
converged Cycles alpha >= 0.5, the same pixels for every image.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from benchmarks.refs import cycles_ref
from benchmarks.refs import scene as refscene
from sample_scenes import _common as common
from tools import lookdev as ld
from tools import render as trender

bpy = common.bpy
TERMS = ("direct", "beam_extra", "scattered", "ambient")


def open_run(folder: Path, name: str, frame: int):
    """The look-dev's scene at its frame, world and size (as ``tools.lookdev`` set them)."""
    bpy.ops.wm.open_mainfile(filepath=str(folder / "scene" / f"{name}.blend"))
    scene = bpy.context.scene
    scene.frame_set(frame)
    sky = ld.sky_radiance(scene)
    ld.constant_world(scene, sky)
    r = scene.render
    r.resolution_x, r.resolution_y = refscene.load_exr(str(folder / "cloudmatrix.exr")).shape[1::-1]
    r.resolution_percentage, r.film_transparent = 100, True
    trender.exr_settings(scene)
    return scene, sky


def core_camera(scene):
    import cloudmatrix as cm

    cam = scene.camera
    m = np.array(cam.matrix_world)
    r = scene.render
    return cm.Camera(m[:3, 3], m[:3, 3] - m[:3, 2], up=m[:3, 1],
                     fov_deg=math.degrees(cam.data.angle), width=r.resolution_x,
                     height=r.resolution_y)


def cloud_values(cloud, camera):
    """(metaballs, shading inputs, the three ramps' gradients: cm_light_grad, cm_beam_grad,
    cm_peak_grad) of ``cloud`` from its written attributes and
    its per-cloud constants; positions and radii in world space as ``tools.lookdev`` takes them,
    the vectors as written (the first pass's, world space)."""
    import cloudmatrix as cm

    lighting = sys.modules[common.EXT_MODULE].blender.lighting
    me = cloud.data
    m = np.array(cloud.matrix_world)
    n = len(me.vertices)
    co = np.zeros(n * 3, np.float32)
    me.vertices.foreach_get("co", co)
    p = co.reshape(n, 3).astype(float) @ m[:3, :3].T + m[:3, 3]
    r = ld._attr(me, "cm_radius").astype(float) * np.cbrt(abs(np.linalg.det(m[:3, :3])))
    tau = ld._attr(me, "cm_tau").astype(float)
    const = lighting.cloud_constants(cloud.cloudmatrix)
    mb = cm.Metaballs(p, r, density=tau / (0.5 * r * math.sqrt(2 * math.pi)),
                      albedo=const["cm_albedo"])
    vec = {k: ld._attr(me, f"cm_{k}", 3).astype(float) for k in
           ("light", "direct", "beam_extra", "scattered", "ambient", "light_dir",
            "scattered_flux", "light_grad", "beam_grad", "peak_grad")}
    to_eye = camera.position - p
    to_eye /= np.linalg.norm(to_eye, axis=1)[:, None]
    values = {k: vec[k] for k in ("light", "direct", "beam_extra", "scattered")}
    values.update(cos=np.einsum("ij,ij->i", vec["light_dir"], to_eye),
                  flux_e=np.einsum("ij,ij->i", vec["scattered_flux"], to_eye),
                  flux_mu=np.linalg.norm(vec["scattered_flux"], axis=1),
                  rayleigh_weight=const["cm_phase"], ambient=vec["ambient"])
    values.update({k[3:]: v for k, v in const.items() if k not in ("cm_albedo", "cm_phase")})
    return mb, values, vec["light_grad"], vec["beam_grad"], vec["peak_grad"]


def core_images(cloud, camera) -> dict:
    """label -> the core's RGBA of the cloud with every term and with each term alone."""
    import cloudmatrix as cm
    from cloudmatrix import shading

    mb, values, grads, beam_grads, peak_grads = cloud_values(cloud, camera)
    res = cm.first_pass(mb, [cm.DirectionalLight()])  # only its length is used with colours=
    out = {}
    for label in ("all", *TERMS):
        v = dict(values)
        for t in TERMS:
            if label not in ("all", t):
                v[t] = np.zeros_like(v[t])
        # the beam ramps with cm_beam_grad, its forward peak with cm_peak_grad, the rest with
        # cm_light_grad (as the material)
        colour, beam, peak = shading.finish_terms(*shading.phase_terms(v), v["ambient"],
                                                  mb.albedo)
        out[label] = cm.composite(mb, res, camera, colours=colour.astype(np.float32),
                                  gradients=grads, beam_colours=beam.astype(np.float32),
                                  beam_gradients=beam_grads,
                                  peak_colours=peak.astype(np.float32),
                                  peak_gradients=peak_grads)
    return out


def cycles_images(scene, folder: Path, spp: int) -> dict:
    """label -> Cycles' RGBA of the run's medium: the sun alone at 0 and 64 volume bounces, the
    sky alone."""
    clouds = ld.clouds(scene)
    color, g = ld.cycles_optics(clouds[0])
    ld.add_medium(scene, str(folder / "medium.vdb"), color, g)
    for c in clouds:
        common.invisible_in_render(c)
    suns = ld.shadowing_lights(scene)
    sky = scene.world
    black = bpy.data.worlds.new("Lookdev Black")
    out = {}
    for label, bounces, sun_on in (("sun, single", 0, True), ("sun", 64, True), ("sky", 64, False)):
        scene.world = sky if not sun_on else black
        for ob in suns:
            ob.hide_render = not sun_on
        cycles_ref.configure_unbiased_cycles(scene, spp, 7, max_bounces=bounces)
        out[label] = ld.render_rgba(scene, folder / "terms_cycles.exr")[0]
    return out


def relit_variants(scene, cam, mask) -> dict:
    """The core image's mean with the model of the round before the demo darkened: the scattered
    light's per-point lobe from the moments (``MultipleScattering.lobe_fit`` None) and the
    billboards' ramp from the first pass's light (``result.intensity``), each alone; relit in this
    process by the add-on's own path, then restored."""
    import dataclasses

    ext = sys.modules[common.EXT_MODULE]
    preset = ext.cloudmatrix.presets.PHYSICAL_FIRST_PASS
    keep_ms, keep_pa = preset["multiple_scattering"], ext.cloudmatrix.point_attributes
    out = {}

    def old_ramp(result, metaballs):  # the gradient of the first pass's light (before 2009aef)
        pa = keep_pa(result, metaballs)
        grad = ext.cloudmatrix.light_gradient.light_gradients(metaballs.centers, metaballs.radii,
                                                             result.intensity)
        return dataclasses.replace(pa, light_grad=grad)

    for label, ms, pa in (("lobe fit off (moments)", dataclasses.replace(keep_ms, lobe_fit=None),
                           keep_pa), ("ramp of the first pass's light", keep_ms, old_ramp),
                          ("relit as shipped (check)", keep_ms, keep_pa)):
        preset["multiple_scattering"] = ms
        ext.cloudmatrix.point_attributes = pa  # the name blender/lighting.py calls
        try:
            img = None
            for cloud in ld.clouds(scene):
                ext.blender.lighting.update_cloud(cloud, scene, force=True, use_cache=False)
                part = core_images(cloud, cam)["all"]
                img = part if img is None else img + part
            out[f"core relit: {label}"] = mean_over(img, mask)
        finally:
            preset["multiple_scattering"] = keep_ms
            ext.cloudmatrix.point_attributes = keep_pa
    return out


def mean_over(rgba, mask) -> float:
    return float(ld.luminance(rgba[..., :3])[mask].mean())


def components(mask) -> np.ndarray:
    """Labels (1..n, 0 outside) of the 4-connected parts of a boolean image."""
    lab = np.zeros(mask.shape, np.int32)
    n = 0
    for y, x in zip(*np.nonzero(mask), strict=True):
        if lab[y, x]:
            continue
        n += 1
        lab[y, x] = n
        stack = [(y, x)]
        while stack:
            a, b = stack.pop()
            for c, d in ((a + 1, b), (a - 1, b), (a, b + 1), (a, b - 1)):
                if 0 <= c < mask.shape[0] and 0 <= d < mask.shape[1] and mask[c, d] and not lab[c, d]:
                    lab[c, d] = n
                    stack.append((c, d))
    return lab


def regions(folder: Path, min_pixels: int = 30) -> list[dict]:
    """Each cloud on screen (a connected part of the converged Cycles alpha > 0.05), largest
    first: pixels, box, the mean alpha and linear luminance of CloudMatrix and of Cycles, their
    medians (what the eye reads in a grainy reference), and the two halves' per-pixel rms
    difference over the mean (the reference's grain: 0 converged)."""
    halves = [refscene.load_exr(str(folder / f"cycles_half_{h}.exr")) for h in "ab"]
    ref = 0.5 * (halves[0] + halves[1])
    cm = refscene.load_exr(str(folder / "cloudmatrix.exr"))
    lab = components(ref[..., 3] > 0.05)
    lum = {k: ld.luminance(v[..., :3]) for k, v in (("cm", cm), ("ref", ref), ("a", halves[0]),
                                                     ("b", halves[1]))}
    out = []
    for k in np.argsort(-np.bincount(lab.ravel())[1:]) + 1:
        r = lab == k
        if r.sum() < min_pixels:
            break
        ys, xs = np.nonzero(r)
        mean = float(lum["ref"][r].mean())
        out.append({"x": [int(xs.min()), int(xs.max())], "y": [int(ys.min()), int(ys.max())],
                    "pixels": int(r.sum()), "alpha": float(cm[..., 3][r].mean()),
                    "alpha_ref": float(ref[..., 3][r].mean()),
                    "radiance": float(lum["cm"][r].mean()), "radiance_ref": mean,
                    "median": float(np.median(lum["cm"][r])),
                    "median_ref": float(np.median(lum["ref"][r])),
                    "grain_ref": float(np.sqrt(((lum["a"] - lum["b"])[r] ** 2).mean()) / mean)})
    return out


def print_regions(rows) -> None:
    print("| x | y | pixels | alpha CM / Cycles | radiance CM / Cycles (x) | median CM / Cycles "
          "| Cycles halves' rms / mean |\n|---|---|---:|---:|---:|---:|---:|")
    for g in rows:
        print(f"| {g['x'][0]}-{g['x'][1]} | {g['y'][0]}-{g['y'][1]} | {g['pixels']} | "
              f"{g['alpha']:.3f} / {g['alpha_ref']:.3f} | {g['radiance']:.3f} / "
              f"{g['radiance_ref']:.3f} ({g['radiance'] / g['radiance_ref']:.2f}) | "
              f"{g['median']:.3f} / {g['median_ref']:.3f} | {g['grain_ref']:.2f} |")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("name")
    ap.add_argument("--out", type=Path, default=Path("out/lookdev"))
    ap.add_argument("--spp", type=int, default=32, help="each Cycles term render")
    ap.add_argument("--no-variants", action="store_true", help="skip the relit variants")
    ap.add_argument("--no-cycles", action="store_true", help="skip Cycles' term renders")
    ap.add_argument("--regions", action="store_true", help="only each cloud on screen")
    args = ap.parse_args(argv)
    folder = (args.out / args.name).resolve()
    if args.regions:
        print_regions(regions(folder))
        return
    common.ensure_addon()
    run = json.loads((folder / "lookdev.json").read_text())
    ref = 0.5 * sum(refscene.load_exr(str(folder / f"cycles_half_{h}.exr")) for h in "ab")
    eevee = refscene.load_exr(str(folder / "cloudmatrix.exr"))
    mask = ref[..., 3] >= 0.5
    scene, _ = open_run(folder, args.name, run["frame"])
    cam = core_camera(scene)
    rows = {"Cycles converged (the run)": mean_over(ref, mask),
            "EEVEE (the run)": mean_over(eevee, mask)}
    core = {}
    for cloud in ld.clouds(scene):
        for label, img in core_images(cloud, cam).items():
            core[label] = img if label not in core else core[label] + img  # one cloud: as is
    rows.update({f"core: {k}": mean_over(v, mask) for k, v in core.items()})
    rows["core alpha / EEVEE alpha"] = float(core["all"][..., 3][mask].mean()
                                             / max(eevee[..., 3][mask].mean(), 1e-9))
    report(rows, folder)
    if not args.no_variants:
        rows.update(relit_variants(scene, cam, mask))
        report(rows, folder)
    if not args.no_cycles:
        rows.update({f"Cycles: {k}": mean_over(v, mask)
                     for k, v in cycles_images(scene, folder, args.spp).items()})
        report(rows, folder)


def report(rows: dict, folder: Path) -> None:
    (folder / "terms.json").write_text(json.dumps(rows, indent=1))
    print("\n".join(f"{k:34s} {v:.4f}" for k, v in rows.items()), flush=True)


if __name__ == "__main__":
    main()
