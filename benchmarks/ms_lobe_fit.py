"""Issue 14's last lever: the scattered light's per-point lobe fitted to the solve's radiance.

    CLOUDMATRIX_REFS_CACHE=... nice -n 10 .venv/bin/python -m benchmarks.ms_lobe_fit \
        [--out docs/ms_lobe_fit.json]

The shader renders the solve's scattered light as a lobe of a fluence and a mean direction
(``cloudmatrix.shading``'s MULTIPLE). Before, they were the solve's moments (phi, F / phi);
``MultipleScattering(lobe_fit=p)`` instead fits them per cell to the solve's in-scatter toward
its 26 lattice directions, each weighted by its solid angle / radiance^p
(``multiple_scattering.fit_lobe``). One constant, p, is chosen here among ``POWERS`` on the
training clouds (cumulus_a, thin) by issue 14's rule (the worst training image + 0.1 x the
mean); the test clouds (cumulus_b, cumulus_c) are scored beside it, never used to choose. Every
image goes through the shipped path (first_pass with the preset's first pass and the solve, then
composite with ``MultipleScatteringPhase``; image / 4 pi is radiance, no gain), on the 128-px
set (docs/references.md, "Issue 14 set"): every cached sun of each cloud.
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np

import cloudmatrix as cm
from cloudmatrix.multiple_scattering import MultipleScattering

from . import evaluate as ev
from .refs import scene

TRAIN = ev.REFIT_TRAIN
#: the candidate weightings: None (the moments, the model before) and the powers p
POWERS = (None, 0.0, 1.0, 2.0, 3.0)


def score(truth, clouds, lobe_fit) -> dict:
    """{"cloud/sun": (error, bias)} of the shipped path with ``lobe_fit``."""
    kw = {k: v for k, v in cm.presets.PHYSICAL_FIRST_PASS.items() if k != "sky"}
    model = MultipleScattering(lobe_fit=lobe_fit)
    out = {}
    for name in clouds:
        mb = ev.metaballs(name)
        pixel = float(np.median(mb.radii)) / 10.0
        cam = ev.camera(name, 128)
        for sun in sorted(s for c, s in truth if c == name):
            res = cm.first_pass(mb, [cm.DirectionalLight(scene.sun_direction(sun))],
                                pixel_size=pixel, scale=0.5, **{**kw, "multiple_scattering": model})
            img = cm.composite(mb, res, cam, phase=cm.MultipleScatteringPhase(model.g,
                                                                              model.peak_g))
            img[..., :3] /= 4 * math.pi
            e = scene.block_error(img, truth[(name, sun)][0])
            out[f"{name}/{sun}"] = (e["mae_rel"], e["bias_rel"])
    return out


def summary(errors: dict) -> dict:
    e = np.array([v[0] for v in errors.values()])
    return dict(mean=float(e.mean()), worst=float(e.max()), images=len(e),
                objective=float(e.max() + 0.1 * e.mean()))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    truth = ev.load_truth(128)
    report = {}
    for p in POWERS:
        train, test = score(truth, TRAIN, p), score(truth, ev.TEST, p)
        report[str(p)] = dict(train=summary(train), test=summary(test), images={**train, **test})
        r = report[str(p)]
        print(f"lobe_fit {p!s:5}: train mean {r['train']['mean']:.3f} worst "
              f"{r['train']['worst']:.3f} objective {r['train']['objective']:.3f} "
              f"({r['train']['images']} images) | test mean {r['test']['mean']:.3f} worst "
              f"{r['test']['worst']:.3f} ({r['test']['images']} images)", flush=True)
    chosen = min(report, key=lambda k: report[k]["train"]["objective"])
    report["chosen on training"] = chosen
    print(f"chosen on training: lobe_fit {chosen}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
