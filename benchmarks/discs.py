"""Discs or shaded cloud: pass two's light across billboards against a volume reference.

    .venv/bin/python benchmarks/discs.py [--size 64x48] [--metaballs 3000] [--density 6]

A dense cumulus (``shapes.cumulus``, density x ``--density``, the weak-light sample's regime)
under a low sun. The light at every metaball centre is exact (``brute_force.direct``: Eq. 1
without the recording matrix), so only pass two differs between the images:

- reference: single scattering of the same Gaussian field, ray marched per pixel (sun
  transmittance by ``brute_force.optical_depth``, isotropic phase): the smooth cloud;
- flat: every billboard one colour (``composite(smooth_light=False)``), the discs;
- smooth: the light across billboards from the log-light gradient (the default).

Prints, per image, the block error against the reference (mean |difference| of 4x4 block means
over the reference's mean, as docs/evaluation.md) and the disc metric: the energy of the
luminance left after a 5 px box blur where the cloud is opaque, over the squared mean
(billboard-scale high frequencies). Writes ``docs/images/discs.png`` (reference | flat |
smooth) with ``--png``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import cloudmatrix as cm  # noqa: E402
from benchmarks import brute_force  # noqa: E402
from cloudmatrix import shapes  # noqa: E402

SUN = cm.DirectionalLight((-0.9, 0.2, -0.35))


def cloud(n, density):
    mb = shapes.cumulus(n, seed=1, radius=0.35)
    return cm.Metaballs(mb.centers, mb.radii, density=mb.density * density, albedo=0.9)


def camera(mb, size):
    ext = float(np.ptp(mb.centers[:, 0]))
    return cm.Camera((0.0, -1.3 * ext, 0.2 * ext), mb.centers.mean(0), width=size[0],
                     height=size[1])


def field_density(mb, points):
    d2 = ((points[:, None, :] - mb.centers[None]) ** 2).sum(-1)
    return (mb.density * np.exp(-d2 / (2 * mb.sigma**2))).sum(1)


def reference(mb, cam, steps=96, chunk=64):
    """Single-scattering volume render (premultiplied RGB, alpha) of the Gaussian field."""
    ys, xs = np.mgrid[0:cam.height, 0:cam.width] + 0.5
    half = 0.5 * max(cam.width, cam.height)
    focal = half / np.tan(np.radians(cam.fov_deg) / 2)
    dirs = (cam.forward[None] * focal + (xs.ravel() - 0.5 * cam.width)[:, None] * cam.right
            + (0.5 * cam.height - ys.ravel())[:, None] * cam.true_up)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    depth = (mb.centers - cam.position) @ cam.forward
    near, far = depth.min() - 3 * mb.radii.max(), depth.max() + 3 * mb.radii.max()
    ts = np.linspace(near, far, steps)
    dt = ts[1] - ts[0]
    to_sun = -np.asarray(SUN.direction) / np.linalg.norm(SUN.direction)
    radiance = np.zeros(len(dirs))
    tau_cam = np.zeros(len(dirs))
    for t in ts:
        pts = cam.position + dirs * t
        rho = np.zeros(len(pts))
        for a in range(0, len(pts), chunk):
            rho[a:a + chunk] = field_density(mb, pts[a:a + chunk])
        live = rho > 1e-4
        sun_t = np.zeros(len(pts))
        if live.any():
            tau = brute_force.optical_depth(mb, pts[live], np.broadcast_to(to_sun, pts[live].shape))
            sun_t[live] = np.exp(-tau)
        step_tau = rho * dt
        radiance += np.exp(-tau_cam) * -np.expm1(-step_tau) * sun_t
        tau_cam += step_tau
    rgb = radiance[:, None] * mb.albedo[0] * SUN.intensity * np.asarray(SUN.color)
    img = np.concatenate([rgb, (1 - np.exp(-tau_cam))[:, None]], 1)
    return img.reshape(cam.height, cam.width, 4)


def disc_metric(img, size=5):
    lum = img[..., :3].sum(-1)
    k = np.ones(size) / size
    blur = np.apply_along_axis(lambda v: np.convolve(v, k, "same"), 0, lum)
    blur = np.apply_along_axis(lambda v: np.convolve(v, k, "same"), 1, blur)
    mask = img[..., 3] > 0.9
    mask[:size], mask[-size:], mask[:, :size], mask[:, -size:] = False, False, False, False
    return float(((lum - blur)[mask] ** 2).mean() / lum[mask].mean() ** 2)


def block_error(img, ref, block=4):
    h, w = (ref.shape[0] // block) * block, (ref.shape[1] // block) * block

    def blocks(a):
        return a[:h, :w, :3].reshape(h // block, block, w // block, block, 3).mean((1, 3))

    return float(np.abs(blocks(img) - blocks(ref)).mean() / blocks(ref).mean())


def images(n, density, size):
    mb = cloud(n, density)
    cam = camera(mb, size)
    exact = brute_force.direct(mb, [SUN])
    res = cm.first_pass(mb, [SUN])  # its structure only: the colours below are exact
    colours = exact.direct * mb.albedo[:, None]
    light = exact.direct
    grads = cm.light_gradient.light_gradients(mb.centers, mb.radii, light)
    out = {"reference": reference(mb, cam)}
    out["flat"] = cm.composite(mb, res, cam, colours=colours, smooth_light=False)
    out["smooth"] = cm.composite(mb, res, cam, colours=colours, gradients=grads)
    return out


def display(img, white):
    rgb = img[..., :3] + (1 - img[..., 3:]) * 0.25 * white
    return (np.clip(rgb / white, 0, 1) ** (1 / 2.2) * 255).astype(np.uint8)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="64x48")
    ap.add_argument("--metaballs", type=int, default=3000)
    ap.add_argument("--density", type=float, default=6.0)
    ap.add_argument("--png", type=Path)
    args = ap.parse_args(argv)
    size = tuple(int(v) for v in args.size.split("x"))
    out = images(args.metaballs, args.density, size)
    ref = out["reference"]
    for name, img in out.items():
        print(f"{name:9s} disc metric {disc_metric(img):.4f}  block error "
              f"{block_error(img, ref):.3f}  mean {img[..., :3].mean():.4f}")
    if args.png:
        from PIL import Image

        white = np.percentile(ref[..., :3], 99.5)
        Image.fromarray(np.concatenate([display(out[k], white) for k in out], 1)).save(args.png)


if __name__ == "__main__":
    main()
