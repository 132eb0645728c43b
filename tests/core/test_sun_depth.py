"""The additive depth matrix toward a sun (cloudmatrix.sun_depth; docs/evaluation.md item 16,
"The kernel, built"): the compiled loop and the NumPy path agree, and the depth and its gradient
across the sun are near the exact half-line depth of the Gaussian blobs."""

import math
import os

import numpy as np
import pytest

import cloudmatrix as cm
from cloudmatrix import own_layer
from cloudmatrix import sun_depth as sd

needs_numba = pytest.mark.skipif(not cm.kernels.available(), reason="numba cannot be imported")
SUN = cm.DirectionalLight((0.3, -0.2, -0.9))


def _cloud(n=300, seed=2, density=1.5):
    rng = np.random.default_rng(seed)
    centers = rng.normal(0.0, 1.0, (n, 3)) * [1.5, 1.0, 0.7]
    return cm.Metaballs(centers, rng.uniform(0.3, 0.6, n), density=density)


def _with_kernel(name, fn):
    cm.kernels.select(name)
    try:
        return fn()
    finally:
        cm.kernels.select(os.environ.get(cm.kernels.ENV_VAR) or "auto")


def _exact(mb, toward, points):
    """The exact optical depth from each point to infinity along ``toward`` through every
    blob (optics.py: sigma = radius / 2), as benchmarks.refs.clouds.halfline_optical_depth."""
    s = 0.5 * mb.radii
    rel = mb.centers[None, :, :] - points[:, None, :]
    t0 = rel @ toward
    rho2 = np.maximum((rel**2).sum(-1) - t0**2, 0.0)
    erf = np.vectorize(math.erf)(t0 / (s * math.sqrt(2.0)))
    amp = mb.density * s * math.sqrt(math.pi / 2.0)
    return (amp * np.exp(-rho2 / (2.0 * s * s)) * (1.0 + erf)).sum(1)


def _exact_across(mb, toward, h=1e-4):
    """The exact depth at each centre and its gradient across ``toward`` (central differences)."""
    tau = _exact(mb, toward, mb.centers)
    grad = np.zeros((len(mb), 3))
    for k in range(3):
        d = np.zeros(3)
        d[k] = h
        grad[:, k] = (_exact(mb, toward, mb.centers + d)
                      - _exact(mb, toward, mb.centers - d)) / (2 * h)
    return tau, grad - (grad @ toward)[:, None] * toward


def _off(tau, grad, exact, exact_grad):
    """(the depth ratio's 10th and 90th percentiles, the gradient's median slope along the
    exact one and its median relative error) over the centres deeper than 0.25."""
    deep = exact > 0.25
    ratio = np.percentile(tau[deep] / exact[deep], [10, 90])
    n2 = (exact_grad[deep] ** 2).sum(1)
    slope = np.median((grad[deep] * exact_grad[deep]).sum(1) / n2)
    err = np.median(np.sqrt(((grad[deep] - exact_grad[deep]) ** 2).sum(1) / n2))
    return ratio[0], ratio[1], slope, err


@needs_numba
@pytest.mark.parametrize("softness", [0.25, 0.0])
def test_the_compiled_loop_and_the_numpy_path_agree(softness):
    """The same depth and gradient from both kernels, soft order and sharp, the factored decay
    rescaled on the way (a cloud deeper than RESCALE soft depths); 1e-12 (measured 2e-15 for
    the depth, 4e-14 for the slope, of 6.5 and 10). Both with the same own-layer hidden depth
    (NumPy's: the compiled own layer's pair shares are float32, test_own_layer.py)."""
    mb = _cloud(density=2.0)
    mb = cm.Metaballs(mb.centers * [1, 1, 20.0], mb.radii, density=2.0)
    layout = sd._sun_layout(mb, SUN, None, 1.0, softness)
    hidden = None
    if softness:
        assert np.ptp(layout.distance) > 2 * sd.RESCALE * layout.soft_depth
        tau0 = sd.peak_optical_depth(mb.density, mb.radii)
        hidden = _with_kernel("numpy", lambda: own_layer.hidden_depth(
            mb.centers, mb.radii, tau0, SUN.direction, layout.soft_depth))
    got = _with_kernel("numba", lambda: sd.sun_depth(mb, SUN, layout, hidden=hidden))
    ref = _with_kernel("numpy", lambda: sd.sun_depth(mb, SUN, layout, hidden=hidden))
    assert got.tau.max() > 1.0
    np.testing.assert_allclose(got.tau, ref.tau, rtol=0, atol=1e-12)
    np.testing.assert_allclose(got.across, ref.across, rtol=0, atol=1e-12)


