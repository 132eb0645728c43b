"""Why the coarse fill's mean alpha cannot follow the fine fill's at the same coverage: prints figures.

    .venv/bin/python benchmarks/edge_frontier.py [--density 5.76] [--seeds 3 7 11] [--skip-rim]

The budget test's two scenes in the core (tests/core/test_detail_invariance.py's sphere mesh,
tests/core/test_budget.py's 8 000 particles in a cube), 1 000 -> 8 000 metaballs, the shipped
model. For each change of the coarse fill's geometry it prints the change of coverage (alpha >
0.05), of the mean alpha over the frame and of the mean brightness, and their gap (mean alpha
minus coverage): the fine fill is always rendered as shipped, the coarse one (and, for the
mesh, the fine one as well: the fit is one rule at every spacing) with the change.

- mesh: the fit's overlap (where the surface sits in the edge's ramp), its shrink floor, a shrink
  forced on every surface metaball, an explicit outward shift of the surface metaballs, the
  surface metaballs' sigma capped at half a pixel in place (the count kept);
- particles: the kept particles' radius (factor^p, their mass kept), the gather's width
  (``budget.SUBSET_GATHER``), each kept particle's mass from a partition of unity over the
  alive particles around it (instead of a common factor); the edge first (the hash rank scaled
  down where the particles' own density is under the median's: more of the edge kept);
- the rim (mesh, shipped): the radii in pixels where the azimuthal profile of alpha crosses
  0.05 / 0.5 / 0.95 at four times the test's resolution, 1 000 / 8 000 / 32 000 metaballs.

Figures in docs/algorithm.md, "The same look at any detail: the coarse edge's frontier".
"""

from __future__ import annotations

import argparse
import functools
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests" / "core")]
import test_budget as tb  # noqa: E402
import test_detail_invariance as tdi  # noqa: E402
from test_adaptive_fill import _sphere_fill  # noqa: E402

import cloudmatrix as cm  # noqa: E402
from cloudmatrix import budget, fill  # noqa: E402

#: the mesh's true silhouette radius in the test's frame (pixels): 111.0 px focal x tan(asin(1/6))
TRUE_RIM_PX = 18.77


def sphere(count, density, fit=fill.fit_to_surface, radius=2.0):
    """tests/core/test_detail_invariance.py's ``_fitted_sphere`` with the fit as an argument."""
    c, v, r = _sphere_fill(radius, count)
    sigma = r / 2
    tau = budget.cell_peak_density(density * v, r, 1.0) * sigma * np.sqrt(2 * np.pi)
    dist = np.linalg.norm(c, axis=1)
    depth, f = fit(radius - dist, sigma, tau)
    c = c / dist[:, None] * (radius - depth)[:, None]
    r, v = r * f, v / f**3
    return cm.Metaballs(c, r, density=budget.cell_peak_density(density * v, r, 1.0), albedo=0.99)


def render(mb, camera, sun, sky):
    res = cm.first_pass(mb, [sun], ambient=sky, scale=0.5,
                        pixel_size=budget.matrix_pixel_size(0.108, 0.5, mb.radii),
                        **cm.presets.PHYSICAL_FIRST_PASS)
    return cm.composite(mb, res, camera, phase=cm.presets.PHYSICAL_PHASE)


def look(img):
    """(coverage, mean alpha, mean luminance) of a premultiplied RGBA image."""
    a = img[..., 3]
    lum = img[..., :3] @ np.array([0.2126, 0.7152, 0.0722])
    return np.array([(a > 0.05).mean(), a.mean(), lum.mean()])


def mesh_look(mb):
    return look(render(mb, tdi._BUDGET_CAMERA, tdi._BUDGET_SUN, tdi._BUDGET_SKY))


# ----------------------------------------------------------------------------- mesh fits


def forced_shrink(floor):
    """Every metaball whose reach passes the surface shrunk to ``floor`` (mass kept), its reach
    then ending on the surface (a sharper edge: sigma floor x h / 2)."""
    def fit(depth, sigma, tau):
        reach = fill.visible_reach(floor * sigma, tau / floor**2)
        touch = fill.visible_reach(sigma, tau) > depth
        return np.where(touch, reach, depth), np.where(touch, floor, 1.0)
    return fit


def shifted(kappa):
    """The shipped fit, then each metaball it touched moved ``kappa`` x its cell side outward."""
    def fit(depth, sigma, tau):
        new, f = fill.fit_to_surface(depth, sigma, tau)
        touch = fill.visible_reach(sigma, tau) > depth
        return np.where(touch, np.maximum(new - kappa * 2 * sigma, 1e-3), new), f
    return fit


