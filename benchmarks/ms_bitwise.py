"""The solve's arrays of this tree against another checkout's, byte for byte.

    .venv/bin/python -m benchmarks.ms_bitwise --base DIR [--kernel numpy] [--quick]

For a change meant to keep the multiple-scattering solve's bits: per cloud, each piece's
medium (sigma_t', albedo, step transmittances, read cells, grid), two suns' ``solve_light``
(beam, fluence, flux; each piece's sun source, moments and lobe), ``solve_sky`` and every array
field of ``point_attributes`` of the preset's first pass (two suns and ``Ambient(0.3)``, scale
0.5), in both trees (``bench_ms_cost.load_tree``). Clouds: cumulus_b, ``shapes.cumulus(3000)``,
a two-piece pair; without ``--quick`` also bench_first_pass's compact and cumulus 24 000 and
the look-dev samples as the add-on lights them (``bench_ms_cost.sample_cloud``: their pixel
size, suns, albedo and g). Prints each cloud's count and the arrays that differ; exits 1 if any.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

import numpy as np

import cloudmatrix as cm
from benchmarks.bench_ms_cost import load_tree, sample_cloud, study_cloud
from cloudmatrix import shapes


def clouds(quick: bool) -> dict:
    """name -> (metaballs, pixel size, sun directions, albedo, g)."""
    one = shapes.cumulus(1500, seed=4)
    pair = cm.Metaballs(np.concatenate([one.centers, one.centers * 0.6 + (14.0, 3.0, 1.0)]),
                        np.concatenate([one.radii, one.radii * 0.8]),
                        density=np.concatenate([one.density, one.density * 2.0]))
    out = {"cumulus_b": (study_cloud(), None, None, 0.99, 0.85),
           "cumulus 3000": (shapes.cumulus(3000, seed=2), None, None, 0.99, 0.85),
           "two pieces": (pair, None, None, 0.99, 0.85)}
    if not quick:
        from benchmarks.bench_first_pass import clouds as bench_clouds
        out["compact 24000"] = (bench_clouds(24_000)["compact"], None, None, 0.99, 0.85)
        out["cumulus 24000"] = (shapes.cumulus(24_000, seed=1), None, None, 0.99, 0.85)
        for name in ("cumulonimbus", "weak_light"):
            smp = sample_cloud(name)
            out[name] = (smp["mb"], smp["pixel_size"], smp["suns"], smp["albedo"], smp["g"])
    return out


def arrays(pkg, mb0, pixel_size, suns, albedo, g) -> dict:
    """Every array named above, of one tree (its own types, its caches cleared first)."""
    ms = sys.modules[pkg.__name__ + ".multiple_scattering"]
    mb = pkg.Metaballs(mb0.centers, mb0.radii, density=mb0.density, albedo=albedo)
    model = dataclasses.replace(ms.MultipleScattering(), g=g)
    suns = suns or [(0.35, 0.25, -1.0), (-0.7, 0.6, 0.1)]
    out = {}
    ms._MEDIA.clear()
    ms._SKIES.clear()
    for k, medium in enumerate(ms._medium(mb, model)):
        for f in ("sig_t", "albedo", "trans", "read"):
            out[f"medium {k} {f}"] = getattr(medium, f)
        out[f"medium {k} grid"] = np.r_[medium.grid.origin, medium.grid.h, medium.grid.shape]
    for j, s in enumerate(suns):
        sc = ms.solve_light(mb, pkg.DirectionalLight(s), model)
        for f in ("beam", "fluence", "flux"):
            out[f"sun {j} {f}"] = getattr(sc, f)
        for k, piece in enumerate(sc.pieces):
            for f in ("sun", "moments", "lobe"):
                out[f"sun {j} piece {k} {f}"] = getattr(piece, f)
    sky = ms.solve_sky(mb, model)
    for f in ("beam", "fluence", "flux"):
        out[f"sky {f}"] = getattr(sky, f)
    ms._MEDIA.clear()
    ms._SKIES.clear()
    preset = {**pkg.presets.PHYSICAL_FIRST_PASS, "multiple_scattering": model}
    res = pkg.first_pass(mb, [pkg.DirectionalLight(s) for s in suns], ambient=pkg.Ambient(0.3),
                         scale=0.5, pixel_size=pixel_size, **preset)
    pa = pkg.point_attributes(res, mb)
    for f in dataclasses.fields(pa):
        value = getattr(pa, f.name)
        if isinstance(value, np.ndarray):
            out[f"point attributes {f.name}"] = value
    return out


def same_bytes(a: np.ndarray, b: np.ndarray) -> bool:
    return (a.dtype == b.dtype and a.shape == b.shape
            and np.ascontiguousarray(a).tobytes() == np.ascontiguousarray(b).tobytes())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", required=True, help="the other checkout")
    ap.add_argument("--kernel", default="numba", choices=("numba", "numpy"))
    ap.add_argument("--quick", action="store_true", help="the three small clouds only")
    args = ap.parse_args(argv)
    base = load_tree(args.base)
    for pkg in (base, cm):
        pkg.kernels.select(args.kernel)
    total = differ = 0
    for name, cloud in clouds(args.quick).items():
        a, b = arrays(base, *cloud), arrays(cm, *cloud)
        if a.keys() != b.keys():
            raise SystemExit(f"{name}: the trees give other arrays: {sorted(set(a) ^ set(b))}")
        bad = [k for k in a if not same_bytes(a[k], b[k])]
        total, differ = total + len(a), differ + len(bad)
        print(f"{name}: {len(a)} arrays, {len(bad)} differ {bad}")
    print(f"{args.kernel}: {total} arrays, {differ} differ")
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