def test_the_depth_is_near_the_exact_and_neither_a_top_hat_nor_a_missing_half_column_is(
        monkeypatch):
    """Within 6 % of the exact half-line depth at 80 % of the centres deeper than 0.25, the
    gradient across the sun its slope within 10 %; written as a top hat over the footprint (the
    transmittance write's), its slope falls flat, and without the metaball's own half column
    tau0 / 2 its depth falls short."""
    mb = _cloud()
    toward = -SUN.direction
    exact, exact_grad = _exact_across(mb, toward)
    assert exact.min() < 0.5 and exact.max() > 8.0
    got = _with_kernel("numpy", lambda: sd.sun_depth(mb, SUN))
    assert np.allclose(got.gradient @ toward, 0.0)
    lo, hi, slope, err = _off(got.tau, got.gradient, exact, exact_grad)
    assert 0.94 < lo and hi < 1.06
    assert 0.9 < slope < 1.1 and err < 0.35
    half = 0.5 * cm.optics.peak_optical_depth(mb.density, mb.radii)
    assert _off(got.tau - half, got.gradient, exact, exact_grad)[0] < 0.85

    def top_hat(dx, dy, s):  # the footprint (radius 2 sigma), anti-aliased
        dist = np.sqrt(dx[:, None] ** 2 + dy[None, :] ** 2)
        return np.clip(2.0 * s + 0.5 - dist, 0.0, 1.0)

    monkeypatch.setattr(sd, "_write_weights", top_hat)
    hat = _with_kernel("numpy", lambda: sd.sun_depth(mb, SUN))
    _, _, hat_slope, hat_err = _off(hat.tau, hat.gradient, exact, exact_grad)
    assert hat_slope < 0.9 or hat_err > 0.35


def test_a_given_layout_and_hidden_depth_are_used_and_bad_input_is_refused():
    """The first pass's own layout gives the same depth as the one built from the same
    settings; a hidden depth given is added as is; a point light, a layout of another cloud or
    another sun, a hidden depth of the wrong shape and a bad coarsening are refused with a
    clear error."""
    mb = _cloud(n=120)
    res = cm.first_pass(mb, [SUN], **cm.presets.PHYSICAL_FIRST_PASS)
    mine = sd.sun_depth(mb, SUN)
    given = sd.sun_depth(mb, SUN, res.parts[0].layout)
    np.testing.assert_allclose(given.tau, mine.tau, rtol=0, atol=1e-12)
    zero = sd.sun_depth(mb, SUN, res.parts[0].layout, hidden=np.zeros(len(mb)))
    assert (zero.tau <= mine.tau).all() and (zero.tau < mine.tau - 1e-3).any()
    with pytest.raises(ValueError, match="DirectionalLight"):
        sd.sun_depth(mb, cm.PointLight((0.0, 0.0, 5.0)))
    with pytest.raises(ValueError, match="120"):
        sd.sun_depth(mb.subset(np.arange(60)), SUN, res.parts[0].layout)
    other = cm.DirectionalLight((0.0, 0.3, -1.0))
    with pytest.raises(ValueError, match="not this sun's"):
        sd.sun_depth(mb, other, res.parts[0].layout)
    with pytest.raises(ValueError, match="hidden"):
        sd.sun_depth(mb, SUN, hidden=np.zeros(3))
    with pytest.raises(ValueError, match="coarsen"):
        sd.sun_depth(mb, SUN, coarsen=0.0)
    assert sd.sun_depth(mb.subset(np.arange(0)), SUN).tau.shape == (0,)


