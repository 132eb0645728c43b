"""First-pass speed: prints measured figures (no pass/fail).

    .venv/bin/python benchmarks/bench_first_pass.py [--quick] [--json docs/bench_first_pass.json]

Cloud: a cumulus of N metaballs (cloudmatrix.shapes.cumulus), one sun plus ambient, default
pixel size (median metaball 10 px in radius) at scale 0.5, so footprints are ~5 elements in
radius, as in the paper's figures. Times are medians over repeats in one process.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import cloudmatrix as cm  # noqa: E402
from cloudmatrix import shapes  # noqa: E402

SUN = cm.DirectionalLight((0.35, 0.25, -1.0), 1.0, (1.0, 0.96, 0.9))
SKY = cm.Ambient(0.3, (0.6, 0.75, 1.0))


#: Fastest wall time of the last timed() call, ms (beside the median on a machine shared with
#: other jobs, where the median is mostly the neighbours' load).
LAST_MIN_MS = [0.0]


def timed(fn, repeats):
    wall, cpu, out = [], [], None
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        out = fn()
        wall.append(time.perf_counter() - w)
        cpu.append(time.process_time() - c)
    LAST_MIN_MS[0] = float(np.min(wall)) * 1e3
    return float(np.median(wall)) * 1e3, float(np.median(cpu)) * 1e3, out


def peak_mb(fn):
    tracemalloc.start()
    fn()
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return peak / 2**20


def rel_error(a, b):
    """Mean absolute difference of the intensities relative to their mean."""
    return float(np.abs(a - b).mean() / np.abs(b).mean())


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats, no 96k cloud")
    ap.add_argument("--json", type=Path, help="also write the figures to this JSON file")
    args = ap.parse_args(argv)
    reps = 3 if args.quick else 11
    report = {"machine": f"{platform.processor() or platform.machine()}, numpy {np.__version__}",
              "scaling": [], "scale_factor": []}
    print(f"# first pass, sun + ambient, scale 0.5 (~5-element footprints); {report['machine']}")
    print(f"{'N':>7} {'wall ms':>9} {'fastest':>8} {'cpu ms':>8} {'batches':>8} {'matrix':>11} {'peak MB':>8}")
    sizes = [2_000, 6_000, 24_000] + ([] if args.quick else [96_000])
    clouds = {n: shapes.cumulus(n, seed=1) for n in sizes}
    for n, mb in clouds.items():
        def run(mb=mb):
            return cm.first_pass(mb, [SUN], ambient=SKY, scale=0.5)
        wall, cpu, res = timed(run, reps if n <= 24_000 else 3)
        fastest = LAST_MIN_MS[0]
        mem = peak_mb(run)
        shape = "x".join(map(str, res.matrix_shape))
        print(f"{n:>7} {wall:>9.1f} {fastest:>8.1f} {cpu:>8.1f} {res.parts[0].n_batches:>8} {shape:>11} {mem:>8.1f}")
        report["scaling"].append(dict(n=n, wall_ms=wall, fastest_ms=fastest, cpu_ms=cpu, batches=res.parts[0].n_batches,
                                      matrix=res.matrix_shape, peak_mb=mem,
                                      parts_ms={k: round(v, 2) for k, v in res.timings.items()}))

    mb = clouds[24_000]
    fast_ms, _, fast = timed(lambda: cm.first_pass(mb, [SUN], ambient=SKY, scale=0.5), reps)
    fast_min = LAST_MIN_MS[0]
    ref_ms, _, ref = timed(lambda: cm.first_pass(mb, [SUN], ambient=SKY, scale=0.5,
                                                 method="reference"), 1)
    diff = float(np.abs(fast.intensity - ref.intensity).max() / np.abs(ref.intensity).max())
    print(f"\n24k: fast {fast_ms:.1f} ms (median; fastest {fast_min:.1f}), reference {ref_ms:.0f} ms, "
          f"speed-up {ref_ms / fast_ms:.1f}x, max |fast - reference| / max = {diff:.2e}")
    report["reference_24k"] = dict(fast_ms=fast_ms, fast_min_ms=fast_min, reference_ms=ref_ms,
                                   speedup=ref_ms / fast_ms, max_rel_diff=diff)
    from benchmarks.refs import harris_lastra as hl

    elem = cm.default_pixel_size(mb) / 0.5
    hl_ms, _, _ = timed(lambda: hl.first_pass(mb.centers, mb.radii, mb.density, SUN.direction,
                                              elem), 3)
    print(f"24k: Harris & Lastra 2001 first pass (CPU reimplementation, sun only, same element "
          f"size): {hl_ms:.0f} ms")
    report["harris_lastra_24k_ms"] = hl_ms

    print("\n# the paper's scaling factor as the speed/accuracy knob (24k, error vs scale 1.0)")
    print(f"{'scale':>6} {'footprint':>9} {'wall ms':>9} {'mean rel err':>13}")
    full = cm.first_pass(mb, [SUN], ambient=SKY, scale=1.0)
    for scale in (1.0, 0.5, 0.35, 0.25, 0.125):
        wall, _, res = timed(lambda s=scale: cm.first_pass(mb, [SUN], ambient=SKY, scale=s), reps)
        err = rel_error(res.intensity, full.intensity)
        print(f"{scale:>6} {10 * scale:>8.1f}e {wall:>9.1f} {err:>13.4f}")
        report["scale_factor"].append(dict(scale=scale, footprint_elements=10 * scale,
                                           wall_ms=wall, mean_rel_err_vs_scale1=err))
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"\nprocess peak RSS {rss:.0f} MB")
    report["peak_rss_mb"] = rss
    if args.json:
        args.json.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
