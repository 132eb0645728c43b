"""A per-point rim term for the back-lit views, fitted on the training clouds (issue 14).

    CLOUDMATRIX_REFS_CACHE=/work/refs-cache \\
    CLOUDMATRIX_REFS_TRUTH=/work/refs-cache-hi:/work/refs-cache-s3 .venv/bin/python -m benchmarks.ms_rim_fit \\
        [--out docs/ms_rim_fit.json]

The worst test image, cumulus_b back-lit, is too dark in its half-transparent rim and too bright
inside (docs/evaluation.md item 14). A per-point term m(x) on the beam and forward peak (or on the
scattered lobe's vMF part), x a per-point feature, changes every image linearly once m is written
in a hat basis of x: the composite is linear in the colours with the ramps fixed, so each basis
function's term is composited once per image (``basis_blocks``) and any piecewise-linear m on the
knots is scored exactly. Features: the depth toward the sun (-ln D), the scattered share
phi / (D + phi), |M|, M . e and M . e / |M| (the formula's flux_mu and flux_e), the metaball's own
peak depth (cm_tau) and, as an oracle no formula input carries, the field's optical depth toward
the eye. Fits: per feature the least-squares m on the back-lit training images (and, not a pick,
on cumulus_b back alone: what any m of that feature could do there); and a one-line form on the
formula's own inputs, m = max(1 + b (c - x), 0) on x = flux_e or flux_e / flux_mu, times a gate
of the view (1, max(cos, 0), max(cos, 0)^2, (1 + cos) / 2), chosen on the training clouds by issue
14's rule (worst training image + 0.1 x the mean), by the rule without the tower, and by the
training mean. The test clouds are only scored. ``--blur``: instead, the back-lit images with the
forward peak's weight averaged over the neighbours (a Gaussian of width ell median radii across
the sun, one radius along it: the peak's light spread sideways), ell 0, 0.5, 1, 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os

import numpy as np

import cloudmatrix as cm
from cloudmatrix.first_pass import point_attributes

from . import ms_terms_fit as mt
from .evaluate import camera, load_truth
from .ms_diagnose import first_pass
from .ms_view_fit import _rounded
from .refs import scene

TRAIN = ("cumulus_a", "thin", "dense", "ridge", "tower")
TEST = ("cumulus_b", "cumulus_c")
#: the terms a basis function multiplies: beam + peak (ramped with the beam's gradient), vMF part
GROUPS = ("bp", "vmf")
KNOTS = {"tau": (0, 0.5, 1, 2, 3, 4.5, 7), "share": (0, .2, .4, .6, .8, .9, 1.0),
         "mu": (0.2, .3, .35, .4, .45, .5, .6), "flux_e": (-0.6, -0.2, 0.1, 0.3, 0.45, 0.6, 0.9),
         "flux_cos": (-1, -0.5, 0, 0.5, 0.8, 0.95, 1.0), "own": (0, 0.5, 1, 1.5, 2, 3, 5),
         "eye_depth": (0, 0.5, 1, 2, 4, 8, 16)}
GATES = {"1": lambda c: 1.0, "max(cos,0)": lambda c: max(c, 0.0),
         "max(cos,0)^2": lambda c: max(c, 0.0) ** 2, "(1+cos)/2": lambda c: (1 + c) / 2}


def hats(x, knots) -> np.ndarray:
    """(K, N) hat functions of x on the knots (x clamped to their range): a partition of unity
    that reproduces any function linear between the knots exactly."""
    knots = np.asarray(knots, np.float64)
    x = np.clip(np.asarray(x, np.float64), knots[0], knots[-1])
    eye = np.eye(len(knots))
    return np.stack([np.interp(x, knots, eye[k]) for k in range(len(knots))])


def _erf(x):
    """erf to 1.5e-7 (Abramowitz and Stegun 7.1.26; no SciPy here)."""
    s, a = np.sign(x), np.abs(x)
    t = 1.0 / (1.0 + 0.3275911 * a)
    poly = ((((1.061405429 * t - 1.453152027) * t + 1.421413741) * t - 0.284496736) * t
            + 0.254829592) * t
    return s * (1.0 - poly * np.exp(-a * a))


def eye_depth(mb, tau, e, chunk=500) -> np.ndarray:
    """The field's optical depth from each metaball's centre toward the eye (along e): each
    Gaussian's line integral, tau_j exp(-d_perp^2 / 2 sigma^2) Phi(t / sigma), sigma = radius / 2,
    tau_j its peak depth."""
    c, sig = mb.centers, mb.radii / 2.0
    out = np.zeros(len(c))
    for s in range(0, len(c), chunk):
        d = c[None] - c[s:s + chunk, None, :]
        t = d @ e
        perp2 = (d * d).sum(-1) - t * t
        out[s:s + chunk] = (tau[None] * np.exp(-perp2 / (2 * sig[None] ** 2))
                            * 0.5 * (1 + _erf(t / (sig[None] * math.sqrt(2))))).sum(1)
    return out


def features(mb, pa, e) -> dict:
    D = pa.direct.astype(np.float64).mean(1)
    phi = pa.scattered.astype(np.float64).mean(1)
    flux = pa.scattered_flux.astype(np.float64)
    mu = np.linalg.norm(flux, axis=1)
    return {"tau": -np.log(np.maximum(D, 1e-12)), "share": phi / np.maximum(D + phi, 1e-30),
            "mu": mu, "flux_e": flux @ e, "flux_cos": flux @ e / np.maximum(mu, 1e-6),
            "own": pa.tau, "eye_depth": eye_depth(mb, pa.tau, e)}


def basis_blocks(name, sun, truth, cache_dir) -> dict:
    """One image's blocks (cached): the truth ``r``, the shipped terms ``beam``, ``peak``,
    ``vmf``, ``rest`` (isotropic + P1 parts), each term group times each hat of each feature
    (``feature|group|k``), and the view's cos."""
    path = os.path.join(cache_dir, f"rim_{name}_{sun}.npz")
    if os.path.exists(path):
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    mb, res = first_pass(name, sun, cache_dir)
    pa = point_attributes(res, mb)
    cam = camera(name, 128)
    e = -cam.forward
    ref = truth[(name, sun)][0]
    mask = scene.cloud_blocks(ref)
    zero = np.zeros((len(mb), 3))

    def comp(colours, beam):
        kw = (dict(colours=zero, beam_colours=colours, beam_gradients=pa.beam_grad) if beam
              else dict(colours=colours))
        img = cm.composite(mb, res, cam, gradients=pa.light_grad, **kw) / (4 * math.pi)
        return scene.luminance_blocks(img)[mask]

    cols = mt.term_colours(mb, res, e, pa)
    group = {"bp": (cols["beam"] + cols["peak"], True), "vmf": (cols["vmf"], False)}
    out = {"r": scene.luminance_blocks(ref)[mask], "beam": comp(cols["beam"], True),
           "peak": comp(cols["peak"], True), "vmf": comp(cols["vmf"], False),
           "rest": comp(cols["iso"] + cols["p1"], False),
           "cos": np.array([float(np.median(pa.light_dir.astype(np.float64) @ e))])}
    for fn, x in features(mb, pa, e).items():
        for k, h in enumerate(hats(x, KNOTS[fn])):
            for g in GROUPS:
                out[f"{fn}|{g}|{k}"] = comp(group[g][0] * h[:, None], group[g][1])
    os.makedirs(cache_dir, exist_ok=True)
    np.savez(path, **out)
    return out


