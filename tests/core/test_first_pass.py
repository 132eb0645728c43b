"""The first pass: both fast kernels against the paper's loop, and physical properties."""

import importlib
import os

import numpy as np
import pytest

import cloudmatrix as cm
from cloudmatrix import kernels, shapes, sweep

first_pass_module = importlib.import_module("cloudmatrix.first_pass")  # the name is the function's

KERNELS = ["numpy", pytest.param("numba", marks=pytest.mark.skipif(
    not kernels.available(), reason="numba cannot be imported here"))]


@pytest.fixture(params=KERNELS)
def kernel(request):
    """Runs a test once per fast kernel; the choice of the environment comes back after it."""
    kernels.select(request.param)
    yield request.param
    kernels.select(os.environ.get(kernels.ENV_VAR) or "auto")


def assert_same(fast, ref, rtol=1e-9, floor=1e-9):
    """Agreement relative to each value, with a floor at ``floor`` times the largest value."""
    floor = floor * max(float(np.abs(ref).max()), 1e-30)
    err = np.abs(fast - ref) / np.maximum(np.abs(ref), floor)
    assert err.max() <= rtol, f"max relative difference {err.max():.3g}"


def both(mb, lights, kernel, **kw):
    """The fast path on the selected kernel and the reference loop; checks that the kernel asked
    for is the one that ran (a fallback taken silently would test the other kernel twice) and
    that every light's float64 matrix value per metaball and final matrix agree."""
    fast = cm.first_pass(mb, lights, method="fast", **kw)
    ref = cm.first_pass(mb, lights, method="reference", **kw)
    assert fast.kernel == kernel and ref.kernel == "reference"
    for pf, pr in zip(fast.parts, ref.parts, strict=True):
        assert_same(pf.scalar, pr.scalar)
        assert_same(pf.matrix, pr.matrix)
    return fast, ref


def _flat(seed):
    return shapes.box(1500, (8.0, 8.0, 0.6), seed=seed)


def _elongated(seed):
    return shapes.box(1500, (12.0, 1.0, 1.0), seed=seed)


def _mixed_radii(seed):
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(1200, 3)) * 2.0
    return cm.Metaballs(pts, rng.uniform(0.05, 0.8, 1200), extinction=rng.uniform(0.05, 0.9, 1200),
                        albedo=rng.uniform(0.5, 1.0, 1200))


CLOUDS = {
    "random": lambda s: shapes.box(1500, (4.0, 4.0, 4.0), seed=s),
    "cumulus": lambda s: shapes.cumulus(2000, seed=s),
    "flat": _flat,
    "elongated": _elongated,
    "dense": lambda s: shapes.box(1500, (3.0, 3.0, 3.0), seed=s, extinction=0.9),
    "sparse": lambda s: shapes.box(300, (30.0, 30.0, 30.0), seed=s, extinction=0.2),
    "mixed_radii": _mixed_radii,
}

SUN = cm.DirectionalLight((0.3, -0.2, -1.0))
SKY = cm.Ambient(0.3, (0.6, 0.7, 1.0))


@pytest.mark.parametrize("name", sorted(CLOUDS))
def test_fast_matches_reference(name, kernel):
    mb = CLOUDS[name](1)
    fast, ref = both(mb, [SUN], kernel, ambient=SKY, scale=0.5)
    assert_same(fast.intensity, ref.intensity)
    assert_same(fast.ambient, ref.ambient)
    if kernel == "numpy":
        assert fast.parts[0].n_batches < len(mb)  # really batched
    else:
        assert fast.parts[0].n_batches == len(mb)  # the loop itself, one metaball a step


@pytest.mark.parametrize("name", ["cumulus", "dense", "mixed_radii"])
def test_sharp_sky_matches_reference(name, kernel):
    """``sky_order_softness=0`` sweeps the sky in the sharp order under a soft sun (the sharp
    kernel in reverse): it must equal the loop as well (catches the sky's soft depth not
    reaching a kernel, or reaching only one)."""
    mb = CLOUDS[name](2)
    fast, ref = both(mb, [SUN], kernel, ambient=SKY, scale=0.5, sky_order_softness=0.0)
    assert_same(fast.ambient, ref.ambient)
    soft = cm.first_pass(mb, [SUN], ambient=SKY, scale=0.5).ambient
    assert np.abs(soft - fast.ambient).max() > 1e-3 * np.abs(soft).max()  # really sharp


