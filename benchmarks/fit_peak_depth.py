"""Issue 14: refit the forward peak's deep-core switch of item 16's row 7, and judge it under a
turning sun (docs/evaluation.md item 17b).

Row 7 takes the peak's weight on the additive matrix's optical depth tau toward the sun
(``cloudmatrix.sun_depth``) but on the solve's grid depth where tau passes a switch, if that is
shallower: ``peak_depth(tau, grid, start, end) = tau + s (min(grid, tau) - tau)``, ``s =
clip((tau - start) / (end - start), 0, 1)`` (start == end: the hard step at tau > start, row 7's
with 8). A grid of (start, end) and a few other forms (:func:`settings`), each scored
by issue 14's rule (the worst training image + 0.1 x the training mean) on the training clouds
only, ms_beam_oracle's row 7 with the built depth and its gradient (as ``bench_sun_depth
--score``); the test clouds are scored for the pick, row 7 hard and the shipped model only. Only
the peak's weight changes between settings, so the first pass, the depth, the truth and the
image less its peak are made once per image and each setting composites the peak alone.
Then a sun turned 12 degrees in 1- and 0.5-degree steps (:data:`SWEEPS`: dense, cumulus_a and
cumulus_b, back-lit and side): the composite's frame-to-frame change over the cloud pixels and
the peak's weight's per metaball, the half step's over the whole step's (smooth: 0.5 within 20 %;
docs/evaluation.md, "Sun sweep: half the step, half the change"), for the shipped model, row 7
hard and the best-scored settings; the pick is the best by the rule of those smooth on every
sweep. All of it twice (``--slopes``): with the depth's slope as ``cloudmatrix.sun_depth`` reads
it before item 17b's port (bilinear: constant within an element, so it jumps where a centre
crosses an element's edge; :func:`_depth_loop_bilinear` keeps that loop for the comparison) and
with the module's continuous one (the difference of two reads half an element either side).
The test clouds are scored at the end for the shipped model, row 7 hard, the best by the rule
and the pick.

    CLOUDMATRIX_REFS_CACHE=/work/refs-cache \\
    CLOUDMATRIX_REFS_TRUTH=/work/refs-cache-hi:/work/refs-cache-s3 \\
        .venv/bin/python -m benchmarks.fit_peak_depth --out docs/fit_peak_depth.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time

import numpy as np

import cloudmatrix as cm
from cloudmatrix import kernels
from cloudmatrix import multiple_scattering as ms
from cloudmatrix import sun_depth as sd
from cloudmatrix.first_pass import point_attributes
from cloudmatrix.sun_depth import sun_depth

from . import ms_beam_oracle as oracle
from .evaluate import camera, load_truth, metaballs
from .ms_terms_fit import term_colours
from .refs import scene
from .stability import step_halving

ROW7 = oracle.VARIANTS["+ the grid's depth beyond tau 8"]
STARTS, WIDTHS = (4, 6, 8, 10, 12, 16), (0, 2, 4, 8, 16)
#: a finer grid where the brief's is best (its end at 8)
FINE_STARTS, FINE_ENDS = (3, 4, 5, 6, 7), (6, 7, 8, 9, 10)
PEAK_GS = (0.65, 0.7, 0.75)
#: the sweeps: (cloud, sun), the sun turned about the vertical from -6 to +6 degrees
SWEEPS = (("dense", "back"), ("dense", "low15_back"), ("dense", "side"), ("cumulus_a", "back"),
          ("cumulus_a", "side"), ("cumulus_b", "back"), ("cumulus_b", "side"))
SWEEP_DEGREES, SWEEP_STEPS = 12.0, 24
#: smooth where the half step's change over the whole step's is 0.5 within 20 %
SMOOTH = (0.4, 0.6)


def _depth_loop_bilinear(x, y, z, order, tau0, sig, inv_h, reach, rescale, mr, ex, ey, out):
    """``cloudmatrix.sun_depth._depth_loop`` as it was before item 17b's port: the slope the
    bilinear read's own, constant within an element, so it jumps where a centre crosses an
    element's edge (the module's slope is the difference of two reads half an element either
    side). The depth and the write are the module's, line for line (the comparison's only)."""
    z_ref = z[order[0]]
    for ii in range(order.shape[0]):
        i = order[ii]
        if inv_h > 0.0 and (z[i] - z_ref) * inv_h > rescale:
            f = math.exp((z_ref - z[i]) * inv_h)
            for ea in range(mr.shape[0]):
                for eb in range(mr.shape[1]):
                    mr[ea, eb, 1] *= f
            z_ref = z[i]
        seen = math.exp((z_ref - z[i]) * inv_h) if inv_h > 0.0 else 0.0
        a, b = int(x[i]), int(y[i])
        s0 = mr[a, b, 0] - seen * mr[a, b, 1]
        s1 = mr[a + 1, b, 0] - seen * mr[a + 1, b, 1]
        s2 = mr[a, b + 1, 0] - seen * mr[a, b + 1, 1]
        s3 = mr[a + 1, b + 1, 0] - seen * mr[a + 1, b + 1, 1]
        fx, fy = x[i] - a, y[i] - b
        out[i, 0] = ((1 - fx) * (1 - fy) * s0 + fx * (1 - fy) * s1 + (1 - fx) * fy * s2
                     + fx * fy * s3)
        out[i, 1] = (1 - fy) * (s1 - s0) + fy * (s3 - s2)
        out[i, 2] = (1 - fx) * (s2 - s0) + fx * (s3 - s1)
        s = sig[i]
        rr = reach * s
        inv = 1.0 / (2.0 * s * s)
        edge = math.exp(-reach * reach * 0.5)
        a0, a1 = int(x[i] - rr), int(x[i] + rr) + 1
        b0, b1 = int(y[i] - rr), int(y[i] + rr) + 1
        sa = sb = 0.0
        for ea in range(a0, a1 + 1):
            w = max(math.exp(-(ea - x[i]) ** 2 * inv) - edge, 0.0)
            ex[ea - a0] = w
            sa += w
        for eb in range(b0, b1 + 1):
            w = max(math.exp(-(eb - y[i]) ** 2 * inv) - edge, 0.0)
            ey[eb - b0] = w
            sb += w
        scale = tau0[i] * 2.0 * math.pi * s * s / max(sa * sb, 1e-300)
        back = 1.0 / seen if inv_h > 0.0 else 0.0
        for ea in range(a0, a1 + 1):
            wa = scale * ex[ea - a0]
            if wa == 0.0:
                continue
            row = mr[ea]
            for eb in range(b0, b1 + 1):
                val = wa * ey[eb - b0]
                row[eb, 0] += val
                row[eb, 1] += val * back


def depth_of(mb, light, pixel, slope="smooth"):
    """``cloudmatrix.sun_depth`` as ``bench_sun_depth --score`` calls it (evaluate's element).
    ``slope``: "smooth" (the module's read), "bilinear" (:func:`_depth_loop_bilinear`'s, the
    read before the port; needs numba) or "exact" (the module's depth, the exact gradient's part across the sun:
    ``ms_beam_oracle.sun_depths``; a diagnosis)."""
    if slope == "exact":
        d = sun_depth(mb, light, pixel_size=pixel, scale=0.5)
        return SlopeSwap(d.tau, _exact_across(mb, light))
    if slope == "smooth":
        return sun_depth(mb, light, pixel_size=pixel, scale=0.5)
    if kernels.active() != "numba":
        raise RuntimeError("the bilinear slope's loop is kept as a numba loop only")
    keep = sd._depth_loop
    sd._depth_loop = _depth_loop_bilinear
    try:
        return sun_depth(mb, light, pixel_size=pixel, scale=0.5)
    finally:
        sd._depth_loop = keep


@dataclasses.dataclass
class SlopeSwap:
    """A depth and a gradient in sun_depth's result's names."""

    tau: np.ndarray
    gradient: np.ndarray


def _exact_across(mb, light) -> np.ndarray:
    """(N, 3) the exact depth's gradient less its part along the sun."""
    w = -np.asarray(light.direction, np.float64)
    _, grad = oracle.sun_depths(mb.centers, mb.radii, mb.density, w)
    return grad - (grad @ w)[:, None] * w


def slope_accuracy(log=print) -> dict:
    """The two slopes against the exact gradient across the sun, by exact-depth band
    (``bench_sun_depth``'s bands), the centres of every training and test cloud at the nine
    suns pooled."""
    from .bench_sun_depth import _bands

    pooled = {"bilinear": [], "smooth": []}
    for name in oracle.TRAIN + oracle.TEST:
        mb = metaballs(name)
        pixel = float(np.median(mb.radii)) / 10.0
        for sun in scene.ALL_SUNS:
            light = cm.DirectionalLight(scene.sun_direction(sun))
            w = -np.asarray(light.direction, np.float64)
            exact, grad = oracle.sun_depths(mb.centers, mb.radii, mb.density, w)
            across = grad - (grad @ w)[:, None] * w
            for slope, parts in pooled.items():
                d = depth_of(mb, light, pixel, slope)
                parts.append((exact, across, d.tau, d.gradient))
    out = {}
    for slope, parts in pooled.items():
        out[slope] = _bands(*(np.concatenate([p[k] for p in parts]) for k in range(4)))
        log(slope + ": " + ", ".join(f"tau {b['band'][0]}-{b['band'][1]} slope {b['slope']:.2f} "
                                     f"err {b['grad_err']:.2f}" for b in out[slope]))
    return out


def slope_cost(repeats=7, log=print) -> dict:
    """ms of ``sun_depth`` with the module's read and with :func:`_depth_loop_bilinear`'s, on
    bench_first_pass's 24 000-metaball clouds with the first pass's layout and hidden depth, A/B
    interleaved in one process (a first call of each to compile), fastest and median."""
    from cloudmatrix import own_layer
    from cloudmatrix.optics import peak_optical_depth

    from .bench_first_pass import SUN, clouds, light

    out = {}
    for name, mb in clouds(24_000).items():
        layout = light(mb).parts[0].layout
        tau0 = peak_optical_depth(mb.density, mb.radii)
        hidden = own_layer.hidden_depth(mb.centers, mb.radii, tau0, SUN.direction,
                                        layout.soft_depth)
        loops = {"bilinear": _depth_loop_bilinear, "smooth": sd._depth_loop}
        t = {k: [] for k in loops}
        for k in range(repeats + 1):
            for key, loop in loops.items():
                keep = sd._depth_loop
                sd._depth_loop = loop
                try:
                    t0 = time.perf_counter()
                    sun_depth(mb, SUN, layout, hidden=hidden)
                    dt = time.perf_counter() - t0
                finally:
                    sd._depth_loop = keep
                if k:
                    t[key].append(1e3 * dt)
        out[name] = {k: dict(fastest_ms=min(v), median_ms=float(np.median(v)))
                     for k, v in t.items()}
        out[name]["ratio"] = dict(fastest=min(t["smooth"]) / min(t["bilinear"]),
                                  median=float(np.median(t["smooth"]) / np.median(t["bilinear"])))
        log(f"{name}: " + ", ".join(f"{k} {v['fastest_ms']:.1f} / {v['median_ms']:.1f} ms"
                                    for k, v in out[name].items() if k != "ratio")
            + f"; smooth / bilinear {out[name]['ratio']['fastest']:.2f} / "
              f"{out[name]['ratio']['median']:.2f}")
    with open("/proc/loadavg") as f:
        out["loadavg"] = f.read().split()[:3]
    return out


def peak_depth(tau, grid, start, end, form="linear"):
    """The peak's depth: tau where tau <= start, blended toward min(grid, tau) up to ``end``.
    form "linear": s = clip((tau - start) / (end - start), 0, 1) (start == end: the step tau >
    start), depth = tau + s (min(grid, tau) - tau); "log": s on log tau (clip(ln(tau / start) /
    ln(end / start), 0, 1)); "geometric": linear s, the blend on the ratio, tau (min(grid, tau)
    / tau)^s; "clamp": tau up to ``start``, then min(tau, max(grid, start)) (``end`` unused)."""
    tau = np.asarray(tau, np.float64)
    near = np.minimum(np.asarray(grid, np.float64), tau)
    if form == "clamp":
        return np.minimum(tau, np.maximum(near, start))
    if end <= start:
        s = (tau > start).astype(np.float64)
    elif form == "log":
        s = np.clip(np.log(np.maximum(tau, 1e-300) / start) / math.log(end / start), 0.0, 1.0)
    else:
        s = np.clip((tau - start) / (end - start), 0.0, 1.0)
    if form == "geometric":
        ratio = near / np.maximum(tau, 1e-300)
        return tau * np.where(s > 0, ratio, 1.0) ** s
    return tau + s * (near - tau)


def settings() -> dict:
    """{name: (form, start, end)}: the brief's (start, end) grid, the log and geometric blends
    and the clamp on part of it, and the two ends (row 6: the exact depth everywhere; the
    grid's depth everywhere)."""
    out = {f"linear {a}-{a + w}": ("linear", a, a + w) for a in STARTS for w in WIDTHS}
    out.update({f"linear {a}-{b}": ("linear", a, b) for a in FINE_STARTS for b in FINE_ENDS
                if b >= a})
    out.update({f"{f} {a}-{a + w}": (f, a, a + w) for f in ("log", "geometric")
                for a in (4, 6, 8) for w in (4, 8, 16)})
    out.update({f"clamp {a}": ("clamp", a, a) for a in (4, 6, 8, 12)})
    out["exact everywhere (row 6)"] = ("linear", math.inf, math.inf)
    out["grid's depth everywhere"] = ("linear", -1.0, -1.0)
    return out


@dataclasses.dataclass
class Prepared:
    """One image: row 7 less its peak (``main``, RGB before / 4 pi; alpha), and what the peak
    needs: the first pass with row 7's beam (``rx``), the depth tau, the grid's depth, the two
    ramps and the peak's colour per unit weight (by peak_g)."""

    key: str
    mb: cm.Metaballs
    rx: object
    cam: cm.Camera
    ref: np.ndarray | None
    tau: np.ndarray
    grid: np.ndarray
    lobe_grad: np.ndarray
    peak_grad: np.ndarray
    main: np.ndarray
    unit: dict
    shipped: np.ndarray | None = None
    shipped_weight: np.ndarray | None = None

    def weight(self, depth, peak_g=0.7) -> np.ndarray:
        """(N,) the peak's weight on ``depth`` (multiple_scattering.peak_weight)."""
        sc = self.rx.scattering[0]
        model = dataclasses.replace(sc.model, peak_g=peak_g)
        f = model.forward_share
        beam = np.exp(-(1 - f * self.mb.albedo) * depth)
        return ms.peak_weight(dataclasses.replace(sc, beam=beam), self.rx.parts[0], self.mb, model)

    def image(self, depth, peak_g=0.7) -> np.ndarray:
        """Row 7's image / 4 pi with the peak on ``depth``."""
        rgb = np.asarray(self.rx.parts[0].light.rgb, np.float64)
        extra = (self.weight(depth, peak_g)[:, None] * rgb).astype(np.float32)
        peak = cm.composite(self.mb, self.rx, self.cam, colours=np.zeros((len(self.mb), 3)),
                            gradients=self.lobe_grad, beam_colours=extra * self.unit[peak_g],
                            beam_gradients=self.peak_grad)
        img = self.main.copy()
        img[..., :3] = (img[..., :3] + peak[..., :3]) / (4 * math.pi)
        return img


def prepare(name, sun, cam, ref=None, direction=None, shipped=False, slope="smooth") -> Prepared:
    """:class:`Prepared` of ``name`` under ``sun`` (a name, or ``direction``: the light's travel),
    as ms_beam_oracle.score and bench_sun_depth --score make row 7; ``shipped``: also the
    shipped model's image (row 1)."""
    mb = metaballs(name)
    pixel = float(np.median(mb.radii)) / 10.0
    light = cm.DirectionalLight(scene.sun_direction(sun) if direction is None else direction)
    res = cm.first_pass(mb, [light], pixel_size=pixel, scale=0.5,
                        **cm.presets.PHYSICAL_FIRST_PASS)
    lobe_grad = point_attributes(res, mb).light_grad
    d = depth_of(mb, light, pixel, slope)
    est = (d.tau, d.gradient)
    rx, pa, bg, pg = oracle._variant(res, mb, light, est, ROW7)
    cols = term_colours(mb, rx, -cam.forward, pa)
    main = cm.composite(mb, rx, cam, colours=cols["vmf"] + cols["iso"] + cols["p1"],
                        gradients=lobe_grad, beam_colours=cols["beam"], beam_gradients=bg)
    unit = {}
    for g in PEAK_GS:
        phase = dataclasses.replace(cm.presets.PHYSICAL_PHASE, peak_g=g)
        env = oracle.mt.phase_env(pa, -cam.forward, phase)
        unit[g] = env["peak"][:, None] * mb.albedo[:, None]
    sc0 = res.scattering[0]
    out = Prepared(f"{name}/{sun}", mb, rx, cam, ref, d.tau,
                   ms._grid_depth(sc0, mb, sc0.model), lobe_grad, pg, main, unit)
    if shipped:
        sx, spa, sbg, spg = oracle._variant(res, mb, light, est, oracle.VARIANTS["shipped"])
        out.shipped = oracle.render(mb, sx, cam, spa, lobe_grad, sbg, spg)
        out.shipped_weight = spa.beam_extra.mean(1) / float(np.mean(light.rgb))
    return out


def _rule(per: dict) -> dict:
    """Issue 14's rule over the training images of ``per`` ({name/sun: (error, bias)})."""
    tr = {k: v[0] for k, v in per.items() if k.split("/")[0] in oracle.TRAIN}
    dn = [v[0] for k, v in per.items() if k.startswith("dense/")]
    mean = float(np.mean(list(tr.values())))
    return dict(objective=max(tr.values()) + 0.1 * mean, train_mean=mean,
                train_worst=max(tr.values()), train_worst_image=max(tr, key=tr.get),
                dense_mean=float(np.mean(dn)), dense_worst=max(dn))


def _error(img, ref):
    e = scene.block_error(img, ref)
    return (e["mae_rel"], e["bias_rel"])


def _summary(rows: dict) -> str:
    r = rows
    out = (f"rule {r['objective']:.4f}  train {r['train_mean']:.3f} / {r['train_worst']:.3f} "
           f"({r['train_worst_image']})  dense {r['dense_mean']:.3f} / {r['dense_worst']:.3f}")
    if "test_mean" in r:
        out += f"  test {r['test_mean']:.3f} / {r['test_worst']:.3f} ({r['test_worst_image']})"
    return out


def _depth(p: Prepared, spec) -> np.ndarray:
    form, start, end = spec
    return peak_depth(p.tau, p.grid, start, end, form)


def score(slope="smooth", log=print) -> dict:
    """Every setting of :func:`settings` (peak_g 0.7) on the training images, the depth's slope
    ``slope`` (:func:`depth_of`), then peak_g at the best three: {"settings": {name:
    {"spec", "images", rule...}}, "peak_g": {...}, "shipped": {...}}."""
    truth = load_truth(128)
    keys = sorted(k for k in truth if k[0] in oracle.TRAIN)
    t0 = time.perf_counter()
    prepared = []
    for name, sun in keys:
        ref = truth[(name, sun)][0]
        prepared.append(prepare(name, sun, camera(name, ref.shape[1]), ref, shipped=True,
                                slope=slope))
    log(f"prepared {len(prepared)} training images in {time.perf_counter() - t0:.0f} s")
    rows = {}
    for label, spec in settings().items():
        per = {p.key: _error(p.image(_depth(p, spec)), p.ref) for p in prepared}
        rows[label] = {"spec": list(spec), "images": per, **_rule(per)}
        log(f"{label:<28} {_summary(rows[label])}")
    shipped = {p.key: _error(p.shipped, p.ref) for p in prepared}
    best = sorted(rows, key=lambda k: rows[k]["objective"])[:3]
    by_g = {}
    for label in best:
        for g in PEAK_GS:
            spec = rows[label]["spec"]
            per = {p.key: _error(p.image(_depth(p, spec), g), p.ref) for p in prepared}
            by_g[f"{label}, peak_g {g}"] = {"images": per, **_rule(per)}
            log(f"{label}, peak_g {g:<6} {_summary(by_g[f'{label}, peak_g {g}'])}")
    return {"settings": rows, "peak_g": by_g,
            "shipped": {"images": shipped, **_rule(shipped)},
            "seconds": time.perf_counter() - t0}


def test_figures(shown, log=print) -> dict:
    """The shipped model and each (slope, setting) of ``shown`` on every image, training and
    test: {"setting, slope": {"images", summary as ms_beam_oracle's}}."""
    truth = load_truth(128)
    keys = sorted(k for k in truth if k[0] in oracle.TRAIN + oracle.TEST)
    spec = settings()
    rows = {"shipped (row 1)": {}, **{f"{label}, {slope} slope": {} for slope, label in shown}}
    for name, sun in keys:
        ref = truth[(name, sun)][0]
        for slope in dict.fromkeys(s for s, _ in shown):
            p = prepare(name, sun, camera(name, ref.shape[1]), ref, shipped=True, slope=slope)
            rows["shipped (row 1)"][p.key] = _error(p.shipped, p.ref)
            for label in (k for s, k in shown if s == slope):
                rows[f"{label}, {slope} slope"][p.key] = _error(p.image(_depth(p, spec[label])),
                                                                p.ref)
    out = {}
    for label, per in rows.items():
        out[label] = {"images": per, **oracle._summary(per)}
        log(f"{label:<28} {_summary(out[label])}")
    return out


def turned(sun, degrees) -> np.ndarray:
    """The travel direction of ``sun`` turned about the vertical (+Z) by ``degrees``."""
    d = scene.sun_direction(sun)
    a = math.radians(degrees)
    c, s = math.cos(a), math.sin(a)
    return np.array([c * d[0] - s * d[1], s * d[0] + c * d[1], d[2]])


def _halving(frames: np.ndarray, mask: np.ndarray) -> dict:
    """stability.step_halving of a 0.5-degree sweep (25, H, W) over the cloud pixels, its
    1-degree sweep every other frame; and the 99th percentile of a 1-degree step's per-pixel
    change over the mean pixel."""
    half = frames[:, mask]
    full = half[::2]
    out = step_halving(full, half)
    out["p99_change"] = float(np.percentile(np.abs(np.diff(full, axis=0)), 99)
                              / np.abs(full).mean())
    return out


def sweep(labels, slope="smooth", log=print) -> dict:
    """Per sweep of :data:`SWEEPS`, for the shipped model and each setting in ``labels``:
    :func:`_halving` of the composite's cloud pixels (``pixels``) and of the peak's weight per
    metaball (``weights``), and how many centres' tau crosses the setting's start during it."""
    spec = settings()
    out = {}
    for name, sun in SWEEPS:
        cam = camera(name, 128)
        shown = ("shipped (row 1)", *labels)
        frames, weights = {k: [] for k in shown}, {k: [] for k in shown}
        taus = []
        for k in range(SWEEP_STEPS + 1):
            deg = -0.5 * SWEEP_DEGREES + k * SWEEP_DEGREES / SWEEP_STEPS
            p = prepare(name, sun, cam, direction=turned(sun, deg), shipped=True, slope=slope)
            taus.append(p.tau)
            frames["shipped (row 1)"].append(p.shipped)
            weights["shipped (row 1)"].append(p.shipped_weight)
            for label in labels:
                depth = _depth(p, spec[label])
                frames[label].append(p.image(depth))
                weights[label].append(p.weight(depth))
        mask = frames["shipped (row 1)"][0][..., 3] > 0.05
        every = np.ones(len(p.tau), bool)
        taus = np.array(taus)
        res = {}
        for label in shown:
            r = res[label] = {"pixels": _halving(np.array(frames[label])[..., :3].sum(-1), mask),
                              "weights": _halving(np.array(weights[label]), every)}
            if label in spec and np.isfinite(spec[label][1]) and spec[label][1] > 0:
                t = spec[label][1]
                r["centres_crossing_start"] = int(((taus.min(0) <= t) & (taus.max(0) > t)).sum())
            px, w = r["pixels"], r["weights"]
            log(f"{name}/{sun} {label:<22} pixels: mean {px['mean_ratio']:.3f} p99 "
                f"{px['p99_ratio']:.3f} worst half {px['worst_half']:.2f} p99 change "
                f"{px['p99_change']:.4f} | weights: mean {w['mean_ratio']:.3f} p99 "
                f"{w['p99_ratio']:.3f} worst half {w['worst_half']:.2f}")
        out[f"{name}/{sun}"] = res
    return out


def _product_frame(mb, light, cam, model, bilinear) -> np.ndarray:
    """The product's image: first_pass(**PHYSICAL_FIRST_PASS) with ``model`` as its solve,
    composite(phase=PHYSICAL_PHASE), / 4 pi; ``bilinear``: the depth's slope read as before
    item 17b's port (:func:`_depth_loop_bilinear`)."""
    keep = sd._depth_loop
    if bilinear:
        sd._depth_loop = _depth_loop_bilinear
    try:
        res = cm.first_pass(mb, [light], pixel_size=float(np.median(mb.radii)) / 10.0,
                            scale=0.5, **{**cm.presets.PHYSICAL_FIRST_PASS,
                                          "multiple_scattering": model})
    finally:
        sd._depth_loop = keep
    img = cm.composite(mb, res, cam, phase=cm.presets.PHYSICAL_PHASE)
    img[..., :3] /= 4 * math.pi
    return img


def shipped_sweep(sweeps=SWEEPS, log=print) -> dict:
    """The turning sun of :func:`sweep` through the product's own path (first pass, composite)
    for the shipped model (the module's slope, ``MultipleScattering()``'s switch) and item 17's
    wiring before it (the bilinear slope, the step at 8), A/B per frame in one process:
    :func:`_halving` of the composite's cloud pixels, per sweep and model."""
    models = {"shipped": (ms.MultipleScattering(), False),
              "item 17 (bilinear slope, step 8)": (
                  ms.MultipleScattering(peak_start=8.0, peak_end=8.0), True)}
    out = {}
    for name, sun in sweeps:
        mb, cam = metaballs(name), camera(name, 128)
        frames = {k: [] for k in models}
        for k in range(SWEEP_STEPS + 1):
            deg = -0.5 * SWEEP_DEGREES + k * SWEEP_DEGREES / SWEEP_STEPS
            light = cm.DirectionalLight(turned(sun, deg))
            for label, (model, bilinear) in models.items():
                frames[label].append(_product_frame(mb, light, cam, model, bilinear))
        mask = frames["shipped"][0][..., 3] > 0.05
        res = out[f"{name}/{sun}"] = {}
        for label, f in frames.items():
            px = res[label] = _halving(np.array(f)[..., :3].sum(-1), mask)
            log(f"{name}/{sun} {label:<34} mean {px['mean_ratio']:.3f} p99 "
                f"{px['p99_ratio']:.3f} worst half {px['worst_half']:.2f} p99 change "
                f"{px['p99_change']:.4f}")
    with open("/proc/loadavg") as f:
        out["loadavg"] = f.read().split()[:3]
    return out


def smooth(sweeps: dict, label: str) -> bool:
    """Both ratios within :data:`SMOOTH` on every sweep."""
    lo, hi = SMOOTH
    return all(lo <= s[label]["pixels"][k] <= hi for s in sweeps.values()
               for k in ("mean_ratio", "p99_ratio"))


def slim(report: dict) -> dict:
    """The json kept in docs/: per setting its summary and the dense cloud's images' errors only
    (the test section keeps every image's error and bias), floats to 4 decimals."""
    def keep(rows):
        for r in rows.values():
            r["images"] = {k: v[0] if isinstance(v, list | tuple) else v
                           for k, v in r["images"].items() if k.startswith("dense/")}

    def rounded(x):
        if isinstance(x, float):
            return round(x, 4)
        if isinstance(x, dict):
            return {k: rounded(v) for k, v in x.items()}
        if isinstance(x, list | tuple):
            return [rounded(v) for v in x]
        return x

    for rep in (v for k, v in report.items() if k in ("bilinear", "smooth")):
        keep(rep["score"]["settings"])
        keep(rep["score"]["peak_g"])
        keep({"shipped": rep["score"]["shipped"]})
    return rounded(report)


def figure(path, shown=(("dense", "back"), ("dense", "low15_back"), ("cumulus_b", "back")),
           pick="linear 3-9"):
    """Luminance of the shipped model, row 7's step at 8 and ``pick`` (both with the continuous
    slope) and the truth, as ms_beam_oracle's figure (docs/fit_peak_depth_back.png)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cloudmatrix.optics import luminance

    truth = load_truth(128)
    spec = settings()
    fig, axes = plt.subplots(len(shown), 4, figsize=(12, 2.6 * len(shown)))
    for ax, (name, sun) in zip(axes, shown, strict=True):
        ref = truth[(name, sun)][0]
        p = prepare(name, sun, camera(name, ref.shape[1]), ref, shipped=True, slope="smooth")
        got = {"shipped": p.shipped, "step at 8": p.image(_depth(p, spec["linear 8-8"])),
               pick: p.image(_depth(p, spec[pick])), "truth": ref}
        top = np.percentile(luminance(ref[..., :3]), 99.5)
        for a, (k, im) in zip(ax, got.items(), strict=True):
            err = "" if k == "truth" else f" ({_error(im, ref)[0]:.3f})"
            a.imshow(np.clip(luminance(im[..., :3]) / top, 0, 1) ** (1 / 2.2), cmap="gray",
                     vmin=0, vmax=1)
            a.set_title(f"{name} {sun}: {k}{err}", fontsize=8)
            a.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=64)


def dumps(x, depth=0, levels=4) -> str:
    """JSON with the first ``levels`` levels of dicts on lines of their own, the rest inline."""
    if isinstance(x, dict) and x and depth < levels:
        pad = " " * (depth + 1)
        items = ",\n".join(f"{pad}{json.dumps(k)}: {dumps(v, depth + 1, levels)}"
                           for k, v in x.items())
        return "{\n" + items + "\n" + " " * depth + "}"
    return json.dumps(x)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="docs/fit_peak_depth.json")
    ap.add_argument("--top", type=int, default=8, help="settings swept: the best by the rule")
    ap.add_argument("--slopes", nargs="+", default=["bilinear", "smooth"],
                    choices=["bilinear", "smooth", "exact"], help="the depth's slope (depth_of)")
    ap.add_argument("--sweep-only", nargs="+", metavar="SETTING",
                    help="only the sweeps of these settings with each of --slopes (may be "
                         "exact), added to --out's json")
    ap.add_argument("--accuracy", action="store_true",
                    help="only the two slopes against the exact gradient, added to --out's json")
    ap.add_argument("--png", help="only draw the back-lit figure (docs/fit_peak_depth_back.png)")
    ap.add_argument("--shipped-sweep", action="store_true",
                    help="only the turning sun through the product's path (shipped_sweep), "
                         "added to --out's json")
    ap.add_argument("--cost", action="store_true",
                    help="only the two slopes' sun_depth time, added to --out's json")
    args = ap.parse_args(argv)
    hard = "linear 8-8"
    if args.png:
        figure(args.png)
        return
    if args.sweep_only or args.accuracy or args.cost or args.shipped_sweep:
        try:
            with open(args.out) as f:
                report = json.load(f)
        except FileNotFoundError:
            report = {}
        for slope in args.slopes if args.sweep_only else ():
            report[f"sweep only, {slope} slope"] = sweep(args.sweep_only, slope)
        if args.accuracy:
            report["slope accuracy"] = slope_accuracy()
        if args.cost:
            report["slope cost"] = [*report.get("slope cost", []), slope_cost()]
        if args.shipped_sweep:
            report["shipped sweep"] = shipped_sweep()
        with open(args.out, "w") as f:
            f.write(dumps(slim(report)) + "\n")
        return
    report, picks = {}, []
    for slope in args.slopes:
        print(f"# {slope} slope")
        rep = report[slope] = {"score": score(slope)}
        rows = rep["score"]["settings"]
        ranked = sorted(rows, key=lambda k: rows[k]["objective"])
        family = [next(k for k in ranked if k.startswith(f))
                  for f in ("linear", "log", "geometric", "clamp")]
        swept = list(dict.fromkeys([hard, *ranked[:args.top], *family]))
        rep["sweep"] = sweep(swept, slope)
        rep["smooth"] = {k: smooth(rep["sweep"], k) for k in swept}
        rep["shipped_smooth"] = smooth(rep["sweep"], "shipped (row 1)")
        passing = [k for k in ranked if rep["smooth"].get(k)]
        rep["best"] = ranked[0]
        rep["pick"] = passing[0] if passing else None
        print("smooth:", ", ".join(f"{k} {v}" for k, v in rep["smooth"].items()))
        print(f"best by the rule: {ranked[0]}; the best of the smooth ones: {rep['pick']}")
        picks += [(slope, k) for k in (hard, ranked[0], rep["pick"]) if k]
    print("# every image: the shipped model, row 7 hard, the best and the pick")
    report["test"] = test_figures(list(dict.fromkeys(picks)))
    with open("/proc/loadavg") as f:
        report["loadavg"] = f.read().split()[:3]
    print("load", " ".join(report["loadavg"]))
    with open(args.out, "w") as f:
        f.write(dumps(slim(report)) + "\n")


if __name__ == "__main__":
    main()