class Study:
    """The cached blocks of every image and the scores of a term."""

    def __init__(self, data: dict):
        self.data = data
        self.train = sorted(k for k in data if k.split("/")[0] in TRAIN)
        self.test = sorted(k for k in data if k.split("/")[0] in TEST)

    def base(self, k):
        d = self.data[k]
        return d["beam"] + d["peak"] + d["vmf"] + d["rest"]

    def cos(self, k) -> float:
        return float(self.data[k]["cos"][0])

    def design(self, k, fn, groups) -> np.ndarray:
        d = self.data[k]
        return np.stack([d[f"{fn}|{g}|{i}"] for g in groups for i in range(len(KNOTS[fn]))], 1)

    def images(self, fn, groups, coef, gate=GATES["1"]) -> dict:
        """{key: blocks} with the terms of ``groups`` times 1 + gate(cos) sum_k coef_k hat_k."""
        return {k: self.base(k) + gate(self.cos(k)) * self.design(k, fn, groups) @ coef
                for k in self.data}

    def errors(self, imgs, keys) -> dict:
        return {k: float(np.abs(imgs[k] - self.data[k]["r"]).mean() / self.data[k]["r"].mean())
                for k in keys}

    def score(self, imgs) -> dict:
        tr, te = self.errors(imgs, self.train), self.errors(imgs, self.test)
        v = list(tr.values())
        nt = [e for k, e in tr.items() if not k.startswith("tower")]
        return dict(rule=max(v) + 0.1 * float(np.mean(v)), train=mt.summary(tr),
                    rule_without_tower=max(nt) + 0.1 * float(np.mean(nt)), test=mt.summary(te),
                    test_worst_image=max(te, key=te.get), test_per_image=te)

    def lsq(self, fn, groups, keys, lam=1e-3) -> np.ndarray:
        """The basis coefficients of least squares (relative to each image's mean) on ``keys``."""
        a, b = [], []
        for k in keys:
            r = self.data[k]["r"]
            s = 1.0 / r.mean() / math.sqrt(len(r))
            a.append(self.design(k, fn, groups) * s)
            b.append((r - self.base(k)) * s)
        a, b = np.concatenate(a), np.concatenate(b)
        return np.linalg.solve(a.T @ a + lam * np.eye(a.shape[1]), a.T @ b)


