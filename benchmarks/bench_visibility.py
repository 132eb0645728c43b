"""``cloudmatrix.visibility.hidden_billboards``: what the renders' cull costs a frame.

    .venv/bin/python benchmarks/bench_visibility.py [--n 24000 36000] [--repeat 7] [--numpy]

A dense cumulus (``shapes.cumulus``, its optical depths x 4: peak ~4, as the look-dev samples'
dense clouds) seen from its side at the look-dev's 200 x 150 (1 px cells) and at 1920 x 1080
(the default grid: the billboards' median sigma 1.5 cells); per size, the fastest and median seconds of the whole call
(projection, sort and loop, CPU seconds; numba, and with ``--numpy`` the NumPy tiles once), how many
billboards it culls, and the share the exact test at the pixel centres culls (the tiles of
``cloudmatrix.composite``, front to back; at 200 x 150 only). The load average is printed.
"""

from __future__ import annotations

import argparse
import functools
import importlib
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import cloudmatrix as cm  # noqa: E402
from cloudmatrix import visibility  # noqa: E402

SIZES = ((200, 150), (1920, 1080))


def exact_hidden(mb, camera) -> tuple[np.ndarray, np.ndarray]:
    """(N,) bool each: every fragment (pixel centre where the opacity is above the cutoff's)
    behind a transmittance under 1/255, the billboards composited front to back at the pixel
    centres; and which have a fragment at all."""
    comp = importlib.import_module("cloudmatrix.composite")  # (the package's name: the function)
    least = -np.expm1(-comp.TAU_CUTOFF)
    trans = np.ones((camera.height, camera.width))
    hidden, drawn = np.zeros(len(mb), bool), np.zeros(len(mb), bool)
    for i, (rows, cols), alpha in comp.billboard_tiles(mb, camera, front_to_back=True):
        inside = alpha > least
        t = trans[rows, cols]
        drawn[i] = inside.any()
        hidden[i] = drawn[i] and bool((t[inside] < visibility.HIDDEN).all())
        trans[rows, cols] = t * (1.0 - alpha)
    return hidden, drawn


def cloud(n: int):
    mb = cm.shapes.cumulus(n, seed=1)
    return cm.Metaballs(mb.centers, mb.radii, density=4.0 * mb.density)


def timed(fn, repeat):
    """(result, fastest, median) of ``repeat`` calls, in CPU seconds of this process (the wall's
    under a load of 4-6 on 2 cores is about twice that)."""
    out, times = None, []
    for _ in range(repeat):
        t0 = time.process_time()
        out = fn()
        times.append(time.process_time() - t0)
    return out, min(times), float(np.median(times))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", nargs="+", type=int, default=[24000, 36000])
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--numpy", action="store_true", help="the NumPy tiles too (seconds a call)")
    args = ap.parse_args(argv)
    print(f"load average {os.getloadavg()[0]:.2f}", flush=True)
    for n in args.n:
        mb = cloud(n)
        c = mb.centers.mean(0)
        cull = functools.partial(visibility.hidden_metaballs, mb)
        for w, h in SIZES:
            camera = cm.Camera(c + np.array([0.0, -40.0, 3.0]), c, fov_deg=40.0, width=w, height=h)
            cull(camera, kernel="numba")  # compiled, or from numba's cache
            hidden, fast, median = timed(functools.partial(cull, camera, kernel="numba"),
                                         args.repeat)
            sigma = mb.sigma * camera.project(mb.centers)[3]
            line = (f"{n:6d} billboards {w}x{h} (cell "
                    f"{visibility.cell_size(w, h, sigma):.2f} px): "
                    f"numba {fast * 1e3:.1f} CPU ms fastest, {median * 1e3:.1f} median; "
                    f"culled {int(hidden.sum())} ({hidden.mean():.1%})")
            if (w, h) == SIZES[0]:  # (one that covers no pixel centre: no fragment to keep)
                exact, drawn = exact_hidden(mb, camera)
                assert not (hidden & drawn & ~exact).any(), "culled a fragment that shows"
                line += f"; the exact test {int(exact.sum())} ({exact.mean():.1%})"
            if args.numpy:
                same, slow, _ = timed(functools.partial(cull, camera, kernel="numpy"), 1)
                line += f"; numpy {slow:.2f} CPU s, " + (
                    "the same" if np.array_equal(same, hidden) else "DIFFERENT")
            print(line + f"  (load {os.getloadavg()[0]:.2f})", flush=True)


if __name__ == "__main__":
    main()