def test_a_turning_sun_changes_the_depth_smoothly(monkeypatch):
    """Turned 0.01 degree at a time, no metaball's depth moves by more than 3e-3 (0.0009 here):
    each axis's weight reaches 0 at the stencil's edge, so an element entering a stencil adds
    nothing at once. Cut off there instead, the Gaussian's edge (1 % of its peak) jumps."""
    mb = _cloud()

    def largest_step(step=0.01, n=20):
        taus = []
        for k in range(n):
            a = math.radians(k * step)
            turn = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0],
                             [0.0, 0.0, 1.0]])
            sun = cm.DirectionalLight(turn @ SUN.direction)
            taus.append(_with_kernel("numpy", lambda sun=sun: sd.sun_depth(mb, sun).tau))
        return np.abs(np.diff(taus, axis=0)).max()

    assert largest_step() < 3e-3

    def cut(dx, dy, s):
        inv, r = 0.5 / (s * s), sd.REACH * s
        wa = np.where(np.abs(dx) <= r, np.exp(-dx * dx * inv), 0.0)
        wb = np.where(np.abs(dy) <= r, np.exp(-dy * dy * inv), 0.0)
        return np.outer(wa, wb)

    monkeypatch.setattr(sd, "_write_weights", cut)
    assert largest_step() > 3e-3


def test_the_slope_does_not_jump_where_a_centre_crosses_an_elements_edge():
    """A probe far downstream of a cloud, moved across the sun 1/50 element at a time over three
    elements (docs/evaluation.md item 17b): the slope (two bilinear reads half an element either
    side) changes by at most 5 % of its range per step (1.2 % here). The bilinear read's own
    slope, constant within an element, jumps by 44 % of the range at an edge (the loop before
    the port: benchmarks.fit_peak_depth._depth_loop_bilinear, test_fit_peak_depth.py)."""
    from cloudmatrix import shapes

    cloud = shapes.cumulus(400, seed=3)
    sun = cm.DirectionalLight((0.2, 0.1, -1.0))
    pixel = float(np.median(cloud.radii)) / 10.0
    elem = 2.0 * pixel  # the layout's element at scale 0.5
    u = np.cross(sun.direction, (1.0, 0.0, 0.0))
    u /= np.linalg.norm(u)
    below = cloud.centers.mean(0) + 3.0 * np.ptp(cloud.centers, 0).max() * np.asarray(
        sun.direction) / np.linalg.norm(sun.direction)
    reads = []
    for k in range(150):
        mb = cm.Metaballs(np.vstack([cloud.centers, below + (k / 50.0) * elem * u]),
                          np.append(cloud.radii, 0.01), density=np.append(cloud.density, 1e-6))
        got = sd.sun_depth(mb, sun, pixel_size=pixel, scale=0.5)
        reads.append((got.tau[-1], *got.gradient[-1]))
    reads = np.array(reads)
    spread = np.abs(reads[:, 1:]).max()
    assert reads[:, 0].min() > 0.5 and spread > 1.0  # in the cloud's shadow, a real slope
    assert np.abs(np.diff(reads[:, 1:], axis=0)).max() < 0.05 * spread


# ------------------------------------------------------------------ wired into the first pass
# (docs/evaluation.md item 17: row 7 of item 16 with this depth, the shipped model)

MODEL = {k: v for k, v in cm.presets.PHYSICAL_FIRST_PASS.items() if k != "sky"}


def _lit(mb, lights, **kw):
    return cm.first_pass(mb, lights, scale=0.5, **{**MODEL, **kw})


