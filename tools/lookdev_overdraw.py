"""How many fragments a look-dev frame's billboards are, and how many of them show (after
``tools.lookdev NAME``): the run's clouds as drawn, composited front to back through the core's
billboard tiles at the run's size.

    .venv/bin/python -m tools.lookdev_overdraw NAME [NAME...] [--out out/lookdev]
        [--cutoffs 0.001 0.01 0.03 0.1]

Per sample: the billboards, their fragments (pixels inside each disc where the optical depth is
above the cutoff; EEVEE draws the octagon around it, 1.055x that) over the frame's pixels, and
the share of fragments and of billboards that lie behind a transmittance under 1/255 (the light
they add is below one 8-bit step of their own brightness: culling them could not be seen),
then the fragments at larger cutoffs (the disc's radius sigma sqrt(2 ln(tau / cutoff)), at most
the octagon's).
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from pathlib import Path

import numpy as np

from sample_scenes import _common as common
from tools import lookdev as ld
from tools import lookdev_terms as terms

#: a fragment behind less transmittance than this adds under one 8-bit step of its own light
HIDDEN = 1.0 / 255.0


def hidden_billboards(mb, camera):
    """(fragments per billboard, hidden fragments per billboard) of the metaballs ``mb``
    composited front to back: a fragment is a pixel where the billboard's optical depth is above
    TAU_CUTOFF, hidden where the transmittance in front of it is under :data:`HIDDEN`."""
    comp = importlib.import_module("cloudmatrix.composite")  # (cloudmatrix.composite: the function)
    least = -np.expm1(-comp.TAU_CUTOFF)  # the opacity at the cutoff's optical depth
    trans = np.ones((camera.height, camera.width))
    frags = np.zeros(len(mb), np.int64)
    hidden = np.zeros(len(mb), np.int64)
    for i, (rows, cols), alpha in comp.billboard_tiles(mb, camera, front_to_back=True):
        inside = alpha > least
        t = trans[rows, cols]
        frags[i] = int(inside.sum())
        hidden[i] = int((inside & (t < HIDDEN)).sum())
        trans[rows, cols] = t * (1.0 - alpha)
    return frags, hidden, float((trans < 0.5).mean())


def fragments(mb, camera) -> dict:
    """Fragments and hidden shares of one frame's billboards."""
    frags, hidden, covered = hidden_billboards(mb, camera)
    drawn = frags > 0
    return {"billboards": int(drawn.sum()), "fragments": int(frags.sum()),
            "hidden_fragments": int(hidden.sum()),
            "hidden_billboards": int((drawn & (hidden == frags)).sum()),
            "fragments_in_hidden_billboards": int(frags[drawn & (hidden == frags)].sum()),
            "coverage": covered}


def cutoff_fragments(mb, camera, cutoffs) -> dict:
    """Fragments (disc areas in pixels) at each cutoff of the billboards' optical depth."""
    from cloudmatrix.optics import peak_optical_depth

    comp = importlib.import_module("cloudmatrix.composite")
    _, _, depth, scale = camera.project(mb.centers)
    dist = np.linalg.norm(mb.centers - camera.position, axis=1)
    tau0 = peak_optical_depth(mb.density, mb.radii) * comp.near_fade(dist, mb.radii)
    sigma = mb.sigma * scale
    out = {}
    for c in cutoffs:
        reach = np.sqrt(2.0 * np.log(np.maximum(tau0, c) / c))
        reach = np.minimum(reach, comp.EDGE)  # the octagon's inradius, about its area
        out[f"{c:g}"] = float(np.sum(np.pi * (sigma * reach) ** 2 * ((tau0 > c) & (depth > 0))))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("names", nargs="+")
    ap.add_argument("--out", type=Path, default=Path("out/lookdev"))
    ap.add_argument("--cutoffs", nargs="+", type=float, default=[1e-3, 1e-2, 3e-2, 1e-1])
    args = ap.parse_args(argv)
    common.ensure_addon()
    ext = sys.modules[common.EXT_MODULE]
    rows = {}
    for name in args.names:
        folder = (args.out / name).resolve()
        run = json.loads((folder / "lookdev.json").read_text())
        scene, _ = terms.open_run(folder, name, run["frame"])
        clouds = ld.clouds(scene)
        ld.warm_first_pass(ext, scene, [c.name for c in clouds])
        camera = terms.core_camera(scene)
        mb = ld.merged_metaballs([ld.cloud_metaballs(c) for c in clouds])
        row = fragments(mb, camera)
        row["cutoffs"] = cutoff_fragments(mb, camera, args.cutoffs)
        row["pixels"] = camera.width * camera.height
        rows[name] = row
        f, px = row["fragments"], row["pixels"]
        cut = "  ".join(f"{k}: {v / px:.2f}" for k, v in row["cutoffs"].items())
        print(f"{name}: {row['billboards']} billboards, {f} fragments = {f / px:.2f} x the frame "
              f"({row['coverage']:.3f} covered); behind transmittance < 1/255: "
              f"{row['hidden_fragments'] / f:.1%} of the fragments, "
              f"{row['hidden_billboards'] / row['billboards']:.1%} of the billboards whole "
              f"({row['fragments_in_hidden_billboards'] / f:.1%} of the fragments); "
              f"fragments per frame pixel by cutoff {cut}", flush=True)
    (args.out / "overdraw.json").write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
