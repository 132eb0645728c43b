"""Why the budget test's sphere mesh renders apart at 1 000 and 8 000 metaballs: prints figures.

    .venv/bin/python benchmarks/mesh_budget.py [--counts 1000 8000 32000] [--densities 5.76 17.28]

The scene is the core reproduction of tests/blender/test_sources.py's mesh case
(tests/core/test_detail_invariance.py: ``_fitted_sphere``, ``_mesh_look``; the sphere filled and
fitted as the mesh reader does, the shipped model, the test's camera, sun and sky). Four tables:

- brightness (the test's mean luminance) at each count: the shipped billboard ramp (its log-light
  gradient fitted to the light pass two shows: beam + its forward peak + the solved scattered
  light + sky, ``point_attributes``' terms), flat billboards (each its centre's colour; with their
  mean alpha over the frame and their light where alpha > 0.99), and the ramp shipped before
  (fitted to the first pass's ``intensity``);
- the shipped model's brightness split by term (the others zeroed), first count to second;
- the solved scattered light alone (its fluence, no phase) rendered two ways: an exact march of
  each fill's own Gaussian field with the fluence trilinear from its own solve (no billboards),
  and billboards painted with the fluence at their centres (flat, and with the shipped ramp);
- where the mass is: the mass-weighted mean of |x|^2 over the Gaussians (|c|^2 + 3 sigma^2),
  against the uniform ball's 3/5 R^2 = 2.4.

``--exact-medium``: the solve sees the sphere itself (its grid cells' occupancy x Density), the
same medium at every count, so what is left is pass two's.

``--pixel-skin SIGMA``: each coarse surface metaball (where the shipped fit's 0.7 x sigma is over
SIGMA) gives part of its mass (the shell twice its depth holds, at most SKIN_SHARE) to a skin
metaball of that sigma at the depth where its own visible reach ends at the surface; the rest is
fitted as shipped. A surface as sharp at 1 000 metaballs as at 8 000 (the count grows).

``--camera-skin``: the fill the mesh reader makes for a cloud seen by the test's camera (a skin of
``budget.skin_side``, 0.25 here, at every count that affords it, the rest inside;
``fill.skin_fill``), in place of the budget's fill.

``--skins W H``: instead of the tables, the look 1 000 -> 8 000 (coverage, mean alpha, brightness,
optical mass) of the three fills the mesh reader has made, the test's camera at W x H pixels (its
pixel 0.108 x 80 / W at the sphere): the budget's own, the camera's skin alone (where a budget
holds it; before ``budget.surface_skin``) and ``budget.surface_skin``'s (shipped).

``--metaball W H``: the same for a metaball object (test_detail_invariance's five balls): its
fill before (the budget's lattice, unfitted), fitted only, and ``fill.fill_metaball_surface``
(shipped), with each fill's time (fastest / median of 5).

Needs numba (the march). Figures in docs/algorithm.md, "The same look at any detail: what is left".
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests" / "core")]
import numba  # noqa: E402
from test_adaptive_fill import _sphere_fill  # noqa: E402
from test_detail_invariance import (  # noqa: E402
    _BUDGET_CAMERA,
    _BUDGET_SKY,
    _BUDGET_SUN,
    _fitted_sphere,
    _metaball_cloud,
)

import cloudmatrix as cm  # noqa: E402
from cloudmatrix import light_gradient  # noqa: E402
from cloudmatrix import multiple_scattering as ms  # noqa: E402

#: the exact march's voxels (world units) over [-EXTENT, EXTENT]^3, and its step
VOXEL, EXTENT = 0.025, 2.5
STEP = 0.2 * VOXEL


def lit(mb):
    return cm.first_pass(mb, [_BUDGET_SUN], ambient=_BUDGET_SKY, scale=0.5,
                         pixel_size=cm.budget.matrix_pixel_size(0.108, 0.5, mb.radii),
                         **cm.presets.PHYSICAL_FIRST_PASS)


def brightness(mb, res, gradients=None, colours=None, flat=False):
    img = cm.composite(mb, res, _BUDGET_CAMERA, phase=cm.presets.PHYSICAL_PHASE,
                       gradients=gradients, colours=colours, smooth_light=not flat)
    return float(img[..., :3].mean(-1).mean())


def opacity_and_inner_light(mb, res):
    """(mean alpha over the frame, mean luminance where alpha > 0.99) of the flat billboards."""
    img = cm.composite(mb, res, _BUDGET_CAMERA, phase=cm.presets.PHYSICAL_PHASE,
                       smooth_light=False)
    alpha, lum = img[..., 3], img[..., :3].mean(-1)
    return float(alpha.mean()), float(lum[alpha > 0.99].mean())


def first_pass_light_gradients(mb, res):
    """The log-light gradient of the first pass's light (the ramp shipped before)."""
    return light_gradient.light_gradients(mb.centers, mb.radii, res.intensity)


