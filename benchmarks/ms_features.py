"""Per-metaball features and linear block maps for issue 14's multiple-scattering candidates.

    CLOUDMATRIX_REFS_CACHE=/work/wt/refs-cache nice -n 10 .venv/bin/python -m benchmarks.ms_features

For fixed geometry the CPU composite is linear in the per-metaball colours, so each cloud gets
one (8x8 blocks x metaballs) contribution matrix W at the 128-px study camera (the same for all
suns); a candidate's block means are then ``W @ colours`` and it is scored with the block error
of ``scene.block_error`` (mean |test - truth| over the truth's cloud blocks / the truth's mean).
This module gathers, per cloud and cached sun, what the candidates of ``benchmarks.ms_candidates``
are built from, and caches it in an .npz (``--cache``):

- ``I``, ``D``: Eq. 3's light of the split model's first pass (``presets.SPLIT_FIRST_PASS``
  without a sky, scale 0.5: the shipped first pass until issue 14's item 12, whose suns sweep the
  beam alone) and its unscattered beam;
- ``tau``: the exact optical depth toward the sun of the Gaussian field (closed form,
  ``clouds.halfline_optical_depth``; O(N^2), a study feature, not a shippable one);
- ``E``: enclosure, 1 - the mean unscattered transmittance from the six axis directions;
- ``phi``, ``Fe``: the flux-limited diffusion fluence and its flux toward the eye from the
  coarse-grid study (``cloudmatrix/diffusion.py`` at the git tag ``experiments-diffusion-2026-12``,
  loaded from git, FLD 32 cells, Eq. 3 source, the settings chosen there);
- ``Dv``: the unscattered transmittance toward the camera (a sweep with the light at the camera;
  view-dependent, a study feature).
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

import cloudmatrix as cm
from cloudmatrix.composite import billboard_tiles

from . import evaluate as ev
from .refs import clouds as refclouds
from .refs import scene

WIDTH = 128
BLOCK = 8
CLOUDS = ("cumulus_a", "thin", "cumulus_b", "cumulus_c")
TRAIN = ("cumulus_a", "thin")
TEST = ("cumulus_b", "cumulus_c")
AXES = ((1.0, 0.0, 0.0), (-1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, -1.0, 0.0),
        (0.0, 0.0, 1.0), (0.0, 0.0, -1.0))
DIFFUSION_TAG = "experiments-diffusion-2026-12"
DEFAULT_CACHE = "/tmp/cloudmatrix_ms_features.npz"


def contribution_matrix(mb: cm.Metaballs, cam: cm.Camera) -> np.ndarray:
    """(blocks, N): the 8x8 block mean of ``composite(colours=c)`` is ``W @ c`` (one channel);
    the billboards and order of cloudmatrix.composite, accumulated front to back."""
    hb, wb = cam.height // BLOCK, cam.width // BLOCK
    trans = np.ones((cam.height, cam.width))
    out = np.zeros((hb * wb, len(mb)))
    for i, (ys, xs), alpha in billboard_tiles(mb, cam, front_to_back=True):
        tile = trans[ys, xs]
        contrib = alpha * tile
        tile *= 1.0 - alpha
        rows = np.arange(ys.start, ys.stop) // BLOCK
        cols = np.arange(xs.start, xs.stop) // BLOCK
        ok_r, ok_c = rows < hb, cols < wb
        blk = np.zeros((hb, wb))
        np.add.at(blk, (rows[ok_r][:, None], cols[ok_c][None, :]), contrib[np.ix_(ok_r, ok_c)])
        out[:, i] = blk.ravel() / BLOCK**2
    return out


def diffusion_module():
    """The coarse-grid study's module, read from its git tag (it left the tree)."""
    src = subprocess.run(["git", "show", f"{DIFFUSION_TAG}:cloudmatrix/diffusion.py"],
                         check=True, capture_output=True, text=True).stdout
    path = os.path.join(tempfile.gettempdir(), "cloudmatrix_diffusion_tag", "diffusion.py")
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:  # numba's cache wants a real file
        f.write(src)
    spec = importlib.util.spec_from_file_location("cloudmatrix._diffusion_tag", path)
    mod = importlib.util.module_from_spec(spec)
    mod.__package__ = "cloudmatrix"
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def split_pass(mb, direction, pixel):
    kw = dict(cm.presets.SPLIT_FIRST_PASS)
    kw.pop("sky")
    return cm.first_pass(mb, [cm.DirectionalLight(direction)], pixel_size=pixel, scale=0.5, **kw)


