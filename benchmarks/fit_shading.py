"""Pass-two shading models fitted on cumulus_a, tested on cumulus_b/c (issue 5).

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 .venv/bin/python -m benchmarks.fit_shading

For fixed geometry the CPU composite is linear in the per-metaball colours (and the study camera
is the same for all five suns), so each cloud gets one (8x8 blocks x metaballs) contribution
matrix W; a model's block means are then W @ colours. Prints:

1. per-image upper bounds: the best any per-image linear mix of a feature set can do (each sun
   and cloud fitted on its own, L1); shows which first-pass features carry the light field's
   shape at all;
2. two-lobe models, every constant fitted on cumulus_a only, with one procedure (diffuse g on a
   0.05 grid, gains by Nelder-Mead; objective the L4 norm of the five suns' errors, and the
   worst sun as a second reading), evaluated on cumulus_b and cumulus_c;
3. the shipped constants (cloudmatrix.presets.PHYSICAL_PHASE) and the enclosure-weighted split
   (ENCLOSED below, not shipped: docs/evaluation.md item 6), the latter also through
   cloudmatrix.composite as a check of the linear evaluation.
"""

from __future__ import annotations

import math
import time

import numpy as np

import cloudmatrix as cm
from cloudmatrix.composite import billboard_tiles
from cloudmatrix.optics import henyey_greenstein

from . import evaluate as ev
from .refs import scene
from .refs.clouds import CUMULUS

BLOCK = 8

#: The six axis directions the enclosure is swept from (an isotropic probe in few sweeps).
ENCLOSURE_AXES = ((1.0, 0.0, 0.0), (-1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, -1.0, 0.0),
                  (0.0, 0.0, 1.0), (0.0, 0.0, -1.0))
#: The enclosure-weighted split fitted on cumulus_a (L4 norm of the five suns' errors):
#: A_0 = direct_gain D with HG direct_g, A_1 = diffuse_gain (I - D) E with HG diffuse_g.
ENCLOSED = dict(direct_g=0.85, direct_gain=1.75, diffuse_g=0.35, diffuse_gain=5.6)


def enclosure(mb: cm.Metaballs, *, pixel_size=None, scale=1.0) -> np.ndarray:
    """How far each metaball is shut in by the cloud: 1 - the mean unscattered transmittance from
    the six axis directions (six first-pass sweeps without forward scattering), in [0, 1]."""
    open_ = np.zeros(len(mb))
    for axis in ENCLOSURE_AXES:
        res = cm.first_pass(mb, [cm.DirectionalLight(axis)], pixel_size=pixel_size, scale=scale,
                            forward_fraction=0.0)
        open_ += res.parts[0].scalar
    return np.clip(1.0 - open_ / len(ENCLOSURE_AXES), 0.0, 1.0)


def enclosed_colours(mb, res, enc, cos) -> np.ndarray:
    """Per-metaball colour toward the eye (before 1/4 pi) of the enclosure-weighted split for a
    sun part at view cosine ``cos``."""
    part = res.parts[0]
    direct = part.direct.astype(np.float64)
    scattered = np.maximum(part.rgb.astype(np.float64) - direct, 0.0) * enc[:, None]
    c = (ENCLOSED["direct_gain"] * direct * henyey_greenstein(cos, ENCLOSED["direct_g"])
         + ENCLOSED["diffuse_gain"] * scattered * henyey_greenstein(cos, ENCLOSED["diffuse_g"]))
    return c * mb.albedo[:, None]


