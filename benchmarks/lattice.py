"""The coarse lattice in the demo: how much of the image's fine detail is locked to it.

    .venv/bin/python benchmarks/lattice.py [--frame 5] [--band 0.25 0.5] [--png F]

The demo's cloud (``sample_scenes.animation.field``, voxel 0.18, about 8 000 metaballs) is
filled by the two-level volume fill, lit by the first pass (the physical model, the demo's sun
and ambient) and composited by the core at the demo's camera (480 x 270), no Blender. Figures:

- lattice-locked energy: the luminance high-passed by a 25 px box blur, at the opaque pixels,
  binned by the phase (6 x 6 bins) of the point each pixel sees (the visible-weighted depth
  along its ray) on the coarse lattice (x and z, the axes across the view); the bin means'
  energy over the squared mean luminance. A pattern on the coarse lattice survives the binning,
  texture that is not on it averages out;
- the same folded on an unrelated period (1.37 x the coarse spacing): the floor, what texture
  and the finite bins leave;
- the same two on the finest lattice (period: the finest side): the rows of dots that narrow
  boundary metaballs draw (``fill.EDGE_WIDTH``, docs/sources.md *The fill's edge*);
- variants: each billboard painted flat (``smooth_light=False``), and its colour smoothed over
  its neighbours (what is left is geometry: the Gaussians' sum and the compositing order).

``--band`` sets ``fill.REFINE_BAND`` for the run (the old band was 0.25 0.5).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import cloudmatrix as cm  # noqa: E402
from cloudmatrix import budget, fill, presets, volume_optics  # noqa: E402
from cloudmatrix.composite import shade  # noqa: E402
from sample_scenes import animation  # noqa: E402

VOXEL = 0.18  # the demo's
BUDGET = 8000
SKY = np.array([0.35, 0.45, 0.6])


def demo_grid(frame: int):
    """The demo's VDB grid at ``frame`` (one box for every frame, as the sample writes it)."""
    field = animation.field()
    boxes = [field.bounds(float(t)) for t in range(10)]
    lo, hi = np.min([b[0] for b in boxes], 0), np.max([b[1] for b in boxes], 0)
    return field.grid(VOXEL, float(frame - 1), lo, hi)


def sun(frame: int):
    """The demo's sun at ``frame`` (sample_scenes.animation: an arc over the top)."""
    t = (frame - 1) / 9
    az, el = math.radians(-80 + 160 * t), math.radians(18 + 35 * math.sin(math.pi * t))
    to_sun = np.array([math.sin(az) * math.cos(el), -math.cos(az) * math.cos(el), math.sin(el)])
    return cm.DirectionalLight(-to_sun, intensity=31.4 / (4 * math.pi), color=(1.0, 0.95, 0.88))


def render(frame: int):
    """(premultiplied RGBA, metaballs, first-pass result, camera, grid origin, finest side)."""
    values, origin = demo_grid(frame)
    k = budget.adaptive_block(0.0, int((values > 0.02).sum()), BUDGET)
    ijk, value, side, k = fill.fill_volume_adaptive(values, np.zeros(3), k,
                                                    budget.CAP_TOLERANCE * BUDGET, 0.02,
                                                    budget.CAP_STEP, k_floor=1.0)
    radii = VOXEL * side
    mb = cm.Metaballs(origin + ijk * VOXEL, radii,
                      density=volume_optics.block_peak_density(value, VOXEL * side, radii),
                      albedo=0.99)
    res = cm.first_pass(mb, [sun(frame)], ambient=cm.Ambient(0.35, color=(0.45, 0.55, 0.75)),
                        scale=0.5, **presets.PHYSICAL_FIRST_PASS)
    cam = cm.Camera((1.2, -29.5, 4.4), (3.5, 0.0, 4.0), fov_deg=2 * math.degrees(math.atan(18 / 34)),
                    width=480, height=270)
    return cm.composite(mb, res, cam, phase=presets.PHYSICAL_PHASE), mb, res, cam, origin, k


def luminance(img):
    return (img[..., :3] + (1 - img[..., 3:4]) * SKY) @ np.array([0.2126, 0.7152, 0.0722])


def box_blur(a, r: int):
    c = np.cumsum(np.cumsum(np.pad(a, ((r + 1, r), (r + 1, r)), mode="edge"), 0), 1)
    n = 2 * r + 1
    return (c[n:, n:] - c[:-n, n:] - c[n:, :-n] + c[:-n, :-n]) / n**2


