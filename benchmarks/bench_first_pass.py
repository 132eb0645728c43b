"""First-pass speed of the shipped model on both kernels against the paper's loop (no pass/fail).

    .venv/bin/python benchmarks/bench_first_pass.py [--quick] [--json docs/bench_first_pass.json]

What the add-on runs: ``first_pass(**presets.PHYSICAL_FIRST_PASS)`` (the suns' beam alone, the
soft order at its default ``order_softness=0.25``, the sky along six fixed directions)
with one sun and the sky (Ambient), default pixel size (median metaball 10 px in radius) at
scale 0.5, so footprints are ~5 elements in radius, as in the paper's figures. Two 24 000-metaball
clouds: ``shapes.cumulus(24000)`` and the same cumulus squeezed to half its size (a compact,
denser cloud: neighbours half as far apart, twice the metaballs along each light path).

The reference is the paper's loop at the paper's cost: ``method="reference"`` with the sky along
the sun's axis (``sky_axes="sun"``: the sun's sweep and one reverse sweep), not the six fixed sky
sweeps the shipped model adds. Each kernel has two rows: "sun turned" (the sun turns a little each
run, the cloud unchanged, so the fixed sky comes from its cache: what a drag of the sun costs)
and "cloud changed" (each run a new cloud, moved by a hair: nothing cached, what a frame of an
animated cloud costs; with numba the fixed sky is swept on a second thread beside the sun,
``kernels.threads()``), and numba a third, "1 thread": cloud changed on one thread. Ratio = reference / row, for the fastest and for the median run, all
measured in the same run; "paired": the median of each run's ratio to its own round's loop
(run seconds before it: the machine's speed moves within minutes). Then sizes 2k-200k on numba (cold, linear growth), the scaling factor,
numba's first compile and its load from the cache.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import cloudmatrix as cm  # noqa: E402
from cloudmatrix import kernels, presets, shapes  # noqa: E402

SUN = cm.DirectionalLight((0.35, 0.25, -1.0), 1.0, (1.0, 0.96, 0.9))
SKY = cm.Ambient(0.3, (0.6, 0.75, 1.0))
SCALE = 0.5
FIRST_PASS = importlib.import_module("cloudmatrix.first_pass")  # the name is also the function's


def clouds(n):
    """The benchmark's two clouds of n metaballs: the cumulus and the compact one."""
    width = 24.0 * (n / 24_000) ** (1 / 3)  # shapes.cumulus's own default width
    return {"cumulus": shapes.cumulus(n, seed=1),
            "compact": shapes.cumulus(n, seed=1, width=0.5 * width)}


def light(mb, method="fast", scale=SCALE, sun=SUN, **kw):
    return cm.first_pass(mb, [sun], ambient=SKY, scale=scale, method=method,
                         **{**presets.PHYSICAL_FIRST_PASS, **kw})


def paper_loop(mb):
    """The reference: the paper's loop with the paper's sky cost (the sun's axis both ways),
    without the shipped model's multiple-scattering solve (not the paper's), and with Eq. 3's
    forward share for the sun and the sky (the preset's suns sweep the beam alone: the same
    reference as before that)."""
    return light(mb, "reference", sky_axes="sun", multiple_scattering=None,
                 forward_fraction=None, sky_forward_fraction=None)


def cold(mb, **kw):
    """The whole model, nothing of the fixed sky cached (what a changed cloud costs)."""
    FIRST_PASS.clear_sky_cache()
    return light(mb, **kw)


def turned_sun(k):
    """The benchmark's sun turned k tenths of a degree about the vertical (a drag)."""
    a = np.radians(0.1 * k)
    x, y, z = SUN.direction
    return cm.DirectionalLight((x * np.cos(a) - y * np.sin(a), x * np.sin(a) + y * np.cos(a), z),
                               SUN.strength, SUN.color)


def moved(mb, k):
    """The cloud moved by a hair: a new cloud for every cache, the same work."""
    return cm.Metaballs(mb.centers + 1e-6 * (k + 1), mb.radii, extinction=mb.extinction,
                        albedo=mb.albedo)


class Runs:
    """Wall times of one case, gathered over rounds that interleave the cases, so a neighbour's
    load spreads over all of them; keeps the fastest run's result."""

    def __init__(self):
        self.ms, self.best, self.paired = [], None, []

    def run(self, fn, reference_ms=None):
        """One timed run; ``reference_ms``: the paper's loop of this round, which the run's
        paired ratio is taken against."""
        t = time.perf_counter()
        out = fn()
        ms = (time.perf_counter() - t) * 1e3
        if not self.ms or ms < min(self.ms):
            self.best = out
        self.ms.append(ms)
        if reference_ms is not None:
            self.paired.append(reference_ms / ms)

    @property
    def fastest(self):
        return float(np.min(self.ms))

    @property
    def median(self):
        return float(np.median(self.ms))


