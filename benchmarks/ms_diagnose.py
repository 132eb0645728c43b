"""Issue 14's model by term against the Mitsuba truth (diagnosis; the 128-px set).

    CLOUDMATRIX_REFS_CACHE=... .venv/bin/python -m benchmarks.ms_diagnose [--clouds dense] [--suns back]

Per image: the shipped path's first pass (``presets.PHYSICAL_FIRST_PASS``, the evaluation's scale
0.5 and pixel size) and pass two split into its three terms (the beam D HG(g), the forward peak
w peak(cos), the scattered lobe), each composited alone with its light ramp (the composite is
linear in the colours once the ramps are fixed), under four ramps: the shipped ones (the beam and
the peak with the beam's gradient, the lobe with the whole shown light's; docs/evaluation.md item
11), the shown light's for all (before item 11), the first pass's light's (before that), none
(flat). Prints each image's block error and bias and each term's share of the image (shipped
ramps); ``--out`` writes them as JSON.
First passes are cached in ``--cache`` (pickles; the same tree gives the same light).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pickle

import numpy as np

import cloudmatrix as cm
from cloudmatrix import light_gradient, shading
from cloudmatrix.composite import _part_values
from cloudmatrix.first_pass import point_attributes

from .evaluate import camera, load_truth, metaballs
from .refs import scene

RAMPS = ("shipped", "shown", "intensity", "flat")
TERMS = ("beam", "peak", "lobe")


def first_pass(name, sun, cache_dir, scale=0.5, **kw):
    """The shipped first pass of one image (pickled in cache_dir when given)."""
    mb = metaballs(name)
    path = cache_dir and os.path.join(cache_dir, f"{name}_{sun}_{scale}.pkl")
    if path and os.path.exists(path) and not kw:
        with open(path, "rb") as f:
            return mb, pickle.load(f)
    light = cm.DirectionalLight(scene.sun_direction(sun))
    pixel = float(np.median(mb.radii)) / 10.0
    fp = {**cm.presets.PHYSICAL_FIRST_PASS, **kw}
    fp.pop("sky", None)
    res = cm.first_pass(mb, [light], pixel_size=pixel, scale=scale, **fp)
    if path and not kw:
        os.makedirs(cache_dir, exist_ok=True)
        with open(path, "wb") as f:
            pickle.dump(res, f)
    return mb, res


def phase_env(pa, to_eye, phase=cm.presets.PHYSICAL_PHASE) -> dict:
    """The shading formula's phase steps (``shading.PHASE_STEPS``) per point toward ``to_eye``,
    from a first pass's point attributes ``pa``, as composite(phase=...) evaluates them."""
    e = np.broadcast_to(to_eye, (len(pa.light), 3))
    flux = pa.scattered_flux.astype(np.float64)
    values = {**_part_values(phase, 0.0),
              "cos": np.einsum("ij,ij->i", pa.light_dir.astype(np.float64), e),
              "light": pa.light, "direct": pa.direct, "beam_extra": pa.beam_extra,
              "scattered": pa.scattered, "flux_e": flux @ to_eye,
              "flux_mu": np.linalg.norm(flux, axis=1)}
    return shading.evaluate(shading.PHASE_STEPS, values)


def term_colours(mb, res, to_eye, pa=None, phase=cm.presets.PHYSICAL_PHASE):
    """{term: (N, 3)} the colours of the shipped pass two's three terms (albedo applied, no
    ambient), as composite(phase=PHYSICAL_PHASE) sums them."""
    pa = point_attributes(res, mb) if pa is None else pa
    env = phase_env(pa, to_eye, phase)
    alb = mb.albedo[:, None]
    return {"beam": pa.direct * env["hg_direct"][:, None] * alb,
            "peak": pa.beam_extra * env["peak"][:, None] * alb,
            "lobe": pa.scattered * env["ms_shape"][:, None] * alb}


def ramps(mb, res, pa):
    """{ramp: {term: gradients (N, 3)}}"""
    one = {"intensity": light_gradient.light_gradients(mb.centers, mb.radii, res.intensity),
           "shown": pa.light_grad, "flat": np.zeros((len(mb), 3))}
    out = {"shipped": {"beam": pa.beam_grad, "peak": pa.beam_grad, "lobe": pa.light_grad}}
    out.update((k, dict.fromkeys(TERMS, g)) for k, g in one.items())
    return {k: out[k] for k in RAMPS}


def diagnose(name, sun, truth, cache_dir, log=print):
    mb, res = first_pass(name, sun, cache_dir)
    pa = point_attributes(res, mb)
    cam = camera(name, truth.shape[1])
    to_eye = -cam.forward
    cols = term_colours(mb, res, to_eye, pa)
    out = {}
    ref_mean = scene.luminance_blocks(truth)[scene.cloud_blocks(truth)].mean()
    for ramp, grads in ramps(mb, res, pa).items():
        imgs = {t: cm.composite(mb, res, cam, colours=c, gradients=grads[t]) / (4 * math.pi)
                for t, c in cols.items()}
        total = sum(imgs.values())
        total[..., 3] = imgs["beam"][..., 3] * 4 * math.pi
        e = scene.block_error(total, truth)
        m = scene.cloud_blocks(truth)
        share = {t: float(scene.luminance_blocks(i)[m].mean() / ref_mean) for t, i in imgs.items()}
        out[ramp] = dict(err=e["mae_rel"], bias=e["bias_rel"], share=share)
    log(f"{name:>9} {sun:<12} " + "  ".join(
        f"{r}: {v['err']:.3f} ({v['bias']:+.2f})" for r, v in out.items())
        + "   shares (of truth) " + " ".join(f"{t} {out['shipped']['share'][t]:.2f}"
                                             for t in TERMS))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clouds", default="cumulus_b,cumulus_c,dense")
    ap.add_argument("--suns", default="")
    ap.add_argument("--cache", default="/tmp/ms_diagnose")
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    truth = load_truth(128)
    suns = [s for s in args.suns.split(",") if s]
    report = {}
    for name in args.clouds.split(","):
        for c, sun in sorted(truth):
            if c == name and (not suns or sun in suns):
                report[f"{name}/{sun}"] = diagnose(name, sun, truth[(c, sun)][0], args.cache)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
