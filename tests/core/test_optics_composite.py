"""Optics helpers, the CPU second pass and the brute-force reference."""

import numpy as np
import pytest

import cloudmatrix as cm
from benchmarks import brute_force
from cloudmatrix import optics


def test_extinction_ratio_round_trip():
    e = np.array([0.0, 0.01, 0.3, 0.7, 0.95])
    r = np.array([0.5, 1.0, 2.0, 0.1, 3.0])
    d = optics.density_from_extinction(e, r)
    np.testing.assert_allclose(optics.extinction_ratio(d, r), e, atol=1e-9)


def _true_profile_disc_transmittance(tau0):
    """Mean transmittance over the footprint disc (radius 2 sigma) with the blob's Gaussian
    profile: tau(b) = tau0 exp(-2u), u = (b / radius)^2 uniform over the disc's area (the first
    pass's first choice of e, docs/algorithm.md)."""
    x, w = np.polynomial.legendre.leggauss(24)
    u = 0.5 * (x + 1.0)
    return float(np.exp(-tau0 * np.exp(-2.0 * u)) @ (0.5 * w))


def test_footprint_carries_the_whole_column_mass():
    # Column mass of a Gaussian: 2 pi sigma^2 tau0; over a disc of radius 2 sigma: tau0 / 2.
    tau0 = 0.8
    d = tau0 / (0.5 * np.sqrt(2 * np.pi))  # radius 1 -> sigma 0.5
    assert optics.extinction_ratio(d, 1.0) == pytest.approx(1 - np.exp(-tau0 / 2), rel=1e-12)
    # The true-profile disc mean misses the 14 % of the mass beyond 2 sigma (thin limit).
    thin = 1e-4 / (0.5 * np.sqrt(2 * np.pi))
    blocked = 1 - _true_profile_disc_transmittance(optics.peak_optical_depth(thin, 1.0))
    assert blocked / optics.extinction_ratio(thin, 1.0) == pytest.approx(1 - np.exp(-2), rel=1e-3)


def test_hg_forward_fraction():
    assert optics.hg_forward_fraction(0.0, 60.0) == pytest.approx(0.25)  # (1 - cos 60) / 2
    assert optics.hg_forward_fraction(0.85, 180.0) == pytest.approx(1.0)
    assert 0.45 < optics.hg_forward_fraction(0.85, 15.0) < 0.55


def _mean_over_sphere(f):
    """Mean over the sphere of a function of cos(theta): trapezoid rule over [-1, 1] / 2."""
    mu = np.linspace(-1, 1, 200001)
    y = f(mu)
    return float((y[1:] + y[:-1]).sum() * (mu[1] - mu[0]) / 4)


def test_rayleigh_mean_is_one_over_the_sphere():
    assert _mean_over_sphere(optics.rayleigh) == pytest.approx(1.0, rel=1e-6)
    hg = _mean_over_sphere(lambda mu: optics.henyey_greenstein(mu, 0.7))
    assert hg == pytest.approx(1.0, rel=1e-4)


def two_in_a_row():
    """Two metaballs on the view axis, the back one at y = 2, the front one at y = 0."""
    mb = cm.Metaballs([[0, 2.0, 0], [0, 0.0, 0]], [1.0, 1.0], extinction=[0.5, 0.3], albedo=0.9)
    sun = cm.DirectionalLight((0, 0, -1), 1.0)
    res = cm.first_pass(mb, [sun])
    cam = cm.Camera((0, -10, 0), (0, 0, 0), up=(0, 0, 1), width=41, height=41, ortho_width=4.0)
    return mb, res, cam


def test_composite_two_metaballs_back_to_front():
    mb, res, cam = two_in_a_row()
    img = cm.composite(mb, res, cam)
    tau0 = optics.peak_optical_depth(mb.density, mb.radii)
    a_back, a_front = 1 - np.exp(-tau0)
    # view axis is perpendicular to the sun: Rayleigh(90 deg) = 0.75
    col = res.intensity[:, 0] * 0.9 * 0.75
    expect = col[0] * a_back * (1 - a_front) + col[1] * a_front
    centre = img[20, 20]
    assert centre[0] == pytest.approx(expect, rel=1e-5)
    assert centre[3] == pytest.approx(1 - (1 - a_back) * (1 - a_front), rel=1e-6)
    # the profile is Gaussian: the alpha falls off away from the centre and is symmetric
    assert img[20, 30, 3] < centre[3] and img[20, 10, 3] == pytest.approx(img[20, 30, 3])


