"""A right-angle term for the scattered light, fitted on the training clouds (issue 14).

    CLOUDMATRIX_REFS_CACHE=/work/refs-cache \\
    CLOUDMATRIX_REFS_TRUTH=/work/refs-cache-hi:/work/refs-cache-s3 .venv/bin/python -m benchmarks.ms_view_fit \\
        [--out docs/ms_view_fit.json]

The views at right angles to the sun are too bright on the test clouds (docs/evaluation.md
item 13, part 2). For a sun and an orthographic camera the cosine between the light's travel
and the eye is one number per image, so a term h(cos) on the scattered light is one gain per
image on ms_terms_fit's cached term images, scored exactly. Candidates, one constant a each:
the scattered lobe (its vMF, isotropic and P1 parts) or its vMF part alone times
1 - a (1 - cos^2). a is chosen on the training clouds (cumulus_a, thin, dense and the training
clouds ridge and tower) by issue 14's rule (worst training image + 0.1 x the mean); the test
clouds (cumulus_b, cumulus_c) are only scored.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from cloudmatrix import shading

from . import ms_terms_fit as mt
from .evaluate import load_truth
from .refs import scene

TRAIN = ("cumulus_a", "thin", "dense", "ridge", "tower")
TEST = ("cumulus_b", "cumulus_c")
FORMS = {"lobe": ("vmf", "iso", "p1"), "vmf": ("vmf",)}
TO_EYE = np.array([0.0, -1.0, 0.0])  # the study camera looks along +Y


def view_cos(key) -> float:
    return float(scene.sun_direction(key.split("/")[1]) @ TO_EYE)


def _gains(key, form, a) -> np.ndarray:
    """The terms' gains of one image: the form's terms times 1 - a (1 - cos^2) (the term images
    carry the shipped lobe, shading.RIGHT_ANGLE's term included: divided out first)."""
    gains = np.ones(len(mt.TERMS))
    s2 = 1.0 - view_cos(key) ** 2
    for t in FORMS["lobe"]:
        gains[mt.TERMS.index(t)] = 1.0 / (1.0 - shading.RIGHT_ANGLE * s2)
    for t in FORMS[form]:
        gains[mt.TERMS.index(t)] *= 1.0 - a * s2
    return gains


def image_errors(data, form, a, keys) -> dict:
    """{key: block error} with the form's terms times 1 - a (1 - cos^2)."""
    return {k: float(np.abs(_gains(k, form, a) @ data[k][0] - data[k][1]).mean()
                     / data[k][1].mean()) for k in keys}


def biases(data, keys, a=0.0) -> dict:
    """{key: bias} of the whole lobe times 1 - a (1 - cos^2) (0: the model before the term)."""
    return {k: float((_gains(k, "lobe", a) @ data[k][0]).mean() / data[k][1].mean() - 1)
            for k in keys}


def _rounded(value, digits=5):
    if isinstance(value, float):
        return round(value, digits)
    if isinstance(value, dict):
        return {k: _rounded(v, digits) for k, v in value.items()}
    if isinstance(value, list):
        return [_rounded(v, digits) for v in value]
    return value


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", default="/tmp/ms_view_fit")
    ap.add_argument("--train", default=",".join(TRAIN))
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    train_clouds = tuple(args.train.split(","))
    mt.TRAIN, mt.TEST = train_clouds, TEST
    truth = load_truth(128)
    clamp = 2.0  # shading.BEAM_LOG_CLAMP, shipped
    data = mt.load(truth, 128, args.cache, (clamp,))[clamp]
    train = sorted(k for k in data if k.split("/")[0] in train_clouds)
    test = sorted(k for k in data if k.split("/")[0] in TEST)
    print("training images:", len(train), " test images:", len(test))
    report = {"train_clouds": list(train_clouds), "bias": biases(data, train + test),
              "bias_shipped": biases(data, train + test, shading.RIGHT_ANGLE), "forms": {}}
    grid = np.round(np.arange(-0.10, 0.301, 0.01), 3)
    for form in FORMS:
        rows = []
        for a in grid:
            tr, te = image_errors(data, form, a, train), image_errors(data, form, a, test)
            rows.append(dict(a=float(a), train=mt.summary(tr), test=mt.summary(te),
                             objective=max(tr.values()) + 0.1 * float(np.mean(list(tr.values()))),
                             test_per_image=te, train_per_image=tr))
        best = min(rows, key=lambda r: r["objective"])
        zero = next(r for r in rows if r["a"] == 0.0)
        for name, r in (("none", zero), ("fitted", best)):
            print(f"{form:>5} {name:<7} a {r['a']:+.2f}  train {r['train']['mean']:.3f} / "
                  f"{r['train']['worst']:.3f} (obj {r['objective']:.3f})  test "
                  f"{r['test']['mean']:.3f} / {r['test']['worst']:.3f}  "
                  + " ".join(f"{s} {v:.2f}" for s, v in r["test"]["by_sun"].items()))
        for r in rows:  # per image only where it is read: no term and the pick
            if r is not best and r is not zero:
                del r["test_per_image"], r["train_per_image"]
        report["forms"][form] = dict(best=best["a"], objective=best["objective"], rows=rows)
    form = min(report["forms"], key=lambda k: report["forms"][k]["objective"])
    report["chosen"] = dict(form=form, a=report["forms"][form]["best"])
    print(f"chosen: {form}, a = {report['chosen']['a']:+.2f}; biases at right angles "
          "(without the term): " + " ".join(f"{k} {v:+.3f}" for k, v in report["bias"].items()
                                   if k.split("/")[1] in ("above", "side", "deg45")))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(_rounded(report), f, indent=1)


if __name__ == "__main__":
    main()
