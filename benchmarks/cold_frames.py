"""Consecutive cold frames of one process, one line each (no pass/fail).

    .venv/bin/python -m benchmarks.cold_frames [--cloud compact] [--frames 14] [--threads 2]
        [--reference ROUNDS]

bench_first_pass's shipped model (sun + sky, scale 0.5) on one of its 24 000-metaball clouds,
the cloud moved by a hair every frame (nothing cached: an animated cloud's frames one after
another, nothing else between them), after four warm frames (the caches at their steady size).
Per frame: the wall, the process's CPU time and its minor page faults. Shows what the medians of
the other benchmarks mix: the first frames' fresh memory (the caches filling) and the machine's
own speed moving between frames (the CPU time rises with no faults). ``--reference ROUNDS``:
that many rounds of the paper's loop (``bench_first_pass.paper_loop``) once and ``--frames``
frames after it, and the ratios loop / frame, fastest and median, all in this run; then each
frame's ratio to the loop of its own round, their largest and median (the machine's speed moves
within minutes: a frame set against the loop run seconds before it, not against the median of
loops run minutes apart).
"""

from __future__ import annotations

import argparse
import resource
import time

import numpy as np

from cloudmatrix import kernels

from . import bench_first_pass as bench


def frame(cloud) -> float:
    """One cold frame of ``cloud``, printed; returns its wall seconds."""
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    cpu, wall = time.process_time(), time.perf_counter()
    bench.light(cloud)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults
    print(f"  frame: wall {wall * 1e3:6.1f} ms, CPU {cpu * 1e3:6.1f} ms, minor faults {faults}")
    return wall


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cloud", default="compact", choices=("compact", "cumulus"))
    ap.add_argument("--frames", type=int, default=14)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reference", type=int, default=0, metavar="ROUNDS")
    args = ap.parse_args(argv)
    kernels.select("numba" if kernels.available() else "numpy")
    kernels.select_threads(args.threads)
    mb = bench.clouds(24_000)[args.cloud]
    for k in range(4):
        bench.light(bench.moved(mb, 10**6 + k))
    loops, walls, paired, turn = [], [], [], 0
    for _ in range(max(args.reference, 1)):
        if args.reference:
            t = time.perf_counter()
            bench.paper_loop(mb)
            loops.append(time.perf_counter() - t)
            print(f"paper's loop {loops[-1]:.2f} s")
        for _ in range(args.frames):
            turn += 1
            walls.append(frame(bench.moved(mb, turn)))
            if loops:
                paired.append(loops[-1] / walls[-1])
    if loops:
        fast, mid = min(loops) / min(walls), float(np.median(loops) / np.median(walls))
        print(f"{args.cloud}: loop {min(loops):.2f} / {np.median(loops):.2f} s, frames "
              f"{min(walls) * 1e3:.1f} / {np.median(walls) * 1e3:.1f} ms: {fast:.1f}x / {mid:.1f}x")
        print(f"{args.cloud}, each frame against its own round's loop (seconds before it): "
              f"{max(paired):.1f}x / {np.median(paired):.1f}x (fastest / median)")


if __name__ == "__main__":
    main()
