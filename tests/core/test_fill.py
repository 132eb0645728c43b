"""cloudmatrix.fill: the metaball-object field as Blender polygonises it, and the lattices."""

import numpy as np
import pytest

from cloudmatrix import fill


def _one_by_one(points, el):
    """The field summed element by element, straight from Blender's densfunc (mball_tessellate.cc):
    into the element's space, sweep (capsule x; plane x, y; cube x, y, z) or stretch (ellipsoid)."""
    total = np.zeros(len(points))
    for i in range(len(el)):
        v = (points - el.co[i]) @ el.rotation[i]
        kind = fill.ELEMENT_TYPES[el.types[i]]
        swept = {"CAPSULE": 1, "PLANE": 2, "CUBE": 3}.get(kind, 0)
        for a in range(swept):
            v[:, a] = np.sign(v[:, a]) * np.maximum(np.abs(v[:, a]) - el.size[i, a], 0.0)
        if kind == "ELLIPSOID":
            v = v / el.size[i]
        t = np.clip(1.0 - (v**2).sum(1) / el.radius[i] ** 2, 0.0, None)
        s = min(el.stiffness[i], 10.0)
        total += (-s if el.negative[i] else s) * t**3
    return total


def _mixed_elements(n=60, seed=4):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    return fill.MetaElements(
        co=rng.uniform(-3, 3, (n, 3)),
        radius=rng.uniform(0.5, 1.5, n),
        stiffness=rng.uniform(0.5, 12.0, n),  # above 10: clamped, as Blender does
        negative=rng.random(n) < 0.2,
        types=rng.integers(0, len(fill.ELEMENT_TYPES), n),
        size=rng.uniform(0.2, 2.0, (n, 3)),
        rotation=fill.quaternion_matrices(q),
        threshold=0.6,
    )


def test_hashed_field_equals_the_sum_over_every_element():
    """The spatial hash skips far elements; it must not skip a near one (any type, rotated)."""
    el = _mixed_elements()
    pts = np.random.default_rng(5).uniform(-6, 6, (3000, 3))
    np.testing.assert_allclose(fill.metaball_field(pts, el), _one_by_one(pts, el), atol=1e-9)
    balls = fill.MetaElements.balls(el.co, el.radius, el.stiffness, el.negative)
    np.testing.assert_allclose(fill.metaball_field(pts, balls), _one_by_one(pts, balls), atol=1e-9)


@pytest.mark.parametrize(
    "kind, size, surface",
    [  # radius 2, stiffness 2, threshold 0.6: a lone ball's surface is at 1.15 (Blender draws it)
        ("BALL", (1, 1, 1), (1.150, 1.150, 1.150)),
        ("ELLIPSOID", (1.5, 1.0, 0.3), (1.724, 1.149, 0.345)),
        ("CAPSULE", (1.5, 1.0, 0.3), (2.650, 1.150, 1.150)),
        ("PLANE", (1.5, 1.0, 0.3), (2.650, 2.150, 1.150)),
        ("CUBE", (1.5, 1.0, 0.3), (2.650, 2.150, 1.450)),
    ],
)
def test_lone_element_surface_where_blender_draws_it(kind, size, surface):
    """Half extents of each element type's surface; the figures are the bounds of the mesh Blender
    5.0 polygonises for that element at resolution 0.02 (the Blender test checks it live)."""
    el = fill.MetaElements.balls([(0, 0, 0)], 2.0)
    el.types[:] = fill.ELEMENT_TYPES.index(kind)
    el.size[:] = size
    t = np.linspace(0.0, 3.0, 3001)
    for axis in range(3):
        line = np.zeros((len(t), 3))
        line[:, axis] = t
        inside = fill.metaball_field(line, el) >= el.threshold
        assert t[inside].max() == pytest.approx(surface[axis], abs=0.003), axis


def test_rotated_element_turns_its_fill():
    el = fill.MetaElements.balls([(0, 0, 0)], 2.0)
    el.types[:] = fill.ELEMENT_TYPES.index("CAPSULE")
    el.size[:] = (1.5, 1, 1)
    el.rotation[:] = fill.quaternion_matrices([(np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4))])
    half = np.abs(fill.fill_metaball(el, 0.05)).max(0)
    assert half[1] > 2.5 and half[0] < 1.2  # the capsule now lies along y


def test_negative_element_carves():
    el = fill.MetaElements.balls([(0, 0, 0), (0, 0, 1.2)], [2.0, 1.0], negative=[False, True])
    pts = fill.fill_metaball(el, 0.05)
    axis = pts[np.abs(pts[:, :2]).max(1) < 0.1]
    assert axis[:, 2].max() < 0.75 and axis[:, 2].min() < -1.1  # the top is carved, not the base
    whole = fill.fill_metaball(el.subset([0]), 0.05)
    assert len(pts) < len(whole)


def test_drop_isolated_removes_lone_points_only():
    inside = np.zeros((5, 5, 5), bool)
    inside[1:3, 1:3, 1:3] = True
    inside[4, 4, 4] = True  # a lone cell
    kept = fill.drop_isolated(inside)
    assert kept[1:3, 1:3, 1:3].all() and kept.sum() == 8


def test_metaball_volume_counts_overlaps_once():
    el = fill.MetaElements.balls(np.zeros((10, 3)), 1.0, stiffness=0.6 / 10 / 0.999)
    # ten coincident balls whose summed field reaches the threshold just inside r ~ 0.03
    one = fill.MetaElements.balls([(0, 0, 0)], 2.0)
    assert fill.metaball_volume(one) == pytest.approx(4 / 3 * np.pi * 1.15**3, rel=0.03)
    assert fill.metaball_volume(el) < 0.01


def test_scaled_element_field_follows_its_map():
    """An element of a family member scaled 1.5x: the field is that of a 1.5x larger element."""
    el = fill.MetaElements.balls([(0, 0, 0)], 2.0)
    big = fill.MetaElements.balls([(0, 0, 0)], 3.0)
    el.rotation[:] = 1.5 * np.eye(3)
    pts = np.random.default_rng(2).uniform(-4, 4, (500, 3))
    np.testing.assert_allclose(fill.metaball_field(pts, el), fill.metaball_field(pts, big),
                               atol=1e-12)


def test_lattice_blocks_cover_every_point_once():
    """The fill's field cells are blocks of its lattice: a block layout that skipped or doubled
    a point (odd shapes, a side larger than the lattice) would leave holes or double fields."""
    for shape, side in (((81, 58, 42), 16), ((5, 1, 7), 16), ((17, 16, 33), 4)):
        idx = np.concatenate(fill._lattice_blocks(shape, side))
        np.testing.assert_array_equal(np.sort(idx), np.arange(np.prod(shape)))


def test_fill_on_lattice_blocks_equals_the_hashed_field():
    """fill_metaball evaluates its lattice block by block: the points are those where the hashed
    field (metaball_field without cells) reaches the threshold on the same lattice."""
    el = _mixed_elements()
    sp = 0.21
    pts = fill.fill_metaball(el, sp)
    lo, hi = fill.positive_bounds(el)
    i0, i1 = np.floor(lo / sp).astype(np.int64), np.ceil(hi / sp).astype(np.int64)
    axes = [(np.arange(a, b) + 0.5) * sp for a, b in zip(i0, i1, strict=True)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    inside = (fill.metaball_field(grid, el) >= el.threshold).reshape([len(a) for a in axes])
    np.testing.assert_array_equal(pts, grid[fill.drop_isolated(inside).ravel()])
    assert len(pts) > 500
