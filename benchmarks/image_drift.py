"""How far a change moves the shipped model's images, against another checkout (no pass/fail).

    .venv/bin/python -m benchmarks.image_drift --base DIR [--width 128]

For a change taken as a tolerance (not to the bit), the figure that says whether
docs/evaluation.md's block errors still stand without the Mitsuba references: on the test clouds
(``evaluate.TEST``) under every sun of ``refs.scene.ALL_SUNS``, the shipped path as the evaluation
runs it (``first_pass(**presets.PHYSICAL_FIRST_PASS)`` at the evaluation's pixel size and scale
0.5, then ``composite`` with ``MultipleScatteringPhase`` at the study camera) in this tree and in
DIR's (``bench_ms_cost.load_tree``). Prints per image the largest relative change of a pixel's
radiance where it is above 1e-3 of the image's brightest, and the change of the image's mean.
A block error is a mean of |model - truth| over blocks divided by the truth's mean, so it moves
by at most the largest relative change (times the model's brightness over the truth's).
"""

from __future__ import annotations

import argparse

import numpy as np

import cloudmatrix as cm

from .bench_ms_cost import load_tree
from .evaluate import TEST, camera, metaballs
from .refs import scene


def image(pkg, name: str, sun: str, width: int) -> np.ndarray:
    """The shipped model's RGB image (H, W, 3) of cloud ``name`` under ``sun`` in tree ``pkg``."""
    mb = metaballs(name)
    mb = pkg.Metaballs(mb.centers, mb.radii, density=mb.density, albedo=0.99)
    light = pkg.DirectionalLight(scene.sun_direction(sun))
    res = pkg.first_pass(mb, [light], pixel_size=float(np.median(mb.radii)) / 10.0, scale=0.5,
                         **pkg.presets.PHYSICAL_FIRST_PASS)
    cam = camera(name, width)
    cam = pkg.Camera(cam.position, cam.look_at, cam.up, width=cam.width, height=cam.height,
                     ortho_width=cam.ortho_width)
    return pkg.composite(mb, res, cam, phase=pkg.MultipleScatteringPhase())[..., :3]


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", required=True, help="the other checkout")
    ap.add_argument("--width", type=int, default=128)
    args = ap.parse_args(argv)
    base = load_tree(args.base)
    worst = widest = 0.0
    for name in TEST:
        for sun in scene.ALL_SUNS:
            now, was = image(cm, name, sun, args.width), image(base, name, sun, args.width)
            lit = was > 1e-3 * was.max()
            rel = float(np.max(np.abs(now - was)[lit] / was[lit])) if lit.any() else 0.0
            mean = float(now.mean() / was.mean() - 1.0)
            spread = float(np.abs(now - was).mean() / was.mean())
            worst, widest = max(worst, rel), max(widest, spread)
            print(f"{name:>10} {sun:>12}: largest relative change {rel:.2e}, mean {mean:+.2e}, "
                  f"mean |change| / mean {spread:.2e}")
    print(f"largest relative change over every image: {worst:.2e}; largest mean |change| over "
          f"the image's mean: {widest:.2e}")


if __name__ == "__main__":
    main()
