"""Uniform vs multi-level (adaptive) volume fill at the same metaball count: prints figures.

    .venv/bin/python benchmarks/adaptive_fill.py [--counts 2000 6000] [--frames 12] [--json F]

The source is a density grid of ``shapes.cumulus_field`` (what a VDB converts). Each fill is
turned into Gaussian metaballs as the add-on does (radius = block side, peak density keeping each
block's optical mass) and composited by the core compositor with an orthographic camera, one pixel
per voxel, against the exact field's alpha 1 - exp(-sum of extinction x voxel) along the view:

- coverage excess: pixels with alpha > 0.05 (source_vs_cycles' coverage) over the exact field's,
  minus 1 (the Gaussian edge blur makes it positive);
- edge error: mean |alpha - exact alpha| over the pixels where either is above 0.01;
- flicker (temporal): the cumulus grows and drifts over ``--frames`` frames, each frame filled on
  its own on the finest side found at frame 0, lit by a sun (first pass) and composited; the
  excess of the frame-to-frame change over the exact field's, mean |d alpha - d alpha_exact| /
  mean alpha, the lit image's excess over a 4x finer uniform fill's change, mean |dI - dI_fine| / mean I_fine
  (stability.py's flicker), and its frame-to-frame change relative to the fine fill's.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import cloudmatrix as cm  # noqa: E402
from cloudmatrix import fill, shapes, volume_optics  # noqa: E402

VOXEL = 0.25
STEP = 2.0 ** (1.0 / 9.0)


def source():
    field = shapes.cumulus_field(seed=3, width=24.0, height=9.0, density=2.0, growth=4.0,
                                 wind=(0.4, 0.0, 0.0))
    return field, field.bounds(4.0)


def grid(t, box):
    field, _ = source()
    return field.grid(VOXEL, t, lo=box[0] - 1.0, hi=box[1] + 1.0)


def uniform(values, k):
    """Today's fill: point-sampled lattice, k voxels apart, block means (fill.fill_volume)."""
    ijk, dens, k = fill.fill_volume(values, np.zeros(3), k, np.inf, 0.0, STEP)
    return ijk, dens, np.full(len(dens), k)


def adaptive(values, k):
    """The two-level blocks at their centres of mass (fill.adaptive_blocks: the mesh and
    metaball fills' rule, and the density fill's before issue 9's edge fix)."""
    c, v, s = fill.adaptive_blocks(np.where(values > 0, values, 0.0), np.zeros(3), k)
    return c, v, s


def volume(values, k):
    """The density fill as the add-on runs it (fill.fill_volume_adaptive: the trilinear field,
    blocks at their centres but the boundary's finest ones moved inward, fill.edge_shape)."""
    dpv = None if volume.constant_edge else fill.column_depth_per_value(1.0, VOXEL)
    c, v, s, _k = fill.fill_volume_adaptive(values, np.zeros(3), k, np.inf, 0.0, STEP,
                                            k_floor=k, depth_per_value=dpv)
    return c, v, s


volume.width = fill.EDGE_WIDTH  # its finest metaballs' size over their blocks'
#: the boundary moved in by EDGE_SHIFT, not by its optical depth (the grid's value is the
#: extinction per unit here: ``metaballs``), the rule before ``fill.edge_shift``
volume.constant_edge = False


def matched(kind, values, count):
    """The fill of ``kind`` whose count is closest to ``count`` (bisection on the finest side)."""
    lo, hi, best = 0.3, 40.0, None
    for _ in range(30):
        k = np.sqrt(lo * hi)
        res = kind(values, k)
        if best is None or abs(len(res[0]) - count) < abs(len(best[0]) - count):
            best = res
        if abs(len(res[0]) - count) <= 0.01 * count:
            break
        lo, hi = (k, hi) if len(res[0]) > count else (lo, k)
    return best


def metaballs(res, origin):
    ijk, value, side = res
    radii = side * VOXEL
    dens = volume_optics.block_peak_density(value, side * VOXEL, radii)
    return cm.Metaballs(origin + ijk * VOXEL, radii, density=dens)


def camera(values, origin):
    nx, _, nz = values.shape
    cx = origin[0] + (nx / 2 - 0.5) * VOXEL
    cz = origin[2] + (nz / 2 - 0.5) * VOXEL
    if nx >= nz:
        return cm.Camera((cx, -100.0, cz), (cx, 0.0, cz), width=nx, height=nz,
                         ortho_width=nx * VOXEL)
    raise ValueError("expected a wide cloud")


def exact_alpha(values):
    tau = values.sum(1) * VOXEL  # along y, the view axis
    return (1.0 - np.exp(-tau))[:, ::-1].T


def alpha(mb, cam):
    res = cm.FirstPassResult(np.zeros((len(mb), 3), np.float32), [], None, (1, 1), 1.0, "", 0.0)
    return cm.composite(mb, res, cam, colours=np.ones((len(mb), 3)))[..., 3]


