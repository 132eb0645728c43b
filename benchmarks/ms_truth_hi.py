"""How much of the shipped model's error on the test clouds is the truth's noise (issue 14).

    CLOUDMATRIX_REFS_CACHE=/work/refs-cache .venv/bin/python -m benchmarks.ms_truth_hi \\
        --hi /work/refs-cache-hi [--out docs/truth_hi.json]

For every test image (cumulus_b, cumulus_c; every sun) with a render in the ``--hi`` cache (the
same 128-px Mitsuba scene at more spp, docs/references.md "The cleaner truth"): each truth's
spp, block noise (``two_seed_noise``) and one half against the other (``block_error``, the
evaluation's "mitsuba, one half vs the other" row), the two truths against each other, and the
shipped path's error (``first_pass(**presets.PHYSICAL_FIRST_PASS)``, ``composite(...,
phase=presets.PHYSICAL_PHASE)``, the evaluation's scale 0.5 and pixel size) against each truth.
Prints per image and per sun direction (means over the two clouds).
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np

import cloudmatrix as cm

from .evaluate import TEST, camera, load_truth, metaballs
from .refs import scene


def shipped_image(name, sun, width=128, scale=0.5, phase=None, **kw):
    """The shipped path's image of one test image (radiance: image / 4 pi)."""
    mb = metaballs(name)
    fp = {**cm.presets.PHYSICAL_FIRST_PASS, **kw}
    fp.pop("sky", None)
    res = cm.first_pass(mb, [cm.DirectionalLight(scene.sun_direction(sun))],
                        pixel_size=float(np.median(mb.radii)) / 10.0, scale=scale, **fp)
    img = cm.composite(mb, res, camera(name, width), phase=phase or cm.presets.PHYSICAL_PHASE)
    img[..., :3] /= 4 * math.pi
    return img


def compare(hi_dir, clouds=TEST, log=print) -> dict:
    low, hi = load_truth(128, dirs=()), load_truth(128, dirs=(hi_dir,))
    rows = {}
    for key in sorted(k for k in hi if k[0] in clouds):
        lo_img, lo_meta = low[key]
        hi_img, hi_meta = hi[key]
        if hi_meta["spp"] <= lo_meta["spp"]:
            continue
        img = shipped_image(*key)
        r = dict(spp=(lo_meta["spp"], hi_meta["spp"]),
                 noise=(lo_meta["noise"]["combined_rms_rel"], hi_meta["noise"]["combined_rms_rel"]),
                 halves=(scene.block_error(*lo_meta["_halves"])["mae_rel"],
                         scene.block_error(*hi_meta["_halves"])["mae_rel"]),
                 low_vs_hi=scene.block_error(lo_img, hi_img)["mae_rel"],
                 model=(scene.block_error(img, lo_img)["mae_rel"],
                        scene.block_error(img, hi_img)["mae_rel"]),
                 bias=(scene.block_error(img, lo_img)["bias_rel"],
                       scene.block_error(img, hi_img)["bias_rel"]),
                 cpu_s=hi_meta["cpu_render_s"])
        rows["/".join(key)] = r
        log(f"{key[0]:>9} {key[1]:<12} spp {r['spp'][0]:>4} -> {r['spp'][1]:>4}  "
            f"noise {r['noise'][0]:.3f} -> {r['noise'][1]:.3f}  halves {r['halves'][0]:.3f} -> "
            f"{r['halves'][1]:.3f}  truth vs truth {r['low_vs_hi']:.3f}  model {r['model'][0]:.3f}"
            f" -> {r['model'][1]:.3f} (bias {r['bias'][0]:+.3f} -> {r['bias'][1]:+.3f})  "
            f"cpu {r['cpu_s']:.0f} s")
    by_sun = {}
    for k, r in rows.items():
        by_sun.setdefault(k.split("/")[1], []).append(r)
    summary = {s: {f: [float(np.mean([r[f][i] for r in v])) for i in (0, 1)]
                   for f in ("halves", "model")} for s, v in by_sun.items()}
    for s, v in summary.items():
        log(f"  {s:<12} halves {v['halves'][0]:.3f} -> {v['halves'][1]:.3f}   model "
            f"{v['model'][0]:.3f} -> {v['model'][1]:.3f}")
    if rows:
        m = [np.mean([r["model"][i] for r in rows.values()]) for i in (0, 1)]
        w = [max(r["model"][i] for r in rows.values()) for i in (0, 1)]
        log(f"  these {len(rows)} images: model mean {m[0]:.3f} -> {m[1]:.3f}, "
            f"worst {w[0]:.3f} -> {w[1]:.3f}")
    return dict(images=rows, by_sun=summary)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hi", required=True, help="the cache folder of the cleaner renders")
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    report = compare(args.hi)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
