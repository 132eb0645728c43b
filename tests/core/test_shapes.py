"""cloudmatrix.shapes: the implicit cloud fields and their metaball fill (no Blender)."""

from __future__ import annotations

import numpy as np
import pytest

import cloudmatrix as cm
from cloudmatrix import shapes

VOXEL = 0.45  # coarse: each field below is a few tens of thousands of voxels


@pytest.fixture(scope="module")
def cumulus_grid():
    f = shapes.cumulus_field(seed=3, width=24.0, height=9.0)
    return f, *f.grid(VOXEL)


def test_perlin_is_deterministic_bounded_and_zero_on_the_lattice():
    """Catches a hash that depends on more than the seed, or gradients that are not unit-edge
    (values beyond [-1, 1], non-zero at integer points)."""
    p = np.random.default_rng(0).uniform(-20, 20, (5000, 3))
    a, b = shapes.perlin(p, 4), shapes.perlin(p, 4)
    assert np.array_equal(a, b)
    assert not np.allclose(a, shapes.perlin(p, 5))
    assert np.abs(a).max() <= 1.0 and a.std() > 0.1
    assert np.allclose(shapes.perlin(np.floor(p), 4), 0.0)


def test_field_is_deterministic_from_its_seed(cumulus_grid):
    f, values, origin = cumulus_grid
    again, o2 = shapes.cumulus_field(seed=3, width=24.0, height=9.0).grid(VOXEL)
    assert np.array_equal(values, again) and np.array_equal(origin, o2)
    other, _ = shapes.cumulus_field(seed=4, width=24.0, height=9.0).grid(VOXEL)
    assert other.shape != values.shape or not np.array_equal(other, values)


def _cross_sections(values, origin, voxel, thr=0.3):
    """Area (voxels) above ``thr`` x max density in each z layer, and the layers' heights."""
    inside = values > thr * values.max()
    return inside.sum(axis=(0, 1)), origin[2] + np.arange(values.shape[2]) * voxel


def test_cumulus_has_a_flat_base(cumulus_grid):
    """No density below z = 0, and right above it the cloud is already broad: its footprint one
    voxel above the base is more than half its widest cross-section. A union of spheres (the old
    shapes.cumulus) has a rounded underside whose bottom layer is a few percent of the widest."""
    f, values, origin = cumulus_grid
    area, z = _cross_sections(values, origin, VOXEL)
    assert values[..., z < -0.01].max() == 0.0
    first = np.flatnonzero(area)[0]
    assert z[first] < 0.5
    assert area[first + 1] > 0.5 * area.max()


