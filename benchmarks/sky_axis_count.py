"""How many fixed sky axes the sky needs: accuracy and cost of each axis set (no pass/fail).

    .venv/bin/python benchmarks/sky_axis_count.py [--samples 200] [--directions 96]
        [--sets cube octahedron] [--budget]

The fixed sky (first_pass's sky_axes="fixed") sweeps each axis of ``first_pass.SKY_AXES`` down
and back up. The sets compared: "cube", the shipped four body diagonals of a cube standing on a
face (eight directions), and "octahedron", three orthogonal axes with the same elevation
(35.3 degrees, a cube standing on a corner: six directions), each turned off the voxel lattice's
diagonals (``first_pass.sky_axes_for``). Per set, on the demo's two clouds and the low-sun flat
box of ``sky_directions.py`` (truth: the brute-force sky there) and on the 24k cumulus and
compact cloud of ``bench_first_pass.py`` (truth on the samples): rule / truth (median, p10,
p90, MAE), the per-metaball difference from the cube's sky (mean and p99 of |set - cube| / the
cube's mean), and the cold sky's thread time (``_fixed_transmittance``, one thread, fastest /
median of 3). ``--budget``: also the shipped render per pixel against the first set's and
``sky_budget.py``'s 1 000 -> 8 000 figures for each set. ``--flicker``: the sky's frame-to-frame
flicker on ``stability.py``'s drifting cumulus (the sky per metaball at scale 0.5 against 2.0,
``stability.flicker``: its excess over the fine matrix's change, relative to the mean sky).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "benchmarks")]
import bench_first_pass as bench  # noqa: E402
import sky_directions as sd  # noqa: E402

from cloudmatrix import kernels  # noqa: E402

fp = importlib.import_module("cloudmatrix.first_pass")


@contextlib.contextmanager
def axes(name):
    """first_pass with the axis set ``name`` (the sky cache cleared either side)."""
    saved = fp.SKY_AXES
    fp.SKY_AXES = fp.sky_axes_for(name)
    fp.clear_sky_cache()
    try:
        yield
    finally:
        fp.SKY_AXES = saved
        fp.clear_sky_cache()


def cold_sky_ms(mb, repeats=3) -> str:
    """Thread time of the fixed sky alone (layouts, sweeps, own-layer passes), a cold cloud."""
    optics = fp._Optics(mb, 0.513, True, True)
    median = float(np.median(mb.radii))
    size = fp.SKY_COARSENING * fp.default_pixel_size(mb) / bench.SCALE
    times = []
    for _ in range(repeats + 1):
        fp.clear_sky_cache()
        t0 = time.thread_time()
        fp._fixed_transmittance(mb, optics, size, 2.0, kernels.active(), 0.25 * median)
        times.append((time.thread_time() - t0) * 1e3)
    return f"{min(times[1:]):.0f} / {np.median(times[1:]):.0f} ms"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=200)
    ap.add_argument("--directions", type=int, default=96)
    ap.add_argument("--sets", nargs="+", default=["cube", "octahedron"])
    ap.add_argument("--budget", action="store_true")
    ap.add_argument("--flicker", action="store_true")
    args = ap.parse_args(argv)
    kernels.select_threads(1)
    print(f"# load {' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    dirs = sd.sphere(args.directions)
    rng = np.random.default_rng(0)
    cases = [(f"demo frame {f}", *sd.demo_cloud(f)) for f in (1, 10)] + [("flat box", *sd.flat_box())]
    cases += [(f"24k {name}", mb, bench.SUN) for name, mb in bench.clouds(24_000).items()]
    for name, mb, sun in cases:
        pick = np.sort(rng.choice(len(mb), min(args.samples, len(mb)), replace=False))
        truth = sd.true_sky(mb, pick, dirs)
        print(f"\n{name}: {len(mb)} metaballs, truth mean {truth.mean():.3f}")
        skies = {}
        for label in args.sets:
            with axes(label):
                skies[label] = sd.sky_of(mb, sun)
                cost = cold_sky_ms(mb) if name.startswith("24k") else ""
            diff = np.abs(skies[label] - skies[args.sets[0]]) / skies[args.sets[0]].mean()
            print(f"  {label:11s} {sd.figures(skies[label][pick], truth)}  vs {args.sets[0]}: "
                  f"mean {diff.mean():.3f} p99 {np.percentile(diff, 99):.3f}  {cost}")
    if args.flicker:
        flicker(args.sets)
    if args.budget:
        images(args.sets)
        import sky_budget
        for label in args.sets:
            print(f"\n# sky_budget.py, axis set {label}")
            with axes(label):
                sky_budget.main([])


def flicker(sets):
    import stability

    import cloudmatrix as cm

    _, first, _ = next(stability.animation())
    pixel = cm.default_pixel_size(first)
    print("\n# the sky's flicker, stability.py's drifting cumulus, scale 0.5 against 2.0")
    for label in sets:
        with axes(label):
            sky = {scale: np.array([cm.first_pass(
                mb, [sun], ambient=cm.Ambient(1.0), scale=scale, pixel_size=pixel,
                **cm.presets.PHYSICAL_FIRST_PASS).ambient[:, 0]
                for _, mb, sun in stability.animation()], float) for scale in (2.0, 0.5)}
        excess, ratio = stability.flicker(sky[0.5], sky[2.0])
        print(f"  {label:11s} excess {excess:.4f}, x fine change {ratio:.2f}, "
              f"mean sky {sky[0.5].mean():.4f}")


def images(sets):
    """The shipped render of sky_budget.py's clouds at 8 000 metaballs under each set, per
    pixel against the first set's: mean and p99 of |difference| / the first's mean, of the
    whole image and of the sky term painted flat."""
    import sky_budget

    import cloudmatrix as cm
    from cloudmatrix import budget

    mesh = (sky_budget._BUDGET_SUN, sky_budget._BUDGET_SKY, sky_budget._BUDGET_CAMERA)
    scenes = {"particles": (sky_budget.particles(8000), (
        sky_budget.test_budget._SUN, sky_budget.test_budget._SKY,
        cm.Camera(**sky_budget.test_budget._CAMERA)))}
    for d in (5.76, 17.28):
        scenes[f"mesh, Density {d:g}"] = (sky_budget._fitted_sphere(8000, d), mesh)
    print("\n# images at 8 000 metaballs, per pixel against " + sets[0])
    for name, (mb, (sun, sky, camera)) in scenes.items():
        shots = {}
        for label in sets:
            with axes(label):
                res = cm.first_pass(mb, [sun], ambient=sky, scale=0.5,
                                    pixel_size=budget.matrix_pixel_size(0.108, 0.5, mb.radii),
                                    **cm.presets.PHYSICAL_FIRST_PASS)
                amb = np.asarray(cm.point_attributes(res, mb).ambient, np.float64)
                shots[label] = [cm.composite(mb, res, camera, phase=cm.presets.PHYSICAL_PHASE,
                                             **kw)[..., :3]
                                for kw in ({}, {"colours": amb * mb.albedo[:, None],
                                               "smooth_light": False})]
        for label in sets[1:]:
            row = []
            for what, a, b in zip(("image", "sky term"), shots[sets[0]], shots[label], strict=True):
                d = np.abs(b - a) / a.mean()
                row.append(f"{what} mean {b.mean() / a.mean() - 1:+.2%}, |d| mean {d.mean():.4f} "
                           f"p99 {np.percentile(d, 99):.4f}")
            print(f"  {name:18s} {label}: " + "; ".join(row))


if __name__ == "__main__":
    main()
