"""The additive depth matrix toward a sun (cloudmatrix.sun_depth; docs/evaluation.md item 16,
"The kernel, built"): the compiled loop and the NumPy path agree, and the depth and its gradient
across the sun are near the exact half-line depth of the Gaussian blobs."""

import math
import os

import numpy as np
import pytest

import cloudmatrix as cm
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
    rescaled on the way (a cloud deeper than RESCALE soft depths)."""
    mb = _cloud(density=2.0)
    mb = cm.Metaballs(mb.centers * [1, 1, 20.0], mb.radii, density=2.0)
    layout = sd._sun_layout(mb, SUN, None, 1.0, softness)
    if softness:
        assert np.ptp(layout.distance) > 2 * sd.RESCALE * layout.soft_depth
    got = _with_kernel("numba", lambda: sd.sun_depth(mb, SUN, layout))
    ref = _with_kernel("numpy", lambda: sd.sun_depth(mb, SUN, layout))
    assert got.tau.max() > 1.0
    np.testing.assert_allclose(got.tau, ref.tau, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.across, ref.across, rtol=0, atol=1e-9)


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