@pytest.mark.parametrize("direction", [(0, 0, -1), (1, 0, 0), (0, -1, 0), (-1, -1, -1)])
def test_lights_along_axes(direction, kernel):
    mb = shapes.box(800, seed=4)
    fast, ref = both(mb, [cm.DirectionalLight(direction)], kernel, ambient=SKY)
    assert_same(fast.intensity, ref.intensity)
    assert np.isfinite(fast.intensity).all()


def test_several_lights_and_point_light_inside(kernel):
    mb = shapes.box(1000, seed=2)
    lights = [SUN, cm.DirectionalLight((-1, 0.2, 0.1), 0.5, (1.0, 0.5, 0.2)),
              cm.PointLight((0.1, 0.2, 0.0), 4.0, (0.8, 0.8, 1.0))]
    fast, ref = both(mb, lights, kernel, ambient=SKY, direct=True)
    assert_same(fast.intensity, ref.intensity)
    for pf, pr in zip(fast.parts, ref.parts, strict=True):
        assert_same(pf.rgb, pr.rgb)


def test_sky_without_a_sun_matches_reference(kernel):
    """The sky swept from above on its own layout (no sun, or only a point light): a kernel that
    swept it in the wrong direction or reused the point light's matrix would differ."""
    mb = shapes.cumulus(1500, seed=6)
    fast, ref = both(mb, [], kernel, ambient=SKY, scale=0.5)
    assert_same(fast.ambient, ref.ambient)
    fast, ref = both(mb, [cm.PointLight((0.0, 0.0, 2.0), 3.0)], kernel, ambient=SKY, direct=True)
    assert_same(fast.intensity, ref.intensity)
    assert_same(fast.parts[0].direct, ref.parts[0].direct)


def test_stencils_follow_ring_factor_and_scale_on_a_relit_cloud(kernel):
    """The same cloud lit again with another ring, scale or sun: stencils kept from the last
    frame (the class tables' cache) must not be reused where the ring or radii differ, and a
    reused one must take the new matrix width."""
    mb = shapes.cumulus(800, seed=7)
    for ring, scale, sun in ((0.1, 0.5, SUN), (0.6, 0.5, SUN), (0.6, 0.7, SUN),
                             (0.6, 0.7, cm.DirectionalLight((1.0, 0.2, -0.1)))):
        fast, ref = both(mb, [sun], kernel, ambient=SKY, ring_factor=ring, scale=scale)
        assert_same(fast.intensity, ref.intensity)


def test_a_turned_sun_reuses_the_class_rows_and_gets_the_same_tables():
    """A sun turned by a degree meets a new set of stencil classes, mostly seen before: the set
    is assembled from each class's cached row. It must equal the set built with no cache, to the
    bit (catches a row that depends on the other classes of its set, e.g. weights normalised by
    numpy's pairwise sum over rows padded to the set's width, and a row filed under the wrong
    class); and a set missed with rows of other sizes in the cache must take the right ones."""
    from cloudmatrix import layout, sweep

    mb = shapes.cumulus(3000, seed=3)
    cached = {}
    for deg in (0.0, 1.0, 2.0, 40.0):
        a = np.radians(deg)
        sun = cm.DirectionalLight((0.35 * np.cos(a) - 0.25 * np.sin(a),
                                   0.35 * np.sin(a) + 0.25 * np.cos(a), -1.0))
        lay = layout.make_layout(mb.centers, mb.radii, sun, 0.05, 0.3, 0.1)
        cached[deg] = sweep._class_tables(lay)
        sweep._STENCILS.clear()
        sweep._CLASS_ROWS.clear()
        fresh = sweep._class_tables(lay)
        if deg == 2.0:
            sweep._class_tables(layout.make_layout(mb.centers, 1.7 * mb.radii, sun, 0.05,
                                                   0.3, 0.1))  # other radii: other rows
        assert np.array_equal(cached[deg][0], fresh[0])
        for got, want in zip(cached[deg][1], fresh[1], strict=True):
            assert np.array_equal(got, want)


