"""How the sky term moves with the detail setting (issue 11 item 3): prints figures.

    .venv/bin/python benchmarks/sky_budget.py [--densities 5.76 17.28] [--dense 60 120]

Two of the budget test's clouds in the core, each at 1 000 and 8 000 metaballs: the particles
(tests/core/test_budget.py's ``_particle_render`` scene, jitter 7, the reader's subset) and the sphere mesh at each
Density (tests/core/test_detail_invariance.py's ``_fitted_sphere``: the budget's fill, and with
the skin the mesh reader gives it for the test's camera, ``budget.surface_skin``), lit with the shipped model
and rendered by the core compositor. Per cloud, 1 000 -> 8 000: the first pass's mean sky over
all metaballs (its transmittance x the sky), the frame's mean alpha (a white colour, flat
billboards), the sky term alone painted flat, that over the alpha (what the visible metaballs'
sky does beyond the opacity), and the shipped render's brightness. ``--dense``: the sphere at
1 000 metaballs at these Densities, the sky term and the brightness (an opaque surface should
look alike at any Density). Figures in docs/algorithm.md, "Ambient light".
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests" / "core")]
import test_budget  # noqa: E402
from test_detail_invariance import (  # noqa: E402
    _BUDGET_CAMERA,
    _BUDGET_SKY,
    _BUDGET_SUN,
    _fitted_sphere,
)

import cloudmatrix as cm  # noqa: E402
from cloudmatrix import budget  # noqa: E402


def particles(cap, count=8000):
    """``_particle_render``'s cloud (jitter 7) at ``cap`` metaballs, subset as the particle
    reader does (``budget.kept_particles``, drawn where ``budget.subset_centres`` puts them)."""
    rng = np.random.default_rng(7)
    n = round(count ** (1 / 3))
    cells = np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), -1).reshape(-1, 3)
    centers = (cells + rng.uniform(0, 1, cells.shape)) * (3.0 / n) - 1.5
    size = np.full(len(centers), 0.08)
    # the particle reader's subset: the edge kept first, each kept particle its own volume
    keep, factor, grow = budget.kept_particles(np.arange(len(centers)), size, cap, centers)
    radii = 0.08 * grow
    peak = budget.cell_peak_density(3.34, radii, 1.0, budget.CELL_BALL)
    drawn = budget.subset_centres(centers, size, keep, factor)
    return cm.Metaballs(drawn, radii, density=peak, albedo=0.99)


def figures(mb, scene) -> dict:
    sun, sky, camera = scene
    res = cm.first_pass(mb, [sun], ambient=sky, scale=0.5,
                        pixel_size=budget.matrix_pixel_size(0.108, 0.5, mb.radii),
                        **cm.presets.PHYSICAL_FIRST_PASS)
    ambient = np.asarray(cm.point_attributes(res, mb).ambient, np.float64)

    def mean(colours=None, smooth=True):
        img = cm.composite(mb, res, camera, phase=cm.presets.PHYSICAL_PHASE, colours=colours,
                           smooth_light=smooth)
        return float(img[..., :3].mean())

    out = {"mean sky": float(ambient[:, 0].mean()),
           "mean alpha": mean(np.ones_like(ambient), smooth=False),
           "sky term, flat": mean(ambient * mb.albedo[:, None], smooth=False),
           "brightness": mean()}
    out["sky over alpha"] = out["sky term, flat"] / out["mean alpha"]
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--densities", type=float, nargs="+", default=[5.76, 17.28])
    ap.add_argument("--dense", type=float, nargs="*", default=[5.76, 60.0, 120.0])
    args = ap.parse_args(argv)
    mesh_scene = (_BUDGET_SUN, _BUDGET_SKY, _BUDGET_CAMERA)
    clouds = {"particles": (particles, (test_budget._SUN, test_budget._SKY,
                                        cm.Camera(**test_budget._CAMERA)))}
    for d in args.densities:
        clouds[f"mesh, Density {d:g}"] = (lambda n, d=d: _fitted_sphere(n, d), mesh_scene)
        clouds[f"mesh with the reader's skin, Density {d:g}"] = (
            lambda n, d=d: _fitted_sphere(n, d, skin=True), mesh_scene)
    for name, (make, scene) in clouds.items():
        a, b = (figures(make(n), scene) for n in (1000, 8000))
        print(name)
        for k in a:
            print(f"  {k:16s} {a[k]:.5f} -> {b[k]:.5f} ({100 * (b[k] / a[k] - 1):+.1f} %)")
    if args.dense:
        rows = [figures(_fitted_sphere(1000, d), mesh_scene) for d in args.dense]
        print(f"mesh at 1 000 metaballs, Density {' / '.join(f'{d:g}' for d in args.dense)}")
        for k in ("mean sky", "sky term, flat", "brightness"):
            print(f"  {k:16s} " + " / ".join(f"{r[k]:.5f}" for r in rows))


if __name__ == "__main__":
    main()
