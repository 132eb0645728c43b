"""The own layer's four-axis pass (a cold frame's sun and the fixed sky's three axes), the working
tree against an older revision of ``cloudmatrix/own_layer.py``, in one process (no pass/fail).

    .venv/bin/python benchmarks/ab_own_layer.py [--base main] [--rounds 7] [--size 24000]

Loads ``own_layer.py`` as it was at ``REV`` (``git show``) beside the working tree's, finds
each cloud's pairs once (the tree's finder; the base's cache gets the same arrays: a pass
streams through them, and two copies of them ran at different speeds) and runs
``hidden_depths`` along bench_first_pass's sun and the sky's three axes with each, interleaved,
on one thread (the pass is the caller's), with the tau0, axes and soft depth a cold frame gives
it (``bench_first_pass.cold``, recorded), and the sun's axis alone (a turned sun's one-axis
pass, ``hidden_depth``). Prints fastest / median thread time of each and the ratio (now /
base), then per cloud (bench_first_pass's two 24k clouds and a few small ones)
the depths' differences (the largest relative one where the base's depth exceeds 1e-3, the
largest absolute one) and the cold frame's float32 intensity and ambient with the base's own
layer against the tree's (the largest relative change of any element above 1e-6 of the
largest). Speed only as ratios in the same run.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
import bench_first_pass as bench  # noqa: E402

from cloudmatrix import kernels, own_layer, shapes, sun_depth  # noqa: E402

FP = bench.FIRST_PASS


def load_base(rev: str, folder: Path):
    """``cloudmatrix/own_layer.py`` of ``rev`` as a module of its own (its own caches)."""
    path = folder / "own_layer.py"
    path.write_text(subprocess.run(["git", "show", f"{rev}:cloudmatrix/own_layer.py"], cwd=ROOT,
                                   check=True, capture_output=True, text=True).stdout)
    spec = importlib.util.spec_from_file_location("cloudmatrix._base_own_layer", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def in_use(module):
    """Point the first pass and the depth matrix at ``module``'s own layer."""
    for name in ("hidden_depth", "hidden_depths", "as_shown"):
        setattr(FP, name, getattr(module, name))
    FP.own_layer_pairs = module.pairs
    sun_depth.hidden_depth = module.hidden_depth


def cold_frame(module, mb):
    """(the cold frame's float32 intensity and ambient, the four-axis pass's arguments) with
    ``module``'s own layer."""
    seen = []
    real = module.hidden_depths

    def record(*args):
        seen.append(args)
        return real(*args)

    in_use(module)
    FP.hidden_depths = record
    try:
        res = bench.cold(mb)
    finally:
        in_use(own_layer)
    return res, seen[0]


def depths(module, given):
    forward, back = module.hidden_depths(*given)
    return np.concatenate([forward, back])


def sun_alone(module, given):
    """A turned sun's pass: its axis alone, forward (``hidden_depth``, the one-axis loop)."""
    centers, radii, tau0, axes_, soft_depth = given
    return module.hidden_depth(centers, radii, tau0, axes_[0], soft_depth)


def apart(now, base):
    """(largest relative difference where base > 1e-3, largest absolute difference)."""
    deep = base > 1e-3
    rel = np.abs(now - base)[deep] / base[deep]
    return float(rel.max(initial=0.0)), float(np.abs(now - base).max())


def changed(now, base):
    """The largest relative change of an element of ``base`` above 1e-6 of its largest."""
    now, base = np.asarray(now, np.float64), np.asarray(base, np.float64)
    big = np.abs(base) > 1e-6 * np.abs(base).max()
    return float((np.abs(now - base)[big] / np.abs(base[big])).max(initial=0.0))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", default="main")
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--size", type=int, default=24_000)
    args = ap.parse_args(argv)
    kernels.select("numba")
    with tempfile.TemporaryDirectory() as folder:
        base = load_base(args.base, Path(folder))
        print(f"# own layer four-axis pass, base {args.base}; load "
              f"{' '.join(f'{x:.1f}' for x in os.getloadavg())}")
        big = bench.clouds(args.size)
        for name, mb in big.items():
            given = cold_frame(own_layer, mb)[1]
            shared = own_layer.pairs(*given[:2])  # the same memory for both passes
            base._PAIRS.put(tuple(given[:2]), (), base.Pairs(*shared))
            for label, run in (("four axes", depths), ("sun alone", sun_alone)):
                times = {"base": [], "now": []}
                for module in (base, own_layer):
                    run(module, given)  # compiled, the pairs found
                for _ in range(args.rounds):
                    for key, module in (("base", base), ("now", own_layer)):
                        t0 = time.thread_time()
                        run(module, given)
                        times[key].append(time.thread_time() - t0)
                fast = {k: 1e3 * min(v) for k, v in times.items()}
                mid = {k: 1e3 * float(np.median(v)) for k, v in times.items()}
                print(f"{name:>8} {len(mb)} {label}: base {fast['base']:.1f} / "
                      f"{mid['base']:.1f} ms, now {fast['now']:.1f} / {mid['now']:.1f} ms "
                      f"(fastest / median thread time), now / base "
                      f"{fast['now'] / fast['base']:.3f} / {mid['now'] / mid['base']:.3f}")
        small = {"cumulus 3000": shapes.cumulus(3000),
                 "dense box 1500": shapes.box(1500, (3.0, 3.0, 3.0), seed=1, extinction=0.9),
                 "slab 1500": shapes.box(1500, (8.0, 8.0, 0.6), seed=1)}
        for name, mb in {**big, **small}.items():
            was, given = cold_frame(base, mb)
            res = cold_frame(own_layer, mb)[0]
            want, got = depths(base, given), depths(own_layer, given)
            rel, absolute = apart(got, want)
            change = [changed(getattr(res, k), getattr(was, k)) for k in ("intensity", "ambient")]
            print(f"{name:>20}: hidden depths (8 rows, largest {want.max():.3f}) relative "
                  f"{rel:.2e} (depth > 1e-3), absolute {absolute:.2e}; the frame's intensity "
                  f"{change[0]:.2e}, ambient {change[1]:.2e} relative"
                  f"{' (identical)' if max(change) == 0 else ''}")


if __name__ == "__main__":
    main()