def by_term(mb, res):
    """The shipped model's brightness with one term kept, the others zeroed."""
    pa = cm.point_attributes(res, mb)
    zero = np.zeros_like(pa.light)
    out = {}
    for term in ("direct", "beam_extra", "scattered", "ambient"):
        kept = dataclasses.replace(pa, **{t: zero for t in ("direct", "beam_extra", "scattered",
                                                             "ambient") if t != term})
        out[term] = _composite_terms(mb, res, kept)
    return out


def _composite_terms(mb, res, pa):
    comp = sys.modules["cloudmatrix.composite"]  # the package's composite is the function
    to_eye = _BUDGET_CAMERA.position - mb.centers
    to_eye /= np.linalg.norm(to_eye, axis=1, keepdims=True)
    flux = pa.scattered_flux.astype(np.float64)
    values = {**comp._part_values(cm.presets.PHYSICAL_PHASE, 0.0),
              "cos": np.einsum("ij,ij->i", pa.light_dir.astype(np.float64), to_eye),
              "light": pa.light, "direct": pa.direct, "beam_extra": pa.beam_extra,
              "scattered": pa.scattered, "flux_e": np.einsum("ij,ij->i", flux, to_eye),
              "flux_mu": np.linalg.norm(flux, axis=1)}
    colours = cm.shading.finish(cm.shading.phase_lit(values), pa.ambient, mb.albedo)
    return brightness(mb, res, colours=colours)


@numba.njit
def _splat(c, sig, peak, out, lo, h):
    n = out.shape[0]
    for i in range(c.shape[0]):
        reach = 3.5 * sig[i]
        x0, x1 = max(int((c[i, 0] - reach - lo) / h), 0), min(int((c[i, 0] + reach - lo) / h) + 1, n)
        y0, y1 = max(int((c[i, 1] - reach - lo) / h), 0), min(int((c[i, 1] + reach - lo) / h) + 1, n)
        z0, z1 = max(int((c[i, 2] - reach - lo) / h), 0), min(int((c[i, 2] + reach - lo) / h) + 1, n)
        inv = 1.0 / (2.0 * sig[i] * sig[i])
        for x in range(x0, x1):
            dx = lo + (x + 0.5) * h - c[i, 0]
            for y in range(y0, y1):
                dy = lo + (y + 0.5) * h - c[i, 1]
                for z in range(z0, z1):
                    dz = lo + (z + 0.5) * h - c[i, 2]
                    out[x, y, z] += peak[i] * math.exp(-(dx * dx + dy * dy + dz * dz) * inv)


@numba.njit
def _march(sig, emit, lo, h, origin, dirs, t0, t1, dt, out):
    n = sig.shape[0]
    for p in range(dirs.shape[0]):
        trans, total, t = 1.0, 0.0, t0
        while t < t1:
            x = int((origin[0] + t * dirs[p, 0] - lo) / h)
            y = int((origin[1] + t * dirs[p, 1] - lo) / h)
            z = int((origin[2] + t * dirs[p, 2] - lo) / h)
            if 0 <= x < n and 0 <= y < n and 0 <= z < n and sig[x, y, z] > 0:
                step = math.exp(-sig[x, y, z] * dt)
                total += emit[x, y, z] * trans * (1.0 - step)
                trans *= step
            t += dt
        out[p] = total