def test_a_layouts_tables_are_kept_per_class_set():
    """A first pass asks for a layout's stencil tables three times (its plan, its footprint
    area, its overlap), so ``sweep.layout_tables`` keeps them on the layout, per class set: the
    fixed sky's layouts ask with the union of their four sets, a sun's with its own. Catches a
    memo keyed on the layout alone, which hands one set's class indices to the other (every
    stencil wrong), and kept tables that differ from fresh ones."""
    from cloudmatrix import layout, sweep

    mb = shapes.cumulus(2000, seed=4)
    lay, other = (layout.make_layout(mb.centers, mb.radii, cm.DirectionalLight(d), 0.05, 0.3,
                                     0.1) for d in ((0.35, 0.25, -1.0), (-0.6, 0.3, -0.5)))
    union = np.unique(np.concatenate([sweep.class_codes(lay), sweep.class_codes(other)]))
    assert len(union) > len(sweep.class_codes(lay))
    own, shared = sweep.layout_tables(lay), sweep.layout_tables(lay, union)
    assert sweep.layout_tables(lay) is own and sweep.layout_tables(lay, union) is shared
    assert not np.array_equal(own[0], shared[0])  # the class indices differ between the sets
    for kept, codes in ((own, None), (shared, union)):
        fresh = sweep._class_tables(lay, codes)
        np.testing.assert_array_equal(kept[0], fresh[0])
        for got, want in zip(kept[1], fresh[1], strict=True):
            np.testing.assert_array_equal(got, want)


def test_tiny_footprints_and_huge_scale_factor(kernel):
    mb = shapes.box(600, seed=5)
    fast, ref = both(mb, [SUN], kernel, ambient=SKY, scale=0.01)  # footprints below one element
    assert fast.matrix_shape[0] * fast.matrix_shape[1] < 200
    assert_same(fast.intensity, ref.intensity)
    fast, ref = both(mb, [SUN], kernel, scale=3.0)
    assert_same(fast.intensity, ref.intensity)


def test_column_darkens_toward_far_side():
    mb = shapes.column(40)  # along +z; the sun shines down from above
    res = cm.first_pass(mb, [cm.DirectionalLight((0, 0, -1))])
    along_light = res.intensity[::-1, 0]  # top first
    assert np.all(np.diff(along_light) < 0)
    assert along_light[0] < 1.0 and along_light[-1] > 0.0


def test_single_metaball_is_eq3_on_a_uniform_matrix():
    mb = cm.Metaballs([[0.0, 0.0, 0.0]], [1.0], extinction=0.3, albedo=0.8)
    res = cm.first_pass(mb, [SUN], forward_fraction=0.5)
    assert res.intensity[0, 0] == pytest.approx(0.7 + 0.3 * 0.8 * 0.5, rel=1e-6)


def test_empty_cloud():
    mb = cm.Metaballs(np.zeros((0, 3)), np.zeros(0))
    res = cm.first_pass(mb, [SUN], ambient=SKY)
    assert res.intensity.shape == (0, 3) and res.ambient.shape == (0, 3)


def test_shuffling_changes_only_the_order():
    mb = shapes.cumulus(1500, seed=3)
    base = cm.first_pass(mb, [SUN], ambient=SKY).intensity
    perm = np.random.default_rng(0).permutation(len(mb))
    shuffled = cm.first_pass(mb.subset(perm), [SUN], ambient=SKY).intensity
    np.testing.assert_array_equal(shuffled, base[perm])


def test_coincident_metaballs_are_defined_and_order_free():
    c = np.array([[0.0, 0.0, 0.0]] * 3 + [[0.1, 0.0, -0.5]])
    mb = cm.Metaballs(c, [0.5, 0.5, 0.5, 0.5])
    a = cm.first_pass(mb, [SUN]).intensity[:, 0]
    b = cm.first_pass(mb.subset([2, 0, 3, 1]), [SUN]).intensity[:, 0]
    assert np.isfinite(a).all()
    np.testing.assert_allclose(np.sort(a), np.sort(b))
    # Soft order: duplicates at one depth see none of each other (whichever the sort puts
    # first), and the metaball behind them sees all three.
    np.testing.assert_allclose(a[:3], a[0], rtol=1e-6)
    assert a[3] < a[0] - 0.2
    sharp = cm.first_pass(mb, [SUN], order_softness=0.0).intensity[:, 0]
    assert len(np.unique(sharp[:3])) == 3  # the paper's sharp order: the sort decides


def test_moving_the_cloud_changes_nothing():
    mb = shapes.cumulus(1500, seed=4)
    base = cm.first_pass(mb, [SUN], ambient=SKY, scale=0.5).intensity
    moved = cm.first_pass(mb.translated((123.4567, -87.654, 31.25)), [SUN], ambient=SKY,
                          scale=0.5).intensity
    np.testing.assert_allclose(moved, base, rtol=1e-5, atol=1e-6)