def contribution_matrix(mb: cm.Metaballs, cam: cm.Camera) -> np.ndarray:
    """(blocks, N): the 8x8 block mean of ``composite(colours=c)`` is ``W @ c`` (one channel).
    The same billboards and order as cloudmatrix.composite, accumulated front to back."""
    hb, wb = cam.height // BLOCK, cam.width // BLOCK
    trans = np.ones((cam.height, cam.width))
    out = np.zeros((hb * wb, len(mb)))
    for i, (ys, xs), alpha in billboard_tiles(mb, cam, front_to_back=True):
        tile = trans[ys, xs]
        contrib = alpha * tile
        tile *= 1.0 - alpha
        y0, y1, x0, x1 = ys.start, ys.stop, xs.start, xs.stop
        rows = np.arange(y0, y1) // BLOCK
        cols = np.arange(x0, x1) // BLOCK
        ok_r, ok_c = rows < hb, cols < wb
        blk = np.zeros((hb, wb))
        np.add.at(blk, (rows[ok_r][:, None], cols[ok_c][None, :]), contrib[np.ix_(ok_r, ok_c)])
        out[:, i] = blk.ravel() / BLOCK**2
    return out


def check_linear(name="cumulus_a", sun="side"):
    """The contribution matrix reproduces cloudmatrix.composite's block means."""
    mb, cam = ev.metaballs(name), ev.camera(name)
    res = cm.first_pass(mb, [cm.DirectionalLight(scene.sun_direction(sun))], scale=0.5)
    col = res.parts[0].rgb.astype(np.float64)
    img = cm.composite(mb, res, cam, colours=col)
    w = contribution_matrix(mb, cam)
    ref = scene.luminance_blocks(img).ravel()
    return float(np.abs(w @ col[:, 0] - ref).max() / ref.max())


def first_pass_beam(mb, direction):
    """(I, D) per metaball: the shipped first pass's light after each metaball and its
    unscattered beam, one sun along ``direction``."""
    res = cm.first_pass(mb, [cm.DirectionalLight(direction)], scale=SCALE, direct=True)
    p = res.parts[0]
    return p.rgb[:, 0].astype(np.float64), p.direct[:, 0].astype(np.float64)


SCALE = 0.5  # the table's first-pass scale


def gather(clouds=CUMULUS, suns=ev.SUNS, beam=first_pass_beam):
    """Per cloud: W, the enclosure, and per sun the truth blocks, mask and first-pass features
    (I: light after each metaball, D: unscattered beam, Drev: beam from the opposite side);
    ``beam(mb, direction)`` gives (I, D)."""
    truth = ev.load_truth()
    data = {}
    for name in clouds:
        mb, cam = ev.metaballs(name), ev.camera(name)
        pixel = cm.default_pixel_size(mb)
        t0 = time.perf_counter()
        enc = enclosure(mb, pixel_size=pixel, scale=SCALE)
        t_enc = time.perf_counter() - t0
        per = {}
        for sun in suns:
            d = scene.sun_direction(sun)
            rgba = truth[(name, sun)][0]
            f = {}
            f["I"], f["D"] = beam(mb, d)
            _, f["Drev"] = beam(mb, -d)
            per[sun] = dict(truth=scene.luminance_blocks(rgba).ravel(),
                            mask=scene.cloud_blocks(rgba).ravel(), cos=ev.view_cos(sun), f=f)
        data[name] = dict(w=contribution_matrix(mb, cam), enc=enc, albedo=mb.albedo, suns=per,
                          t_enclosure=t_enc)
    return data


def _err(pred, y):
    return float(np.abs(pred - y).mean() / y.mean())


def _design(cd, sd, cols):
    """Block means of the per-metaball colour columns (before albedo / 4 pi) over the mask."""
    m = sd["mask"]
    f = np.stack(cols, 1) * (cd["albedo"][:, None] / (4 * math.pi))
    return cd["w"][m] @ f, sd["truth"][m]


def _l1fit(x, y, iters=40):
    c = np.linalg.lstsq(x, y, rcond=None)[0]
    for _ in range(iters):
        w = 1.0 / np.maximum(np.abs(x @ c - y), 1e-6 * y.mean())
        s = np.sqrt(w)
        c = np.linalg.lstsq(x * s[:, None], y * s, rcond=None)[0]
    return c