def _rays(cam):
    ys, xs = np.mgrid[0:cam.height, 0:cam.width] + 0.5
    focal = 0.5 * max(cam.width, cam.height) / np.tan(np.radians(cam.fov_deg) / 2)
    d = (cam.forward * focal + (xs - 0.5 * cam.width)[..., None] * cam.right
         - (ys - 0.5 * cam.height)[..., None] * cam.true_up).reshape(-1, 3)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def exact_fluence_image(mb, solved) -> float:
    """Mean over the frame of the fluence marched through the fill's own Gaussian field."""
    n = int(round(2 * EXTENT / VOXEL))
    sig = np.zeros((n, n, n))
    _splat(mb.centers, mb.sigma, np.asarray(mb.density, np.float64), sig, -EXTENT, VOXEL)
    ax = -EXTENT + (np.arange(n) + 0.5) * VOXEL
    vox = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
    emit = ms.gather([solved.moments[0]], solved.grid, vox)[:, 0].reshape(n, n, n)
    out = np.zeros(_BUDGET_CAMERA.width * _BUDGET_CAMERA.height)
    dist = float(np.linalg.norm(_BUDGET_CAMERA.position))
    _march(sig, emit, -EXTENT, VOXEL, _BUDGET_CAMERA.position, _rays(_BUDGET_CAMERA),
           dist - EXTENT * 1.2, dist + EXTENT * 1.2, STEP, out)
    return float(out.mean())


def fluence_billboards(mb, res, solved, ramp: bool) -> float:
    phi = ms.gather([solved.moments[0]], solved.grid, mb.centers)[:, 0]
    img = cm.composite(mb, res, _BUDGET_CAMERA, colours=np.repeat(phi[:, None], 3, 1),
                       smooth_light=ramp)
    return float(img[..., :3].mean())


def mass_moment(mb) -> float:
    m = ms.gaussian_mass(mb)
    return float(np.sum(m * (np.einsum("ij,ij->i", mb.centers, mb.centers) + 3 * mb.sigma**2))
                 / m.sum())


def solve_the_exact_ball(density, radius=2.0, albedo=0.99, sub=6):
    """Make the multiple-scattering solve see the sphere itself (each grid cell's occupancy,
    ``sub``^3 samples, times ``density``) instead of the splatted metaballs: the same medium at
    every count."""

    def medium(metaballs, index, model):
        part = metaballs if len(index) == len(metaballs) else metaballs.subset(index)
        grid = ms.make_grid(part, model)
        axes = [grid.origin[a] + (np.arange(grid.shape[a] * sub) + 0.5) * grid.h / sub
                for a in range(3)]
        x, y, z = np.meshgrid(*axes, indexing="ij")
        inside = (x * x + y * y + z * z < radius * radius).astype(np.float64)
        nx, ny, nz = grid.shape
        occ = inside.reshape(nx, sub, ny, sub, nz, sub).mean((1, 3, 5))
        f = model.forward_share
        sig_t = density * occ * (1.0 - f * albedo)
        alb = (1.0 - f) * density * albedo * occ / np.maximum(sig_t, 1e-12)
        return ms._Medium(index, grid, sig_t, alb, ms._step_transmittance(sig_t, grid.h),
                          ms._read_cells(grid, part.centers))

    ms._make_medium = medium
    ms._MEDIA = type(ms._MEDIA)(kept=4)  # forget the media splatted before


#: most of a surface metaball's mass its pixel skin takes (``--pixel-skin``)
SKIN_SHARE = 0.3


def pixel_skin_sphere(count, density, skin_sigma, radius=2.0):
    """``_fitted_sphere`` with a pixel skin (``--pixel-skin``): a surface metaball whose fitted
    sigma (0.7 x its own) is over ``skin_sigma`` splits into a skin metaball of ``skin_sigma``
    carrying the share q of its mass the shell of twice the skin's depth holds (q = 2 depth /
    the metaball's unshrunk visible reach, at most SKIN_SHARE) and the rest, fitted as shipped."""
    from cloudmatrix import fill

    c, v, r = _sphere_fill(radius, count)
    sigma = r / 2
    tau = cm.budget.cell_peak_density(density * v, r, 1.0) * sigma * np.sqrt(2 * np.pi)
    dist = np.linalg.norm(c, axis=1)
    depth0, out = radius - dist, c / dist[:, None]
    band = fill.visible_reach(sigma, tau)
    q = np.full(len(c), SKIN_SHARE)
    for _ in range(6):  # the skin's depth depends on its share: a few fixed-point steps
        skin_depth = fill.visible_reach(skin_sigma, q * tau * sigma**2 / skin_sigma**2)
        q = np.clip(2 * skin_depth / np.maximum(band, 1e-12), 0.0, SKIN_SHARE)
    split = (depth0 < band) & (fill.SURFACE_SHRINK * sigma > skin_sigma)
    q = np.where(split, q, 0.0)
    depth, f = fill.fit_to_surface(depth0, sigma, tau * (1 - q))
    centers = np.vstack([out * (radius - depth)[:, None],
                         out[split] * (radius - skin_depth[split])[:, None]])
    radii = np.r_[r * f, np.full(split.sum(), 2 * skin_sigma)]
    share = np.r_[v * (1 - q) / f**3, v[split] * q[split] * (r[split] / (2 * skin_sigma)) ** 3]
    return cm.Metaballs(centers, radii, albedo=0.99,
                        density=cm.budget.cell_peak_density(density * share, radii, 1.0))


