"""Issue 14's multiple-scattering candidates scored on the 128-px Mitsuba set.

    CLOUDMATRIX_REFS_CACHE=/work/wt/refs-cache nice -n 10 .venv/bin/python -m benchmarks.ms_features
    nice -n 10 .venv/bin/python -m benchmarks.ms_candidates [--out docs/ms_candidates.json]

Every candidate is a per-metaball colour toward the eye, ``albedo / 4 pi x sum_j a_j B_j``, with
basis columns B_j built from benchmarks.ms_features' features and the view cosine; the weights
a_j (and the few nonlinear constants, on a grid) are fitted ONCE on the training clouds
(cumulus_a and thin, every cached sun) minimising the worst training image's block error + 0.1 x
the mean (issue 14's rule, smoothed: log-sum-exp over the images, Adam). The test clouds (cumulus_b, cumulus_c, nine suns) are
only scored. "Per image" rows fit the weights on each test image alone: the best that feature
set can do at all (an upper bound, not a model).
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np

from cloudmatrix.optics import henyey_greenstein

from . import ms_features as mf


def hg(cos, g):
    return float(henyey_greenstein(cos, g))


def design(data, img, basis):
    """(X over the cloud blocks, truth y) of one image for ``basis(f) -> (N, p)`` columns."""
    name, sun = img
    k = f"{name}/{sun}/"
    f = {key[len(k):]: v for key, v in data.items() if key.startswith(k)}
    f.update(E=data[f"{name}/E"], Dv=data[f"{name}/Dv"], cos=float(f["cos"]))
    cols = basis(f) * (data[f"{name}/albedo"][:, None] / (4 * math.pi))
    m = f["mask"].astype(bool)
    return data[f"{name}/W"][m] @ cols, f["truth"][m]


def err(x, y, a):
    return float(np.abs(x @ a - y).mean() / y.mean())


def fit(systems, steps=3000, temperature=0.01, eps=0.005, lr=0.02):
    """Weights minimising a smoothed (worst image + 0.1 x mean) of the images' relative L1
    errors: log-sum-exp at ``temperature`` for the worst, sqrt(r^2 + eps^2) for |r|; Adam on
    column-normalised weights from the least-squares start."""
    xs = [x / y.mean() for x, y in systems]
    ys = [y / y.mean() for _, y in systems]
    big_x = np.concatenate(xs)
    scale = np.maximum(np.abs(big_x).mean(0), 1e-12)
    xs = [x / scale for x in xs]
    b = np.linalg.lstsq(np.concatenate(xs), np.concatenate(ys), rcond=None)[0]
    m, v = np.zeros_like(b), np.zeros_like(b)
    for t in range(1, steps + 1):
        rs = [x @ b - y for x, y in zip(xs, ys, strict=True)]
        e = np.array([np.sqrt(r * r + eps * eps).mean() for r in rs])
        w = np.exp((e - e.max()) / temperature)
        w = w / w.sum() + 0.1 / len(e)
        grad = sum(wi * (x.T @ (r / np.sqrt(r * r + eps * eps))) / len(r)
                   for wi, x, r in zip(w, xs, rs, strict=True))
        m = 0.9 * m + 0.1 * grad
        v = 0.999 * v + 0.001 * grad * grad
        step = lr * (0.1 ** (t / steps))
        b -= step * (m / (1 - 0.9**t)) / (np.sqrt(v / (1 - 0.999**t)) + 1e-12)
    return b / scale


def objective(errors):
    v = list(errors.values())
    return max(v) + 0.1 * float(np.mean(v))


def score(data, basis, a, clouds):
    return {img: err(*design(data, img, basis), a) for img in mf.images(data, clouds)}


def summary(errors):
    per = {}
    for (_, sun), e in errors.items():
        per.setdefault(sun, []).append(e)
    return dict(mean=float(np.mean(list(errors.values()))), worst=float(max(errors.values())),
                per_sun={s: float(np.mean(v)) for s, v in sorted(per.items())})


def run_candidate(data, label, bases, log=print):
    """bases: {setting: basis}; fits each on training, keeps the best training objective."""
    best = None
    train_imgs = mf.images(data, mf.TRAIN)
    for setting, basis in bases.items():
        a = fit([design(data, img, basis) for img in train_imgs])
        tr = score(data, basis, a, mf.TRAIN)
        if best is None or objective(tr) < best[0]:
            best = (objective(tr), setting, basis, a, tr)
    _, setting, basis, a, tr = best
    te = score(data, basis, a, mf.TEST)
    row = dict(setting=setting, weights=[float(v) for v in a], train=summary(tr),
               test=summary(te))
    log(f"{label:<44} {setting:<28} train {row['train']['mean']:.3f}/{row['train']['worst']:.3f}"
        f"  test {row['test']['mean']:.3f}/{row['test']['worst']:.3f}")
    return row


def per_image_bound(data, label, basis, log=print):
    errs = {}
    for img in mf.images(data, mf.TEST):
        x, y = design(data, img, basis)
        errs[img] = err(x, y, fit([(x, y)]))
    row = dict(test=summary(errs))
    log(f"{label:<44} {'per image (upper bound)':<28} {'':>19}  test "
        f"{row['test']['mean']:.3f}/{row['test']['worst']:.3f}")
    return row


# ------------------------------------------------------------------ candidates


def shipped(f):
    """presets.PHYSICAL_PHASE: the beam with HG 0.85, the rest with HG 0.5 and gain 4.9."""
    c = f["cos"]
    return (f["D"] * hg(c, 0.85) + 4.9 * (f["I"] - f["D"]) * hg(c, 0.5))[:, None]


def split(g):
    return lambda f: np.stack([f["D"] * hg(f["cos"], 0.85),
                               (f["I"] - f["D"]) * hg(f["cos"], g)], 1)


def octaves(a, c, n=4, tau="exact", powder=0.0):
    """Wrenninge: octave i = exp(-a^i tau) HG(cos, c^i 0.85), its weight free; powder
    (1 - exp(-k tau)) on the octaves i >= 1."""
    def basis(f):
        t = f["tau"] if tau == "exact" else -np.log(np.maximum(f["D"], 1e-12))
        cols = []
        for i in range(n):
            col = np.exp(-(a**i) * t) * hg(f["cos"], (c**i) * 0.85)
            if i and powder:
                col = col * (1.0 - np.exp(-powder * t))
            cols.append(col)
        return np.stack(cols, 1)
    return basis


def diffusion(g):
    return lambda f: np.stack([f["D"] * hg(f["cos"], 0.85), (f["I"] - f["D"]) * hg(f["cos"], g),
                               f["phi"], f["Fe"]], 1)


LOBES = (0.85, 0.5, 0.0)


def learned(features, lobes=LOBES):
    """Each feature times each HG lobe: a linear per-metaball correction."""
    def basis(f):
        cols = []
        for feat in features:
            v = FEATURES[feat](f)
            cols += [v * hg(f["cos"], g) for g in lobes]
        return np.stack(cols, 1)
    return basis


FEATURES = {
    "D": lambda f: f["D"],
    "S": lambda f: f["I"] - f["D"],
    "SE": lambda f: (f["I"] - f["D"]) * f["E"],
    "E": lambda f: f["E"],
    "T4": lambda f: np.exp(-0.25 * f["tau"]),
    "T16": lambda f: np.exp(-0.0625 * f["tau"]),
    "phi": lambda f: f["phi"],
    "Fe": lambda f: f["Fe"],
    "Dv": lambda f: f["Dv"],
    "SDv": lambda f: (f["I"] - f["D"]) * f["Dv"],
    "phiDv": lambda f: f["phi"] * f["Dv"],
}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", default=mf.DEFAULT_CACHE)
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    data = mf.load(args.cache)
    report = {}
    tr = score(data, shipped, np.ones(1), mf.TRAIN)
    te = score(data, shipped, np.ones(1), mf.TEST)
    report["shipped split"] = dict(setting="PHYSICAL_PHASE", train=summary(tr), test=summary(te))
    print(f"{'shipped split':<44} {'PHYSICAL_PHASE':<28} train {summary(tr)['mean']:.3f}/"
          f"{summary(tr)['worst']:.3f}  test {summary(te)['mean']:.3f}/{summary(te)['worst']:.3f}")
    gs = np.arange(0.0, 0.81, 0.1)
    report["split refit"] = run_candidate(data, "split refit", {f"g {g:.1f}": split(g) for g in gs})
    oct_grid = {f"a {a} c {c} k {k}": octaves(a, c, powder=k) for a in (0.25, 0.5)
                for c in (0.5, 0.7) for k in (0.0, 2.0)}
    report["(a) octaves, exact tau"] = run_candidate(data, "(a) octaves, exact tau", oct_grid)
    oct_beam = {f"a {a} c {c} k {k}": octaves(a, c, tau="beam", powder=k) for a in (0.25, 0.5)
                for c in (0.5, 0.7) for k in (0.0, 2.0)}
    report["(a) octaves, beam tau"] = run_candidate(data, "(a) octaves, beam tau", oct_beam)
    report["(b) FLD 32 + split"] = run_candidate(data, "(b) FLD 32 + split",
                                                 {f"g {g:.1f}": diffusion(g) for g in gs})
    sets = {"D S": ("D", "S"), "D S SE E": ("D", "S", "SE", "E"),
            "D S SE E T4 T16": ("D", "S", "SE", "E", "T4", "T16"),
            "D S SE E phi Fe": ("D", "S", "SE", "E", "phi", "Fe"),
            "D S SE E Dv SDv": ("D", "S", "SE", "E", "Dv", "SDv"),
            "all": tuple(FEATURES)}
    for label, feats in sets.items():
        key = f"(c) learned: {label}"
        report[key] = run_candidate(data, key, {"lobes 0.85 0.5 0": learned(feats)})
        report[key]["per_image"] = per_image_bound(data, key, learned(feats))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