def test_results_bounded_by_incident_light():
    mb = shapes.cumulus(2000, seed=5, extinction=0.05, albedo=1.0)
    sun = cm.DirectionalLight((0, 0.3, -1), 2.0, (1.0, 0.9, 0.7))
    sky = cm.Ambient(0.8, (0.5, 0.6, 1.0))
    res = cm.first_pass(mb, [sun], ambient=sky, forward_fraction=1.0)
    assert (res.parts[0].rgb <= sun.rgb + 1e-6).all()
    lum = cm.optics.luminance(res.intensity)
    assert lum.max() <= max(sun.strength, sky.strength) + 1e-5
    assert (res.intensity >= 0).all()


def test_weaker_light_cannot_brighten_what_a_stronger_lit():
    mb = shapes.box(800, seed=6)
    strong = cm.DirectionalLight((0, 0, -1), 1.0)
    weak_same_way = cm.DirectionalLight((0, 0, -1), 0.4)
    one = cm.first_pass(mb, [strong]).intensity
    two = cm.first_pass(mb, [weak_same_way, strong]).intensity
    np.testing.assert_allclose(two, one, atol=1e-7)
    # from below, the weak light does reach the shaded underside
    below = cm.first_pass(mb, [strong, cm.DirectionalLight((0, 0, 1), 0.4)]).intensity
    low = mb.centers[:, 2] < -1.5
    assert (below[low, 0] >= one[low, 0]).all() and below[low, 0].mean() > one[low, 0].mean()


def test_ambient_fills_the_far_side():
    mb = shapes.box(1500, (4, 4, 4), seed=7, extinction=0.6)
    sun = cm.DirectionalLight((0, 0, -1))
    no_sky = cm.first_pass(mb, [sun]).intensity[:, 0]
    sky = cm.first_pass(mb, [sun], ambient=cm.Ambient(0.3)).intensity[:, 0]
    bottom = mb.centers[:, 2] < -1.5
    assert sky[bottom].mean() > no_sky[bottom].mean() + 0.05
    assert (sky >= no_sky - 1e-7).all()


def test_ambient_without_sun_sweeps_from_above():
    mb = shapes.box(800, seed=8)
    res = cm.first_pass(mb, [], ambient=cm.Ambient(0.5))
    top = mb.centers[:, 2] > 1.5
    bottom = mb.centers[:, 2] < -1.5
    assert res.intensity[top, 0].mean() > res.intensity[bottom, 0].mean()
    assert res.intensity.max() <= 0.5 + 1e-6


def test_point_light_falls_off_with_distance_and_shadow():
    mb = shapes.box(1000, seed=9, extinction=0.5)
    bulb = cm.PointLight((0.0, 0.0, 0.0), 1.0)
    res = cm.first_pass(mb, [bulb])
    d = np.linalg.norm(mb.centers, axis=1)
    near, far = d < 0.8, d > 1.8
    assert res.intensity[near, 0].mean() > 5 * res.intensity[far, 0].mean()
    assert res.matrix_shape[0] == 6 * res.matrix_shape[1]  # six stacked cube faces


def test_pixel_size_sets_the_matrix_resolution():
    mb = shapes.box(500, (4, 4, 4), seed=10)
    a = cm.first_pass(mb, [cm.DirectionalLight((0, 0, -1))], pixel_size=0.1)
    b = cm.first_pass(mb, [cm.DirectionalLight((0, 0, -1))], pixel_size=0.1, scale=0.5)
    assert a.element_size == pytest.approx(0.1) and b.element_size == pytest.approx(0.2)
    # 4 units / element size, plus a margin of one read radius (in elements) on each side
    assert 1.6 < a.matrix_shape[0] / b.matrix_shape[0] < 2.0


def test_result_exposes_parts_matrices_and_timings():
    mb = shapes.box(300, seed=11)
    res = cm.first_pass(mb, [SUN], ambient=SKY)
    part = res.parts[0]
    assert part.matrix.shape == res.matrix_shape
    assert part.scalar.shape == (300,) and part.rgb.dtype == np.float32
    assert res.intensity.dtype == np.float32 and res.intensity.shape == (300, 3)
    assert {"total", "setup", "sweep", "ambient"} <= set(res.timings)
    np.testing.assert_allclose(res.intensity, part.rgb + res.ambient, rtol=1e-6)