FEATURES = {
    "D, I-D": lambda cd, f: [f["D"], f["I"] - f["D"]],
    "D, (I-D) E": lambda cd, f: [f["D"], (f["I"] - f["D"]) * cd["enc"]],
    "D, I-D, E, Drev, 1": lambda cd, f: [f["D"], f["I"] - f["D"], cd["enc"], f["Drev"],
                                          np.ones_like(f["D"])],
}


def upper_bounds(data):
    print("1. per-image upper bounds (each image's own L1 fit; suns " + ", ".join(ev.SUNS) + ")")
    for label, fn in FEATURES.items():
        e = [_err(*(lambda xy: (xy[0] @ _l1fit(*xy), xy[1]))(_design(cd, sd, fn(cd, sd["f"]))))
             for cd in data.values() for sd in cd["suns"].values()]
        print(f"  {label:<22} mean {np.mean(e):.3f} worst {max(e):.3f}  "
              + " ".join(f"{v:.2f}" for v in e))


# ----------------------------------------------------------------------------- two-lobe models


def _columns(data, enclosed):
    """Per (cloud, sun): block means of the beam and scattered colour (phase 1), truth, cos."""
    out = {}
    for name, cd in data.items():
        for sun, sd in cd["suns"].items():
            f = sd["f"]
            scat = (f["I"] - f["D"]) * (cd["enc"] if enclosed else 1.0)
            (x, y) = _design(cd, sd, [f["D"], scat])
            out[(name, sun)] = (x[:, 0], x[:, 1], y, sd["cos"])
    return out


def _errors(cols, a0, a1, g, g0=0.85):
    return {k: _err(a0 * henyey_greenstein(c, g0) * xd + a1 * henyey_greenstein(c, g) * xs, y)
            for k, (xd, xs, y, c) in cols.items()}


def nelder_mead(f, x0, step=0.3, iters=300, tol=1e-8):
    pts = [np.asarray(x0, float)] + [np.asarray(x0, float) + step * e for e in np.eye(len(x0))]
    vals = [f(p) for p in pts]
    for _ in range(iters):
        order = np.argsort(vals)
        pts, vals = [pts[i] for i in order], [vals[i] for i in order]
        if vals[-1] - vals[0] < tol:
            break
        c = np.mean(pts[:-1], 0)
        xr = 2 * c - pts[-1]
        fr = f(xr)
        if fr < vals[0]:
            xe = 3 * c - 2 * pts[-1]
            fe = f(xe)
            pts[-1], vals[-1] = (xe, fe) if fe < fr else (xr, fr)
        elif fr < vals[-2]:
            pts[-1], vals[-1] = xr, fr
        else:
            xc = 0.5 * (c + pts[-1])
            fc = f(xc)
            if fc < vals[-1]:
                pts[-1], vals[-1] = xc, fc
            else:
                pts = [pts[0]] + [0.5 * (pts[0] + p) for p in pts[1:]]
                vals = [vals[0]] + [f(p) for p in pts[1:]]
    i = int(np.argmin(vals))
    return pts[i], vals[i]


def fit_two_lobes(cols, free_direct, p_norm):
    """Constants on cumulus_a: diffuse g on a 0.05 grid; the gains (the beam's only with
    ``free_direct``) minimise the p-norm of the five suns' errors."""
    train = {k: v for k, v in cols.items() if k[0] == ev.TRAIN}

    def score(a0, a1, g):
        e = np.array(list(_errors(train, a0, a1, g).values()))
        return float(np.mean(e**p_norm) ** (1 / p_norm))

    best = None
    for g in np.round(np.arange(0.0, 0.91, 0.05), 2):
        if free_direct:
            runs = [nelder_mead(lambda q, g=g: score(np.exp(q[0]), np.exp(q[1]), g), [a, b])
                    for a in (0.0, 0.7) for b in (1.0, 2.0)]
            q, _ = min(runs, key=lambda r: r[1])
            q, v = nelder_mead(lambda q, g=g: score(np.exp(q[0]), np.exp(q[1]), g), q, step=0.05)
            a0, a1 = float(np.exp(q[0])), float(np.exp(q[1]))
        else:
            gains = np.geomspace(0.3, 50, 300)
            vals = [score(1.0, a, g) for a in gains]
            a0, a1, v = 1.0, float(gains[int(np.argmin(vals))]), min(vals)
        if best is None or v < best[0]:
            best = (v, float(g), a0, a1)
    return best[1:]


