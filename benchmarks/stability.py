"""Temporal stability and hostile input: prints measured figures (no pass/fail).

    .venv/bin/python benchmarks/stability.py [--json docs/stability.json] [--parts ...]
        [--order-softness S] [--blender]

Temporal: a cumulus drifts and evolves while the sun turns 0.25 degrees a frame. Flicker is the
frame-to-frame change that a 4x finer matrix (scale 2.0) does not have: mean |dI - dI_fine| over
metaballs (relative to the mean light) and over pixels of the composited image.
Sun sweep: a fog ball on a voxel lattice (1 743 metaballs, as a fog VDB converts), the artist's
defaults (scale 0.5, one element per render pixel, the split model, a sky), 160 x 120, the sun
turning 1 degree a frame over 12 frames and 0.5 degree over 24. A smooth lighting halves every
frame-to-frame change with the step: the ratios (half step / full step) of the mean |change| and
its 99th percentile, over metaballs and over cloud pixels, should be 0.5 (within 20 %); "worst
half" is the largest share of a 1-degree change that one of its two half steps carries (0.5 when
smooth, 1 when the change comes in one jump). Core: first_pass + composite; ``--blender``: the
add-on converts a fog VDB, ``cloudmatrix.relight`` per frame and EEVEE renders (needs bpy).
Hostile input: what each bad cloud gets (error or result), with time and peak memory.
Fill (``--parts fill``): an evolving cumulus grid converted frame by frame with today's uniform
fill and the two-level fill at the same count, before and after in one run (adaptive_fill.py).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import cloudmatrix as cm  # noqa: E402
from cloudmatrix import shapes  # noqa: E402

FRAMES = 16


def animation(n=3000, seed=2):
    base = shapes.cumulus(n, seed=seed)
    rng = np.random.default_rng(seed)
    wobble = rng.normal(size=(n, 3)) * 0.02
    for f in range(FRAMES):
        a = np.radians(30 + 0.25 * f)
        sun = cm.DirectionalLight((np.cos(a), 0.3, -np.sin(a)))
        centers = base.centers + (0.01 * f, 0.004 * f, 0.0) + wobble * np.sin(0.3 * f)
        yield f, cm.Metaballs(centers, base.radii, extinction=base.extinction), sun


def light_frames(scale, pixel_size, camera):
    lights, images = [], []
    for _, mb, sun in animation():
        res = cm.first_pass(mb, [sun], ambient=cm.Ambient(0.3), scale=scale, pixel_size=pixel_size)
        lights.append(res.intensity[:, 0])
        rgba = cm.composite(mb, res, camera)
        images.append(rgba[..., 0] + (1 - rgba[..., 3]) * 0.4)
    return np.array(lights), np.array(images)


def flicker(values, fine):
    d, df = np.diff(values, axis=0), np.diff(fine, axis=0)
    return float(np.abs(d - df).mean() / np.abs(fine).mean()), float(np.abs(d).mean() / np.abs(df).mean())


def temporal(report):
    _, mb0, _ = next(animation())
    pix = cm.default_pixel_size(mb0)
    ext = float(np.ptp(mb0.centers[:, 0]))
    cam = cm.Camera((0, -1.6 * ext, 0.3 * ext), (0, 0, 0.15 * ext), width=160, height=100)
    fine_l, fine_i = light_frames(2.0, pix, cam)
    print(f"# temporal flicker over {FRAMES} frames (reference: scale 2.0)")
    print(f"{'scale':>6} {'metaball excess':>16} {'x fine change':>14} {'pixel excess':>13}")
    for scale in (1.0, 0.5, 0.25):
        lit, img = light_frames(scale, pix, cam)
        ml, rl = flicker(lit, fine_l)
        mi, _ = flicker(img, fine_i)
        print(f"{scale:>6} {ml:>16.4f} {rl:>14.2f} {mi:>13.4f}")
        report["temporal"].append(dict(scale=scale, metaball_excess=ml, change_ratio=rl,
                                       pixel_excess=mi))


# --------------------------------------------------------------------------- sun sweep

SWEEP_SIZE = (160, 120)
SWEEP_AZIMUTH, SWEEP_ELEVATION, SWEEP_DEGREES = -50.0, 40.0, 12


def fog_ball(n_target=1743, spacing=0.2):
    """Metaballs on a lattice inside a ball, density 1 - r/R (a fog VDB as the add-on fills it:
    one metaball per lattice point, radius = spacing, optical depth scaled by the density)."""
    big = spacing * (n_target * 3 / (4 * np.pi)) ** (1 / 3)
    k = int(np.ceil(big / spacing)) + 1
    ax = np.arange(-k, k + 1) * spacing
    pts = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
    r = np.linalg.norm(pts, axis=1)
    inside = r < big
    plain = cm.Metaballs(pts[inside], np.full(inside.sum(), spacing), extinction=0.3)
    return cm.Metaballs(plain.centers, plain.radii, density=plain.density * (1 - r[inside] / big),
                        albedo=0.99)


def sun_travel(azimuth_deg, elevation_deg=SWEEP_ELEVATION):
    """Travel direction of a sun shining from this azimuth (0 = from -Y) and elevation."""
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    return -np.array([np.sin(az) * np.cos(el), -np.cos(az) * np.cos(el), np.sin(el)])


def sweep_camera(mb):
    ext = float(np.ptp(mb.centers[:, 0]))
    return cm.Camera((0.3 * ext, -2.2 * ext, 0.4 * ext), (0, 0, 0), fov_deg=40,
                     width=SWEEP_SIZE[0], height=SWEEP_SIZE[1])


def step_halving(full, half):
    """Figures of a 1-degree sweep ``full`` (13, ...) against a 0.5-degree one ``half`` (25, ...)
    over the same range (last axis: metaballs or cloud pixels)."""
    d_full, d_half = np.abs(np.diff(full, axis=0)), np.abs(np.diff(half, axis=0))
    first = np.abs(half[1::2] - half[0:-1:2]).mean(1)
    second = np.abs(half[2::2] - half[1::2]).mean(1)
    whole = np.maximum(np.abs(half[2::2] - half[0:-1:2]).mean(1), 1e-30)
    return dict(mean_ratio=float(d_half.mean() / d_full.mean()),
                p99_ratio=float(np.percentile(d_half, 99) / np.percentile(d_full, 99)),
                worst_half=float((np.maximum(first, second) / whole).max()),
                change=float(d_full.mean() / np.abs(full).mean()))


def core_sweep_frames(mb, cam, step, softness):
    pix = 2 * float(np.median(mb.radii)) / 9.0  # the camera's pixel at the cloud, about
    lights, images = [], []
    for f in range(int(round(SWEEP_DEGREES / step)) + 1):
        sun = cm.DirectionalLight(sun_travel(SWEEP_AZIMUTH + step * f), 1.6)
        kw = dict(cm.presets.PHYSICAL_FIRST_PASS)
        if softness is not None:
            kw["order_softness"] = softness
        res = cm.first_pass(mb, [sun], ambient=cm.Ambient(0.3), pixel_size=pix, scale=0.5, **kw)
        lights.append(res.intensity.sum(1))
        rgba = cm.composite(mb, res, cam, phase=cm.presets.PHYSICAL_PHASE)
        images.append(rgba[..., :3].sum(-1))
    alpha = rgba[..., 3]
    return np.array(lights), np.array(images), alpha > 0.05


def print_halving(label, fig):
    print(f"{label:<28} {fig['mean_ratio']:>10.3f} {fig['p99_ratio']:>10.3f} "
          f"{fig['worst_half']:>11.2f} {fig['change']:>12.4f}")


def sun_sweep(report, softness=None):
    mb = fog_ball()
    cam = sweep_camera(mb)
    lit_1, img_1, mask = core_sweep_frames(mb, cam, 1.0, softness)
    lit_h, img_h, _ = core_sweep_frames(mb, cam, 0.5, softness)
    print(f"\n# sun sweep, core: fog ball {len(mb)} metaballs, {SWEEP_SIZE[0]}x{SWEEP_SIZE[1]}, "
          f"sun {SWEEP_DEGREES} degrees in 1- and 0.5-degree steps (smooth: ratios 0.5)")
    print(f"{'':<28} {'mean ratio':>10} {'p99 ratio':>10} {'worst half':>11} {'change/deg':>12}")
    out = {"metaballs": step_halving(lit_1, lit_h),
           "pixels": step_halving(img_1[:, mask], img_h[:, mask])}
    print_halving("core, per metaball", out["metaballs"])
    print_halving("core, composited pixels", out["pixels"])
    report["sun_sweep_core"] = out


def fill_flicker(report, frames=10, count=3000):
    """Flicker of a converted volume: today's uniform fill vs the two-level fill at the same
    count, an evolving cumulus grid filled frame by frame (benchmarks/adaptive_fill.py)."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import adaptive_fill

    out = {"temporal": []}
    adaptive_fill.temporal(count, frames, out)
    report["fill"] = out["temporal"]


