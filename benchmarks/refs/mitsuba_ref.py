"""Ground truth: Mitsuba 3 volumetric path tracing of the exact metaball density field.

The field ``sigma_t(x) = sum_i d_i exp(-|x - c_i|^2 / (2 s_i^2))`` (see clouds.py) is sampled at
voxel centres (voxel = min sigma / 2.5 by default) into a ``gridvolume`` (numpy [z, y, x], trilinear,
``to_world`` mapping the unit cube onto the padded bounding box), used as the ``sigma_t`` of a
``heterogeneous`` medium (albedo 0.99, ``hg`` phase g = 0.85) inside a ``cube`` with a ``null`` BSDF.
Light: ``directional`` sun, irradiance 1, ``direction`` = light travel; optional ``constant`` sky.
Integrator ``volpath`` (max_depth 64 by default; 48+ is indistinguishable from unlimited for tau 15),
``hide_emitters`` so the background is black and, with ``pixel_format rgba``, A = 1 - transmittance.
Box pixel filter. Independent sampler, rendered in passes of ``pass_spp`` (the LLVM back end holds a
whole pass in memory).

Command line (writes EXR + PNG previews + a JSON summary; results are cached):

    .venv-bench/bin/python -m benchmarks.refs.mitsuba_ref --clouds cumulus_a --suns all --spp 1024

Python:

    from benchmarks.refs import mitsuba_ref
    res = mitsuba_ref.reference("cumulus_a", "above")   # cached; res["rgba"] (H, W, 4) float32
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from . import cache, scene
from .clouds import CLOUD_NAMES, CUMULUS, Cloud, Grid, column_optical_depth, make_cloud, voxelize

LLVM19 = "/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1"
RENDERER_VERSION = 1

_mi = None


def mitsuba(variant: str | None = None):
    """Import Mitsuba with the fastest working CPU variant (llvm_ad_rgb with LLVM 19, else scalar_rgb).

    LLVM 15 (Debian 12's default) aborts the process on Mitsuba's kernels, so llvm is used only when
    DRJIT_LIBLLVM_PATH points to an existing LLVM >= 16 or Debian's libLLVM 19 is installed.
    """
    global _mi
    if _mi is not None and (variant is None or _mi.variant() == variant):
        return _mi
    if "DRJIT_LIBLLVM_PATH" not in os.environ and os.path.exists(LLVM19):
        os.environ["DRJIT_LIBLLVM_PATH"] = LLVM19
    import mitsuba as mi

    want = variant or os.environ.get("CLOUDMATRIX_MI_VARIANT")
    if want is None:
        want = "llvm_ad_rgb" if os.path.exists(os.environ.get("DRJIT_LIBLLVM_PATH", "")) else "scalar_rgb"
    try:
        mi.set_variant(want)
    except Exception:
        mi.set_variant("scalar_rgb")
    _mi = mi
    return mi


def _transform_unit_cube(grid: Grid, mi, centered: bool):
    size = grid.size
    T = mi.ScalarTransform4f
    if centered:  # the cube shape spans [-1, 1]^3
        return T().translate((grid.origin + size / 2).tolist()) @ T().scale((size / 2).tolist())
    return T().translate(grid.origin.tolist()) @ T().scale(size.tolist())


def sensor_dict(cam: scene.Camera, spp: int, seed: int, mi) -> dict:
    T = mi.ScalarTransform4f
    film = {
        "type": "hdrfilm", "width": cam.width, "height": cam.height, "pixel_format": "rgba",
        "component_format": "float32", "rfilter": {"type": "box"},
    }
    look = T().look_at(origin=list(cam.position), target=list(cam.look_at), up=list(cam.up))
    if cam.is_ortho:
        # Mitsuba's orthographic film spans [-1, 1] horizontally in camera space; scale it.
        s = cam.ortho_width / 2.0
        d = {"type": "orthographic", "to_world": look @ T().scale([s, s, 1.0])}
    else:
        d = {"type": "perspective", "to_world": look, "fov": cam.fov_deg, "fov_axis": "x",
             "near_clip": 0.01, "far_clip": 1e4}
    d["film"] = film
    d["sampler"] = {"type": "independent", "sample_count": spp, "seed": seed}
    return d


def build_scene(cloud: Cloud, sun_dir, cam: scene.Camera, *, spp: int = 64, seed: int = 0,
                albedo: float = 0.99, g: float = 0.85, sky: float | None = None,
                sun_irradiance: float = 1.0, max_depth: int = 64, grid: Grid | None = None):
    mi = mitsuba()
    grid = grid or voxelize(cloud)
    vol = mi.VolumeGrid(np.ascontiguousarray(grid.values[..., None], dtype=np.float32))
    d = {
        "type": "scene",
        "integrator": {"type": "volpath", "max_depth": int(max_depth), "hide_emitters": True},
        "sensor": sensor_dict(cam, spp, seed, mi),
        "sun": {"type": "directional", "direction": [float(x) for x in sun_dir],
                "irradiance": {"type": "rgb", "value": [sun_irradiance] * 3}},
        "cloud": {
            "type": "cube", "to_world": _transform_unit_cube(grid, mi, centered=True),
            "bsdf": {"type": "null"},
            "interior": {
                "type": "heterogeneous", "albedo": float(albedo), "scale": 1.0,
                "sigma_t": {"type": "gridvolume", "grid": vol, "filter_type": "trilinear",
                            "to_world": _transform_unit_cube(grid, mi, centered=False)},
                "phase": {"type": "hg", "g": float(g)},
            },
        },
    }
    if sky:
        d["sky"] = {"type": "constant", "radiance": {"type": "rgb", "value": [float(sky)] * 3}}
    return mi.load_dict(d)


_SCENE_MEMO: dict = {}


def render(cloud: Cloud, sun_dir, cam: scene.Camera, spp: int, seed: int = 0, pass_spp: int = 64,
           grid: Grid | None = None, **kw) -> tuple[np.ndarray, float]:
    """Render (H, W, 4) linear float32 RGBA with ``spp`` samples (in passes). Returns (rgba, seconds)."""
    mi = mitsuba()
    pass_spp = min(pass_spp, spp)
    key = (id(grid), cloud.digest(), tuple(np.round(sun_dir, 9)), cam, pass_spp, tuple(sorted(kw.items())))
    if _SCENE_MEMO.get("key") != key:  # reuse the loaded scene across passes / halves
        _SCENE_MEMO.clear()
        _SCENE_MEMO.update(key=key, scene=build_scene(cloud, sun_dir, cam, spp=pass_spp, seed=seed,
                                                      grid=grid, **kw))
    sc = _SCENE_MEMO["scene"]
    t, c0 = time.perf_counter(), time.process_time()
    acc = None
    n = max(1, spp // pass_spp)
    for k in range(n):
        img = np.array(mi.render(sc, spp=pass_spp, seed=seed * 100003 + k), dtype=np.float64)
        acc = img if acc is None else acc + img
    render.last_cpu_s = time.process_time() - c0
    return (acc / n).astype(np.float32), time.perf_counter() - t


def _render_halves(cloud, sun_dir, cam, spp, target_noise, max_spp, kw):
    """Two independent estimates (A, B) with equal spp; grow them until the noise target is met."""
    step = 64 if target_noise else spp // 2
    first = spp // 2
    sums = [None, None]
    done, t_all, c_all, k = 0, 0.0, 0.0, 0
    while True:
        n = first if done == 0 else step
        for h in range(2):
            img, t = render(cloud, sun_dir, cam, n, seed=1 + 2 * k + h, **kw)
            t_all += t
            c_all += render.last_cpu_s
            sums[h] = img.astype(np.float64) * n if sums[h] is None else sums[h] + img * n
        done += n
        k += 1
        a, b = (sums[0] / done).astype(np.float32), (sums[1] / done).astype(np.float32)
        if not target_noise or 2 * done >= max_spp:
            break
        if scene.two_seed_noise(a, b)["combined_rms_rel"] <= target_noise:
            break
    return a, b, t_all, c_all, 2 * done


def analytic_alpha(cloud: Cloud, cam: scene.Camera) -> np.ndarray:
    """Exact 1 - transmittance per pixel centre for an orthographic camera (closed form)."""
    o, f = cam.ortho_rays()
    tau = column_optical_depth(cloud, o, f)
    return (1 - np.exp(-tau)).reshape(cam.height, cam.width).astype(np.float32)


def reference(cloud_name: str, sun: str | tuple = "above", *, camera: str = "ortho", width: int = 256,
              spp: int = 512, albedo: float = 0.99, g: float = 0.85, sky: float | None = None,
              max_depth: int = 64, tau_max: float | None = None, pass_spp: int = 64,
              target_noise: float | None = 0.03, max_spp: int = 2048,
              use_cache: bool = True, out_dir: str | None = None, verbose: bool = True) -> dict:
    """Cached ground-truth image: two independent halves A and B (different seeds), averaged.

    With ``target_noise`` (default 0.03 = 3 % RMS relative noise of the 8x8 block means of the
    final image, scene.two_seed_noise 'combined_rms_rel'), ``spp`` is the minimum: both halves grow
    by 64 spp steps until the measured noise is below the target or ``max_spp`` is reached.
    ``target_noise=None`` renders exactly ``spp``.

    Returns dict(rgba, half_a, half_b, meta) with meta holding noise (scene.two_seed_noise), timing,
    the voxel grid, the variant, and the analytic-alpha check (ortho only).
    """
    cloud = make_cloud(cloud_name, tau_max=tau_max)
    sun_dir = scene.sun_direction(sun)
    sun_name = sun if isinstance(sun, str) else "custom"
    cam = scene.study_camera(cloud, width=width, kind=camera)
    mi = mitsuba()
    spec = {
        "renderer": "mitsuba", "version": RENDERER_VERSION, "mitsuba": mi.__version__,
        "variant": mi.variant(), "cloud": cloud_name, "digest": cloud.digest(), "sun_name": sun_name,
        "sun": sun_dir, "camera": cam.key(), "spp": spp, "albedo": albedo, "g": g, "sky": sky,
        "max_depth": max_depth, "pass_spp": pass_spp, "target_noise": target_noise,
        "max_spp": max_spp if target_noise else None,
    }
    hit = cache.load("mitsuba", spec) if use_cache else None
    if hit is not None:
        arrays, meta = hit
        res = dict(rgba=arrays["rgba"], half_a=arrays["half_a"], half_b=arrays["half_b"], meta=meta)
    else:
        t0 = time.perf_counter()
        grid = voxelize(cloud)
        t_vox = time.perf_counter() - t0
        kw = dict(albedo=albedo, g=g, sky=sky, max_depth=max_depth, grid=grid, pass_spp=pass_spp)
        a, b, ta, ca, spp_done = _render_halves(cloud, sun_dir, cam, spp, target_noise, max_spp, kw)
        rgba = 0.5 * (a + b)
        meta = {
            "cloud": cloud_name, "sun_name": sun_name, "sun": sun_dir.tolist(), "camera": cam.key(),
            "spp": spp_done, "target_noise": target_noise, "variant": mi.variant(), "grid_xyz": list(grid.shape_xyz), "voxel": grid.voxel,
            "voxel_over_min_sigma": grid.voxel / float(cloud.sigma.min()),
            "time_voxelize_s": t_vox, "time_render_s": ta, "cpu_render_s": ca, "spp_done": spp_done,
            "load_avg_1min": os.getloadavg()[0], "noise": scene.two_seed_noise(a, b),
        }
        if cam.is_ortho:
            al = analytic_alpha(cloud, cam)
            meta["alpha_vs_analytic"] = {"max_abs": float(np.abs(rgba[..., 3] - al).max()),
                                         "mean_abs": float(np.abs(rgba[..., 3] - al).mean())}
        cache.store("mitsuba", spec, {"rgba": rgba, "half_a": a, "half_b": b}, meta)
        res = dict(rgba=rgba, half_a=a, half_b=b, meta=meta)
    if out_dir:
        stem = os.path.join(out_dir, f"mitsuba_{cloud_name}_{sun_name}_{camera}")
        scene.save_exr(stem + ".exr", res["rgba"])
        scene.save_png(stem + ".png", res["rgba"])
    if verbose:
        m = res["meta"]
        print(f"mitsuba {cloud_name:10s} {sun_name:6s} {camera:5s} spp={m['spp']} "
              f"t={m['time_render_s']:.1f}s cpu={m.get('cpu_render_s', float('nan')):.0f}s noise(blocks, combined)={m['noise']['combined_rms_rel']:.4f} "
              f"mean={float(res['rgba'][..., :3].mean()):.4f}" + (" [cache]" if hit else ""), flush=True)
    return res


def metaball_light(cloud: Cloud, sun_dir, *, view_dir=(0.0, 1.0, 0.0), samples: int = 4096,
                   seed: int = 7, albedo: float = 0.99, g: float = 0.85, max_depth: int = 64,
                   grid: Grid | None = None, chunk: int = 1 << 21) -> dict:
    """Per-metaball ground truth at the metaball centres, for a sun of irradiance 1.

    The indirect radiance L(c, w) arriving at a centre c from direction w is what ``volpath``
    returns for a ray starting at c inside the medium (its ``sample()`` called with our own rays);
    the direct sun, a delta, is added in closed form with the exact transmittance
    ``T = exp(-halfline tau toward the sun)`` (clouds.halfline_optical_depth). Two estimates:

    * ``mean_intensity`` J(c) = (1/4pi) * integral of incident radiance = T / (4 pi) + E_uniform[L]
      (fluence / 4 pi; isotropic "light on the metaball").
    * ``inscatter`` S(c) = integral p(w_in . e) / 4pi L dw = p(sun . e) / 4pi * T + E_{w_in ~ HG}[L],
      e = -view_dir the direction light travels to the eye (``view_dir`` = the camera's forward,
      (0, 1, 0) for the study camera): the radiance that unit albedo * sigma_s at c scatters
      toward the camera.
    * ``direct`` T(c), plus the standard errors of the two MC parts (``*_stderr``).

    Cost: 2 * N * samples paths (N = 3000, samples = 4096: ~25 M paths).
    """
    mi = mitsuba()
    import drjit as dr

    grid = grid or voxelize(cloud)
    sun = np.asarray(sun_dir, dtype=np.float64)
    sun /= np.linalg.norm(sun)
    to_eye = -np.asarray(view_dir, dtype=np.float64)
    to_eye /= np.linalg.norm(to_eye)
    cam = scene.Camera((0, 0, 0), (0, 1, 0), width=8, height=8, ortho_width=1.0)
    sc = build_scene(cloud, sun, cam, spp=1, albedo=albedo, g=g, max_depth=max_depth, grid=grid)
    medium = sc.shapes()[0].interior_medium()
    integrator = sc.integrator()
    from .clouds import halfline_optical_depth

    t0 = time.perf_counter()
    T = np.exp(-halfline_optical_depth(cloud, cloud.centers, -sun))
    n = len(cloud)
    rng = np.random.default_rng(seed)
    out = {}
    for mode in ("uniform", "hg"):
        acc = np.zeros(n)
        acc2 = np.zeros(n)
        per = max(1, chunk // n)
        done = 0
        while done < samples:
            m = min(per, samples - done)
            idx = np.repeat(np.arange(n), m)
            u1, u2 = rng.random(len(idx)), rng.random(len(idx))
            if mode == "uniform":
                z = 1 - 2 * u1
                w = _sphere_dir(z, u2)
            else:  # w_in (light travel) ~ HG about to_eye; we trace back along w = -w_in
                w = -_hg_sample(to_eye, g, u1, u2)
            o = cloud.centers[idx]
            ray = mi.RayDifferential3f(mi.Point3f(*[mi.Float(o[:, k].astype(np.float32)) for k in range(3)]),
                           mi.Vector3f(*[mi.Float(w[:, k].astype(np.float32)) for k in range(3)]))
            sampler = mi.load_dict({"type": "independent"})
            sampler.seed(seed * 7919 + done + (0 if mode == "uniform" else 10**7), len(idx))
            L, _, _ = integrator.sample(sc, sampler, ray, medium=medium, active=mi.Bool(True))
            v = np.array(L[0], dtype=np.float64)
            dr.eval()
            s = v.reshape(n, m)
            acc += s.sum(1)
            acc2 += (s**2).sum(1)
            done += m
        mean = acc / samples
        err = np.sqrt(np.maximum(acc2 / samples - mean**2, 0) / samples)
        out[mode] = (mean, err)
    from .harris_lastra import hg_phase

    p_sun = float(hg_phase(np.dot(sun, to_eye), g)) / (4 * np.pi)
    return {
        "direct": T.astype(np.float32),
        "mean_intensity": (T / (4 * np.pi) + out["uniform"][0]).astype(np.float32),
        "mean_intensity_stderr": out["uniform"][1].astype(np.float32),
        "inscatter": (p_sun * T + out["hg"][0]).astype(np.float32),
        "inscatter_stderr": out["hg"][1].astype(np.float32),
        "time_s": time.perf_counter() - t0, "samples": samples,
    }


def _sphere_dir(z, u):
    r = np.sqrt(np.maximum(1 - z * z, 0))
    phi = 2 * np.pi * u
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], -1)


def _hg_sample(axis, g, u1, u2):
    """Directions with cos(angle to axis) ~ Henyey-Greenstein(g)."""
    if abs(g) < 1e-4:
        cos_t = 1 - 2 * u1
    else:
        sq = (1 - g * g) / (1 - g + 2 * g * u1)
        cos_t = (1 + g * g - sq * sq) / (2 * g)
    a = np.asarray(axis, dtype=np.float64)
    t = np.array([1.0, 0, 0]) if abs(a[0]) < 0.9 else np.array([0, 1.0, 0])
    b1 = np.cross(a, t)
    b1 /= np.linalg.norm(b1)
    b2 = np.cross(a, b1)
    sin_t = np.sqrt(np.maximum(1 - cos_t**2, 0))
    phi = 2 * np.pi * u2
    return (cos_t[:, None] * a + (sin_t * np.cos(phi))[:, None] * b1 + (sin_t * np.sin(phi))[:, None] * b2)


def metaball_reference(cloud_name: str, sun="above", *, samples: int = 4096, use_cache=True, **kw) -> dict:
    """Cached :func:`metaball_light` for a named cloud and study sun (view = study camera)."""
    cloud = make_cloud(cloud_name)
    sun_dir = scene.sun_direction(sun)
    mi = mitsuba()
    spec = {"renderer": "mitsuba_metaball", "version": RENDERER_VERSION, "mitsuba": mi.__version__,
            "cloud": cloud_name, "digest": cloud.digest(), "sun_name": sun if isinstance(sun, str) else "custom",
            "sun": sun_dir, "samples": samples, **kw}
    hit = cache.load("mitsuba_metaball", spec) if use_cache else None
    if hit:
        return dict(hit[0], meta=hit[1])
    res = metaball_light(cloud, sun_dir, samples=samples, **kw)
    arrays = {k: v for k, v in res.items() if isinstance(v, np.ndarray)}
    meta = {"time_s": res["time_s"], "samples": samples,
            "rel_stderr_median": {k: float(np.median(arrays[k + "_stderr"] / np.maximum(arrays[k], 1e-12)))
                                  for k in ("mean_intensity", "inscatter")}}
    cache.store("mitsuba_metaball", spec, arrays, meta)
    return dict(arrays, meta=meta)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--clouds", default="cumulus", help="comma list, 'cumulus' or 'all'")
    ap.add_argument("--suns", default="all", help="comma list of " + ",".join(scene.ALL_SUNS) + ", 'all' (the five) or 'low'")
    ap.add_argument("--camera", default="ortho", choices=["ortho", "persp"])
    ap.add_argument("--spp", type=int, default=512, help="minimum spp (exact spp with --target-noise 0)")
    ap.add_argument("--target-noise", type=float, default=0.03,
                    help="grow spp until the 8x8-block RMS noise is below this (0: off)")
    ap.add_argument("--max-spp", type=int, default=2048)
    ap.add_argument("--width", type=int, default=256)
    ap.add_argument("--max-depth", type=int, default=64)
    ap.add_argument("--g", type=float, default=0.85)
    ap.add_argument("--albedo", type=float, default=0.99)
    ap.add_argument("--sky", type=float, default=None, help="constant sky radiance (default none)")
    ap.add_argument("--no-cache", action="store_true")
    ap.add_argument("--out", default="out/refs")
    args = ap.parse_args(argv)
    clouds = {"cumulus": CUMULUS, "all": CLOUD_NAMES}.get(args.clouds, tuple(args.clouds.split(",")))
    named = {"all": tuple(scene.SUNS), "low": tuple(scene.LOW_SUNS)}
    suns = named.get(args.suns) or tuple(args.suns.split(","))
    summary = []
    t = time.perf_counter()
    for c in clouds:
        for s in suns:
            r = reference(c, s, camera=args.camera, width=args.width, spp=args.spp, albedo=args.albedo,
                          g=args.g, sky=args.sky, max_depth=args.max_depth,
                          target_noise=args.target_noise or None, max_spp=args.max_spp,
                          use_cache=not args.no_cache, out_dir=args.out)
            summary.append(r["meta"])
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "mitsuba_summary.json"), "w") as f:
        json.dump(summary, f, indent=1)
    print(f"total {time.perf_counter() - t:.1f}s, variant {mitsuba().variant()}")


if __name__ == "__main__":
    main()
