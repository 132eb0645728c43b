"""The log-light gradient a billboard shades with (cloudmatrix.light_gradient) and its effect in
the compositor: exact where it should be, the same from both kernels, and no discs."""

import numpy as np
import pytest

import cloudmatrix as cm
from benchmarks import discs
from cloudmatrix import shapes
from cloudmatrix.light_gradient import LOG_CLAMP, light_factor, light_gradients

try:
    import numba  # noqa: F401
    KERNELS = ["numpy", "numba"]
except ImportError:
    KERNELS = ["numpy"]


def _jittered_lattice(n_side=9, spacing=0.5, radius=0.5, seed=0):
    rng = np.random.default_rng(seed)
    g = np.arange(n_side) * spacing
    c = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    c = c + rng.uniform(-0.15, 0.15, c.shape) * spacing
    r = radius * rng.uniform(0.8, 1.6, len(c))  # mixed sizes, as the adaptive fills make
    return c, r


@pytest.mark.parametrize("kernel", KERNELS)
def test_exact_on_an_exponential_light_field(kernel):
    """light = exp(a + g . x) (Eq. 3's fall-off in a uniform medium) has log-light gradient g
    everywhere: the fit recovers it at every metaball with neighbours on all sides (catches a
    wrong sign, a missing weight or a neighbour outside the search)."""
    c, r = _jittered_lattice()
    g = np.array([0.5, -0.3, 0.6])
    light = np.exp(0.2 + c @ g)[:, None] * np.array([1.0, 0.9, 0.7])
    grad = light_gradients(c, r, light, kernel=kernel)
    np.testing.assert_allclose(grad, np.broadcast_to(g, grad.shape), atol=2e-3)


@pytest.mark.parametrize("kernel", KERNELS)
def test_zero_for_constant_light_and_for_a_lone_metaball(kernel):
    c, r = _jittered_lattice(5)
    assert np.abs(light_gradients(c, r, np.full((len(c), 3), 0.4), kernel=kernel)).max() < 1e-6
    lone = light_gradients(np.vstack([c, [[50.0, 0, 0]]]), np.r_[r, 0.5],
                           np.r_[np.ones(len(c)), 2.0], kernel=kernel)
    np.testing.assert_array_equal(lone[-1], 0.0)


def test_kernels_agree_on_a_lit_cloud():
    """numba's loop and the NumPy pairs give the same sums (the NumPy path is the fallback
    without numba; a difference would make renders depend on what is installed)."""
    if "numba" not in KERNELS:
        pytest.skip("numba is not installed")
    mb = shapes.cumulus(1500, seed=4)
    res = cm.first_pass(mb, [cm.DirectionalLight((0.3, -0.2, -1.0))], ambient=cm.Ambient(0.3))
    a = light_gradients(mb.centers, mb.radii, res.intensity, kernel="numba")
    b = light_gradients(mb.centers, mb.radii, res.intensity, kernel="numpy")
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    assert np.abs(a).max() > 0.1


def test_relit_cloud_reuses_its_geometry_and_a_changed_cloud_does_not():
    """The numba path keeps each cloud's fit geometry for the next relight (light_gradient
    _GEOMETRY). Catches a cache that answers for the wrong cloud: the same arrays changed in
    place must give the new cloud's gradients, and a relight of the cached cloud the same
    gradients as a fresh fit."""
    if "numba" not in KERNELS:
        pytest.skip("numba is not installed")
    from cloudmatrix import light_gradient

    c, r = _jittered_lattice(6)
    light = np.exp(c @ np.array([0.5, -0.3, 0.6]))
    first = light_gradients(c, r, light, kernel="numba")
    relit = light_gradients(c, r, light[::-1], kernel="numba")  # from the cache
    light_gradient._GEOMETRY.clear()
    np.testing.assert_array_equal(relit, light_gradients(c, r, light[::-1], kernel="numba"))
    c[:, 0] *= 2.0  # the same array, a stretched cloud: half the gradient along x
    stretched = light_gradients(c, r, light, kernel="numba")
    np.testing.assert_allclose(stretched, light_gradients(c, r, light, kernel="numpy"),
                               rtol=1e-5, atol=1e-6)
    assert np.abs(stretched - first).max() > 0.1


def test_bad_input_is_a_clear_error():
    with pytest.raises(ValueError, match="radius"):
        light_gradients(np.zeros((2, 3)), [0.5, 0.0], np.ones(2))
    with pytest.raises(ValueError, match="3 centres, 2 radii"):
        light_gradients(np.zeros((3, 3)), [0.5, 0.5], np.ones(3))
    assert light_gradients(np.zeros((0, 3)), [], np.zeros((0, 3))).shape == (0, 3)


def test_light_factor_is_clamped():
    assert light_factor([10.0, 0, 0], [1.0, 0, 0]) == pytest.approx(np.exp(LOG_CLAMP))
    assert light_factor([10.0, 0, 0], [-1.0, 0, 0]) == pytest.approx(np.exp(-LOG_CLAMP))
    assert light_factor([0.2, 0, 0], [1.0, 5.0, 0]) == pytest.approx(np.exp(0.2))


def test_pass_two_is_closer_to_the_volume_reference():
    """A dense cloud under a low sun (the weak-light regime), exact light at the centres: the
    billboards shaded across (the default) are nearer the ray-marched single-scattering image
    of the same field than flat billboards (which show each centre's light: far too dark where
    the eye sees a dense metaball's lit front). benchmarks/discs.py measures it larger."""
    out = discs.images(800, 2.5, (32, 24))
    ref = out["reference"]
    flat, smooth = discs.block_error(out["flat"], ref), discs.block_error(out["smooth"], ref)
    assert smooth < 0.8 * flat, (smooth, flat)
    np.testing.assert_allclose(out["smooth"][..., 3], out["flat"][..., 3], atol=1e-6)