def skin_rules(width: int, height: int, densities) -> None:
    """``--skins``: the three fills' look 1 000 -> 8 000 at W x H (docs/algorithm.md, *a skin
    no budget sets*)."""
    pixel = 0.108 * 80 / width
    cam = cm.Camera((0, -12, 0), (0, 0, 0), fov_deg=39.6, width=width, height=height)
    shipped = cm.budget.surface_skin
    rules = {"budget's fill": dict(skin=False), "camera's skin alone": dict(skin=True),
             "surface_skin (shipped)": dict(skin=True)}
    print(f"{width} x {height}, pixel {pixel:.4f}: camera's skin {cm.budget.skin_side(pixel):.4f}")
    for density in densities:
        for name, kw in rules.items():
            cm.budget.surface_skin = (shipped if name != "camera's skin alone" else
                                      lambda _c, _v, _floor=0.0: (cm.budget.skin_side(pixel), 0))
            looks = []
            try:
                for count in (1000, 8000):
                    mb = _fitted_sphere(count, density, pixel=pixel, **kw)
                    looks.append((len(mb.radii), _look(mb, cam, pixel)))
            finally:
                cm.budget.surface_skin = shipped
            (n1, a), (n8, b) = looks
            ch = " / ".join(f"{100 * (y / x - 1):+.1f}" for x, y in zip(a, b, strict=True))
            print(f"  Density {density:g} {name:24s} {n1} / {n8} metaballs: coverage / mean "
                  f"alpha / brightness / mass {ch} %")


def metaball_rules(width: int, height: int, densities, repeat: int = 5) -> None:
    """``--metaball``: a metaball object's look 1 000 -> 8 000 at W x H (test_detail_invariance's
    five-ball cloud, a fixed budget as the reader resolves it): its fill before (the budget's
    lattice, not fitted), fitted only, and the shipped ``fill.fill_metaball_surface`` (the
    skin of ``budget.surface_skin`` and the fit); and each fill's time, fastest / median."""
    import time

    from cloudmatrix import fill

    el, pixel = _metaball_cloud(), 0.108 * 80 / width
    cam = cm.Camera((0, -12, 0), (0, 0, 0), fov_deg=39.6, width=width, height=height)
    vol = fill.metaball_volume(el)
    print(f"{width} x {height}, pixel {pixel:.4f}: camera's skin {cm.budget.skin_side(pixel):.4f}")

    def make(cap, density, rule):
        sp = cm.budget.fill_spacing(vol, cm.budget.Budget(cap))
        n = cm.budget.CAP_TOLERANCE * min(cap, vol / sp**3)
        if rule == "budget's fill (before)":
            return fill.fill_metaball_adaptive(el, sp, n)
        skin = rule == "fill_metaball_surface"
        return fill.fill_metaball_surface(el, sp, n, 0.0, skin, density)[:3]

    for density in densities:
        for rule in ("budget's fill (before)", "fitted, no skin", "fill_metaball_surface"):
            looks, times = [], []
            for cap in (1000, 8000):
                t = []
                for _ in range(repeat):
                    t0 = time.perf_counter()
                    c, v, s = make(cap, density, rule)
                    t.append(time.perf_counter() - t0)
                mb = cm.Metaballs(c, s, density=cm.budget.cell_peak_density(density * v, s, 1.0),
                                  albedo=0.99)
                looks.append((len(v), _look(mb, cam, pixel)))
                times.append(f"{min(t):.3f} / {float(np.median(t)):.3f}")
            (n1, a), (n8, b) = looks
            ch = " / ".join(f"{100 * (y / x - 1):+.1f}" for x, y in zip(a, b, strict=True))
            print(f"  Density {density:g} {rule:24s} {n1} / {n8} metaballs: coverage / mean "
                  f"alpha / brightness / mass {ch} %; fill {times[0]} s, {times[1]} s")


