"""The solve's grid made finer where a cloud's cells are optically too deep for its shadow
(issue 13's cumulonimbus and weak light: docs/evaluation.md 12c)."""

import dataclasses

import numpy as np
import pytest

import cloudmatrix as cm
from cloudmatrix import multiple_scattering as ms


def lattice(lo, hi, spacing):
    axes = [np.arange(a, b, spacing) for a, b in zip(lo, hi, strict=True)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


def tower_and_anvil(density=4.0):
    """A dense 22-unit tower 40 tall under a 50 x 30 anvil 6 thick (the cumulonimbus sample's
    proportions), metaballs on a 1.5-unit lattice."""
    tower = lattice((-11, -11, 0), (11, 11, 40), 1.5)
    anvil = lattice((-14, -15, 40), (36, 15, 46), 1.5)
    centers = np.concatenate([tower, anvil])
    return cm.Metaballs(centers, np.full(len(centers), 1.5), density=density, albedo=0.99)


def grid_of(mb, model=None):
    sun, model = cm.DirectionalLight((0.3, 0.2, -0.93)), model or ms.MultipleScattering()
    return ms.solve_light(mb, sun, model).grid


def cells_across_tower(grid):
    return 22.0 / grid.h


def test_a_dense_tower_gets_twice_the_cells_across():
    model = ms.MultipleScattering()
    coarse = grid_of(tower_and_anvil(), dataclasses.replace(model, cell_depth=None))
    fine = grid_of(tower_and_anvil(), model)
    assert cells_across_tower(coarse) < 7  # the anvil sets the box: 16 cells along ~54 units
    assert fine.h == pytest.approx(coarse.h / ms.MAX_DEPTH_FACTOR)
    assert cells_across_tower(fine) >= 12


def test_a_cumulus_keeps_its_sixteen_cells():
    mb = cm.shapes.cumulus(3000, seed=1)
    model = ms.MultipleScattering()
    assert grid_of(mb, model).shape == ms.make_grid(mb, model).shape


def test_a_thin_tower_keeps_its_grid():
    """The same shape at a tenth of the density: its cells are not deep, nothing to refine."""
    mb = tower_and_anvil(density=0.4)
    assert grid_of(mb).shape == ms.make_grid(mb, ms.MultipleScattering()).shape


def test_a_cloud_a_little_denser_changes_its_cell_a_little():
    """In proportion, no steps: a frame 5 % denser than the last refines its cell by about 5 %
    more (a stepped rule jumped 1.5x at a threshold: a visible pop in a growing cloud)."""
    model = ms.MultipleScattering()
    coarse = ms.make_grid(tower_and_anvil(2.2), model)
    a, b = grid_of(tower_and_anvil(2.2)), grid_of(tower_and_anvil(2.31))
    fa, fb = coarse.h / a.h, coarse.h / b.h
    assert 1.05 < fa < fb < ms.MAX_DEPTH_FACTOR  # refined, not capped
    assert fb / fa == pytest.approx(1.05, abs=0.01)


def test_depth_factor_is_in_proportion_and_capped():
    model = ms.MultipleScattering(cell_depth=2.0)
    one = np.ones((2, 2, 2))
    got = [ms.depth_factor(d * one, 1.0, model) for d in (0.0, 2.0, 2.1, 3.0, 3.1, 40.0)]
    assert got == pytest.approx([1.0, 1.0, 1.05, 1.5, 1.55, ms.MAX_DEPTH_FACTOR])
    assert ms.depth_factor(40.0 * one, 1.0, dataclasses.replace(model, cell_depth=None)) == 1.0


def test_cell_depth_must_be_positive():
    with pytest.raises(ValueError, match="cell_depth"):
        ms.MultipleScattering(cell_depth=0.0).check()