def attempt(name, make, report):
    tracemalloc.start()
    t = time.perf_counter()
    try:
        mb, kw = make()
        res = cm.first_pass(mb, [cm.DirectionalLight((0.2, 0.1, -1))], **kw)
        outcome = f"ok: {len(res.intensity)} lit, finite={bool(np.isfinite(res.intensity).all())}"
    except ValueError as err:
        outcome = f"ValueError: {err}"
    dt = time.perf_counter() - t
    peak = tracemalloc.get_traced_memory()[1] / 2**20
    tracemalloc.stop()
    print(f"{name:<28} {dt:>7.2f} s {peak:>8.1f} MB  {outcome[:110]}")
    report["hostile"].append(dict(case=name, seconds=dt, peak_mb=peak, outcome=outcome))


def hostile(report):
    rng = np.random.default_rng(0)
    print("\n# hostile input")
    cases = {
        "NaN centre": lambda: (cm.Metaballs([[0, 0, 0], [np.nan, 0, 0]], [1, 1]), {}),
        "zero radius": lambda: (cm.Metaballs([[0, 0, 0], [1, 0, 0]], [1, 0]), {}),
        "1e6 apart, default pixel": lambda: (cm.Metaballs([[0, 0, 0], [1e6, 0, 0]], [1, 1]), {}),
        "1e6 apart, pixel 1e3": lambda: (cm.Metaballs([[0, 0, 0], [1e6, 0, 0]], [1, 1]),
                                          dict(pixel_size=1e3)),
        "all coincident x2000": lambda: (cm.Metaballs(np.zeros((2000, 3)), np.ones(2000)), {}),
        "tiny pixel (huge matrix)": lambda: (shapes.box(1000, seed=1), dict(pixel_size=1e-4)),
        "400k metaballs": lambda: (cm.Metaballs(rng.uniform(-40, 40, (400_000, 3)),
                                                 np.full(400_000, 0.3)), dict(scale=0.5)),
    }
    for name, make in cases.items():
        attempt(name, make, report)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path)
    ap.add_argument("--parts", nargs="+", default=["temporal", "sweep", "hostile"],
                    choices=["temporal", "sweep", "hostile", "fill"],
                    help="fill (not in the default): uniform vs two-level volume fill flicker")
    ap.add_argument("--order-softness", type=float, default=None,
                    help="first_pass order_softness for the core sun sweep (default: the core's)")
    ap.add_argument("--blender", action="store_true",
                    help="also the sun sweep through the add-on and EEVEE (bpy)")
    args = ap.parse_args(argv)
    report = {"temporal": [], "hostile": []}
    if args.json and args.json.exists():  # keep the parts not run this time
        report.update(json.loads(args.json.read_text()))
    if "temporal" in args.parts:
        report["temporal"] = []
        temporal(report)
    if "sweep" in args.parts:
        sun_sweep(report, args.order_softness)
    if args.blender:
        from stability_blender import blender_sun_sweep

        blender_sun_sweep(report, step_halving, print_halving)
    if "hostile" in args.parts:
        report["hostile"] = []
        hostile(report)
    if "fill" in args.parts:
        fill_flicker(report)
    if args.json:
        args.json.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
