"""``cloudmatrix.composite`` against the compositor it replaced (a NumPy loop over billboards).

    .venv/bin/python benchmarks/bench_composite.py [--n 3000] [--size 128] [--repeat 7]

Prints fastest and median seconds of the old loop (kept here only for the ratio) and of each
kernel of ``composite`` (numba where installed, the NumPy one always), all measured in this run
on the same lit cumulus, and the largest difference of each image from the old one.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import cloudmatrix as cm  # noqa: E402
from cloudmatrix import shapes  # noqa: E402
from cloudmatrix.composite import TAU_CUTOFF, _compiled_loop  # noqa: E402
from cloudmatrix.optics import peak_optical_depth  # noqa: E402


def old_composite(metaballs, result, camera):
    """The compositor as it was: one NumPy tile per billboard, blended back to front."""
    colours = cm.shade(metaballs, result, camera.position)
    px, py, depth, scale = camera.project(metaballs.centers)
    sigma_px = metaballs.sigma * scale
    tau0 = peak_optical_depth(metaballs.density, metaballs.radii)
    reach = sigma_px * np.sqrt(2.0 * np.log(np.maximum(tau0, TAU_CUTOFF * 1.0001) / TAU_CUTOFF))
    visible = (depth > 0) & (tau0 > 0) & np.isfinite(px) & np.isfinite(py)
    img = np.zeros((camera.height, camera.width, 4))
    for i in np.flatnonzero(visible)[np.argsort(-depth[visible], kind="stable")]:
        x0, x1 = int(max(np.floor(px[i] - reach[i]), 0)), int(min(np.ceil(px[i] + reach[i]),
                                                                   camera.width))
        y0, y1 = int(max(np.floor(py[i] - reach[i]), 0)), int(min(np.ceil(py[i] + reach[i]),
                                                                   camera.height))
        if x0 >= x1 or y0 >= y1:
            continue
        xs = np.arange(x0, x1) + 0.5 - px[i]
        ys = np.arange(y0, y1) + 0.5 - py[i]
        b2 = ys[:, None] ** 2 + xs[None, :] ** 2
        alpha = 1.0 - np.exp(-tau0[i] * np.exp(-b2 / (2.0 * sigma_px[i] ** 2)))
        tile = img[y0:y1, x0:x1]
        tile *= (1.0 - alpha)[..., None]
        tile[..., :3] += alpha[..., None] * colours[i]
        tile[..., 3] += alpha
    return img.astype(np.float32)


def timed(fn, repeat):
    times, out = [], None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return out, min(times), float(np.median(times))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=3000)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--repeat", type=int, default=7)
    args = ap.parse_args(argv)
    mb = shapes.cumulus(args.n, seed=1)
    res = cm.first_pass(mb, [cm.DirectionalLight((0.3, -0.2, -1.0))], ambient=cm.Ambient(0.3))
    ext = float(np.ptp(mb.centers[:, 0]))
    cam = cm.Camera((0, -1.6 * ext, 0.3 * ext), (0, 0, 0.15 * ext), width=args.size,
                    height=args.size)
    kernels = ["numpy"]
    if _compiled_loop() is not None:
        t = time.perf_counter()
        cm.composite(mb, res, cam, kernel="numba")
        print(f"numba: first call (compile or cache load) {time.perf_counter() - t:.2f} s")
        kernels.insert(0, "numba")
    ref, fast0, med0 = timed(lambda: old_composite(mb, res, cam), args.repeat)
    print(f"{args.n} metaballs, {args.size} x {args.size} px, {args.repeat} runs each")
    print(f"{'':<16} {'fastest s':>10} {'median s':>10} {'x old (fastest/median)':>24} "
          f"{'max |diff|':>11}")
    print(f"{'old loop':<16} {fast0:>10.4f} {med0:>10.4f}")
    for k in kernels:
        img, fast, med = timed(lambda k=k: cm.composite(mb, res, cam, kernel=k), args.repeat)
        print(f"{'composite ' + k:<16} {fast:>10.4f} {med:>10.4f} "
              f"{fast0 / fast:>12.1f} / {med0 / med:<9.1f} {np.abs(img - ref).max():>11.2g}")


if __name__ == "__main__":
    main()