def test_cumulus_top_has_turrets_at_several_scales(cumulus_grid):
    """The top surface is rough at more than one scale: its height map departs from a smoothed
    copy of itself (small turrets) and the smoothed copy has several separate summits (big
    turrets). Catches the turret noise or the turret generations going missing (a smooth dome)."""
    f, values, origin = cumulus_grid
    inside = values > 0.3 * values.max()
    top = np.where(inside.any(2), inside.shape[2] - np.argmax(inside[..., ::-1], axis=2), 0) * VOXEL
    covered = top > 0
    k = 7  # box blur of about 3 units
    pad = np.pad(top, k // 2, mode="edge")
    smooth = np.mean([pad[i : i + top.shape[0], j : j + top.shape[1]]
                      for i in range(k) for j in range(k)], axis=0)
    rough = (top - smooth)[covered & (np.abs(top - smooth) < 3)].std()
    assert rough > 0.15, rough
    # summits of the smoothed top: local maxima over a 5-voxel window, high up
    win = np.pad(smooth, 2, mode="constant")
    neigh = np.max([win[i : i + top.shape[0], j : j + top.shape[1]]
                    for i in range(5) for j in range(5)], axis=0)
    summits = (smooth >= neigh) & (smooth > 0.5 * smooth.max()) & covered
    assert summits.sum() >= 3, summits.sum()


def test_edges_are_thinned_into_wisps():
    """With wisps the density at the edge is eroded: the thin share of the cloud (below 20 % of
    the peak) grows against the same field without wisps. Catches wisp doing nothing."""
    kw = dict(seed=3, width=16.0, height=6.0)
    solid, _ = shapes.cumulus_field(wisp=0.0, **kw).grid(VOXEL)
    wispy, _ = shapes.cumulus_field(wisp=0.8, **kw).grid(VOXEL)

    def thin_share(v):
        some = v > 0.01 * v.max()
        return ((v < 0.2 * v.max()) & some).sum() / some.sum()

    assert thin_share(wispy) > thin_share(solid) * 1.2


def test_growing_cumulus_builds_turrets_and_drifts_with_the_wind():
    """Time changes the shape, not its scale: the base stays at z = 0 and the base's footprint
    stays, while mass and the top grow (new turrets) and the whole cloud moves with the wind.
    Catches growth by scaling (the base would widen and lift) and a wind that is ignored."""
    f = shapes.cumulus_field(seed=21, width=16.0, height=6.0, growth=10.0, wind=(0.5, 0.0, 0.0))
    lo0, hi0 = f.bounds(10.0)
    lo = np.minimum(lo0 - (5, 0, 0), f.bounds(0.0)[0])
    grids = [f.grid(VOXEL, t, lo, hi0)[0] for t in (0.0, 10.0)]
    a0, a1 = (_cross_sections(g, lo + VOXEL / 2, VOXEL)[0] for g in grids)
    mass = [float(g.sum()) for g in grids]
    tops = [np.flatnonzero(a)[-1] for a in (a0, a1)]
    assert mass[1] > 1.1 * mass[0] and tops[1] > tops[0]
    first = np.flatnonzero(a0)[0]
    assert np.flatnonzero(a1)[0] == first
    assert abs(a1[first + 1] / a0[first + 1] - 1) < 0.25
    x = lo[0] + VOXEL / 2 + np.arange(grids[0].shape[0]) * VOXEL
    cx = [float((g.sum((1, 2)) * x).sum() / g.sum()) for g in grids]
    assert 3.5 < cx[1] - cx[0] < 6.5  # 0.5 units a time unit for 10 units of time


def test_other_makers_give_their_shapes():
    """A deck is wide and thin with gaps; a cumulonimbus is tall, cut flat at the top, with an
    anvil wider than its tower."""
    deck = shapes.stratocumulus_field(seed=1, size=(40.0, 30.0), thickness=3.0, base=5.0)
    v, o = deck.grid(0.6)
    inside = v > 0.2 * v.max()
    z = o[2] + np.arange(v.shape[2]) * 0.6
    occupied = z[inside.any((0, 1))]
    assert occupied.min() >= 4.5 and occupied.max() <= 5.0 + 3.0 * 1.2
    x, y = (o[a] + np.arange(v.shape[a]) * 0.6 for a in (0, 1))
    centre = (np.abs(x)[:, None] < 18) & (np.abs(y)[None, :] < 13)
    cover = inside.any(2)[centre].mean()
    assert 0.45 < cover < 0.95, cover
    cb = shapes.cumulonimbus_field(seed=2, height=40.0)
    v, o = cb.grid(1.5)
    inside = v > 0.2 * v.max()
    z = o[2] + np.arange(v.shape[2]) * 1.5
    assert z[inside.any((0, 1))].max() <= 40.0 * 1.02 + 1.5
    width = inside.any(1).sum(0)  # x extent (voxels) of each z layer
    tower = width[(z > 0.3 * 40) & (z < 0.5 * 40)].max()
    anvil = width[(z > 0.85 * 40) & (z < 0.95 * 40)].max()
    assert anvil > 1.5 * tower, (anvil, tower)


def test_fill_keeps_the_mass_the_count_and_puts_small_metaballs_at_the_edge(cumulus_grid):
    """The metaball fill: about n metaballs; their summed Gaussians carry the grid's mass (within
    5 %) and reproduce the field (mean absolute error a fraction of the mean); the small
    metaballs sit nearer the surface than the big ones. Catches a lost LATTICE_SUM factor
    (mass off by 2x), the small ones double-counting the big ones' tails, and inverted levels."""
    f, values, origin = cumulus_grid
    mb = shapes.fill_grid(values, origin, VOXEL, 3000)
    assert 2700 <= len(mb) <= 3300
    mass = (mb.density * (2 * np.pi) ** 1.5 * mb.sigma**3).sum()
    assert mass == pytest.approx(values.sum() * VOXEL**3, rel=0.05)
    sizes = np.unique(mb.radii)
    assert len(sizes) == 2 and sizes[1] == pytest.approx(2 * sizes[0])
    dens = shapes._sample(values, origin, VOXEL, mb.centers)
    small, big = mb.radii == sizes[0], mb.radii == sizes[1]
    # the big ones fill a good part of the volume (each stands for eight small ones)
    assert 8 * big.sum() > 0.2 * (8 * big.sum() + small.sum()), (big.sum(), small.sum())
    assert np.median(dens[small]) < np.median(dens[big])
    back, o2 = shapes.splat(mb, VOXEL)
    ref = shapes._sample(values, origin, VOXEL, o2 + np.argwhere(back > -1) * VOXEL)
    err = np.abs(back.ravel() - ref).sum() / ref.sum()
    assert err < 0.35, err


def test_splat_of_one_metaball_holds_its_mass():
    mb = cm.Metaballs([[0.3, -0.2, 0.1]], [1.0], density=2.0)
    values, _ = shapes.splat(mb, 0.1)
    assert values.sum() * 0.1**3 == pytest.approx(2.0 * (2 * np.pi) ** 1.5 * 0.5**3, rel=0.01)


def test_fill_rejects_an_empty_grid():
    with pytest.raises(ValueError, match="fill_grid"):
        shapes.fill_grid(np.zeros((4, 4, 4)), np.zeros(3), 1.0, 10)


def test_field_metaballs_are_a_cloud_the_first_pass_lights():
    """End to end on the core: a field's metaballs are lit brighter on the sun's side."""
    f = shapes.cumulus_field(seed=1, width=12.0, height=5.0)
    mb = f.metaballs(1500, voxel=0.4)
    res = cm.first_pass(mb, [cm.DirectionalLight((1.0, 0.0, 0.0))])
    x = mb.centers[:, 0]
    lit = res.parts[0].scalar
    assert lit[x < np.percentile(x, 20)].mean() > 2 * lit[x > np.percentile(x, 80)].mean()


def test_plume_widens_bends_and_boils():
    """The smoke plume widens with height, leans downwind (+x) at the top, and changes with t
    while it stays in place (its billows rise through it). Catches a column (no spread, no bend)
    and a time parameter that does nothing."""
    f = shapes.plume_field(seed=4, height=9.0, radius=0.5, spread=0.16, bend=2.5)
    lo, hi = f.bounds(0.0)
    v0, o = f.grid(0.3, 0.0, lo, hi)
    v1, _ = f.grid(0.3, 6.0, lo, hi)
    z = o[2] + np.arange(v0.shape[2]) * 0.3
    x = o[0] + np.arange(v0.shape[0]) * 0.3
    inside = v0 > 0.1 * v0.max()
    width = inside.any(1).sum(0)
    low, high = (z > 0.5) & (z < 2.5), (z > 6.0) & (z < 8.0)
    assert width[high].mean() > 1.5 * width[low].mean()
    cx = [(v0[..., m].sum((1, 2)) * x).sum() / v0[..., m].sum() for m in (low, high)]
    assert cx[1] - cx[0] > 1.0
    assert np.abs(v1 - v0).sum() > 0.2 * v0.sum()
    assert abs(v1.sum() / v0.sum() - 1) < 0.3