def test_sub_element_motion_changes_shadow_smoothly():
    """A blocker gliding across a shadowed metaball darkens it gradually, not in one jump."""
    sun = cm.DirectionalLight((0, 0, -1))
    elem = 0.1
    lit = []
    for x in np.arange(0.0, 1.2001, 0.05):  # the blocker slides 12 elements sideways
        mb = cm.Metaballs([[x, 0.0, 1.0], [0.0, 0.0, 0.0], [3.0, 3.0, 0.0]], [0.3, 0.3, 0.3],
                          extinction=0.8)
        lit.append(cm.first_pass(mb, [sun], pixel_size=elem).intensity[1, 0])
    lit = np.array(lit)
    total = lit.max() - lit.min()
    assert total > 0.1  # the blocker really casts a shadow
    # No step of half an element may carry more than 15 % of the whole change (footprints
    # snapped to whole elements jumped once per element: 21 % steps).
    assert np.abs(np.diff(lit)).max() < 0.15 * total


def test_unscattered_beam_matches_reference_and_is_beer_lambert_on_a_column(kernel):
    mb = CLOUDS["cumulus"](2)
    fast, ref = both(mb, [SUN], kernel, ambient=SKY, direct=True, scale=0.5)
    assert_same(fast.parts[0].direct, ref.parts[0].direct)
    assert_same(fast.ambient, ref.ambient)
    fast = cm.first_pass(mb, [SUN], direct=True, scale=0.5)
    assert_same(fast.intensity, cm.first_pass(mb, [SUN], scale=0.5).intensity)
    assert (fast.parts[0].direct <= fast.parts[0].rgb + 1e-7).all()
    col = shapes.column(10, extinction=0.3)
    beam = cm.first_pass(col, [cm.DirectionalLight((0, 0, -1))], direct=True).parts[0].direct
    down = beam[::-1, 0]
    assert down[0] == pytest.approx(0.7, rel=1e-6)  # Beer-Lambert through one metaball (float32)
    # Each further metaball passes 70 % of its footprint; the anti-aliased rim keeps a little
    # more, so the ratio creeps up but stays near 0.7.
    assert (0.7 < down[1:] / down[:-1]).all() and (down[1:] / down[:-1] < 0.76).all()


def test_sample_depth_takes_the_light_arriving_at_each_metaball(kernel):
    mb = CLOUDS["cumulus"](3)
    after = cm.first_pass(mb, [SUN], scale=0.5, direct=True)
    arriving, ref = both(mb, [SUN], kernel, scale=0.5, direct=True, sample_depth=0.0)
    assert_same(arriving.intensity, ref.intensity)
    assert_same(arriving.parts[0].direct, ref.parts[0].direct)
    assert (arriving.intensity >= after.intensity - 1e-9).all()
    col = shapes.column(5, extinction=0.3)
    beam = cm.first_pass(col, [cm.DirectionalLight((0, 0, -1))], direct=True,
                         sample_depth=0.0).parts[0].direct[::-1, 0]
    assert beam[0] == pytest.approx(1.0, rel=1e-6)  # the first metaball sees the full sun
    with pytest.raises(ValueError, match="sample_depth"):
        cm.first_pass(col, [SUN], sample_depth=1.5)


def test_layout_projection_without_blas_equals_the_matrix_product():
    """The layouts project the centres term by term (OpenBLAS threads an (N, 3) @ (3,) product
    and its worker then spins beside the fixed sky's thread): the same numbers as ``@`` to
    rounding, for every axis (catches a component taken from the wrong column)."""
    from cloudmatrix import layout

    rng = np.random.default_rng(7)
    centers = rng.normal(size=(5000, 3)) * 10.0
    for axis in (rng.normal(size=3), np.array([0.0, 0.0, -1.0]), np.array([1.0, -2.0, 0.5])):
        np.testing.assert_allclose(layout._project(centers, axis), centers @ axis,
                                   rtol=1e-12, atol=1e-12 * np.abs(centers).max())


