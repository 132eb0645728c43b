"""How well the first pass's sky rule estimates an isotropic sky's transmittance (no pass/fail).

    .venv/bin/python benchmarks/sky_directions.py [--samples 600] [--directions 192]

The truth per metaball: the mean over ``--directions`` directions of the whole sphere (Fibonacci
spiral) of exp(-optical depth) from its centre to infinity through the Gaussian sum (exact line
integrals, as in benchmarks/brute_force.py, compiled by numba), on ``--samples`` metaballs drawn
at random. The optical depth is the sweep's own: Eq. 3 keeps the share ``albedo x r`` of the
extinguished light in the beam (r = the forward fraction, 0.51 for the shipped g = 0.85 in 15
degrees), so the truth uses the density times ``1 - albedo x r``; the unscattered truth (the
whole density) is printed too. Each rule's sky (``first_pass(...).ambient`` under Ambient(1), the shipped model) is
compared with it: the median and the 10th / 90th percentiles of rule / truth over the samples
with truth > 0.05, and the mean absolute error relative to the truth's mean. The clouds: the
demo's (``sample_scenes.animation``, frames 1 and 10, its low suns, filled as the add-on fills
it, about 8 000 metaballs), and a wide flat box under a sun 10 degrees up, where the layers under the top are
deep along the sun's axis; the "layers" rows are the box's middle (2 x 2 units) by height.

The "one axis, exact" row is the old rule's directions with exact transmittances, which
separates the error of the directions from the sweep's.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numba
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import cloudmatrix as cm  # noqa: E402
from benchmarks import lattice  # noqa: E402
from cloudmatrix import presets  # noqa: E402
from cloudmatrix.optics import hg_forward_fraction  # noqa: E402


@numba.njit(parallel=True, cache=True)
def _optical_depths(centers, sigma, density, origins, directions):
    """(P, K) optical depth from each origin along each unit direction to infinity."""
    p, k, n = len(origins), len(directions), len(centers)
    out = np.zeros((p, k))
    for i in numba.prange(p):
        for j in range(k):
            w = directions[j]
            acc = 0.0
            for m in range(n):
                rx = centers[m, 0] - origins[i, 0]
                ry = centers[m, 1] - origins[i, 1]
                rz = centers[m, 2] - origins[i, 2]
                t0 = rx * w[0] + ry * w[1] + rz * w[2]
                b2 = max(rx * rx + ry * ry + rz * rz - t0 * t0, 0.0)
                s = sigma[m]
                if b2 > 36.0 * s * s:  # beyond 6 sigma: exp(-18) of the peak
                    continue
                acc += (density[m] * s * math.sqrt(math.pi / 2) * math.exp(-b2 / (2 * s * s))
                        * (1.0 + math.erf(t0 / (s * math.sqrt(2.0)))))
            out[i, j] = acc
    return out


def sphere(k: int) -> np.ndarray:
    """k roughly uniform unit directions over the whole sphere (Fibonacci spiral)."""
    i = np.arange(k) + 0.5
    z = 1.0 - 2.0 * i / k
    phi = i * np.pi * (3.0 - np.sqrt(5.0))
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def kept_density(mb: cm.Metaballs) -> np.ndarray:
    """The density the sweep's beam sees: less the forward-scattered share it keeps."""
    return mb.density * (1.0 - mb.albedo * hg_forward_fraction(0.85, 15.0))


def true_sky(mb: cm.Metaballs, pick, directions, density=None) -> np.ndarray:
    density = kept_density(mb) if density is None else density
    tau = _optical_depths(mb.centers, mb.sigma, density, mb.centers[pick], directions)
    return np.exp(-tau).mean(axis=1)


def one_axis_exact(mb, pick, sun) -> np.ndarray:
    d = np.asarray(sun.direction, float)
    d = d / np.linalg.norm(d)
    return true_sky(mb, pick, np.stack([d, -d]))