def pixel_sigma(sigma_px, overlap=0.5):
    """The surface metaballs (reach past the surface) at most ``sigma_px`` (the shipped shrink
    where that is smaller), in place of their own: no metaball added, the count kept; each moved
    in until its reach (``overlap``) ends on the surface."""
    def fit(depth, sigma, tau):
        touch = fill.visible_reach(sigma, tau) > depth
        f0 = np.minimum(fill.SURFACE_SHRINK, sigma_px / sigma)
        small = touch & (f0 < fill.SURFACE_SHRINK)
        new, f = fill.fit_to_surface(depth, sigma, tau)
        reach = fill.visible_reach(f0 * sigma, tau / f0**2, overlap)
        return np.where(small, np.maximum(depth, reach), new), np.where(small, f0, f)
    return fit


MESH_FITS = {
    "shipped (overlap 2, shrink 0.7)": fill.fit_to_surface,
    "overlap 1": functools.partial(fill.fit_to_surface, overlap=1.0),
    "overlap 0.5": functools.partial(fill.fit_to_surface, overlap=0.5),
    "shrink floor 0.4": functools.partial(fill.fit_to_surface, shrink=0.4),
    "shrink forced to 0.5": forced_shrink(0.5),
    "outward shift 0.05 h": shifted(0.05),
    "surface sigma half a pixel (0.054)": pixel_sigma(0.054),
    "the same, overlap 0.1": pixel_sigma(0.054, 0.1),
}


def rim_radii(mb, scale=4):
    """Mean (over 180 sectors) radius in pixels of the test's frame where alpha last exceeds
    0.05, 0.5 and 0.95, rendered at ``scale`` times the test's resolution."""
    cam = tdi._BUDGET_CAMERA
    fine = cm.Camera(tuple(cam.position), (0, 0, 0), fov_deg=39.6, width=80 * scale,
                     height=60 * scale)
    a = render(mb, fine, tdi._BUDGET_SUN, tdi._BUDGET_SKY)[..., 3]
    ys, xs = (np.mgrid[0:60 * scale, 0:80 * scale] + 0.5) / scale
    rr, th = np.hypot(xs - 40, ys - 30), np.arctan2(ys - 30, xs - 40)
    edges = np.linspace(-np.pi, np.pi, 181)
    out = np.zeros((180, 3))
    for s, (t0, t1) in enumerate(zip(edges[:-1], edges[1:], strict=True)):
        m = (th >= t0) & (th < t1) & (rr > 14) & (rr < 22)
        for j, level in enumerate((0.05, 0.5, 0.95)):
            above = rr[m][a[m] > level]
            out[s, j] = above.max() if len(above) else np.nan
    return np.nanmean(out, 0)


# ----------------------------------------------------------------------------- particles


def kept_shares(points, radii, keep, width):
    """Each kept particle's volume over its own: the alive particles' volume shared among the
    kept ones by a partition of unity (tent kernels on a lattice ``width`` apart)."""
    w = np.asarray(radii, np.float64) ** 3
    lo = np.floor(points.min(0) / width)
    dims = (np.floor(points.max(0) / width) - lo).astype(np.int64) + 2
    size = int(np.prod(dims))
    flat, tent = budget._tent_corners(points / width - lo, dims)
    k_flat, k_tent = flat[keep], tent[keep]
    kept_sum = np.bincount(k_flat.ravel(), k_tent.ravel(), size)
    reach = (tent * kept_sum[flat]).sum(1)
    share = np.where(reach > 1e-12, w / np.maximum(reach, 1e-300), 0.0)
    field = np.bincount(flat.ravel(), (tent * share[:, None]).ravel(), size)
    mass = (k_tent * field[k_flat]).sum(1)
    return mass * w.sum() / max(mass.sum(), 1e-300) / w[keep]


def edge_first(points, radii, ids, cap, beta):
    """The kept subset with the edge first: each particle's fixed rank scaled by 1 - beta e,
    e = 1 - (its volume density, a tent splat of width 2 x the grown radius) / the median's,
    clipped to [0, 1] (0 inside, about 1/2 on a face), the ``cap`` lowest kept."""
    width = 2.0 * float(np.median(radii)) * (len(ids) / cap) ** (1.0 / 3.0)
    w = np.asarray(radii, np.float64) ** 3
    lo = np.floor(points.min(0) / width) - 1
    dims = (np.floor(points.max(0) / width) - lo).astype(np.int64) + 3
    flat, tent = budget._tent_corners(points / width - lo, dims)
    field = np.bincount(flat.ravel(), (tent * w[:, None]).ravel(), int(np.prod(dims)))
    rho = (tent * field[flat]).sum(1)
    e = np.clip(1.0 - rho / np.median(rho), 0.0, 1.0)
    rank = budget._rank(ids) * (1.0 - beta * e)
    keep = np.sort(np.argpartition(rank, cap - 1)[:cap])
    return keep, float((w.sum() / w[keep].sum()) ** (1.0 / 3.0))


