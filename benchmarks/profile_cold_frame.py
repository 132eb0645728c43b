"""Where a cold frame of the shipped model spends its CPU, per thread and per piece (no pass/fail).

    nice -n 10 .venv/bin/python -m benchmarks.profile_cold_frame [--cloud compact] [--threads 2]
        [--frames 6]

The shipped first pass (``presets.PHYSICAL_FIRST_PASS``, sun + sky, numba) of one of
``bench_first_pass``'s 24 000-metaball clouds, a new cloud every frame (moved by a hair: nothing
cached), after two warm frames. Each piece below is wrapped and timed in the thread that runs it
(``time.thread_time``), exclusive of the wrapped pieces it calls, so a thread's pieces and its
"other" (Python between them, NumPy element-wise work, allocation) add up to its CPU. Prints per
thread and piece the fastest / median ms per frame and the calls per frame, each thread's total,
the frame's wall and process CPU, and the load.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
import bench_first_pass as bench  # noqa: E402

from cloudmatrix import _numba_sweep, kernels, own_layer, presets, sweep  # noqa: E402
from cloudmatrix import multiple_scattering as ms  # noqa: E402

fp = importlib.import_module("cloudmatrix.first_pass")  # the name is also the function's
sun_depth = importlib.import_module("cloudmatrix.sun_depth")

#: (owner, attribute, label): the pieces timed. Functions are wrapped where the caller looks them
#: up (first_pass's own names for what it imported).
PIECES = (
    (fp, "make_layout", "layout + sort"),
    (fp, "class_codes", "stencil classes"),
    (fp._Sweeper, "__init__", "stencil tables (sweeper)"),
    (fp._Optics, "sweep_terms", "sweep terms (footprint area)"),
    (sun_depth, "_matrix_depth", "sun depth matrix"),
    (sun_depth, "light_basis", "sun depth basis"),
    (fp, "own_layer_pairs", "pair search"),
    (own_layer, "pairs", "pair search (cache read)"),
    (fp, "hidden_depths", "own layer: sun + sky pass"),
    (fp._Optics, "sample_factor_of", "own layer: sun factors"),
    (fp._Optics, "both_ways_of", "own layer: sky factors"),
    (fp._Optics, "both_ways", "own layer: sky axis pass"),
    (fp._Sweeper, "run", "sky sweeps"),
    (ms, "solve_lights", "ms: solve sun"),
    (ms, "solve_sky", "ms: solve sky"),
    (fp, "_sky_total", "sky total"),
    (fp, "_added_light", "added light"),
    (fp, "_fixed_sky", "fixed sky wait/total"),
    (own_layer, "_pair_grid", "pair search: cells"),
    (own_layer, "_reused_or_new", "pair search: arrays"),
    (own_layer, "_pair_arrays", "pair search: new arrays"),
    (own_layer, "_widths", "pair search: widths"),
    (own_layer, "as_shown", "own layer: as shown"),
    (fp, "shown_sky_factors", "own layer: sky factor exps"),
    (fp._Optics, "_factors", "own layer: sun factor exps"),
    (sweep, "footprint_overlap", "footprint overlap"),
    (_numba_sweep, "sweep_soft", "sky sweeps: kernel"),
    (sun_depth, "_check_layout", "sun depth: layout check"),
    (sun_depth, "peak_optical_depth", "sun depth: tau0"),
    (fp._Solves, "result", "solve wait"),
)

_stack = threading.local()
TIMELINE: list = []  # (thread, piece, wall start, wall end, thread seconds) of the outermost


def wrap(owner, name, label, spent):
    """Replace ``owner.name`` with a version that adds its exclusive thread time to
    ``spent[(thread, label)]``."""
    real = owner.__dict__[name] if isinstance(owner, type) else getattr(owner, name)

    def timed(*args, **kwargs):
        stack = _stack.__dict__.setdefault("s", [])
        stack.append(0.0)
        t0, t_wall = time.thread_time(), time.perf_counter()
        try:
            return real(*args, **kwargs)
        finally:
            dt = time.thread_time() - t0
            inner = stack.pop()
            if stack:
                stack[-1] += dt
            key = (threading.current_thread().name.split("_")[0], label)
            spent[key][0] += dt - inner
            spent[key][1] += 1
            if len(stack) == 0:  # outermost: its wall span (--timeline)
                TIMELINE.append((key[0], label, t_wall, time.perf_counter(), dt))

    setattr(owner, name, timed)
    return real


def wrap_task(owner, name, label, spent):
    """The whole task a worker thread runs: its thread total."""
    real = owner.__dict__[name]

    def task(*args, **kwargs):
        t0 = time.thread_time()
        try:
            return real(*args, **kwargs)
        finally:
            if threading.current_thread() is not threading.main_thread():  # (else the caller's)
                spent[(threading.current_thread().name.split("_")[0], "TOTAL")][0] += (
                    time.thread_time() - t0)

    setattr(owner, name, task)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cloud", default="compact", choices=("compact", "cumulus"))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--size", type=int, default=24_000)
    ap.add_argument("--timeline", action="store_true",
                    help="also print the last frame's outermost pieces in wall order, per thread")
    args = ap.parse_args(argv)
    kernels.select("numba")
    kernels.select_threads(args.threads)
    mb = bench.clouds(args.size)[args.cloud]

    def light(k):
        return fp.first_pass(bench.moved(mb, k), [bench.SUN], ambient=bench.SKY,
                             scale=bench.SCALE, **presets.PHYSICAL_FIRST_PASS)

    for k in (999, 998, 997, 996):  # compiled, the caches at their steady size (four clouds)
        light(k)
    spent = defaultdict(lambda: [0.0, 0])
    for owner, name, label in PIECES:
        wrap(owner, name, label, spent)
    wrap_task(fp._FixedSkyJob, "_sweep", "sky worker", spent)
    wrap_task(fp._Solves, "_run", "solve worker", spent)
    frames = []
    for k in range(args.frames):
        spent.clear()
        TIMELINE.clear()
        t0, c0, h0 = time.perf_counter(), time.process_time(), time.thread_time()
        light(k)
        spent[("MainThread", "TOTAL")][0] += time.thread_time() - h0
        frames.append((time.perf_counter() - t0, time.process_time() - c0,
                       {key: tuple(v) for key, v in spent.items()}))
    print(f"# cold frame profile: {args.cloud} {args.size}, {args.threads} thread(s), "
          f"{args.frames} frames; load {' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    keys = sorted({key for *_, s in frames for key in s})
    by_thread = defaultdict(list)
    for key in keys:
        by_thread[key[0]].append(key[1])
    for thread, labels in by_thread.items():
        rows = []
        for label in labels:
            vals = [1e3 * s.get((thread, label), (0.0, 0))[0] for *_, s in frames]
            calls = [s.get((thread, label), (0.0, 0))[1] for *_, s in frames]
            rows.append((float(np.median(vals)), label, min(vals), np.median(calls)))
        total = [1e3 * s.get((thread, "TOTAL"), (0.0, 0))[0] for *_, s in frames]
        wrapped = [1e3 * sum(v[0] for (t, lb), v in s.items() if t == thread and lb != "TOTAL")
                   for *_, s in frames]
        other = [t - w for t, w in zip(total, wrapped, strict=True)]
        print(f"{thread}: total {min(total):.1f} / {np.median(total):.1f} ms")
        for med, label, low, calls in sorted(rows, reverse=True):
            if label != "TOTAL":
                print(f"  {label:<32} {low:7.1f} / {med:7.1f} ms  ({calls:g} calls)")
        print(f"  {'other (unwrapped)':<32} {min(other):7.1f} / {np.median(other):7.1f} ms")
    if args.timeline:  # the last frame: wall ms from its start, thread ms of each piece
        print("# the last frame's timeline (wall ms from its start; the piece's thread ms)")
        for thread, label, start, end, dt in sorted(TIMELINE, key=lambda e: e[2]):
            print(f"  {thread:<16} {1e3 * (start - t0):7.1f} - {1e3 * (end - t0):7.1f}  "
                  f"{label:<32} {1e3 * dt:6.1f}")
    wall = [1e3 * w for w, *_ in frames]
    cpu = [1e3 * c for _, c, _ in frames]
    print(f"frame: wall {min(wall):.1f} / {np.median(wall):.1f} ms, process CPU "
          f"{min(cpu):.1f} / {np.median(cpu):.1f} ms")


if __name__ == "__main__":
    main()