def demo_cloud(frame: int) -> tuple[cm.Metaballs, cm.DirectionalLight]:
    from cloudmatrix import budget, fill, volume_optics

    values, origin = lattice.demo_grid(frame)
    k = budget.adaptive_block(0.0, int((values > 0.02).sum()), lattice.BUDGET)
    ijk, value, side, k = fill.fill_volume_adaptive(values, np.zeros(3), k,
                                                    budget.CAP_TOLERANCE * lattice.BUDGET, 0.02,
                                                    budget.CAP_STEP, k_floor=1.0)
    radii = lattice.VOXEL * side
    mb = cm.Metaballs(origin + ijk * lattice.VOXEL, radii,
                      density=volume_optics.block_peak_density(value, lattice.VOXEL * side, radii),
                      albedo=0.99)
    return mb, lattice.sun(frame)


def flat_box(elevation_deg=10.0) -> tuple[cm.Metaballs, cm.DirectionalLight]:
    """A wide flat lattice slab (12 x 12 x 2, spacing 0.25, extinction 2 per unit) and a low sun."""
    from cloudmatrix.volume_optics import block_peak_density

    ax = np.arange(-6.0, 6.0 + 1e-9, 0.25)
    z = np.arange(0.0, 2.0 + 1e-9, 0.25)
    pts = np.stack(np.meshgrid(ax, ax, z, indexing="ij"), -1).reshape(-1, 3)
    r = np.full(len(pts), 0.5)
    mb = cm.Metaballs(pts, r, density=block_peak_density(2.0, 0.25, r), albedo=0.99)
    el = math.radians(elevation_deg)
    return mb, cm.DirectionalLight((-math.cos(el), -0.3 * math.cos(el), -math.sin(el)), 2.0)


def sky_of(mb, sun, **kw) -> np.ndarray:
    res = cm.first_pass(mb, [sun], ambient=cm.Ambient(1.0), scale=0.5,
                        **{**presets.PHYSICAL_FIRST_PASS, **kw})
    return res.ambient[:, 0].astype(float)


def figures(est, truth) -> str:
    ok = truth > 0.05
    q = est[ok] / truth[ok]
    mae = np.abs(est - truth).mean() / truth.mean()
    return (f"median {np.median(q):5.2f}  p10 {np.percentile(q, 10):5.2f}  "
            f"p90 {np.percentile(q, 90):5.2f}  MAE {mae:5.2f}  below half {np.mean(q < 0.5):5.1%}")


def _layers(mb, sun, rules, dirs):
    """The box's middle, layer by layer: truth and each rule, means."""
    middle = np.flatnonzero((np.abs(mb.centers[:, 0]) < 1) & (np.abs(mb.centers[:, 1]) < 1))
    truth = true_sky(mb, middle, dirs)
    skies = {label: sky_of(mb, sun, **kw)[middle] for label, kw in rules.items()}
    z = mb.centers[middle, 2]
    print("  layers (z: truth, " + ", ".join(skies) + ")")
    for level in np.unique(z)[::-1]:
        at = z == level
        print(f"    z {level:4.2f}: {truth[at].mean():.3f}  "
              + "  ".join(f"{s[at].mean():.3f}" for s in skies.values()))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=600)
    ap.add_argument("--directions", type=int, default=192)
    ap.add_argument("--rules", nargs="*", default=None,
                    help="sky_axes settings to compare (first_pass's sky_axes), default all")
    args = ap.parse_args(argv)
    dirs = sphere(args.directions)
    rng = np.random.default_rng(0)
    rules = RULES if args.rules is None else {k: RULES[k] for k in args.rules}
    cases = [(f"demo frame {f}", *demo_cloud(f)) for f in (1, 10)] + [("flat box", *flat_box())]
    for name, mb, sun in cases:
        pick = np.sort(rng.choice(len(mb), min(args.samples, len(mb)), replace=False))
        truth = true_sky(mb, pick, dirs)
        bare = true_sky(mb, pick, dirs, mb.density)
        print(f"\n{name}: {len(mb)} metaballs, truth mean {truth.mean():.3f} over {len(pick)} "
              f"(unscattered {bare.mean():.3f})")
        print(f"  {'one axis, exact':24s} {figures(one_axis_exact(mb, pick, sun), truth)}")
        for label, kw in rules.items():
            print(f"  {label:24s} {figures(sky_of(mb, sun, **kw)[pick], truth)}")
        if name == "flat box":
            _layers(mb, sun, rules, dirs)


RULES: dict[str, dict] = {
    "sun's axis (old)": {"sky_axes": "sun"},
    "fixed axes": {"sky_axes": "fixed"},
}

if __name__ == "__main__":
    main()