def test_the_shipped_beam_and_peak_come_from_the_sun_depth():
    """With the solve, each sun's part carries its depth (the same as sun_depth on that part's
    layout), and the per-point terms are row 7's: D = exp(-tau) rgb, the beam's ramp -grad tau,
    the peak's weight on peak_depth(tau, the grid's depth) (the ramp from 3 to 9) with D =
    exp(-tau), its ramp d ln w / d tau x grad tau. Catches the matrix's D or the grid's depth left in, or a ramp swapped."""
    from cloudmatrix import multiple_scattering as ms

    mb = _cloud(n=200, density=2.5)
    sun = cm.DirectionalLight((0.3, -0.2, -0.9), 1.5, (1.0, 0.9, 0.7))
    res = _lit(mb, [sun])
    part, sc = res.parts[0], res.scattering[0]
    depth = sd.sun_depth(mb, sun, part.layout)
    np.testing.assert_allclose(part.sun_depth.tau, depth.tau, rtol=0, atol=1e-12)
    tau = depth.tau  # below, inside and past the switch's ramp (3 to 9, item 17b)
    assert tau.max() > 9.0 and tau.min() < 1.0 and ((tau > 3.0) & (tau < 9.0)).sum() > 10
    pa = cm.point_attributes(res, mb)
    rgb = np.asarray(sun.rgb)
    np.testing.assert_allclose(pa.direct, np.exp(-depth.tau)[:, None] * rgb, rtol=1e-5,
                               atol=1e-8)
    np.testing.assert_allclose(pa.light, pa.direct, rtol=1e-6)  # the sun's light is its beam
    np.testing.assert_allclose(pa.beam_grad, -depth.gradient, rtol=1e-5, atol=1e-6)
    model = sc.model
    grid = ms._grid_depth(sc, mb, model)
    share = np.clip((tau - 3.0) / 6.0, 0.0, 1.0)
    tau_p = tau + share * (np.minimum(grid, tau) - tau)
    w = (np.maximum(ms.forward_peak(tau_p, mb.albedo, model) - np.exp(-depth.tau)
                    * float(cm.optics.henyey_greenstein(1.0, model.g)), 0.0)
         / float(ms.peak_lobe(1.0, model)))
    np.testing.assert_allclose(pa.beam_extra, w[:, None] * rgb, rtol=1e-5, atol=1e-8)
    slope = ms.peak_log_slope(depth.tau, mb.albedo, model)
    np.testing.assert_allclose(pa.peak_grad, slope[:, None] * depth.gradient, rtol=1e-4,
                               atol=1e-5)
    assert np.abs(pa.peak_grad - pa.beam_grad).max() > 0.1
    old = _lit(mb, [sun], multiple_scattering=ms.MultipleScattering(sun_depth=False))
    before = cm.point_attributes(old, mb)  # the model before: the matrix's beam, one ramp
    assert old.parts[0].sun_depth is None and old.parts[0].matrix is not None
    np.testing.assert_allclose(before.direct, old.parts[0].rgb, rtol=1e-6)
    assert np.abs(pa.direct - before.direct).max() > 0.05  # not the matrix's
    np.testing.assert_array_equal(before.peak_grad, before.beam_grad)


def test_the_peak_depth_switches_to_the_grids_depth_where_tau_is_deep():
    """peak_depth: tau where it is shallow, min(grid, tau) past the switch (hard at start ==
    end: row 7's step at 8), a straight blend between (shipped: 3 to 9, item 17b);
    MultipleScattering refuses a switch that ends before it starts."""
    from cloudmatrix import multiple_scattering as ms

    tau = np.array([1.0, 8.0, 8.5, 12.0, 20.0])
    grid = np.array([0.5, 4.0, 3.0, 14.0, 10.0])
    np.testing.assert_allclose(ms.peak_depth(tau, grid, 8.0, 8.0), [1.0, 8.0, 3.0, 12.0, 10.0])
    blend = ms.peak_depth(tau, grid, 8.0, 16.0)
    np.testing.assert_allclose(blend, [1.0, 8.0, 8.5 + (8.5 - 8.0) / 8 * (3.0 - 8.5), 12.0,
                                       10.0])
    shipped = ms.MultipleScattering()  # item 17b's refit: a ramp from 3 to 9
    assert (shipped.peak_start, shipped.peak_end) == (3.0, 9.0)
    for bad in (dict(peak_start=9.0, peak_end=8.0), dict(peak_start=-1.0),
                dict(peak_end=float("nan"))):
        with pytest.raises(ValueError, match="peak_start"):
            ms.MultipleScattering(**bad).check()


def test_the_first_pass_reuses_its_hidden_depth(monkeypatch):
    """The sun's own-layer pass already finds the hidden depth the depth matrix adds: the first
    pass hands it over instead of a second pass over the pairs (sun_depth's own would raise
    here), and the depth is the same as with sun_depth's own pass."""
    mb = _cloud(n=150)
    own = sd.sun_depth(mb, SUN, _lit(mb, [SUN]).parts[0].layout)

    def refused(*args, **kwargs):
        raise AssertionError("the hidden depth's pass paid twice")

    monkeypatch.setattr(sd, "hidden_depth", refused)
    res = _lit(mb, [SUN])
    np.testing.assert_allclose(res.parts[0].sun_depth.tau, own.tau, rtol=0, atol=1e-12)
    assert res.timings["sun_depth"] >= 0.0


