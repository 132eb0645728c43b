"""Volume shader inputs -> cloud optics (cloudmatrix.volume_optics), against Cycles' formulas."""

import numpy as np
import pytest

from cloudmatrix import volume_optics as vo


def test_principled_grey_smoke():
    """Quick Smoke's material (density 5, colour 0.5, absorption colour black): Cycles gives
    scattering 2.5 and absorption 2.5 per unit, so extinction 5 and albedo 0.5."""
    o = vo.from_principled(5.0, (0.5, 0.5, 0.5, 1.0), (0, 0, 0, 1), 0.0, "density")
    assert o.density == pytest.approx(5.0)
    assert o.albedo == pytest.approx(0.5)
    assert (o.g, o.grid) == (0.0, "density")


def test_principled_absorption_colour_lowers_extinction():
    """Absorption colour white: absorption = (1 - colour) x (1 - sqrt(1)) = 0, only scattering
    left: extinction = density x colour, albedo 1 (Cycles' svm_node_principled_volume)."""
    o = vo.from_principled(2.0, (0.25, 0.25, 0.25), (1, 1, 1), 0.3)
    assert o.density == pytest.approx(0.5)
    assert o.albedo == pytest.approx(1.0)
    assert o.g == pytest.approx(0.3)


def test_principled_white_scatters_everything():
    o = vo.from_principled(1.0, (1, 1, 1), (0, 0, 0), 0.0)
    assert (o.density, o.albedo) == (pytest.approx(1.0), pytest.approx(1.0))


def test_scatter_and_absorption_nodes():
    s = vo.from_scatter(3.0, (0.8, 0.8, 0.8), 0.5)
    assert (s.density, s.albedo, s.g) == (pytest.approx(2.4), 1.0, 0.5)
    a = vo.from_absorption(3.0, (0.25, 0.25, 0.25))
    assert (a.density, a.albedo) == (pytest.approx(2.25), 0.0)


def test_anisotropy_is_kept_inside_hg_range():
    assert vo.from_principled(1, (1, 1, 1), (0, 0, 0), 1.0).g == pytest.approx(0.99)


def test_block_peak_density_keeps_the_optical_mass():
    """A lattice of Gaussians (spacing s, radius s) carrying blocks of uniform extinction k sums
    to k inside the lattice (the Gaussian sum of a lattice is nearly flat at sigma = s / 2), and
    each Gaussian's volume integral is k s^3."""
    s, k = 0.5, 3.0
    peak = vo.block_peak_density(k, s, s)
    sigma = s / 2
    assert peak * vo.GAUSS_VOLUME * sigma**3 == pytest.approx(k * s**3)
    g = np.arange(-8, 9) * s
    centres = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    probe = np.array([[0.1, 0.05, -0.2]])
    d2 = ((centres[None] - probe[:, None]) ** 2).sum(-1)
    field = (peak * np.exp(-d2 / (2 * sigma**2))).sum(1)
    assert field[0] == pytest.approx(k, rel=0.01)


def test_split_lobes_follow_the_medium():
    assert vo.split_lobes(0.0, 0.85, 0.5) == (0.0, 0.0)
    d, f = vo.split_lobes(0.85, 0.85, 0.5)
    assert (d, f) == (pytest.approx(0.85), pytest.approx(0.5))
