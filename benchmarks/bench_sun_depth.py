"""The additive depth matrix toward the sun (cloudmatrix.sun_depth; docs/evaluation.md item 16,
"The kernel, built"): its accuracy against the exact depth and its cost in a cold first pass.

    .venv/bin/python -m benchmarks.bench_sun_depth [--accuracy | --score] [--repeats 7] [--json OUT]

Cost (default): bench_first_pass's two 24 000-metaball clouds, its cold frame (the shipped first
pass with the sky, scale 0.5, the cloud moved by a hair each run so nothing is cached), A/B in
one process: per repeat the first pass alone, then on another hair's cloud the first pass and
:func:`sun_depth` on its own sun layout (the own-layer pairs the first pass found; the hidden
depth's pass paid again), fastest and median; and the pieces: the depth matrix's loop at the
layout's element and at 2x it (``coarsen``), the hidden depth's pass, the sun's beam-only sweep
(``timings["sweep"]``).

``--accuracy``: every training and test cloud of item 15 at the nine suns, at evaluate's element
(median radius / 10 / 0.5): the depth's ratio to the exact (``ms_beam_oracle.sun_depths``) by
exact-depth band, all centres pooled (10th / 50th / 90th percentiles), and the gradient across
the sun against the exact's part across it (median slope and relative error); beside it the
oracle's prototype (``sun_depths_matrix``, no gradient along the sun) and 2x the element.

``--score`` (needs CLOUDMATRIX_REFS_CACHE / CLOUDMATRIX_REFS_TRUTH as ms_beam_oracle): item 16's
row 7 scored with the exact depth, the prototype's (row 11 without the gradient along the sun)
and this module's (``ms_beam_oracle.matrix_probe`` with those two forms).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

import cloudmatrix as cm
from cloudmatrix import kernels, own_layer
from cloudmatrix.optics import peak_optical_depth
from cloudmatrix.sun_depth import sun_depth

from .bench_first_pass import SUN, clouds, light
from .ms_beam_oracle import BANDS, TEST, TRAIN, sun_depths, sun_depths_matrix
from .refs import scene


def _stats(ms: list) -> dict:
    return dict(fastest_ms=min(ms), median_ms=float(np.median(ms)))


def cost(repeats=7, log=print) -> dict:
    """ms of the cold first pass alone and with the depth on top (A/B, interleaved), and the
    pieces, per cloud."""
    out = {}
    for name, mb in clouds(24_000).items():
        def moved(k, mb=mb):
            return cm.Metaballs(mb.centers + 1e-9 * k, mb.radii, density=mb.density,
                                albedo=mb.albedo)

        sun_depth(moved(0), SUN, light(moved(0)).parts[0].layout)  # compile, warm
        t = {k: [] for k in ("first pass", "first pass + depth", "depth", "depth matrix",
                             "depth matrix, 2x element", "hidden depth", "its sun sweep")}
        for k in range(repeats):
            cloud = moved(2 * k + 1)
            t0 = time.perf_counter()
            light(cloud)
            t["first pass"].append(1e3 * (time.perf_counter() - t0))
            cloud = moved(2 * k + 2)
            t0 = time.perf_counter()
            res = light(cloud)
            t1 = time.perf_counter()
            layout = res.parts[0].layout
            sun_depth(cloud, SUN, layout)
            t2 = time.perf_counter()
            t["first pass + depth"].append(1e3 * (t2 - t0))
            t["depth"].append(1e3 * (t2 - t1))
            t["its sun sweep"].append(res.timings["sweep"])
            tau0 = peak_optical_depth(cloud.density, cloud.radii)
            t0 = time.perf_counter()
            hidden = own_layer.hidden_depth(cloud.centers, cloud.radii, tau0, SUN.direction,
                                            layout.soft_depth)
            t["hidden depth"].append(1e3 * (time.perf_counter() - t0))
            for key, coarsen in (("depth matrix", 1.0), ("depth matrix, 2x element", 2.0)):
                t0 = time.perf_counter()
                sun_depth(cloud, SUN, layout, hidden=hidden, coarsen=coarsen)
                t[key].append(1e3 * (time.perf_counter() - t0))
        out[name] = {k: _stats(v) for k, v in t.items()}
        a, b = t["first pass"], t["first pass + depth"]
        out[name]["ratio"] = dict(fastest=min(b) / min(a), median=float(np.median(b) / np.median(a)))
        log(f"{name}: " + ", ".join(f"{k} {v['fastest_ms']:.1f} / {v['median_ms']:.1f} ms"
                                    for k, v in out[name].items() if k != "ratio")
            + f"; ratio {out[name]['ratio']['fastest']:.3f} / {out[name]['ratio']['median']:.3f}")
    return out


def _bands(exact, exact_g, tau, grad) -> list[dict]:
    rows = []
    for lo, hi in zip(BANDS[:-1], BANDS[1:], strict=True):
        sel = (exact >= lo) & (exact < hi)
        if sel.sum() < 5:
            continue
        n2 = np.maximum((exact_g[sel] ** 2).sum(1), 1e-30)
        q = np.percentile(tau[sel] / exact[sel], [10, 50, 90])
        rows.append(dict(band=[lo, None if np.isinf(hi) else hi], n=int(sel.sum()),
                         ratio=[float(x) for x in q],
                         slope=float(np.median((grad[sel] * exact_g[sel]).sum(1) / n2)),
                         grad_err=float(np.median(np.sqrt(((grad[sel] - exact_g[sel]) ** 2)
                                                          .sum(1) / n2)))))
    return rows


def accuracy(log=print) -> dict:
    """Band statistics of the depth against the exact, all centres of item 15's clouds at the
    nine suns pooled."""
    from .evaluate import metaballs

    forms = ("sun_depth", "sun_depth, 2x element", "oracle prototype")
    pooled = {f: [] for f in forms}
    for name in TRAIN + TEST:
        mb = metaballs(name)
        pixel = float(np.median(mb.radii)) / 10.0
        for sun in scene.ALL_SUNS:
            light_ = cm.DirectionalLight(scene.sun_direction(sun))
            w = -light_.direction
            tau, grad = sun_depths(mb.centers, mb.radii, mb.density, w)
            across = grad - (grad @ w)[:, None] * w
            for f in forms:
                if f == "oracle prototype":
                    got = sun_depths_matrix(mb.centers, mb.radii, mb.density, w, along=False)
                else:
                    d = sun_depth(mb, light_, pixel_size=pixel, scale=0.5,
                                  coarsen=2.0 if "2x" in f else 1.0)
                    got = d.tau, d.gradient
                pooled[f].append((tau, across, *got))
    out = {}
    for f, parts in pooled.items():
        out[f] = _bands(*(np.concatenate([p[k] for p in parts]) for k in range(4)))
        log(f)
        for b in out[f]:
            r = b["ratio"]
            log(f"  tau {b['band'][0]}-{b['band'][1]}: n {b['n']}  ratio {r[0]:.2f} / {r[1]:.2f} "
                f"/ {r[2]:.2f}  slope {b['slope']:.2f}  grad err {b['grad_err']:.2f}")
    return out


def score(log=print) -> dict:
    """``ms_beam_oracle.matrix_probe`` with two forms: the oracle's prototype and this module's
    depth (at evaluate's element, median radius / 10 / 0.5)."""
    from . import ms_beam_oracle as oracle

    prototype = oracle.sun_depths_matrix

    def depth(centers, radii, density, toward, profile, *args, **kw):
        if profile != "built":
            return prototype(centers, radii, density, toward, profile, *args, **kw)
        got = sun_depth(cm.Metaballs(centers, radii, density=density),
                        cm.DirectionalLight(-np.asarray(toward, float)),
                        pixel_size=float(np.median(radii)) / 10.0, scale=0.5)
        return got.tau, got.gradient

    forms = {"prototype (row 11, no gradient along the sun)": ("gauss", True, 3.0, False),
             "cloudmatrix.sun_depth": ("built", True, 3.0, False)}
    saved = oracle.MATRIX_FORMS, oracle.sun_depths_matrix
    oracle.MATRIX_FORMS, oracle.sun_depths_matrix = forms, depth
    try:
        return oracle.matrix_probe(log)
    finally:
        oracle.MATRIX_FORMS, oracle.sun_depths_matrix = saved


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--accuracy", action="store_true")
    p.add_argument("--score", action="store_true")
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--json")
    a = p.parse_args(argv)
    out = {"kernel": kernels.active()}
    if a.score:
        out["score"] = score()
    elif a.accuracy:
        out["accuracy"] = accuracy()
    else:
        out["cost"] = cost(a.repeats)
    with open("/proc/loadavg") as f:
        out["loadavg"] = f.read().split()[:3]
    print("load", " ".join(out["loadavg"]))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