def _line(tag, s) -> str:
    return (f"{tag:<44} rule {s['rule']:.3f} (w/o tower {s['rule_without_tower']:.3f})  train "
            f"{s['train']['mean']:.3f} / {s['train']['worst']:.3f}  test {s['test']['mean']:.3f} / "
            f"{s['test']['worst']:.3f} ({s['test_worst_image']}), cumulus_b back "
            f"{s['test_per_image']['cumulus_b/back']:.3f}")


def free_fits(st: Study, log=print) -> list:
    """Least-squares m per feature and term group: on the back-lit training images, and (an
    oracle, not a pick) on cumulus_b back alone."""
    back = [k for k in st.train if st.cos(k) > 0.9]
    rows = []
    for fit_on, keys in (("training back-lit", back), ("cumulus_b back (oracle)",
                                                        ["cumulus_b/back"])):
        for fn in KNOTS:
            for groups in (("bp",), ("vmf",), GROUPS):
                coef = st.lsq(fn, groups, keys)
                s = st.score(st.images(fn, groups, coef))
                log(_line(f"{fit_on}: {fn} x {'+'.join(groups)}", s))
                rows.append(dict(fit_on=fit_on, feature=fn, groups=list(groups),
                                 m_at_knots=(1 + coef).tolist(), **s))
    return rows


def line_fits(st: Study, log=print) -> dict:
    """m = max(1 + b (c - x), 0) on the beam and peak, x = flux_e or flux_e / flux_mu, times each
    gate; b and c on a grid. Picks by the rule, the rule without the tower, the training mean."""
    rows = []
    for fn in ("flux_e", "flux_cos"):
        knots = np.asarray(KNOTS[fn])
        for gate in GATES:
            for b in np.arange(-1.0, 3.001, 0.25):
                for c in np.arange(-0.4, 0.801, 0.1):
                    coef = np.maximum(1 + b * (c - knots), 0.0) - 1
                    s = st.score(st.images(fn, ("bp",), coef, GATES[gate]))
                    rows.append(dict(feature=fn, gate=gate, b=float(b), c=float(c), **s))
    picks = {}
    for crit, key in (("rule", lambda r: r["rule"]),
                      ("rule_without_tower", lambda r: r["rule_without_tower"]),
                      ("train_mean", lambda r: r["train"]["mean"]),
                      ("test_worst (oracle, not a pick)", lambda r: r["test"]["worst"])):
        r = min(rows, key=key)
        picks[crit] = r
        log(_line(f"{crit}: {r['feature']} {r['gate']} b {r['b']:+.2f} c {r['c']:+.1f}", r))
    return picks


