"""Consecutive cold frames of one process, one line each (no pass/fail).

    .venv/bin/python -m benchmarks.cold_frames [--cloud compact] [--frames 14] [--threads 2]

bench_first_pass's shipped model (sun + sky, scale 0.5) on one of its 24 000-metaball clouds,
the cloud moved by a hair every frame (nothing cached: an animated cloud), after one warm frame.
Per frame: the wall, the process's CPU time and its minor page faults. Shows what the medians of
the other benchmarks mix: the first frames' fresh memory (the caches filling) and the machine's
own speed moving between frames (the CPU time rises with no faults).
"""

from __future__ import annotations

import argparse
import resource
import time

from cloudmatrix import kernels

from . import bench_first_pass as bench


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cloud", default="compact", choices=("compact", "cumulus"))
    ap.add_argument("--frames", type=int, default=14)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    kernels.select_threads(args.threads)
    mb = bench.clouds(24_000)[args.cloud]
    bench.cold(mb)
    for k in range(args.frames):
        cloud = bench.moved(mb, k)
        faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        cpu, wall = time.process_time(), time.perf_counter()
        bench.light(cloud)
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
        faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults
        print(f"frame {k:2d}: wall {wall * 1e3:6.1f} ms, CPU {cpu * 1e3:6.1f} ms, "
              f"minor faults {faults}")


if __name__ == "__main__":
    main()