def sharpness(a, ex):
    cov, cov_ex = (a > 0.05).sum(), (ex > 0.05).sum()
    edge = (a > 0.01) | (ex > 0.01)
    return dict(coverage_excess=float(cov / cov_ex - 1.0),
                edge_error=float(np.abs(a - ex)[edge].mean()))


def still(counts, report):
    _, box = source()
    values, origin = grid(2.0, box)
    cam = camera(values, origin)
    ex = exact_alpha(values)
    print(f"# silhouette at t = 2, grid {values.shape}, {int((values > 0).sum())} voxels > 0")
    print(f"{'fill':>9} {'count':>7} {'sides':>14} {'coverage excess':>16} {'edge error':>11}")
    for count in counts:
        for name, kind in (("uniform", uniform), ("adaptive", adaptive), ("volume", volume)):
            res = matched(kind, values, count)
            mb = metaballs(res, origin)
            fig = sharpness(alpha(mb, cam), ex)
            mass = float((res[1] * res[2] ** 3).sum() / values.sum())
            sides = np.unique(np.round(res[2], 2))
            print(f"{name:>9} {len(mb):>7} {str(sides.tolist())[:14]:>14} "
                  f"{fig['coverage_excess']:>+16.3f} {fig['edge_error']:>11.4f}  mass {mass:.4f}")
            report["still"].append(dict(fill=name, count=len(mb), mass_ratio=mass, **fig))


def frames_of(kind, count, frames, box, cam_values):
    """Per frame: (alpha, lit image, exact alpha) of the animated source filled by ``kind``; the
    finest side is found once at frame 0 for ``count`` and kept (a fixed lattice), as the add-on
    keeps a cloud's resolved spacing over an animation."""
    k = None
    out = []
    sun = cm.DirectionalLight((np.cos(np.radians(35)), 0.3, -np.sin(np.radians(35))))
    for f in range(frames):
        values, origin = grid(1.5 + 0.05 * f, box)
        if k is None:
            res = matched(kind, values, count)
            k = float(np.min(res[2])) / getattr(kind, "width", 1.0)  # the finest side
        res = kind(values, k)
        mb = metaballs(res, origin)
        cam = camera(*cam_values)
        lit = cm.first_pass(mb, [sun], ambient=cm.Ambient(0.3), scale=0.5)
        rgba = cm.composite(mb, lit, cam)
        out.append((alpha(mb, cam), rgba[..., 0] + (1 - rgba[..., 3]) * 0.4,
                    exact_alpha(values), len(mb)))
    return out


def temporal(count, frames, report):
    _, box = source()
    v0, o0 = grid(1.5, box)  # the lattice box is the same at every frame (lo, hi fixed)
    runs = {}
    for name, kind, n in (("fine uniform", uniform, 4 * count), ("uniform", uniform, count),
                          ("adaptive", adaptive, count), ("volume", volume, count)):
        runs[name] = frames_of(kind, n, frames, box, (v0, o0))
    fine_img = np.array([r[1] for r in runs["fine uniform"]])
    print(f"# flicker over {frames} frames (growing, drifting cumulus), about {count} metaballs")
    print(f"{'fill':>12} {'count':>11} {'alpha excess':>13} {'lit excess':>11} "
          f"{'x fine lit change':>18}")
    for name, rs in runs.items():
        a = np.array([r[0] for r in rs])
        img = np.array([r[1] for r in rs])
        ex = np.array([r[2] for r in rs])
        excess = float(np.abs(np.diff(a, axis=0) - np.diff(ex, axis=0)).mean() / ex.mean())
        d, dfine = np.diff(img, axis=0), np.diff(fine_img, axis=0)
        lit = float(np.abs(d - dfine).mean() / np.abs(fine_img).mean())
        ratio = float(np.abs(d).mean() / np.abs(dfine).mean())
        counts = [r[3] for r in rs]
        print(f"{name:>12} {min(counts):>5}-{max(counts):<5} {excess:>13.4f} {lit:>11.4f} "
              f"{ratio:>18.3f}")
        report["temporal"].append(dict(fill=name, count_min=min(counts), count_max=max(counts),
                                       alpha_excess=excess, lit_excess=lit,
                                       lit_change_vs_fine=ratio))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--counts", type=int, nargs="*", default=[2000, 6000])
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--flicker-count", type=int, default=3000)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--constant-edge", action="store_true",
                    help="the density fill's boundary moved in by fill.EDGE_SHIFT whatever its "
                    "optical depth (the rule before fill.edge_shift)")
    args = ap.parse_args(argv)
    volume.constant_edge = args.constant_edge
    report = {"still": [], "temporal": [], "levels": fill.ADAPTIVE_LEVELS,
              "band": list(fill.REFINE_BAND)}
    if args.counts:
        still(args.counts, report)
    if args.frames > 1:
        temporal(args.flicker_count, args.frames, report)
    if args.json:
        args.json.write_text(json.dumps(report, indent=1) + "\n")


if __name__ == "__main__":
    main()