def sideways(mb, direction, values, ell, chunk=500) -> np.ndarray:
    """values (N, 3) averaged over the metaballs with a Gaussian of width ell across the unit
    ``direction`` and the median radius along it."""
    c, along_w = mb.centers, float(np.median(mb.radii))
    across = c - np.outer(c @ direction, direction)
    out = np.zeros_like(values)
    for s in range(0, len(c), chunk):
        d2 = ((across[s:s + chunk, None] - across[None]) ** 2).sum(-1)
        along = (c[None] - c[s:s + chunk, None]) @ direction
        k = np.exp(-d2 / (2 * ell ** 2) - along ** 2 / (2 * along_w ** 2))
        out[s:s + chunk] = (k @ values) / k.sum(1)[:, None]
    return out


def blurred_peak(truth, cache_dir, ells=(0.0, 0.5, 1.0, 2.0), log=print) -> dict:
    """{image: {ell: (error, bias)}} of the back-lit images with the peak's weight spread
    sideways (:func:`sideways`), through the shipped composite otherwise."""
    out = {}
    for name, sun in sorted(truth):
        if name not in TRAIN + TEST or "back" not in sun:
            continue
        mb, res = first_pass(name, sun, cache_dir)
        pa = point_attributes(res, mb)
        cam = camera(name, 128)
        ref = truth[(name, sun)][0]
        mask = scene.cloud_blocks(ref)
        r = scene.luminance_blocks(ref)[mask]
        s = np.asarray(res.parts[0].light.direction, np.float64)
        s = s / np.linalg.norm(s)
        row = {}
        for ell in ells:
            extra = pa.beam_extra.astype(np.float64)
            if ell:
                extra = sideways(mb, s, extra, ell * float(np.median(mb.radii)))
            cols = mt.term_colours(mb, res, -cam.forward,
                                   dataclasses.replace(pa, beam_extra=extra.astype(np.float32)))
            img = cm.composite(mb, res, cam, colours=cols["vmf"] + cols["iso"] + cols["p1"],
                               gradients=pa.light_grad, beam_colours=cols["beam"] + cols["peak"],
                               beam_gradients=pa.beam_grad) / (4 * math.pi)
            t = scene.luminance_blocks(img)[mask]
            row[ell] = (float(np.abs(t - r).mean() / r.mean()), float(t.mean() / r.mean() - 1))
        out[f"{name}/{sun}"] = row
        log(f"{name:<10} {sun:<12} " + "  ".join(f"ell {e}: {v[0]:.3f} ({v[1]:+.3f})"
                                                 for e, v in row.items()))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", default="/tmp/ms_rim_fit")
    ap.add_argument("--blur", action="store_true", help="the peak's weight spread sideways")
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    truth = load_truth(128)
    if args.blur:
        report = {"blurred_peak": blurred_peak(truth, args.cache)}
        if args.out:
            with open(args.out, "w") as f:
                json.dump(_rounded(report), f, indent=1)
        return
    data = {f"{n}/{s}": basis_blocks(n, s, truth, args.cache)
            for n, s in sorted(truth) if n in TRAIN + TEST}
    st = Study(data)
    print("training images:", len(st.train), " test images:", len(st.test))
    shipped = st.score({k: st.base(k) for k in data})
    print(_line("shipped (no rim term)", shipped))
    report = {"shipped": shipped, "free": free_fits(st), "line": line_fits(st)}
    if args.out:
        for r in report["free"]:
            del r["test_per_image"]
        with open(args.out, "w") as f:
            json.dump(_rounded(report), f, indent=1)


if __name__ == "__main__":
    main()