def beam(mb, direction, pixel):
    res = cm.first_pass(mb, [cm.DirectionalLight(direction)], pixel_size=pixel, scale=0.5,
                        forward_fraction=0.0)
    return res.parts[0].scalar.astype(np.float64)


def gather(truth, log=print) -> dict:
    dif = diffusion_module()
    model = dif.DiffusionModel(resolution=32, source="eq3")
    out = {}
    for name in CLOUDS:
        mb = ev.metaballs(name)
        cloud = refclouds.make_cloud(name)
        cam = ev.camera(name, WIDTH)
        pixel = float(np.median(mb.radii)) / 10.0
        w = contribution_matrix(mb, cam)
        enc = 1.0 - np.mean([beam(mb, a, pixel) for a in AXES], 0)
        dv = beam(mb, -ev.TO_EYE, pixel)
        out[f"{name}/W"] = w
        out[f"{name}/E"] = enc
        out[f"{name}/Dv"] = dv
        out[f"{name}/albedo"] = mb.albedo
        suns = sorted(s for c, s in truth if c == name)
        for sun in suns:
            d = scene.sun_direction(sun)
            res = split_pass(mb, d, pixel)
            p = res.parts[0]
            sc = dif.solve(mb, res, model)
            rgba = truth[(name, sun)][0]
            k = f"{name}/{sun}/"
            out[k + "I"] = p.rgb[:, 0].astype(np.float64)
            out[k + "D"] = p.direct[:, 0].astype(np.float64)
            out[k + "tau"] = refclouds.halfline_optical_depth(cloud, cloud.centers, -d)
            out[k + "phi"] = sc.phi
            out[k + "Fe"] = sc.flux @ ev.TO_EYE
            out[k + "truth"] = scene.luminance_blocks(rgba).ravel()
            out[k + "mask"] = scene.cloud_blocks(rgba).ravel()
            out[k + "cos"] = np.array(float(d @ ev.TO_EYE))
            out[k + "noise"] = np.array(truth[(name, sun)][1]["noise"]["combined_rms_rel"])
        log(f"{name}: {len(mb)} metaballs, {w.shape[0]} blocks, suns {', '.join(suns)}")
    return out


def load(path=DEFAULT_CACHE) -> dict:
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def images(data: dict, clouds) -> list[tuple[str, str]]:
    return sorted({tuple(k.split("/")[:2]) for k in data if k.count("/") == 2
                   and k.split("/")[0] in clouds})


def time_first_pass(name="cumulus_b", sun="deg45", repeats=7) -> dict:
    """ms (fastest, median) of the plain first pass and of the split model's (numba kernel)."""
    mb = ev.metaballs(name)
    pixel = float(np.median(mb.radii)) / 10.0
    d = scene.sun_direction(sun)
    fns = {"plain": lambda: cm.first_pass(mb, [cm.DirectionalLight(d)], pixel_size=pixel,
                                          scale=0.5),
           "split first pass": lambda: split_pass(mb, d, pixel)}
    for f in fns.values():
        f()
    out = {}
    for key, f in fns.items():
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            f()
            ts.append(1e3 * (time.perf_counter() - t0))
        out[key] = (min(ts), float(np.median(ts)))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", default=DEFAULT_CACHE)
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    data = gather(ev.load_truth(WIDTH))
    np.savez(args.cache, **data)
    print(f"{len(data)} arrays in {args.cache}, {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