def seen_points(img, mb, res, cam):
    """(H, W, 3) the point each pixel sees: its ray at the visible-weighted depth."""
    depth = (mb.centers - cam.position) @ cam.forward
    w = cm.composite(mb, res, cam, colours=np.repeat(depth[:, None], 3, 1), smooth_light=False)
    d = w[..., 0] / np.maximum(img[..., 3], 1e-6)
    ys, xs = np.mgrid[0:cam.height, 0:cam.width] + 0.5
    focal = 0.5 * max(cam.width, cam.height) / math.tan(math.radians(cam.fov_deg) / 2)
    rx, ry = (xs - 0.5 * cam.width) / focal, (0.5 * cam.height - ys) / focal
    ray = cam.forward + rx[..., None] * cam.right + ry[..., None] * cam.true_up
    return cam.position + d[..., None] * ray


def locked_energy(img, points, origin, period_vox: float, bins: int = 6, blur: int = 12):
    """Energy of the high-passed luminance that is locked to a lattice of ``period_vox`` voxels
    (block edges at whole multiples less half a voxel, as fill.adaptive_blocks places them)."""
    lum = luminance(img)
    high = lum - box_blur(lum, blur)
    ok = img[..., 3] > 0.999
    ok[:blur], ok[-blur:], ok[:, :blur], ok[:, -blur:] = False, False, False, False
    phase = np.mod(((points - origin) / VOXEL + 0.5) / period_vox, 1.0)
    b = np.floor(phase[..., [0, 2]] * bins).astype(int)[ok]
    key = b[:, 0] * bins + b[:, 1]
    count = np.bincount(key, minlength=bins * bins)
    mean = np.bincount(key, high[ok], minlength=bins * bins) / np.maximum(count, 1)
    return float((count * mean**2).sum() / count.sum() / lum[ok].mean() ** 2)


def neighbour_mean(points, values, h: float):
    """Mean of ``values`` over the points in the 27 cells of side ``h`` around each point."""
    cell = np.floor(points / h).astype(np.int64)
    cell -= cell.min(0) - 1
    acc, cnt = np.zeros(tuple(cell.max(0) + 2)), np.zeros(tuple(cell.max(0) + 2))
    np.add.at(acc, tuple(cell.T), values)
    np.add.at(cnt, tuple(cell.T), 1.0)
    for axis in range(3):
        acc = np.roll(acc, 1, axis) + acc + np.roll(acc, -1, axis)
        cnt = np.roll(cnt, 1, axis) + cnt + np.roll(cnt, -1, axis)
    return acc[tuple(cell.T)] / cnt[tuple(cell.T)]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frame", type=int, default=5)
    ap.add_argument("--band", type=float, nargs=2, default=None)
    ap.add_argument("--png", type=Path, help="write the shaded image here")
    args = ap.parse_args(argv)
    if args.band is not None:
        fill.REFINE_BAND = tuple(args.band)
        fill.adaptive_blocks.__defaults__ = (fill.ADAPTIVE_LEVELS, fill.REFINE_BAND,
                                             *fill.adaptive_blocks.__defaults__[2:])
    img, mb, res, cam, origin, k = render(args.frame)
    points = seen_points(img, mb, res, cam)
    colours = shade(mb, res, cam.position, phase=presets.PHYSICAL_PHASE)
    sides = mb.radii / VOXEL
    smooth = np.stack([neighbour_mean(mb.centers, colours[:, c], 2 * VOXEL * sides.min())
                       for c in range(3)], 1)
    print(f"frame {args.frame}, band {fill.REFINE_BAND}: {len(mb)} metaballs, sides "
          f"{np.unique(np.round(sides, 2)).tolist()}")
    print(f"{'image':>22} {'coarse-locked':>14} {'floor':>9} {'ratio':>6} {'fine-locked':>12} "
          f"{'floor':>9} {'ratio':>6}")
    for name, im in (("shaded", img),
                     ("flat billboards", cm.composite(mb, res, cam, colours=colours,
                                                      smooth_light=False)),
                     ("smoothed colours", cm.composite(mb, res, cam, colours=smooth,
                                                       smooth_light=False))):
        locked = locked_energy(im, points, origin, 2 * k)
        floor = locked_energy(im, points, origin, 2 * k * 1.37)
        fine = locked_energy(im, points, origin, k)
        fine_floor = locked_energy(im, points, origin, k * 1.37)
        print(f"{name:>22} {locked:>14.2e} {floor:>9.2e} {locked / floor:>6.1f} {fine:>12.2e} "
              f"{fine_floor:>9.2e} {fine / fine_floor:>6.1f}")
    if args.png:
        from PIL import Image

        rgb = img[..., :3] + (1 - img[..., 3:4]) * SKY
        Image.fromarray((np.clip(rgb / (1 + rgb), 0, 1) ** (1 / 2.2) * 255).astype(np.uint8)
                        ).save(args.png)


if __name__ == "__main__":
    main()
