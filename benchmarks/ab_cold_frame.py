"""A cold frame of the shipped model, the working tree against an older revision of the own layer
and the first pass, in one process (no pass/fail).

    .venv/bin/python benchmarks/ab_cold_frame.py [--base REV] [--rounds 3] [--threads 1]
        [--reference] [--size 24000]

Loads ``cloudmatrix/first_pass.py``, ``cloudmatrix/own_layer.py``, the compiled sweeps of
``cloudmatrix/_numba_sweep.py``, the shipped keywords of ``cloudmatrix/presets.py`` and, where
``REV`` has them, the layouts of ``cloudmatrix/layout.py`` and the depth matrix of
``cloudmatrix/sun_depth.py`` as they were at ``REV`` (``git show``; the rest of the package is
the working tree's) beside the working
tree's and lights the 24k clouds of ``bench_first_pass`` (``--size``: of another size) with
each, a new cloud every run (moved by a hair: nothing cached), in interleaved rounds, so the
machine's load falls on both alike. Prints fastest / median wall and process CPU time, their
ratios (now / base), whether the float32 intensity and sky are identical, and on two threads
each thread's own CPU time (the caller's and the fixed sky's worker's: where two cores really
run at once, the larger of the two is the frame, unless the solves' third thread makes half the
process CPU time the larger). With ``--reference`` also the paper's loop
(``bench_first_pass.paper_loop``) once per cloud in the same run, and each tree's ratio to it
(reference / wall, fastest and median): the issue's target as both trees meet it at one load.
Speed only as ratios in the same run.
"""

from __future__ import annotations

import argparse
import importlib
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

from cloudmatrix import kernels, presets  # noqa: E402


class _BaseKernels:
    """:mod:`cloudmatrix.kernels` for the base's first pass, its compiled sweeps those of the
    base (``loop``)."""

    def __init__(self, loop):
        self._loop_module = loop

    def _loop(self):
        return self._loop_module

    def __getattr__(self, name):
        return getattr(kernels, name)


def load_base(rev: str, folder: Path):
    """The first pass of ``rev`` with the own layer and the compiled sweeps of ``rev`` (its own
    caches and workers) and the shipped keywords of ``rev`` (``preset``: a revision before
    sky_forward_fraction rejects today's)."""
    modules = {}
    for name in ("_numba_sweep", "own_layer", "first_pass", "presets"):
        path = folder / f"{name}.py"
        path.write_text(subprocess.run(["git", "show", f"{rev}:cloudmatrix/{name}.py"], cwd=ROOT,
                                       check=True, capture_output=True, text=True).stdout)
        full = f"cloudmatrix._base_{name}"
        spec = importlib.util.spec_from_file_location(full, path)
        modules[name] = importlib.util.module_from_spec(spec)
        sys.modules[full] = modules[name]
        spec.loader.exec_module(modules[name])
    for name in ("hidden_depth", "hidden_depths", "as_shown"):  # those rev's first pass has
        if hasattr(modules["first_pass"], name):
            setattr(modules["first_pass"], name, getattr(modules["own_layer"], name))
    if hasattr(modules["first_pass"], "own_layer_pairs"):  # its worker's search: rev's, not
        # the tree's (else rev's frame searched twice, the tree's cache and then its own)
        modules["first_pass"].own_layer_pairs = modules["own_layer"].pairs
    for name in ("layout", "sun_depth"):  # rev's layouts and depth matrix too, where it has
        shown = subprocess.run(["git", "show", f"{rev}:cloudmatrix/{name}.py"], cwd=ROOT,
                               capture_output=True, text=True)  # them (else the tree's)
        if shown.returncode == 0:
            path = folder / f"{name}.py"
            path.write_text(shown.stdout)
            full = f"cloudmatrix._base_{name}"
            spec = importlib.util.spec_from_file_location(full, path)
            modules[name] = importlib.util.module_from_spec(spec)
            sys.modules[full] = modules[name]
            spec.loader.exec_module(modules[name])
    if "layout" in modules:
        modules["first_pass"].make_layout = modules["layout"].make_layout
    if "sun_depth" in modules and hasattr(modules["first_pass"], "_sun_depth"):
        depth = modules["sun_depth"].sun_depth
        modules["first_pass"]._sun_depth = (
            lambda metaballs, light, layout, hidden: depth(metaballs, light, layout, hidden=hidden))
    modules["first_pass"].preset = modules["presets"].PHYSICAL_FIRST_PASS
    if not hasattr(modules["_numba_sweep"], "LANES"):  # the tree's plan widens rev's scratch
        modules["_numba_sweep"].LANES = 1  # by LANES - 1: by nothing, as rev's did
    modules["first_pass"].kernels = _BaseKernels(modules["_numba_sweep"])
    return modules["first_pass"]


