"""Which of pass two's terms makes the views at right angles to the sun too bright (issue 14).

    CLOUDMATRIX_REFS_CACHE=/work/refs-cache [CLOUDMATRIX_REFS_TRUTH=/work/refs-cache-hi] \\
        .venv/bin/python -m benchmarks.ms_terms_fit [--out docs/ms_terms_fit.json]

Per image of the 128-px set (training cumulus_a, thin, dense; test cumulus_b, cumulus_c; every
cached sun): the shipped first pass and pass two split into five terms, each composited alone
with the shipped ramp (the beam and the forward peak with the beam's gradient, the scattered
lobe's parts with the whole shown light's): the beam D HG(g), the peak w peak(cos), and the
scattered light's vMF part f phi vMF, its isotropic part (1 - f) phi and its P1 part (1 - f) 3 g'
phi M . e. The composite is linear in the colours once the ramps are fixed, so the shipped
image is the terms' sum and a gain per term is scored exactly from the cached term images
(``--cache``). Prints each image's bias and the terms' shares of the truth, then the gains fitted
on the training clouds only by issue 14's rule (worst training image + 0.1 x the mean; one
gain per chosen term, a coarse grid) and what they score on the test clouds.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os

import numpy as np

import cloudmatrix as cm
from cloudmatrix import shading
from cloudmatrix.first_pass import point_attributes

from .evaluate import camera, load_truth
from .ms_diagnose import first_pass, phase_env
from .refs import scene

TERMS = ("beam", "peak", "vmf", "iso", "p1")
TRAIN = ("cumulus_a", "thin", "dense")
TEST = ("cumulus_b", "cumulus_c")


def term_colours(mb, res, to_eye, pa, phase=cm.presets.PHYSICAL_PHASE):
    """{term: (N, 3)} the shipped pass two's five terms (albedo applied, no ambient; the lobe's
    parts with the right-angle term, shading.RIGHT_ANGLE, as the shader has them)."""
    env = phase_env(pa, to_eye, phase)
    alb = mb.albedo[:, None]
    f, gp = env["forward_share"], env["g_prime"]
    s = pa.scattered * alb * np.asarray(env["right_angle"], np.float64)[..., None]
    return {"beam": pa.direct * env["hg_direct"][:, None] * alb,
            "peak": pa.beam_extra * env["peak"][:, None] * alb,
            "vmf": s * (f * env["lobe"])[:, None],
            "iso": s * (1 - f),
            "p1": s * ((1 - f) * 3 * gp * (pa.scattered_flux.astype(np.float64) @ to_eye))[:, None]}


def term_images(name, sun, width, cache_dir, clamps=(1.5,)):
    """{term: (H, W, 4) image / 4 pi}, the beam and the peak once per beam ramp clamp
    (``shading.BEAM_LOG_CLAMP``; keys ``beam@2.0``), cached as npz in cache_dir."""
    ra = f"_ra{shading.RIGHT_ANGLE}" if shading.RIGHT_ANGLE else ""  # the shader's term
    path = os.path.join(cache_dir, f"terms_{name}_{sun}_{width}{ra}.npz")
    out = {}
    if os.path.exists(path):
        with np.load(path) as z:
            out = {k: z[k] for k in z.files}
    want = [f"{t}@{c}" for t in ("beam", "peak") for c in clamps] + ["vmf", "iso", "p1"]
    if all(k in out for k in want):
        return out
    mb, res = first_pass(name, sun, cache_dir)
    pa = point_attributes(res, mb)
    cam = camera(name, width)
    cols = term_colours(mb, res, -cam.forward, pa)
    zero = np.zeros((len(mb), 3))
    for t in ("vmf", "iso", "p1"):
        out.setdefault(t, cm.composite(mb, res, cam, colours=cols[t], gradients=pa.light_grad)
                       / (4 * math.pi))
    keep = shading.BEAM_LOG_CLAMP
    try:
        for t, c in itertools.product(("beam", "peak"), clamps):
            if f"{t}@{c}" not in out:
                shading.BEAM_LOG_CLAMP = c
                out[f"{t}@{c}"] = cm.composite(
                    mb, res, cam, colours=zero, gradients=pa.light_grad, beam_colours=cols[t],
                    beam_gradients=pa.beam_grad) / (4 * math.pi)
    finally:
        shading.BEAM_LOG_CLAMP = keep
    os.makedirs(cache_dir, exist_ok=True)
    np.savez(path, **out)
    return out


def blocks(img, truth):
    m = scene.cloud_blocks(truth)
    return scene.luminance_blocks(img)[m]


def load(truth, width, cache_dir, clamps, log=print):
    """{clamp: {image key: (term block matrix (T, B), truth blocks (B,))}}"""
    data = {c: {} for c in clamps}
    for (name, sun) in sorted(truth):
        if name not in TRAIN + TEST:
            continue
        ref = truth[(name, sun)][0]
        imgs = term_images(name, sun, width, cache_dir, clamps)
        r = blocks(ref, ref)
        for c in clamps:
            a = np.stack([blocks(imgs[f"{t}@{c}" if t in ("beam", "peak") else t], ref)
                          for t in TERMS])
            data[c][f"{name}/{sun}"] = (a, r)
        a = data[clamps[0]][f"{name}/{sun}"][0]
        total = a.sum(0)
        log(f"{name:>9} {sun:<12} err {np.abs(total - r).mean() / r.mean():.3f} bias "
            f"{total.mean() / r.mean() - 1:+.3f}  shares " + " ".join(
                f"{t} {a[i].mean() / r.mean():.2f}" for i, t in enumerate(TERMS)))
    return data


def errors(data, gains, keys):
    g = np.asarray(gains)
    return {k: float(np.abs(g @ data[k][0] - data[k][1]).mean() / data[k][1].mean())
            for k in keys}


def summary(errs) -> dict:
    by = {}
    for k, e in errs.items():
        by.setdefault(k.split("/")[1], []).append(e)
    v = list(errs.values())
    return dict(mean=float(np.mean(v)), worst=float(np.max(v)),
                by_sun={s: float(np.mean(x)) for s, x in by.items()})


def fit(data, free, grid, log=print):
    """Gains of the ``free`` terms (others 1) on the training images, issue 14's rule."""
    train = [k for k in data if k.split("/")[0] in TRAIN]
    test = [k for k in data if k.split("/")[0] in TEST]
    best = None
    for vals in itertools.product(grid, repeat=len(free)):
        gains = [1.0] * len(TERMS)
        for t, v in zip(free, vals, strict=True):
            gains[TERMS.index(t)] = v
        e = errors(data, gains, train)
        obj = max(e.values()) + 0.1 * np.mean(list(e.values()))
        if best is None or obj < best[0]:
            best = (obj, gains)
    obj, gains = best
    tr, te = summary(errors(data, gains, train)), summary(errors(data, gains, test))
    log(f"free {','.join(free):<14} gains " + " ".join(f"{t} {g:.2f}" for t, g in zip(TERMS, gains, strict=True))
        + f"  train {tr['mean']:.3f} / {tr['worst']:.3f} (obj {obj:.3f})  test "
        f"{te['mean']:.3f} / {te['worst']:.3f}  " + " ".join(
            f"{s} {v:.2f}" for s, v in te["by_sun"].items()))
    return dict(free=list(free), gains=gains, objective=float(obj), train=tr, test=te)