def particle_look(cap, seed, power=1.0, gather=None, shares=False, size=0.08, edge=0.0):
    """tests/core/test_budget.py's ``_particle_render`` (8 000 jittered particles of ``size``,
    Density 3.34 over each ball) at ``cap`` metaballs, the kept particles' radius factor^power
    (their ball's mass kept), the gather's width ``gather`` x the shipped rule's, or (``shares``)
    each kept particle's volume from :func:`kept_shares`."""
    rng = np.random.default_rng(seed)
    n = 20
    cells = np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), -1).reshape(-1, 3)
    centers = (cells + rng.uniform(0, 1, cells.shape)) * (3.0 / n) - 1.5
    r0 = np.full(len(centers), size)
    keep, factor = budget.particle_subset(np.arange(len(centers)), r0, cap)
    if edge > 0 and factor > 1:
        keep, factor = edge_first(centers, r0, np.arange(len(centers)), cap, edge)
    mass_radius = np.full(len(keep), size * factor)
    if shares and factor > 1:
        mass_radius = size * np.cbrt(kept_shares(centers, r0, keep, 2 * size * factor))
    radii = mass_radius * (factor ** (power - 1.0))
    peak = budget.cell_peak_density(3.34, mass_radius, 1.0, budget.CELL_BALL)
    peak = peak * (mass_radius / radii) ** 3  # the ball's mass in a Gaussian of ``radii``
    shipped = budget.SUBSET_GATHER
    budget.SUBSET_GATHER = shipped * (gather or 1.0)
    try:
        drawn = budget.subset_centres(centers, r0, keep, factor)
    finally:
        budget.SUBSET_GATHER = shipped
    mb = cm.Metaballs(drawn, radii, density=peak, albedo=0.99)
    return look(render(mb, cm.Camera(**tb._CAMERA), tb._SUN, tb._SKY))


PARTICLE_CHANGES = {
    "plain rank, one factor (before)": {},
    "kept radius factor^0.8": {"power": 0.8},
    "kept radius factor^1.2": {"power": 1.2},
    "gather x0.87 (1.0)": {"gather": 1.0 / 1.15},
    "gather x1.39 (1.6)": {"gather": 1.6 / 1.15},
    "mass by partition of unity": {"shares": True},
    "edge first (beta 0.5)": {"edge": 0.5},
    "edge first (beta 1)": {"edge": 1.0},
    "edge first (beta 1), partition (shipped)": {"edge": 1.0, "shares": True},
}


def row(name, coarse, fine):
    ch = 100 * (fine / coarse - 1)
    print(f"  {name:34s} coverage {ch[0]:+5.1f}  mean alpha {ch[1]:+5.1f}  brightness "
          f"{ch[2]:+5.1f}  gap {ch[1] - ch[0]:+5.1f} %")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--density", type=float, default=tdi.SPHERE_DENSITY)
    ap.add_argument("--seeds", type=int, nargs="+", default=[3, 7, 11])
    ap.add_argument("--skip-rim", action="store_true")
    args = ap.parse_args(argv)
    print(f"mesh (sphere of radius 2, Density {args.density:g}), 1 000 -> 8 000:")
    for name, fit in MESH_FITS.items():
        row(name, mesh_look(sphere(1000, args.density, fit)),
            mesh_look(sphere(8000, args.density, fit)))
    print(f"particles (8 000, seeds {args.seeds}), 1 000 -> 8 000, mean over the seeds:")
    fine = {s: particle_look(8000, s) for s in args.seeds}
    for name, kw in PARTICLE_CHANGES.items():
        coarse = np.mean([particle_look(1000, s, **kw) / fine[s] for s in args.seeds], 0)
        row(name, coarse, np.ones(3))
    if not args.skip_rim:
        print(f"rim of the shipped mesh fill (pixels; the sphere's own {TRUE_RIM_PX}):")
        for count in (1000, 8000, 32000):
            r05, r50, r95 = rim_radii(sphere(count, args.density))
            print(f"  {count:6d}: alpha 0.05 at {r05:.2f}, 0.5 at {r50:.2f}, 0.95 at {r95:.2f} "
                  f"(ramp {r05 - r95:.2f}, 0.05 -> 0.5 {r05 - r50:.2f})")
    print(f"(pixel: {2 * math.tan(math.radians(39.6) / 2) * 12 / 80:.4f} units at the cloud)")


if __name__ == "__main__":
    main()
