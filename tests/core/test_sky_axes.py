"""The fixed sky's axis sets (first_pass.sky_axes_for): the geometry the sky's rule relies on.

Bugs caught: a set whose directions do not weigh every orientation alike (a second moment
that is not isotropic: a thin layer's sky would depend on how it is tilted), axes that are not
orthogonal or not at one elevation, and a turn that puts a direction near the voxel lattice's
body diagonals (a sweep along them darkened a lattice slab to 0.05 of its sky,
docs/algorithm.md).
"""

import importlib

import numpy as np
import pytest

fp = importlib.import_module("cloudmatrix.first_pass")  # the module (the package exports the function)


def _both_ways(axes):
    return np.concatenate([axes, -axes])


@pytest.mark.parametrize("name", ["cube", "octahedron"])
def test_the_directions_weigh_every_orientation_alike(name):
    """Their second moment is isotropic, sum d d^T = (K / 3) I: the mean over them of any
    quadratic in the direction (a thin layer's transmittance to second order in its
    optical depth along each direction) is the whole sphere's. Two of the cube's axes fail."""
    dirs = _both_ways(fp.sky_axes_for(name))
    assert np.allclose(np.linalg.norm(dirs, axis=1), 1.0)
    assert np.allclose(dirs.T @ dirs, len(dirs) / 3 * np.eye(3), atol=1e-12)
    square = _both_ways(fp.sky_axes_for("square"))
    assert not np.allclose(square.T @ square, len(square) / 3 * np.eye(3), atol=1e-3)


def test_the_shipped_axes_are_the_octahedrons_three_orthogonal_ones():
    axes = fp.SKY_AXES
    assert axes.shape == (3, 3)
    assert np.allclose(axes @ axes.T, np.eye(3), atol=1e-12)
    assert np.allclose(np.degrees(np.arcsin(axes[:, 2])), 35.26438968, atol=1e-6)


@pytest.mark.parametrize("name", ["cube", "octahedron"])
def test_no_direction_lies_near_the_lattices_body_diagonals(name):
    dirs = _both_ways(fp.sky_axes_for(name))
    diagonals = _both_ways(np.array([[1, 1, 1], [1, -1, 1], [-1, 1, 1], [-1, -1, 1]]) / np.sqrt(3))
    nearest = np.degrees(np.arccos(np.clip(dirs @ diagonals.T, -1, 1))).min()
    # the same elevation as the diagonals: the octahedron's 15 degrees off in azimuth are
    # 12.2 degrees of arc, the cube's 20 are 16.3
    assert nearest > 12.0


def test_an_unknown_axis_set_is_refused():
    with pytest.raises(ValueError, match="sky axis set"):
        fp.sky_axes_for("icosahedron")