def test_a_point_light_keeps_the_matrixs_beam_and_mixed_parts_share_the_ramps():
    """A point light has no depth matrix (sun_depth refuses it): alone, its beam is the matrix's
    and its peak (none: no solve for it) ramps as its beam, as before; beside a sun, D is the
    sun's exp(-tau) rgb plus the lamp's matrix beam, and the beam's ramp is the two gradients
    weighted by their shares of the luminance."""
    from cloudmatrix.light_gradient import light_gradients

    mb = _cloud(n=150)
    lamp = cm.PointLight((0.5, -0.5, 6.0), 40.0)
    alone = _lit(mb, [lamp])
    assert alone.parts[0].sun_depth is None
    pa = cm.point_attributes(alone, mb)
    np.testing.assert_allclose(pa.direct, alone.parts[0].rgb, rtol=1e-6)
    np.testing.assert_array_equal(pa.peak_grad, pa.beam_grad)
    np.testing.assert_allclose(pa.beam_grad, light_gradients(mb.centers, mb.radii, pa.direct),
                               rtol=1e-5, atol=1e-6)
    both = _lit(mb, [SUN, lamp])
    tau = both.parts[0].sun_depth.tau
    d_sun = np.exp(-tau)[:, None] * np.asarray(SUN.rgb)
    d_lamp = both.parts[1].rgb.astype(np.float64)
    pb = cm.point_attributes(both, mb)
    np.testing.assert_allclose(pb.direct, d_sun + d_lamp, rtol=1e-5, atol=1e-8)
    ls, ll = cm.optics.luminance(d_sun), cm.optics.luminance(d_lamp)
    lamp_grad = light_gradients(mb.centers, mb.radii, d_lamp)
    want = ((ls[:, None] * -both.parts[0].sun_depth.gradient + ll[:, None] * lamp_grad)
            / (ls + ll)[:, None])
    np.testing.assert_allclose(pb.beam_grad, want, rtol=1e-4, atol=1e-5)


@needs_numba
def test_the_wired_terms_are_the_same_with_either_kernel():
    """The first pass's depth and the per-point beam terms agree between numba and NumPy."""
    mb = _cloud(n=200, density=2.0)
    got = {k: _with_kernel(k, lambda: cm.point_attributes(_lit(mb, [SUN]), mb))
           for k in ("numba", "numpy")}
    for name in ("direct", "beam_extra", "beam_grad", "peak_grad"):
        a, b = getattr(got["numba"], name), getattr(got["numpy"], name)
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5 * max(np.abs(b).max(), 1e-9),
                                   err_msg=name)


def test_the_suns_sweep_is_left_out_where_nothing_reads_it():
    """With the depth wired in, the shipped first pass (the beam alone, the fixed sky's own
    sweeps) reads nothing of the sun's sweep, so it does not run it: the part has no matrix, its
    light is exp(-tau) rgb, and the beam terms are those of a first pass that must sweep the sun
    (the paper's supplement sky reads its final matrix). Catches the sweep run for nothing, or
    a skipped sweep that changes the beam."""
    mb = _cloud(n=200, density=2.0)
    sky = cm.Ambient(0.4)
    skipped = _lit(mb, [SUN], ambient=sky, sky="transmitted")
    swept = _lit(mb, [SUN], ambient=sky, sky="supplement")
    part = skipped.parts[0]
    assert part.matrix is None and skipped.timings["sweep"] == 0.0
    assert swept.parts[0].matrix is not None and swept.timings["sweep"] > 0.0
    np.testing.assert_allclose(part.rgb, np.exp(-part.sun_depth.tau)[:, None] * SUN.rgb,
                               rtol=1e-6)
    a, b = cm.point_attributes(skipped, mb), cm.point_attributes(swept, mb)
    for name in ("direct", "light", "beam_extra", "beam_grad", "peak_grad"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=1e-5, atol=1e-7,
                                   err_msg=name)
