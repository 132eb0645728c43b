"""A thin, wide deck's multiple-scattering grid (issue 13's stratocumulus): enough cells through
its depth that the forward peak's depth toward the sun is not smeared (docs/lookdev.md)."""

import dataclasses

import numpy as np

import cloudmatrix as cm
from cloudmatrix import multiple_scattering as ms


def deck(size=(30.0, 20.0, 1.6), spacing=0.6, seed=0):
    """A slab of metaballs, 30 x 20 wide and 1.6 thick (the stratocumulus sample's proportions)."""
    grid = np.mgrid[[slice(0, s, spacing) for s in size]].reshape(3, -1).T
    jitter = np.random.default_rng(seed).uniform(-0.06, 0.06, grid.shape)
    return cm.Metaballs(grid + jitter, np.full(len(grid), spacing), density=1.5, albedo=0.99)


def bottom_peak_weight(mb, resolution):
    """Mean forward-peak weight of the deck's lowest layer under a sun 35 degrees up, through the
    shipped first pass at the solve's ``resolution``."""
    kw = dict(cm.presets.PHYSICAL_FIRST_PASS)
    kw["multiple_scattering"] = dataclasses.replace(kw["multiple_scattering"], resolution=resolution)
    el = np.radians(35.0)
    sun = cm.DirectionalLight((0.3 * np.cos(el), 0.95 * np.cos(el), -np.sin(el)))
    res = cm.first_pass(mb, [sun], pixel_size=0.06, **kw)
    w = cm.point_attributes(res, mb).beam_extra.mean(1)
    return float(w[mb.centers[:, 2] < 0.4].mean())


def test_thin_deck_grid_has_cells_through_its_depth():
    grid = ms.make_grid(deck(), ms.MultipleScattering())
    through = grid.shape[2] - 2 * ms.MultipleScattering().pad_cells
    assert through >= ms.MIN_THIN_CELLS - 1  # the box's rounding can lose part of one
    assert max(grid.shape) <= ms.MAX_THIN_FACTOR * 16 + 2 * 1 + 1


def test_a_cumulus_grid_is_unchanged_by_the_thin_rule():
    mb = cm.shapes.cumulus(3000, seed=1)
    model = ms.MultipleScattering()
    s = mb.sigma[:, None]
    longest = float(((mb.centers + 3 * s).max(0) - (mb.centers - 3 * s).min(0)).max())
    assert np.isclose(ms.make_grid(mb, model).h, longest / model.resolution)


def test_thin_deck_forward_peak_agrees_with_a_fine_grid():
    """The base of the deck (what a camera below it sees toward the sun): its forward peak at the
    default settings within 50 % of a 64-cell grid's (1.39x). On 16 cells along its length (two
    through its depth) it was 3.4x."""
    mb = deck()
    assert bottom_peak_weight(mb, 16) < 1.5 * bottom_peak_weight(mb, 64)