def table(errs, label):
    suns = list(ev.SUNS)
    train = [errs[(ev.TRAIN, s)] for s in suns]
    test = np.array([[errs[(c, s)] for s in suns] for c in ev.TEST])
    return (f"  {label:<44} train {' '.join(f'{v:.3f}' for v in train)} (worst {max(train):.3f})"
            f" | test mean {test.mean():.3f} worst {test.max():.3f} | test per sun "
            + " ".join(f"{v:.3f}" for v in test.mean(0)))


def models(data):
    print("2. two-lobe models, fitted on cumulus_a (train per sun: " + ", ".join(ev.SUNS)
          + "; test = cumulus_b and cumulus_c)")
    cols = {False: _columns(data, False), True: _columns(data, True)}
    fits = {}
    for label, enclosed, free in (("split, beam gain 1 (the shipped structure)", False, False),
                                  ("split + beam gain", False, True),
                                  ("enclosed split (beam gain, (I-D) E)", True, True)):
        for p_norm in (4, 32):
            g, a0, a1 = fit_two_lobes(cols[enclosed], free, p_norm)
            fits[(label, p_norm)] = (g, a0, a1)
            print(table(_errors(cols[enclosed], a0, a1, g),
                        f"{label}, L{p_norm}: g={g:.2f} a0={a0:.2f} a1={a1:.2f}"))
    print("3. presets")
    sp = cm.presets.PHYSICAL_PHASE
    print(table(_errors(cols[False], 1.0, sp.diffuse_gain, sp.diffuse_g), "shipped PHYSICAL_PHASE"))
    print(table(_errors(cols[True], ENCLOSED["direct_gain"], ENCLOSED["diffuse_gain"],
                        ENCLOSED["diffuse_g"], ENCLOSED["direct_g"]), "ENCLOSED (not shipped)"))
    return fits


def check_core(name="cumulus_b", sun="back"):
    """cloudmatrix.composite with the ENCLOSED colours against the matrix evaluation."""
    truth = ev.load_truth()[(name, sun)][0]
    mb, cam = ev.metaballs(name), ev.camera(name)
    res = cm.first_pass(mb, [cm.DirectionalLight(scene.sun_direction(sun))], scale=SCALE,
                        **cm.presets.PHYSICAL_FIRST_PASS)
    t0 = time.perf_counter()
    enc = enclosure(mb, pixel_size=cm.default_pixel_size(mb), scale=SCALE)
    t_enc = time.perf_counter() - t0
    # The study camera is orthographic: one cos theta for all metaballs, as benchmarks.evaluate.
    img = cm.composite(mb, res, cam, colours=enclosed_colours(mb, res, enc, ev.view_cos(sun)))
    img[..., :3] /= 4 * math.pi  # phase mean 1 -> per steradian, as benchmarks.evaluate
    e = scene.block_error(img, truth)["mae_rel"]
    print(f"  core check {name}/{sun}: cloudmatrix.composite error {e:.3f}; enclosure "
          f"(6 sweeps) {t_enc * 1e3:.0f} ms, first pass {res.timings['total']:.0f} ms")
    return e


if __name__ == "__main__":
    print("linear compositor: max rel diff to cloudmatrix.composite", f"{check_linear():.1e}")
    data = gather()
    upper_bounds(data)
    models(data)
    check_core()