def _look(mb, cam, pixel):
    """(coverage alpha > 0.05, mean alpha, mean luminance, optical mass) of the core render."""
    res = cm.first_pass(mb, [_BUDGET_SUN], ambient=_BUDGET_SKY, scale=0.5,
                        pixel_size=cm.budget.matrix_pixel_size(pixel, 0.5, mb.radii),
                        **cm.presets.PHYSICAL_FIRST_PASS)
    img = cm.composite(mb, res, cam, phase=cm.presets.PHYSICAL_PHASE)
    return ((img[..., 3] > 0.05).mean(), img[..., 3].mean(), img[..., :3].mean(-1).mean(),
            ms.gaussian_mass(mb).sum())


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--counts", type=int, nargs="+", default=[1000, 8000, 32000])
    ap.add_argument("--densities", type=float, nargs="+", default=[5.76, 17.28])
    ap.add_argument("--exact-medium", action="store_true",
                    help="the solve sees the sphere itself, not the splatted metaballs")
    ap.add_argument("--pixel-skin", type=float, default=0.0, metavar="SIGMA",
                    help="split the coarse surface metaballs into a skin of this sigma and the rest")
    ap.add_argument("--camera-skin", action="store_true",
                    help="the mesh reader's fill for the test's camera: a skin of budget.skin_side")
    ap.add_argument("--skins", type=int, nargs=2, metavar=("W", "H"),
                    help="the three skin rules' look 1 000 -> 8 000 at W x H pixels")
    ap.add_argument("--metaball", type=int, nargs=2, metavar=("W", "H"),
                    help="a metaball object's fills' look 1 000 -> 8 000 at W x H pixels")
    args = ap.parse_args(argv)
    if args.metaball:
        metaball_rules(*args.metaball, [5.76 / 3] + args.densities)
        return
    if args.skins:
        skin_rules(*args.skins, [5.76 / 3] + args.densities)
        return
    sphere = (functools.partial(pixel_skin_sphere, skin_sigma=args.pixel_skin)
              if args.pixel_skin > 0 else _fitted_sphere)
    if args.camera_skin:
        sphere = functools.partial(_fitted_sphere, skin=True)
    for density in args.densities:
        if args.exact_medium:
            solve_the_exact_ball(density)
        print(f"\nDensity {density:g} (counts {args.counts}; metaballs "
              f"{[len(sphere(n, density).radii) for n in args.counts]})")
        rows = {k: [] for k in ("shipped ramp", "flat", "flat: mean alpha",
                                "flat: light where opaque", "ramp of the first pass (before)",
                                "fluence, exact march", "fluence, flat billboards",
                                "fluence, shipped ramp", "mass <|x|^2> (ball 2.4)")}
        terms = []
        for count in args.counts:
            mb = sphere(count, density)
            res = lit(mb)
            solved = res.scattering[0]
            rows["shipped ramp"].append(brightness(mb, res))
            rows["flat"].append(brightness(mb, res, flat=True))
            alpha, inner = opacity_and_inner_light(mb, res)
            rows["flat: mean alpha"].append(alpha)
            rows["flat: light where opaque"].append(inner)
            rows["ramp of the first pass (before)"].append(
                brightness(mb, res, gradients=first_pass_light_gradients(mb, res)))
            rows["fluence, exact march"].append(exact_fluence_image(mb, solved))
            rows["fluence, flat billboards"].append(fluence_billboards(mb, res, solved, False))
            rows["fluence, shipped ramp"].append(fluence_billboards(mb, res, solved, True))
            rows["mass <|x|^2> (ball 2.4)"].append(mass_moment(mb))
            if len(terms) < 2:
                terms.append(by_term(mb, res))
        for name, vals in rows.items():
            change = " ".join(f"{100 * (v / vals[-1] - 1):+.1f}" for v in vals[:-1])
            print(f"  {name:28s} " + " / ".join(f"{v:.5f}" for v in vals)
                  + f"   (against the last: {change} %)")
        if len(terms) == 2:
            print("  by term, first count -> second (share of the first's brightness):")
            total = sum(terms[0].values())
            for term in terms[0]:
                a, b = terms[0][term], terms[1][term]
                print(f"    {term:10s} {a:.5f} -> {b:.5f} ({100 * (b / a - 1):+.1f} %, "
                      f"{100 * a / total:.0f} %)")


if __name__ == "__main__":
    main()