def timed_worker(module, seconds):
    """Record the fixed sky worker's thread time of each sweep into ``seconds``."""
    real = module._FixedSkyJob._sweep

    def sweep(self):
        t0 = time.thread_time()
        out = real(self)
        seconds.append(time.thread_time() - t0)
        return out

    module._FixedSkyJob._sweep = sweep


def light(module, mb):
    return module.first_pass(mb, [bench.SUN], ambient=bench.SKY, scale=bench.SCALE,
                             **getattr(module, "preset", presets.PHYSICAL_FIRST_PASS))


def ms(values):
    return f"{1e3 * min(values):.0f} / {1e3 * np.median(values):.0f}"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", default="a29afe2", help="the revision to compare with")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--size", type=int, default=24_000,
                    help="metaballs of bench_first_pass's two clouds (default 24 000)")
    ap.add_argument("--reference", action="store_true",
                    help="also time the paper's loop once per cloud (~15-40 s each)")
    args = ap.parse_args(argv)
    kernels.select_threads(args.threads)
    now = importlib.import_module("cloudmatrix.first_pass")
    with tempfile.TemporaryDirectory() as folder:
        base = load_base(args.base, Path(folder))
        worker: list = []
        for module in (base, now):
            timed_worker(module, worker)
        print(f"# cold frame, {args.size}, {args.threads} thread(s), base {args.base}; load "
              f"{' '.join(f'{x:.1f}' for x in os.getloadavg())}")
        turn = 0
        for cloud, mb in bench.clouds(args.size).items():
            for module in (base, now):  # compiled, and the caches at their steady size
                light(module, bench.moved(mb, 999))
                light(module, bench.moved(mb, 998))
            got = {label: {"wall": [], "cpu": [], "caller": [], "worker": []}
                   for label in ("base", "now")}
            for _ in range(args.rounds):
                for label, module in (("base", base), ("now", now)):
                    for _ in range(2):
                        turn += 1
                        moved = bench.moved(mb, turn)
                        worker.clear()
                        t0, c0, h0 = time.perf_counter(), time.process_time(), time.thread_time()
                        light(module, moved)
                        row = got[label]
                        row["wall"].append(time.perf_counter() - t0)
                        row["cpu"].append(time.process_time() - c0)
                        row["caller"].append(time.thread_time() - h0)
                        row["worker"].append(worker[0] if worker else 0.0)
            if args.reference:  # between the rounds' halves: the same load as the frames
                t0 = time.perf_counter()
                bench.paper_loop(mb)
                loop_s = time.perf_counter() - t0
                for label, row in got.items():
                    wall, cpu = row["wall"], row["cpu"]
                    larger = [max(c, w) for c, w in zip(row["caller"], row["worker"],
                                                        strict=True)]
                    print(f"{cloud:>8} {label:>4}: the paper's loop {loop_s:.1f} s = "
                          f"{loop_s / min(wall):.1f}x / {loop_s / np.median(wall):.1f}x "
                          f"(fastest / median wall), {loop_s / min(cpu):.1f}x / "
                          f"{loop_s / np.median(cpu):.1f}x (CPU)"
                          + (f", {loop_s / min(larger):.1f}x / {loop_s / np.median(larger):.1f}x "
                             f"(busier thread), {2 * loop_s / min(cpu):.1f}x / "
                             f"{2 * loop_s / np.median(cpu):.1f}x (CPU / 2)"
                             if args.threads > 1 else ""))
            moved = bench.moved(mb, 10**6)
            a, b = light(base, moved), light(now, moved)
            same = np.array_equal(a.intensity, b.intensity) and np.array_equal(a.ambient, b.ambient)
            apart = max(float(np.abs(x - y).max() / np.abs(y).max())
                        for x, y in ((a.intensity, b.intensity), (a.ambient, b.ambient)))
            for label, row in got.items():
                larger = [max(c, w) for c, w in zip(row["caller"], row["worker"], strict=True)]
                print(f"{cloud:>8} {label:>4}: wall {ms(row['wall'])} ms, cpu {ms(row['cpu'])}"
                      + (f", caller {ms(row['caller'])}, worker {ms(row['worker'])}, larger "
                         f"{ms(larger)}" if args.threads > 1 else ""))
            ratio = {k: (min(got["now"][k]) / min(got["base"][k]),
                         np.median(got["now"][k]) / np.median(got["base"][k]))
                     for k in ("wall", "cpu")}
            print(f"{cloud:>8} now / base: wall {ratio['wall'][0]:.3f} / {ratio['wall'][1]:.3f}, "
                  f"cpu {ratio['cpu'][0]:.3f} / {ratio['cpu'][1]:.3f}; results identical {same}"
                  + ("" if same else f" (largest difference {apart:.1e} of the largest value)"))


if __name__ == "__main__":
    main()