def test_composite_order_matters():
    """The nearer billboard covers the farther one, seen from either side. Catches blending in
    the wrong order (nearest first, input order, or depth with the wrong sign): each of these
    swaps the two expected pixels on at least one side."""
    mb, res, cam = two_in_a_row()
    flipped = cm.Camera((0, 12, 0), (0, 0, 0), width=41, height=41, ortho_width=4.0)
    a_y2, a_y0 = 1 - np.exp(-optics.peak_optical_depth(mb.density, mb.radii))
    red_y2_blue_y0 = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    from_minus_y = cm.composite(mb, res, cam, colours=red_y2_blue_y0)[20, 20]
    from_plus_y = cm.composite(mb, res, flipped, colours=red_y2_blue_y0)[20, 20]
    # from -Y the blue y = 0 metaball is in front and dims the red one; from +Y the other way
    np.testing.assert_allclose(from_minus_y[[0, 2]], [a_y2 * (1 - a_y0), a_y0], rtol=1e-5)
    np.testing.assert_allclose(from_plus_y[[0, 2]], [a_y2, a_y0 * (1 - a_y2)], rtol=1e-5)
    assert from_minus_y[3] == pytest.approx(from_plus_y[3])


def test_brute_force_transmittance_single_and_pair():
    mb = cm.Metaballs([[0, 0, 0]], [1.0], density=2.0)
    bf = brute_force.direct(mb, [cm.DirectionalLight((0, 0, -1))])
    tau0 = optics.peak_optical_depth(2.0, 1.0)
    assert bf.transmittance[0][0] == pytest.approx(np.exp(-tau0 / 2), rel=1e-6)
    pair = cm.Metaballs([[0, 0, 0], [0, 0, 5.0]], [1.0, 1.0], density=2.0)
    bf = brute_force.direct(pair, [cm.DirectionalLight((0, 0, -1))])
    assert bf.transmittance[0][0] == pytest.approx(np.exp(-1.5 * tau0), rel=1e-5)
    assert bf.transmittance[0][1] == pytest.approx(np.exp(-0.5 * tau0), rel=1e-5)


def test_recording_matrix_tracks_brute_force_ordering():
    """The recording matrix's shadows against the exact transmittance of the Gaussian field, a
    slanted sun. Measured: 37 % mean error (footprint averaging, docs/evaluation.md), corr 0.94.
    Catches a sweep from the other side (error 169 %, corr -0.28), x and y swapped in the
    light's direction (60 %, 0.83) or only in the matrix's basis (56 %, 0.85), a mirrored sun
    (102 %, 0.42); the old corr > 0.8 let both swaps through. (A swap in the processing order
    alone, 40 %, 0.93, is too close to tell here.)"""
    mb = cm.shapes.cumulus(1200, seed=2)
    sun = cm.DirectionalLight((0.8, 0.2, -1))
    rm = cm.first_pass(mb, [sun], forward_fraction=0.0).parts[0].scalar
    bf = brute_force.direct(mb, [sun]).transmittance[0]
    assert np.abs(rm - bf).mean() / bf.mean() < 0.45
    assert np.corrcoef(rm, bf)[0, 1] > 0.9


def test_first_order_scattering_adds_light():
    mb = cm.shapes.box(150, (2, 2, 2), seed=1, extinction=0.5)
    sun = cm.DirectionalLight((0, 0, -1))
    res = brute_force.first_order(mb, [sun], scatterers=150)
    assert res.scattered.shape == (150, 3) and (res.scattered > 0).all()
    assert res.scattered[:, 0].mean() < res.direct[:, 0].mean()