def peak_mb(fn):
    tracemalloc.start()
    fn()
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return peak / 2**20


#: New clouds lit before the timed runs: the caches (pairs, fixed sky: four clouds each) filled,
#: so a timed run's arrays are the spare ones a dropped cloud left, not fresh memory (the first
#: round's first cloud-changed runs cost the compact cloud 83-113 ms against 73-77 after).
WARM_CLOUDS = 4
CASES = ("sun turned", "cloud changed", "1 thread")
#: "1 thread": cloud changed with kernels.select_threads(1), the fixed sky swept after the sun
#: instead of beside it on a second core (numba only: the NumPy path never uses a thread)


def one_thread(fn):
    before = kernels.threads()
    kernels.select_threads(1)
    try:
        return fn()
    finally:
        kernels.select_threads(before)


def cases_of(name):
    return CASES if name == "numba" else CASES[:2]


def against_reference(reps, ref_reps, names):
    """Both kernels, sun turned and cloud changed, and the paper's loop on the two 24k clouds;
    each round one reference run, then a share of each row's runs."""
    rows = []
    print("\n# 24 000 metaballs: shipped model vs the paper's loop (sky_axes='sun'; "
          "ratio = reference / row)")
    print(f"{'cloud':>8} {'kernel':>9} {'case':>13} {'fastest':>9} {'median':>9} "
          f"{'x fastest':>10} {'x median':>9} {'paired':>7}  parts ms (fastest run)")
    per_round = -(-reps // ref_reps)
    for cloud, mb in clouds(24_000).items():
        ref = Runs()
        fast = {(name, case): Runs() for name in names for case in cases_of(name)}
        for name in names:  # the caches at their steady size, as from an animation's fifth
            kernels.select(name)  # frame on (its first frames' fresh memory: cold_frames)
            for k in range(WARM_CLOUDS):
                light(moved(mb, 10**6 + k))
        turn = 0  # each run a new sun angle and a new cloud, built outside the timing
        for _ in range(ref_reps):
            ref.run(lambda mb=mb: paper_loop(mb))
            for name in names:
                kernels.select(name)
                cold(mb)  # this kernel's sky in the cache: the drag starts from a lit cloud
                loop = ref.ms[-1]  # this round's: each run's paired ratio
                for _ in range(per_round):
                    turn += 1
                    sun, new_cloud = turned_sun(turn), moved(mb, turn)
                    fast[name, CASES[0]].run(lambda mb=mb, sun=sun: light(mb, sun=sun), loop)
                    fast[name, CASES[1]].run(lambda m=new_cloud: light(m), loop)
                    if name == "numba":
                        other = moved(mb, 100_000 + turn)  # new to every cache too
                        fast[name, CASES[2]].run(lambda m=other: one_thread(lambda: light(m)),
                                                 loop)
        print(f"{cloud:>8} {'reference':>9} {'paper loop':>13} {ref.fastest:>9.0f} "
              f"{ref.median:>9.0f}")
        for (name, case), runs in fast.items():
            res = runs.best
            parts = {k: round(v, 1) for k, v in res.timings.items()}
            x_min, x_med = ref.fastest / runs.fastest, ref.median / runs.median
            x_paired = float(np.median(runs.paired))
            print(f"{cloud:>8} {name:>9} {case:>13} {runs.fastest:>9.1f} {runs.median:>9.1f} "
                  f"{x_min:>10.1f} {x_med:>9.1f} {x_paired:>7.1f}  {parts}")
            rows.append(dict(cloud=cloud, kernel=res.kernel, case=case, fastest_ms=runs.fastest,
                             median_ms=runs.median, reference_fastest_ms=ref.fastest,
                             reference_median_ms=ref.median, ratio_fastest=x_min,
                             ratio_median=x_med, ratio_paired_median=x_paired,
                             matrix=res.matrix_shape,
                             batches=res.parts[0].n_batches, parts_ms=parts))
    kernels.select("auto")
    print("(both kernels equal the loop to 1e-9: tests/core/test_kernels.py)")
    return rows


def scaling(sizes, reps):
    """The numba kernel from 2k to 200k metaballs, both clouds, all sizes in every round."""
    cases = {(n, cloud): mb for n in sizes for cloud, mb in clouds(n).items()}
    runs = {case: Runs() for case in cases}
    for _ in range(reps):
        for case, mb in cases.items():
            runs[case].run(lambda mb=mb: cold(mb))
    rows = []
    print("\n# numba kernel, cold (sky not cached), growth with N (ms per 1 000 metaballs "
          "should stay flat)")
    print(f"{'N':>8} {'cloud':>8} {'fastest':>9} {'median':>9} {'ms/1k':>7} {'matrix':>11} "
          f"{'peak MB':>8}")
    for (n, cloud), mb in cases.items():
        r = runs[n, cloud]
        mem = peak_mb(lambda mb=mb: cold(mb))
        shape = "x".join(map(str, r.best.matrix_shape))
        print(f"{n:>8} {cloud:>8} {r.fastest:>9.1f} {r.median:>9.1f} "
              f"{r.fastest / n * 1e3:>7.2f} {shape:>11} {mem:>8.1f}")
        rows.append(dict(n=n, cloud=cloud, kernel=r.best.kernel, fastest_ms=r.fastest,
                         median_ms=r.median, ms_per_1k=r.fastest / n * 1e3,
                         matrix=r.best.matrix_shape, peak_mb=mem,
                         parts_ms={k: round(v, 2) for k, v in r.best.timings.items()}))
    return rows


def scale_factor(reps):
    """The paper's scaling factor as the speed/accuracy knob (24k cumulus, numba)."""
    scales = (1.0, 0.5, 0.35, 0.25, 0.125)
    mb = clouds(24_000)["cumulus"]
    runs = {s: Runs() for s in scales}
    for _ in range(reps):
        for s in scales:
            runs[s].run(lambda s=s: cold(mb, scale=s))
    full = runs[1.0].best
    rows = []
    print("\n# the paper's scaling factor (24k cumulus, numba, cold; error vs scale 1.0)")
    print(f"{'scale':>6} {'footprint':>9} {'fastest':>9} {'median':>9} {'mean rel err':>13}")
    for s, r in runs.items():
        err = float(np.abs(r.best.intensity - full.intensity).mean()
                    / np.abs(full.intensity).mean())
        print(f"{s:>6} {10 * s:>8.1f}e {r.fastest:>9.1f} {r.median:>9.1f} {err:>13.4f}")
        rows.append(dict(scale=s, footprint_elements=10 * s, fastest_ms=r.fastest,
                         median_ms=r.median, mean_rel_err_vs_scale1=err))
    return rows


WARM = ("import time; t = time.perf_counter(); from cloudmatrix import kernels; "
        "print(kernels.warm_up(), time.perf_counter() - t)")


def compile_times():
    """numba's first compile (an empty cache folder) and the load from that cache, each in a
    fresh interpreter: (warm_up seconds, with the import of numba and the core) each."""
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache, CLOUDMATRIX_KERNEL="numba")
        got = []
        for _ in range(2):
            out = subprocess.run([sys.executable, "-c", WARM], cwd=ROOT, env=env, check=True,
                                 capture_output=True, text=True).stdout.split()
            got.append([float(x) for x in out])
    (first, first_all), (cached, cached_all) = got
    print(f"\nnumba: first compile {first:.2f} s (with imports {first_all:.2f} s), "
          f"from the cache {cached:.2f} s (with imports {cached_all:.2f} s)")
    return dict(first_compile_s=first, first_with_imports_s=first_all, cached_load_s=cached,
                cached_with_imports_s=cached_all)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help="fewer repeats, one reference run, sizes 2k, 24k and 200k only")
    ap.add_argument("--json", type=Path, help="also write the figures to this JSON file")
    args = ap.parse_args(argv)
    reps, ref_reps = (3, 1) if args.quick else (12, 3)
    sizes = [2_000, 24_000, 200_000] if args.quick else [2_000, 6_000, 24_000, 60_000, 100_000,
                                                          200_000]
    names = ["numba", "numpy"] if kernels.available() else ["numpy"]
    report = {"machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
                         f"numpy {np.__version__}", "quick": args.quick,
              "config": "first_pass(**PHYSICAL_FIRST_PASS), sun + Ambient, scale 0.5, "
                        "soft order 0.25 (the default); reference: the loop, sky_axes='sun'",
              "load": os.getloadavg()}
    print(f"# first pass, shipped model, sun + sky, scale 0.5 (~5-element footprints); "
          f"{report['machine']}; kernels: {', '.join(names)}; load "
          f"{' '.join(f'{x:.1f}' for x in report['load'])}")
    if kernels.available():
        report["compile"] = compile_times()
        report["warm_up_s"] = kernels.warm_up()
    report["against_reference"] = against_reference(reps, ref_reps, names)
    if kernels.available():
        report["scaling"] = scaling(sizes, reps)
        report["scale_factor"] = scale_factor(reps)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"\nprocess peak RSS {rss:.0f} MB")
    report["peak_rss_mb"] = rss
    if args.json:
        args.json.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
