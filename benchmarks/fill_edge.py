"""The density fill's edge on source_vs_cycles' own grids: silhouette against Cycles, lattice ripple.

    .venv/bin/python benchmarks/fill_edge.py [--width 0.9] [--shift 0.18] [--band 0.6 1.0]
                                             [--uniform W]

Bakes and converts the two sources of ``benchmarks/source_vs_cycles.py`` (Quick Smoke at
resolution 48, frame 30; the plume fog VDB) with the add-on, keeping what the density fill was
given (``fill.fill_volume_adaptive``'s arguments) and how the cloud maps its output (centres,
radii, optical depths: linear in the fill's, fitted). Then, without Blender, for the fill with
the edge settings of the command line (``fill.EDGE_WIDTH``, ``EDGE_SHIFT``, ``EDGE_BAND``;
``--uniform W``: every finest metaball W wide, the rule before ``fill.edge_shape``):

- core coverage: the cloud composited by the core (``cm.composite``) at the benchmark's camera,
  160 x 120, alpha > 0.05, against the Cycles coverage in ``docs/source_vs_cycles.json``
  (Quick Smoke density 5, density 1, plume fog). EEVEE draws it 0.3-0.8 points wider;
- ripple: the fill's column optical depth over the exact trilinear field's, along each grid
  axis, at pixels a sixth of the finest side where the field's depth is 0.3-10, binned on the
  finest lattice's phase (6 x 6): the RMS of the bin means over their mean (the lattice-locked
  error that draws rows of dots), and the thin edge's depth (alpha 0.05-0.1) over the field's.

No Cycles render (a minute of baking, seconds of core).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import tempfile
from pathlib import Path
from types import SimpleNamespace

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import source_vs_cycles as svc  # noqa: E402  (bpy, the private user folder)

# isort: split
import bpy  # noqa: E402
import numpy as np  # noqa: E402

import cloudmatrix as cm  # noqa: E402
from cloudmatrix import fill  # noqa: E402

SIZE = (160, 120)


def capture():
    """{source: dict(fill arguments, fitted map, camera)} of the smoke and the fog, as converted."""
    import mantaflow_workaround

    ext = svc.common.ensure_addon()
    mantaflow_workaround.apply()
    fill_mod = sys.modules[ext.__name__ + ".cloudmatrix.fill"]
    seen = []
    original = fill_mod.fill_volume_adaptive

    def spy(arr, origin, k, cap, thr, step, k_floor=1.0, levels=fill.ADAPTIVE_LEVELS, **kw):
        out = original(arr, origin, k, cap, thr, step, k_floor=k_floor, levels=levels, **kw)
        seen.append(dict(arr=np.array(arr, np.float64), origin=np.array(origin, np.float64), k=k,
                         cap=cap, thr=thr, step=step, k_floor=k_floor, out=out))
        return out

    fill_mod.fill_volume_adaptive = spy
    work = Path(tempfile.mkdtemp(prefix="cloudmatrix-fill-edge-"))
    cases = {}
    try:
        scene = svc.base_scene("smoke", target=(0.0, 0.0, 1.3), distance=7.0)
        svc.settings(scene, SIZE, "BLENDER_EEVEE", 16)
        source = svc.smoke_source(scene, work, 30, 48)
        cases["smoke"] = converted(scene, source, seen)
        scene = svc.base_scene("fog", target=(0.0, 0.0, 3.4), distance=16.0)
        svc.settings(scene, SIZE, "BLENDER_EEVEE", 16)
        cases["fog"] = converted(scene, svc.fog_source(scene, work), seen)
    finally:
        fill_mod.fill_volume_adaptive = original
        shutil.rmtree(work, ignore_errors=True)
    return cases


def cached_capture(path: Path | None):
    """:func:`capture`, read from ``path`` where it was saved before (written there if not)."""
    import pickle

    if path is not None and path.exists():
        return pickle.loads(path.read_bytes())
    cases = capture()  # with the shipped settings: the add-on's own copy of the fill
    if path is not None:
        path.write_bytes(pickle.dumps(cases))
    return cases


def converted(scene, source, seen):
    assert bpy.ops.cloudmatrix.convert(source=source.name) == {"FINISHED"}
    cloud = bpy.data.objects[f"{source.name} Cloud"]
    centres, radius, tau = svc.cloud_points(cloud)
    args = seen[-1]
    ijk, value, side, _k = args.pop("out")
    affine = np.linalg.lstsq(np.c_[ijk, np.ones(len(centres))], centres, rcond=None)[0]
    vox = float(np.linalg.norm(affine[:3], axis=1).mean())
    r0 = float(np.median(radius / side))  # radius per side (world)
    c = float(np.median(tau / (value * side)))  # column depth through the centre per value x side
    cam = scene.camera
    fov = math.degrees(2.0 * math.atan(0.5 * cam.data.sensor_width / cam.data.lens))
    return dict(args=args, affine=affine, vox=vox, r0=r0, c=c,
                extinction=c * math.pi * r0**2 / (2.0 * vox**3), cam=np.array(cam.matrix_world),
                fov=fov)


def fill_of(case, scale: float = 1.0):
    """The fill with the current edge settings: (centres in the grid's index space, value, side,
    k); the lattice anchored at the grid's own index origin, as the add-on fills it, with the
    optical depth the cloud's metaballs get (``scale`` x the captured material's)."""
    a = case["args"]
    ijk, value, side, k = fill.fill_volume_adaptive(a["arr"], a["origin"], a["k"], a["cap"],
                                                    a["thr"], a["step"], k_floor=a["k_floor"],
                                                    depth_per_value=case["c"] * scale)
    return ijk - a["origin"], value, side, k


def core_coverage(case, scale: float) -> tuple[float, int]:
    ijk, value, side, _k = fill_of(case, scale)
    centres = np.c_[ijk + case["args"]["origin"], np.ones(len(value))] @ case["affine"]
    r = case["r0"] * side
    tau = case["c"] * value * side * scale
    mb = cm.Metaballs(centres, r, density=tau / (0.5 * r * np.sqrt(2.0 * np.pi)))
    m = case["cam"]
    cam = cm.Camera(m[:3, 3], m[:3, 3] - m[:3, 2], up=m[:3, 1], fov_deg=case["fov"],
                    width=SIZE[0], height=SIZE[1])
    zeros = np.zeros((len(r), 3))
    img = cm.composite(mb, SimpleNamespace(intensity=zeros), cam, colours=zeros, gradients=zeros)
    return float((img[..., 3] > 0.05).mean()), len(r)


def axis_depths(case, axis: int, bins: int = 6):
    """(exact column depth, fill's column depth, pixel axes, k) along grid ``axis``."""
    a = np.where(case["args"]["arr"] > case["args"]["thr"], case["args"]["arr"], 0.0)
    ijk, value, side, k = fill_of(case)
    across = [i for i in range(3) if i != axis]
    g = [np.arange(-1.5, a.shape[i] + 0.5, k / bins) for i in across]
    cols = np.pad(a.sum(axis), 1)  # the trilinear field's column integral: the samples' sum
    ix, iz = (np.floor(gi + 1).astype(int) for gi in g)
    tx, tz = g[0] + 1 - ix, g[1] + 1 - iz
    exact = 0.0
    for dx in (0, 1):
        for dz in (0, 1):
            w = np.outer(tx if dx else 1 - tx, tz if dz else 1 - tz)
            exact = exact + w * cols[np.ix_(np.clip(ix + dx, 0, cols.shape[0] - 1),
                                            np.clip(iz + dz, 0, cols.shape[1] - 1))]
    sigma = case["r0"] * side / (2.0 * case["vox"])  # voxels
    depth = np.zeros_like(exact)
    for p, sg, mass in zip(ijk, sigma, value * side**3, strict=True):
        x, z = p[across[0]], p[across[1]]
        jx, jz = np.abs(g[0] - x) < 4 * sg, np.abs(g[1] - z) < 4 * sg
        depth[np.ix_(jx, jz)] += mass / (2 * np.pi * sg * sg) * np.outer(
            np.exp(-((g[0][jx] - x) ** 2) / (2 * sg * sg)),
            np.exp(-((g[1][jz] - z) ** 2) / (2 * sg * sg)))
    per = case["extinction"] * case["vox"]
    return exact * per, depth * per, g, across, k


def ripple(case, bins: int = 6) -> tuple[float, float]:
    """(lattice ripple, thin edge's depth ratio), means over the three axes."""
    origin = case["args"]["origin"]
    rip, thin = [], []
    for axis in range(3):
        exact, depth, g, across, k = axis_depths(case, axis, bins)
        sel = (exact > 0.3) & (exact < 10.0)
        phase = [np.floor(np.mod((g[i] + origin[across[i]] + 0.5) / k - 0.5, 1.0) * bins)
                 .astype(int) for i in range(2)]
        key = (phase[0][:, None] * bins + phase[1][None, :])[sel]
        ratio = (depth / np.maximum(exact, 1e-12))[sel]
        count = np.bincount(key, minlength=bins * bins)
        mean = np.bincount(key, ratio, minlength=bins * bins) / np.maximum(count, 1)
        mu = (count * mean).sum() / count.sum()
        rip.append(math.sqrt((count * (mean - mu) ** 2).sum() / count.sum()) / mu)
        alpha = 1.0 - np.exp(-exact)
        edge = (alpha > 0.05) & (alpha <= 0.1)
        thin.append(depth[edge].sum() / exact[edge].sum())
    return float(np.mean(rip)), float(np.mean(thin))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--width", type=float, default=fill.EDGE_WIDTH)
    ap.add_argument("--shift", type=float, default=fill.EDGE_SHIFT)
    ap.add_argument("--band", type=float, nargs=2, default=fill.EDGE_BAND)
    ap.add_argument("--uniform", type=float, default=None,
                    help="every finest metaball this wide, none moved (the rule before)")
    ap.add_argument("--cache", type=Path, default=None,
                    help="keep the captured fill inputs in this file (pickle) and reuse them: "
                    "no bake on the next run")
    args = ap.parse_args(argv)
    cases = cached_capture(args.cache)
    if args.uniform is not None:
        fill.EDGE_WIDTH, fill.EDGE_SHIFT, fill.EDGE_BAND = args.uniform, 0.0, (-1e9, 1.0 - 1e9)
    else:
        fill.EDGE_WIDTH, fill.EDGE_SHIFT, fill.EDGE_BAND = args.width, args.shift, tuple(args.band)
    cycles = json.loads((ROOT / "docs" / "source_vs_cycles.json").read_text())
    print(f"width {fill.EDGE_WIDTH}, shift {fill.EDGE_SHIFT}, band {fill.EDGE_BAND}")
    for name, src, scale in (("smoke", "smoke", 1.0), ("smoke_d1", "smoke", 0.2),
                             ("fog", "fog", 1.0)):
        cover, n = core_coverage(cases[src], scale)
        ref = cycles[name]["cycles"]["coverage"]
        print(f"{name:9s} {n:5d} metaballs  core coverage {cover:.4f} against Cycles' {ref:.4f}"
              f" ({100 * (cover / ref - 1):+.1f} %)")
    for src in ("smoke", "fog"):
        rip, thin = ripple(cases[src])
        print(f"{src:9s} lattice ripple {100 * rip:.1f} %, thin edge's depth x{thin:.2f}")
    sys.stdout.flush()
    svc.common.remove_own_user_folder()
    os._exit(0)  # a process that ran a fluid domain aborts at exit (see source_vs_cycles)


if __name__ == "__main__":
    main()
