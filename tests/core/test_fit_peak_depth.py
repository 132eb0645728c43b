"""benchmarks/fit_peak_depth.py (docs/evaluation.md item 17b): the peak depth's switch forms, its
cached render against ms_beam_oracle's row 7, and the bilinear slope kept for the comparison."""

import numpy as np
import pytest

import cloudmatrix as cm
from benchmarks import fit_peak_depth as fit
from cloudmatrix import kernels

needs_numba = pytest.mark.skipif(not kernels.available(), reason="numba cannot be imported here")


def test_the_hard_step_is_row_7s_switch_and_the_blends_are_continuous():
    rng = np.random.default_rng(1)
    tau, grid = rng.uniform(0, 20, 4000), rng.uniform(0, 20, 4000)
    near = np.minimum(grid, tau)
    np.testing.assert_allclose(fit.peak_depth(tau, grid, 8, 8), np.where(tau > 8, near, tau),
                               rtol=1e-12, atol=1e-12)
    for form in ("linear", "log", "geometric"):
        d = fit.peak_depth(tau, grid, 4, 8, form)
        below, past, mid = tau <= 4, tau >= 8, (tau > 4) & (tau < 8)
        np.testing.assert_allclose(d[below], tau[below])
        np.testing.assert_allclose(d[past], near[past])
        assert np.all(d[mid] <= tau[mid] + 1e-12) and np.all(d[mid] >= near[mid] - 1e-12)
    # along tau, under a shallow grid depth: the blends move a little per step, the step jumps
    t = np.linspace(0.0, 20.0, 20001)
    g = np.full_like(t, 2.0)
    for form, start, end in (("linear", 4, 8), ("log", 4, 8), ("geometric", 4, 8),
                             ("clamp", 6, 6)):
        assert np.abs(np.diff(fit.peak_depth(t, g, start, end, form))).max() < 0.01
    assert np.abs(np.diff(fit.peak_depth(t, g, 8, 8))).max() > 5.0


def test_the_cached_render_is_the_oracles_row_7_and_row_6():
    """Prepared.image (the image less its peak made once, the peak composited per setting)
    equals ms_beam_oracle's whole render of row 7 (the hard step at 8) and row 6 (the exact
    depth everywhere), with the built depth in both."""
    from benchmarks import ms_beam_oracle as oracle
    from benchmarks.evaluate import camera, metaballs
    from benchmarks.refs import scene
    from cloudmatrix.first_pass import point_attributes

    name, sun = "cumulus_b", "low15_back"
    cam = camera(name, 64)
    p = fit.prepare(name, sun, cam)
    mb = metaballs(name)
    light = cm.DirectionalLight(scene.sun_direction(sun))
    pixel = float(np.median(mb.radii)) / 10.0
    res = cm.first_pass(mb, [light], pixel_size=pixel, scale=0.5,
                        **cm.presets.PHYSICAL_FIRST_PASS)
    lobe_grad = point_attributes(res, mb).light_grad
    d = fit.depth_of(mb, light, pixel)
    assert (d.tau > 8).any() and (d.tau < 4).any()
    for variant, depth in (("+ the grid's depth beyond tau 8", fit.peak_depth(p.tau, p.grid, 8, 8)),
                           ("+ peak on the exact depth", p.tau)):
        rx, pa, bg, pg = oracle._variant(res, mb, light, (d.tau, d.gradient),
                                         oracle.VARIANTS[variant])
        want = oracle.render(mb, rx, cam, pa, lobe_grad, bg, pg)
        np.testing.assert_allclose(p.image(depth), want, rtol=1e-5, atol=1e-7)


@needs_numba
def test_the_smooth_slope_keeps_the_depth_and_does_not_jump_at_element_edges():
    """A probe far downstream of a cloud, moved across the sun by 1/50 element at a time: the
    bilinear read's slope (the loop before item 17b's port) jumps where the probe crosses an
    element's edge, the module's smooth slope changes by a small step; both read the same depth
    (test_sun_depth.py checks the module's alone)."""
    from cloudmatrix import shapes

    cloud = shapes.cumulus(400, seed=3)
    sun = cm.DirectionalLight((0.2, 0.1, -1.0))
    pixel = float(np.median(cloud.radii)) / 10.0
    elem = 2.0 * pixel  # the layout's element at scale 0.5
    u = np.cross(sun.direction, (1.0, 0.0, 0.0))
    u /= np.linalg.norm(u)
    below = cloud.centers.mean(0) + 3.0 * np.ptp(cloud.centers, 0).max() * np.asarray(
        sun.direction) / np.linalg.norm(sun.direction)
    read = {"bilinear": [], "smooth": []}
    for k in range(150):
        probe = below + (k / 50.0) * elem * u
        mb = cm.Metaballs(np.vstack([cloud.centers, probe]), np.append(cloud.radii, 0.01),
                          density=np.append(cloud.density, 1e-6))
        for slope in read:
            got = fit.depth_of(mb, sun, pixel, slope)
            read[slope].append((got.tau[-1], *got.gradient[-1]))
    bil, smo = np.array(read["bilinear"]), np.array(read["smooth"])
    np.testing.assert_allclose(smo[:, 0], bil[:, 0], rtol=1e-12)
    assert bil[:, 0].min() > 0.5
    spread = np.abs(bil[:, 1:]).max()
    jump_b = np.abs(np.diff(bil[:, 1:], axis=0)).max() / spread
    jump_s = np.abs(np.diff(smo[:, 1:], axis=0)).max() / spread
    assert jump_b > 5.0 * jump_s, (jump_b, jump_s)