@pytest.mark.parametrize("order_softness", [0.25, 0.0])
def test_beam_only_sweep_reads_no_ring_and_matches_reference(order_softness, kernel,
                                                            monkeypatch):
    """forward_fraction=0 (the shipped suns' sweep): no S_p, so the kernels read the footprint
    only (catches a beam-only sweep still gathering its ring, or a second matrix swept for
    ``direct``), and the result is the loop's; the light is the beam."""
    mb = CLOUDS["mixed_radii"](4)
    kw = dict(scale=0.5, forward_fraction=0.0, direct=True, exact_mass=True, own_layer=True,
              order_softness=order_softness)
    fast, ref = both(mb, [SUN], kernel, **kw)
    assert_same(fast.parts[0].direct, ref.parts[0].direct)
    np.testing.assert_array_equal(fast.parts[0].direct, fast.parts[0].rgb)
    layout = fast.parts[0].layout
    _cls, tables = sweep.layout_tables(layout)
    n_fp, n_disc = tables[3], tables[4]
    assert (n_disc > n_fp).any()  # the ring exists: the layout still has one
    trans, scatter = np.full(len(mb), 0.5), np.zeros(len(mb))
    if kernel == "numba":
        plan = sweep.LoopPlan(layout, trans, scatter, kernels._loop())
        np.testing.assert_array_equal(plan.n_read, n_fp)
    else:
        plan = sweep.FastPlan(layout, trans, scatter)
        assert all(rw == ww for _a, _b, rw, ww in plan.batches)
    lit = sweep.FastPlan(layout, trans, np.full(len(mb), 0.1))  # S_p > 0: the ring is read
    assert any(rw > ww for _a, _b, rw, ww in lit.batches)
    # the light arriving at each metaball (sample_depth < 1): from the one matrix's sweep where
    # the kernel gives it (the soft order), else from the beam swept beside it: the loop's
    halfway, ref = both(mb, [SUN], kernel, **kw, sample_depth=0.5)
    assert_same(halfway.parts[0].direct, ref.parts[0].direct)
    np.testing.assert_allclose(halfway.parts[0].direct, halfway.parts[0].rgb, rtol=1e-6)
    assert (halfway.parts[0].rgb >= fast.parts[0].rgb - 1e-7).all()
    swept = []  # the sun's sweeps: with a second matrix (the beam) or without
    run = first_pass_module._Sweeper.run
    monkeypatch.setattr(first_pass_module._Sweeper, "run", lambda self, matrix, *a, **k: (
        swept.append(k.get("direct") is not None), run(self, matrix, *a, **k))[1])
    for depth in (1.0, 0.5):
        cm.first_pass(mb, [SUN], method="fast", **kw, sample_depth=depth)
    assert swept == [False, order_softness == 0.0]  # the sharp order's arriving: the beam's


@pytest.mark.parametrize("sky_axes", ["fixed", "sun"])
def test_sky_forward_fraction_is_honoured_apart_from_the_suns(sky_axes, kernel):
    """The sky's sweeps take ``sky_forward_fraction``, the suns' ``forward_fraction``: the suns'
    beam alone with the sky's forward share gives the beam-only suns' light and the sky of a
    first pass whose suns scatter forward (the shipped preset; catches the sky taking the
    suns' fraction, as it did before the keyword)."""
    mb = CLOUDS["cumulus"](5)
    kw = dict(scale=0.5, exact_mass=True, own_layer=True, sky="transmitted", sky_axes=sky_axes,
              direct=True)
    sky_r = 0.5
    both_own = cm.first_pass(mb, [SUN], ambient=SKY, forward_fraction=0.0,
                             sky_forward_fraction=sky_r, **kw)
    beam_suns = cm.first_pass(mb, [SUN], ambient=SKY, forward_fraction=0.0, **kw)
    scattering = cm.first_pass(mb, [SUN], ambient=SKY, forward_fraction=sky_r, **kw)
    assert both_own.forward_fraction == 0.0 and both_own.sky_forward_fraction == sky_r
    assert_same(both_own.ambient, scattering.ambient)
    assert_same(both_own.parts[0].rgb, beam_suns.parts[0].rgb)
    assert_same(both_own.parts[0].direct, scattering.parts[0].direct)
    # the sky's share matters: without it the sky is darker inside the cloud
    assert beam_suns.ambient.sum() < 0.95 * both_own.ambient.sum()
    assert both_own.parts[0].rgb.sum() < 0.95 * scattering.parts[0].rgb.sum()
    ref = cm.first_pass(mb, [SUN], ambient=SKY, forward_fraction=0.0, sky_forward_fraction=sky_r,
                        method="reference", **kw)
    assert_same(both_own.ambient, ref.ambient)
    with pytest.raises(ValueError, match="sky_forward_fraction = 1.5"):
        cm.first_pass(mb, [SUN], ambient=SKY, sky_forward_fraction=1.5)