def joint_fit(data, axes, log=print):
    """Issue 14's rule over every clamp of ``data`` and the grid ``axes`` ({term: gains}) at
    once, on the training images; returns the best and the test figures there."""
    best = None
    for c, d in data.items():
        train = [k for k in d if k.split("/")[0] in TRAIN]
        for vals in itertools.product(*axes.values()):
            gains = [1.0] * len(TERMS)
            for t, v in zip(axes, vals, strict=True):
                gains[TERMS.index(t)] = v
            e = errors(d, gains, train)
            obj = max(e.values()) + 0.1 * np.mean(list(e.values()))
            if best is None or obj < best[0] - 1e-12:
                best = (obj, c, gains)
    obj, c, gains = best
    d = data[c]
    test = [k for k in d if k.split("/")[0] in TEST]
    tr = summary(errors(d, gains, [k for k in d if k.split("/")[0] in TRAIN]))
    te_e = errors(d, gains, test)
    te = summary(te_e)
    log(f"joint {','.join(axes)}: clamp {c} gains " + " ".join(
        f"{t} {g:.2f}" for t, g in zip(TERMS, gains, strict=True)) + f"  train {tr['mean']:.3f} / "
        f"{tr['worst']:.3f} (obj {obj:.3f})  test {te['mean']:.3f} / {te['worst']:.3f}  "
        + " ".join(f"{s} {v:.2f}" for s, v in te["by_sun"].items()))
    return dict(axes={k: list(map(float, v)) for k, v in axes.items()}, clamp=c, gains=gains,
                objective=float(obj), train=tr, test=te, test_per_image=te_e)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", default="/tmp/ms_terms")
    ap.add_argument("--clamps", default="1.5,2.0,2.5,3.0", help="beam ramp clamps to score")
    ap.add_argument("--lobe-p1", type=float, default=None, metavar="K",
                    help="the experiment of a P1 weight K in the shader's shape: the solve's lobe "
                         "fitted to f vMF + (1 - f)(1 + 3 g' K M . w) (its own cache) and the p1 "
                         "term scored at K only")
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    truth = load_truth(128)
    clamps = tuple(float(c) for c in args.clamps.split(","))
    if args.lobe_p1 is not None:
        from cloudmatrix import multiple_scattering as ms
        table, k = ms._lobe_table, args.lobe_p1
        ms._lobe_table = lambda f, gp: table(f, gp * k)
        args.cache = f"{args.cache}_p1_{k}"
    data = load(truth, 128, args.cache, clamps)
    if args.lobe_p1 is not None:
        for c, d in data.items():
            gains = [1.0] * len(TERMS)
            gains[TERMS.index("p1")] = args.lobe_p1
            tr = summary(errors(d, gains, [k for k in d if k.split("/")[0] in TRAIN]))
            te_e = errors(d, gains, [k for k in d if k.split("/")[0] in TEST])
            te = summary(te_e)
            print(f"lobe fitted with P1 x {args.lobe_p1}, clamp {c}: train {tr['mean']:.3f} / "
                  f"{tr['worst']:.3f} (obj {tr['worst'] + 0.1 * tr['mean']:.3f}), test "
                  f"{te['mean']:.3f} / {te['worst']:.3f}  " + " ".join(
                      f"{s} {v:.2f}" for s, v in te["by_sun"].items()))
            print("   test per image: " + " ".join(f"{k} {v:.3f}" for k, v in te_e.items()))
        return
    grid = np.round(np.arange(0.5, 1.51, 0.05), 2)
    report = {}
    log = print
    for c in clamps:
        d = data[c]
        train = [k for k in d if k.split("/")[0] in TRAIN]
        test = [k for k in d if k.split("/")[0] in TEST]
        ones = [1.0] * len(TERMS)
        e_tr = errors(d, ones, train)
        rep = {"shipped": {"train": summary(e_tr), "test": summary(errors(d, ones, test)),
                           "train_per_image": e_tr}, "fits": []}
        tr, te = rep["shipped"]["train"], rep["shipped"]["test"]
        worst = max(e_tr, key=e_tr.get)
        log(f"beam clamp {c}: train {tr['mean']:.3f} / {tr['worst']:.3f} ({worst}; obj "
            f"{tr['worst'] + 0.1 * tr['mean']:.3f}), test {te['mean']:.3f} / {te['worst']:.3f}  "
            + " ".join(f"{s} {v:.2f}" for s, v in te["by_sun"].items()))
        for free in (("vmf",), ("iso",), ("p1",), ("beam",), ("peak",), ("vmf", "iso"),
                     ("iso", "p1"), ("vmf", "p1")):
            rep["fits"].append(fit(d, free, grid if len(free) == 1 else grid[::2]))
        report[str(c)] = rep
    fine = np.round(np.arange(0.0, 1.01, 0.1), 2)
    report["joint"] = [
        joint_fit(data, {"p1": fine}, log),
        joint_fit(data, {"p1": fine, "vmf": np.round(np.arange(0.8, 1.11, 0.05), 2)}, log),
        joint_fit(data, {"p1": fine, "vmf": np.round(np.arange(0.8, 1.11, 0.05), 2),
                         "iso": np.round(np.arange(0.8, 1.41, 0.1), 2)}, log)]
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
