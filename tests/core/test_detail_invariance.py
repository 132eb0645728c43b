"""The same medium at two levels of detail must be lit alike (issue 11 item 3).

The add-on's budget test (tests/blender/test_sources.py, test_render_does_not_depend_on_the_budget)
found the finer fill of a cloud rendered darker; the core compositor, fed the cloud's own
attributes, renders the same difference as EEVEE, so it is in the light the first pass gives
each metaball (docs/sources.md, *The same cloud at budgets 1 000 and 8 000*). These tests pin
that without Blender: a uniform medium filled on lattices of two spacings (radius = spacing,
the fill's rule; the mass is the same), lit by the physical first pass at the add-on's matrix
resolution for the budget test's camera (pixel size 0.108, Scale Factor 0.5).
"""

import functools
import os

import numpy as np
import pytest

import cloudmatrix as cm

DENSITY = 1.5  # extinction per unit
PIXEL_SIZE, SCALE = 0.108, 0.5  # the add-on's matrix for the budget test's 80 x 60 camera
#: the split model's first pass (the shipped one's sweep, without the multiple-scattering solve
#: these tests do not look at), which has first_pass's detail fix (exact mass, own layer;
#: docs/algorithm.md, "The light and the metaball size")
DETAIL_FIX = cm.presets.SPLIT_FIRST_PASS
#: the shipped model without it (the paper's Eq. 3 and its sample)
WITHOUT_FIX = {**DETAIL_FIX, "exact_mass": False, "own_layer": False}


def _lattice(spacing, inside):
    """Metaballs of radius ``spacing`` on a lattice of that spacing over [-2, 2]^3 where
    ``inside`` (points -> bool), each carrying DENSITY x spacing^3 of medium."""
    ax = np.arange(-2 + spacing / 2, 2, spacing)
    c = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
    c = c[inside(c)]
    r = np.full(len(c), spacing)
    peak = DENSITY * spacing**3 / ((2 * np.pi) ** 1.5 * (r / 2) ** 3)
    return cm.Metaballs(c, r, density=peak, albedo=0.99)


def _lit(mb, sun):
    return cm.first_pass(mb, [sun], pixel_size=PIXEL_SIZE, scale=SCALE,
                         **DETAIL_FIX)


def _beam_at_depth(spacing, depth, **kw):
    """Unscattered beam (1 = the sun) ``depth`` below the slab's top (sun straight down), away
    from the sides: the layers' mean beams at their centres, interpolated in log."""
    beam, centre_depth, _, _ = _layer_beams(spacing, **kw)
    return float(np.exp(np.interp(depth, centre_depth, np.log(beam))))


def test_light_through_a_slab_does_not_depend_on_the_spacing():
    """The unscattered beam one unit into a uniform slab (optical depth 1.5): the same with
    metaballs of radius 0.5 and 0.25 (10 %), and Beer-Lambert's (10 %). Catches a sweep whose
    per-metaball attenuation does not add up to the medium's optical depth at every metaball
    size: before the fix 0.282 and 0.185 (exp(-1.5) = 0.223): a metaball saw none of its own
    layer and the quantised footprint's area changed the optical depth the matrix carried
    (docs/algorithm.md, "The light and the metaball size")."""
    coarse, fine = _beam_at_depth(0.5, 1.0), _beam_at_depth(0.25, 1.0)
    assert coarse == pytest.approx(fine, rel=0.1), (coarse, fine, np.exp(-DENSITY))
    assert fine == pytest.approx(np.exp(-DENSITY), rel=0.1), (fine, np.exp(-DENSITY))


def _layer_beams(spacing, **kw):
    """Mean unscattered beam per lattice layer (top first) of the slab's middle, sun straight
    down its columns, and each layer's centre depth below the top."""
    mb = _lattice(spacing, lambda c: np.ones(len(c), bool))
    res = cm.first_pass(mb, [cm.DirectionalLight((0, 0, -1))], pixel_size=PIXEL_SIZE,
                        scale=SCALE, **{**DETAIL_FIX, **kw})
    z = mb.centers[:, 2]
    core = (np.abs(mb.centers[:, :2]) < 1).all(1)
    layers = np.unique(z)[::-1]
    beam = np.array([res.parts[0].direct[core & (z == zz), 0].mean() for zz in layers])
    return beam, 2.0 - layers, res, mb


@pytest.mark.parametrize("spacing, factor", [(0.25, 2.5), (0.5, 6.0)])
def test_light_never_grows_down_a_column(spacing, factor):
    """A sun straight down a dense lattice's columns (optical depth 6 top to bottom): the beam
    falls layer by layer and ends within ``factor`` of Beer-Lambert at the deepest centre.
    Catches the soft order reapplying a nearer writer's brightening as a ratio without a bound:
    down the columns it compounded until the light grew with depth (spacing 0.25: 0.10 at depth
    2, 0.58 at the bottom, exact 0.002; spacing 0.5: 0.089 at the bottom, exact 0.004). The
    coarse lattice's remaining excess (4.6x) is the spacing dependence pinned below."""
    beam, depth, _, _ = _layer_beams(spacing)
    exact = np.exp(-DENSITY * depth[-1])
    assert (np.diff(beam) <= 1e-6).all(), beam.round(3)
    assert beam[-1] < factor * exact, (beam[-1], exact)


@pytest.mark.parametrize("kernel", ["numpy", pytest.param("numba", marks=pytest.mark.skipif(
    not cm.kernels.available(), reason="numba cannot be imported here"))])
def test_column_write_bound_matches_the_reference_loop(kernel):
    """The soft write's bound (sweep.SOFT_MAX_WRITE) binds on this slab; the numba kernel and the
    NumPy path must bound it as the reference loop does (the float64 light per metaball and the final matrix, 1e-9 of the incident light).
    The reference with the same kernel: its own-layer term is the kernel's (numba's takes each
    pair's shares in float32, 8.9e-9 relative apart from NumPy's here)."""
    cm.kernels.select(kernel)
    try:
        _, _, fast, mb = _layer_beams(0.25)
        ref = cm.first_pass(mb, [cm.DirectionalLight((0, 0, -1))], pixel_size=PIXEL_SIZE,
                            scale=SCALE, method="reference", **DETAIL_FIX)
    finally:
        cm.kernels.select(os.environ.get(cm.kernels.ENV_VAR) or "auto")
    assert fast.kernel == kernel
    # atol 1e-10 of the incident light: the soft kernel's log domain rounds to ~1e-9 relative
    # (4e-11 absolute here) where the light has fallen to a few percent
    np.testing.assert_allclose(fast.parts[0].scalar, ref.parts[0].scalar, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(fast.parts[0].matrix, ref.parts[0].matrix, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("spacing", [0.25, 0.5])
def test_the_top_layer_is_lit_as_deep_as_its_centre(spacing):
    """The slab's top layer of metaballs: the beam equals exp(-density x centre depth) within
    5 % (now 0.841 / 0.689 at spacing 0.25 / 0.5, exact 0.829 / 0.687). Catches the first of
    the two causes of the spacing dependence: each metaball saw none of its equal-depth
    neighbours (the soft order), whose Gaussians put half their column above its centre, so
    the top layer got exp(-density spacing / pi) whatever its overlap (0.887 / 0.788)."""
    beam, depth, _, _ = _layer_beams(spacing)
    assert beam[0] == pytest.approx(np.exp(-DENSITY * depth[0]), rel=0.05)


@pytest.mark.parametrize("spacing", [0.25, 0.5])
def test_the_first_layers_follow_beer_lambert(spacing):
    """The beam at the centres of the slab's layers down to optical depth 2 is Beer-Lambert's
    within 12 %. Catches the second cause: the quantised footprint's area set the optical
    depth a layer put on the matrix (radius 1.16 elements drawn as 1.25: +17 % area, so a
    layer's optical depth 0.45 instead of 0.375 at spacing 0.25). Errors before: -19 % / +33 %
    at spacing 0.25 / 0.5; with the own layer alone (``exact_mass=False``) -24 % / +17 %, with
    the exact mass alone (``own_layer=False``) +15 % / +24 %; with both within 10 %."""
    beam, depth, _, _ = _layer_beams(spacing)
    near = DENSITY * depth <= 2.0
    np.testing.assert_allclose(beam[near], np.exp(-DENSITY * depth[near]), rtol=0.12)


def _face_brightness(spacing, model=None):
    """Mean colour of the middle of the slab's sunlit top face seen from 45 degrees above (alpha
    1 there: no edge in the window), the sun behind the camera's shoulder."""
    mb = _lattice(spacing, lambda c: np.ones(len(c), bool))
    sun = cm.DirectionalLight((0.5, 0.5, -1.0))
    res = _lit(mb, sun) if model is None else cm.first_pass(
        mb, [sun], pixel_size=PIXEL_SIZE, scale=SCALE, **model)
    cam = cm.Camera((0, -8, 8), (0, 0, 0), fov_deg=20, width=48, height=48)
    img = cm.composite(mb, res, cam, phase=cm.presets.SPLIT_PHASE)
    window = img[16:32, 16:32]
    return float(window[..., :3].mean()), float(window[..., 3].min())


def test_a_slab_renders_alike_at_two_spacings():
    """The slab's top face rendered by the core compositor with the split model at lattice
    spacing 0.5 and 0.25 (the shipped multiple-scattering model: tests/core/
    test_multiple_scattering.py): the same mean brightness within 3 % (the budget test's criterion).
    Before the detail fix the finer lattice rendered 3.8 % darker (0.2588 -> 0.2488); now
    0.2370 -> 0.2327 (-1.8 %)."""
    (b1, a1), (b2, a2) = _face_brightness(0.5), _face_brightness(0.25)
    assert min(a1, a2) > 0.99  # the window sees the face only
    assert b2 == pytest.approx(b1, rel=0.03), (b1, b2)


def test_without_the_fix_a_slab_renders_darker_at_the_finer_spacing():
    """The same face without the detail fix: the finer lattice renders more than 3 % darker
    (0.2588 -> 0.2488, -3.8 %). Keeps the test above honest: it would pass on any model that
    does not depend on the spacing here, and this one does."""
    (b1, _), (b2, _) = _face_brightness(0.5, WITHOUT_FIX), _face_brightness(0.25, WITHOUT_FIX)
    assert b2 < 0.97 * b1, (b1, b2)


def _dense_cluster():
    """Eight heavily overlapping dense metaballs (what Convert makes of a 1-unit sphere mesh at
    the default look: radius 0.448, peak optical depth ~10 each, centres within 0.17), two
    layers 0.14 apart along z."""
    c = np.array([(x, y, z) for x in (-0.15, 0.15) for y in (-0.09, 0.09) for z in (-0.07, 0.07)])
    return cm.Metaballs(c, np.full(8, 0.448), density=np.full(8, 18.41), albedo=0.99)


@pytest.mark.parametrize("fix", [False, True])
def test_a_dense_cluster_is_brightest_toward_the_sun(fix):
    """The sun straight down on the dense cluster: its upper layer must get more light than its
    lower one (now 0.128 against 0.048; without the fix 0.51 / 0.30). Catches the own layer's
    hidden depth summed as optical depth, which the matrix's footprint mean of transmittances
    never shows a dense write as (top 0.0027, bottom 0.0068; tests/blender/test_lighting.py's
    point-light sphere found it: docs/algorithm.md, "The light and the metaball size")."""
    mb = _dense_cluster()
    model = DETAIL_FIX if fix else WITHOUT_FIX
    res = cm.first_pass(mb, [cm.DirectionalLight((0, 0, -1))], pixel_size=0.1266, scale=0.5,
                        **model)
    light = res.parts[0].scalar
    top, bottom = mb.centers[:, 2] > 0, mb.centers[:, 2] < 0
    assert light[top].mean() > light[bottom].mean(), (light[top], light[bottom])


#: the Blender budget test's scene (tests/blender/test_sources.py, its mesh case): the default
#: camera 12 units away at 80 x 60 pixels (pixel 0.108 at the cloud), its sun and default world
_BUDGET_CAMERA = cm.Camera((0, -12, 0), (0, 0, 0), fov_deg=39.6, width=80, height=60)
_BUDGET_SUN = cm.DirectionalLight((-2 / 3, 1 / 3, -2 / 3), intensity=0.0796)
_BUDGET_SKY = cm.Ambient(1.0, (0.0509,) * 3)
#: Convert's Density for the budget test's UV sphere (no material: budget.default_density)
SPHERE_DENSITY = 5.76


def _fitted_sphere(count, density, radius=2.0, skin=False, pixel=0.108):
    """A sphere mesh's cloud as the mesh reader makes it with Density: the two-level occupancy
    fill at about ``count`` metaballs (``skin``: with the skin of a camera whose pixel is
    ``pixel`` at the sphere, ``_skin_sphere_fill``; without, the budget's fill as without a
    camera), kept inside the surface
    (``fill.fit_to_surface``; the sphere's nearest surface point is radial), each carrying
    ``density`` x its cell."""
    from test_adaptive_fill import _sphere_fill

    c, v, r = _skin_sphere_fill(count, radius, pixel) if skin else _sphere_fill(radius, count)
    sigma = r / 2
    tau = cm.budget.cell_peak_density(density * v, r, 1.0) * sigma * np.sqrt(2 * np.pi)
    dist = np.linalg.norm(c, axis=1)
    depth, f = cm.fill.fit_to_surface(radius - dist, sigma, tau)
    c = c / dist[:, None] * (radius - depth)[:, None]
    r, v = r * f, v / f**3
    return cm.Metaballs(c, r, density=cm.budget.cell_peak_density(density * v, r, 1.0),
                        albedo=0.99)


def _sphere_blocks(radius, spacing):
    """The two-level occupancy fill of a sphere at ``spacing`` (test_adaptive_fill's
    ``_sphere_fill``, one spacing): (count, (centres, share, side))."""
    i0 = np.floor(-radius / spacing - 0.5)
    ax = (np.arange(i0, -i0 + 1) + 0.5) * spacing
    x, y, z = np.meshgrid(ax, ax, ax, indexing="ij")
    c, v, s = cm.fill.occupancy_blocks(x**2 + y**2 + z**2 < radius**2, np.full(3, i0))
    return len(v), ((c - i0) * spacing + ax[0], v, s * spacing)


def _coarse_key(points, spacing):
    """The coarse block (side 2 x ``spacing``) of the sphere's lattice holding each point: the
    lattice's points sit at (k + 1/2) x spacing."""
    return np.floor(points / (2.0 * spacing)).astype(np.int64)


def _skin_sphere_fill(count, radius=2.0, pixel=0.108):
    """The sphere as the mesh reader fills it for a cloud with Density seen by a camera (whose
    pixel, ``pixel``, no longer sets the skin): a skin of ``budget.surface_skin`` (the finest a
    budget of ``budget.SKIN_BUDGET`` holds) and the rest of about ``count`` metaballs inside
    (``fill.skin_fill``); the budget's own fill where the skin does not fit. (centres, share,
    side)."""
    from test_adaptive_fill import _sphere_fill

    volume = 4.0 / 3.0 * np.pi * radius**3
    spacing = (volume / count) ** (1 / 3)
    blocks = functools.partial(_sphere_blocks, radius)
    skin, _n = cm.budget.surface_skin(blocks, volume)
    res = cm.fill.skin_fill(blocks, _coarse_key, skin, spacing, 1.1 * count)
    return _sphere_fill(radius, count) if res is None else res


def _mesh_look(mb, smooth_light=True):
    """(coverage alpha > 0.05, mean luminance) of the shipped model's core render of ``mb`` in
    the budget test's scene, the matrix as the add-on chooses it (budget.matrix_pixel_size)."""
    res = cm.first_pass(mb, [_BUDGET_SUN], ambient=_BUDGET_SKY, scale=0.5,
                        pixel_size=cm.budget.matrix_pixel_size(0.108, 0.5, mb.radii),
                        **cm.presets.PHYSICAL_FIRST_PASS)
    img = cm.composite(mb, res, _BUDGET_CAMERA, phase=cm.presets.PHYSICAL_PHASE,
                       smooth_light=smooth_light)
    return float((img[..., 3] > 0.05).mean()), float(img[..., :3].mean(-1).mean())


def _big_dense_billboards(figures):
    return pytest.mark.xfail(strict=True, reason=(
        f"not reached: brightness {figures} (1 000 -> 8 000): the coarse fill's surface is less "
        "opaque at the same coverage (mean alpha -4.2 / -3.8 %: its wider Gaussians, fitted "
        "inside the surface) and, at three times the Density, its light; docs/algorithm.md, "
        "\"The same look at any detail: what is left\", benchmarks/mesh_budget.py"))


@pytest.mark.parametrize("density", [
    SPHERE_DENSITY / 3,
    pytest.param(SPHERE_DENSITY, marks=pytest.mark.xfail(strict=True, reason=(
        "not reached since the sky's light is scattered on (multiple_scattering.solve_sky): "
        "+4.8 % (1 000 -> 8 000; +2.7 % without it): the sky's scattered part 0.00740 / "
        "0.00806 (+8.9 %) with its mass-weighted fluence equal (0.626 / 0.625), so what differs "
        "is how the visible surface metaballs show it (not the solves' readout: their mean "
        "over each metaball's Gaussian gives +5.6 %, the readout weighted by where it is seen "
        "+5.7 %); docs/algorithm.md, \"Multiple scattering in pass two\", *The sky's light "
        "scattered on*, and \"The same look at any detail: the solves' readout\""))),
    pytest.param(3 * SPHERE_DENSITY, marks=_big_dense_billboards("+5.9 %")),
])
def test_a_hard_surface_is_lit_alike_at_two_budgets(density):
    """The budget test's mesh case without Blender: a sphere of radius 2 filled at 1 000 and
    8 000 metaballs as the mesh reader fills it, lit and composited by the core with the
    shipped model: coverage and brightness within 3 % (the Blender test's criterion; EEVEE at
    Density 5.76: +1.8 / +3.6 %, here -0.7 / +2.8 %). Passes at a third of Convert's Density
    (+0.0 / +1.4 %) and, since the scattered light's lobe is fitted to the solve, at Convert's
    (+2.8 %; +3.1 % before); marked at three times it (+5.9 %; +6.6 % before the lobe fit, +3.3
    / +7.6 % before the sky counted a metaball's own write by its two faces), so a fix tuned on
    the Blender test's one Density shows here. With the billboard's ramp fitted to the first
    pass's light (shipped before) -5.9 / +10.7 % (EEVEE -7.0 % at 5.76). Lit on one matrix for both budgets
    (pixel 0.06 / 0.03 / 0.015) Convert's sphere is -6.8 / -9.6 / -9.2 % apart: the matrix rule
    is not the cause (docs/algorithm.md, "The same look at any detail: what is left"). This is
    the budget's fill, which the mesh reader keeps without a camera or for a budget under the
    skin (``budget.surface_skin``); with the skin it passes at all three Densities (the tests
    below)."""
    (c1, b1), (c8, b8) = (_mesh_look(_fitted_sphere(n, density)) for n in (1000, 8000))
    assert c1 > 0.2 and b1 > 1e-3  # the sphere fills a fifth of the frame and is lit
    assert c8 == pytest.approx(c1, rel=0.03)
    assert b8 == pytest.approx(b1, rel=0.03), (b1, b8)


@pytest.mark.parametrize("density", [SPHERE_DENSITY / 3, SPHERE_DENSITY, 3 * SPHERE_DENSITY])
def test_a_hard_surface_with_the_camera_skin_looks_alike_at_two_budgets(density):
    """The budget test's sphere as the mesh reader fills it when a camera sees it: a skin of
    ``budget.skin_side`` (2.5 pixels, 0.25 here) at both budgets and the rest of the budget
    inside (``fill.skin_fill``). Coverage, mean alpha and brightness within 3 % at a third of,
    at and at three times Convert's Density (measured -0.7 / -1.4 / 0.0 %, -0.4 / -0.3 / -0.1
    %, -2.0 / -0.6 / +1.7 %; the budget's own fill, the tests above, 0.0 / -0.7 / 0.0 %, +4.6
    / +4.2 / +3.8 %, +0.6 / +4.7 / +7.4 %)."""
    looks = []
    for n in (1000, 8000):
        mb = _fitted_sphere(n, density, skin=True)
        res = cm.first_pass(mb, [_BUDGET_SUN], ambient=_BUDGET_SKY, scale=0.5,
                            pixel_size=cm.budget.matrix_pixel_size(0.108, 0.5, mb.radii),
                            **cm.presets.PHYSICAL_FIRST_PASS)
        img = cm.composite(mb, res, _BUDGET_CAMERA, phase=cm.presets.PHYSICAL_PHASE)
        looks.append([(img[..., 3] > 0.05).mean(), img[..., 3].mean(), img[..., :3].mean()])
    (c1, a1, b1), (c8, a8, b8) = looks
    assert c1 > 0.2 and b1 > 1e-3
    assert c8 == pytest.approx(c1, rel=0.03)
    assert a8 == pytest.approx(a1, rel=0.03)
    assert b8 == pytest.approx(b1, rel=0.03), (b1, b8)


def test_the_camera_skin_spends_the_budget_inside_and_keeps_the_mass():
    """``fill.skin_fill`` on the budget test's sphere: the same skin cells at budgets 1 000 and
    8 000, the larger budget spent on finer metaballs inside, each count within its cap, and
    the mass (share x side^3) the skin fill's own, to rounding, at both."""
    skin = cm.budget.skin_side(0.108)
    n_skin, (cs, vs, ss) = _sphere_blocks(2.0, skin)
    fills = {n: _skin_sphere_fill(n) for n in (1000, 8000)}
    for n, (c, v, r) in fills.items():
        assert len(v) <= 1.1 * n
        assert np.sum(v * r**3) == pytest.approx(np.sum(vs * ss**3), rel=1e-9)
        outer = np.isclose(r, skin)
        np.testing.assert_allclose(c[outer], cs[np.isclose(ss, skin)])
    assert fills[1000][2].min() == pytest.approx(skin)  # 1 000 affords the skin, no finer
    assert fills[8000][2].min() < 0.5 * skin and len(fills[8000][1]) > 4 * len(fills[1000][1])


#: a camera four times the budget test's resolution (320 x 240): its skin (2.5 pixels, 0.0625)
#: needs 31 368 metaballs on the test's sphere, which neither budget holds
_FINE_PIXEL = 0.027
_FINE_CAMERA = cm.Camera((0, -12, 0), (0, 0, 0), fov_deg=39.6, width=320, height=240)


@pytest.mark.parametrize("density", [SPHERE_DENSITY / 3, SPHERE_DENSITY, 3 * SPHERE_DENSITY])
def test_a_hard_surface_looks_alike_at_two_budgets_where_neither_holds_the_camera_skin(density):
    """The budget test's sphere seen at 320 x 240: the camera's skin is over both budgets, so
    the skin is the finest a budget of ``budget.SKIN_BUDGET`` holds (``budget.surface_skin``,
    0.25 here) at 1 000 and 8 000 metaballs alike, the rest inside. Coverage, mean alpha and
    brightness within 3 %, total optical mass within 2 % at a third of, at and at three times
    Convert's Density (measured -1.2 / -1.0 / -0.8 %, -0.4 / -0.3 / -0.0 %, -1.2 / +0.0 /
    +2.3 %, mass -0.00 %; the budget's own fill, which the mesh reader made here before: +0.0
    / +0.1 / +0.2 %, +4.7 / +4.4 / +4.0 %, +2.1 / +5.7 / +9.5 %, mass -0.5 %)."""
    looks = []
    for n in (1000, 8000):
        mb = _fitted_sphere(n, density, skin=True, pixel=_FINE_PIXEL)
        res = cm.first_pass(mb, [_BUDGET_SUN], ambient=_BUDGET_SKY, scale=0.5,
                            pixel_size=cm.budget.matrix_pixel_size(_FINE_PIXEL, 0.5, mb.radii),
                            **cm.presets.PHYSICAL_FIRST_PASS)
        img = cm.composite(mb, res, _FINE_CAMERA, phase=cm.presets.PHYSICAL_PHASE)
        looks.append([(img[..., 3] > 0.05).mean(), img[..., 3].mean(), img[..., :3].mean(),
                      cm.multiple_scattering.gaussian_mass(mb).sum()])
    (c1, a1, b1, m1), (c8, a8, b8, m8) = looks
    assert c1 > 0.2 and b1 > 1e-3
    assert c8 == pytest.approx(c1, rel=0.03)
    assert a8 == pytest.approx(a1, rel=0.03)
    assert b8 == pytest.approx(b1, rel=0.03), (b1, b8)
    assert m8 == pytest.approx(m1, rel=0.02)


def test_the_surface_skin_is_the_finest_the_smallest_budget_holds():
    """``budget.surface_skin`` on the budget test's sphere: the finest rung whose skin fill is
    within SKIN_BUDGET x 1.1 metaballs (0.25, 1 056; the next finer 2 088), whatever the search
    starts from (a guess from the volume), and not below a floor (Auto's Min Radius). Never the
    budget's, nor the camera's: a coarse camera skin left a small or far surface a few dozen
    metaballs at any budget."""
    blocks = functools.partial(_sphere_blocks, 2.0)
    volume = 4.0 / 3.0 * np.pi * 2.0**3
    cap = cm.budget.CAP_TOLERANCE * cm.budget.SKIN_BUDGET
    side, n = cm.budget.surface_skin(blocks, volume)
    assert side == pytest.approx(0.25) and n == blocks(side)[0] <= cap
    assert blocks(side / cm.budget.SKIN_STEP)[0] > cap
    for guess in (8 * volume, volume / 8, 64 * volume):
        assert cm.budget.surface_skin(blocks, guess)[0] == pytest.approx(0.25)
    coarse = cm.budget.SKIN_STEP ** 3 * 0.25
    side, n = cm.budget.surface_skin(blocks, volume, floor=0.9 * coarse)
    assert side == pytest.approx(coarse) and n == blocks(coarse)[0]


def test_a_budget_under_the_skin_gets_no_skin_fill():
    """Where the skin alone is over the cap the skin fill declines (None: the reader fills as
    the budget allows, coarser), a camera twice as far gets a skin a rung or more coarser, and
    nothing inside is finer than a floor (Auto's Min Radius, where it is under the skin)."""
    blocks = functools.partial(_sphere_blocks, 2.0)
    skin = cm.budget.skin_side(0.108)
    assert cm.fill.skin_fill(blocks, _coarse_key, skin, 0.5, 200.0) is None
    assert cm.budget.skin_side(0.216) >= skin * 2 ** (2 / 3)
    # Auto's Min Radius holds inside too: at the skin's own side the skin fill alone
    c, v, r = cm.fill.skin_fill(blocks, _coarse_key, skin, 0.05, 1e5, floor=skin)
    assert r.min() == pytest.approx(skin) and len(v) == _sphere_blocks(2.0, skin)[0]
    c, v, r = cm.fill.skin_fill(blocks, _coarse_key, skin, 0.05, 1e5, floor=0.9 * skin / 2)
    assert r.min() >= 0.9 * skin / 2


def _mean_alpha(mb) -> float:
    res = cm.first_pass(mb, [_BUDGET_SUN], ambient=_BUDGET_SKY, scale=0.5,
                        pixel_size=cm.budget.matrix_pixel_size(0.108, 0.5, mb.radii),
                        **cm.presets.PHYSICAL_FIRST_PASS)
    img = cm.composite(mb, res, _BUDGET_CAMERA, phase=cm.presets.PHYSICAL_PHASE)
    return float(img[..., 3].mean())


@pytest.mark.xfail(strict=True, reason=(
    "not reached: mean alpha +4.2 % (1 000 -> 8 000) at coverage -0.7 %: the edge's ramp (alpha "
    "0.05 -> 0.5) is about 0.4 x the surface spacing wide (0.93 / 0.50 px), so at the same "
    "silhouette the coarse rim is less opaque; no change of the fit's placement or size tried "
    "moves the gap (mean alpha - coverage) below 3.3 %; benchmarks/edge_frontier.py, "
    "docs/algorithm.md, \"The same look at any detail: the coarse edge's frontier\""))
def test_a_coarse_hard_surface_is_as_opaque_as_a_fine_one():
    """The budget test's sphere (Convert's Density) at 1 000 and 8 000 metaballs: the mean alpha
    over the frame within 3 % (it covers the same pixels, within 1 %: the coverage test above).
    What the brightness shares whatever the light: the fill's own part of the budget test. The
    budget's fill (no camera); with the camera's skin -0.3 % (the skin test above)."""
    coarse, fine = (_mean_alpha(_fitted_sphere(n, SPHERE_DENSITY)) for n in (1000, 8000))
    assert fine == pytest.approx(coarse, rel=0.03), (coarse, fine)


@pytest.mark.parametrize("count", [
    8000,
    pytest.param(1000, marks=pytest.mark.xfail(strict=True, reason=(
        "not reached: the fit moves the coarse surface metaballs inward (mass moment -8.6 % at "
        "Density 5.76, -12.0 % at 17.28); a surface sigma of half a pixel keeps it (2.39 / 2.37) "
        "but darkens the coarse fill's light; docs/algorithm.md, \"The same look at any detail: the coarse "
        "edge's frontier\""))),
])
@pytest.mark.parametrize("density", [SPHERE_DENSITY, 3 * SPHERE_DENSITY])
def test_a_fitted_sphere_keeps_its_mass_where_the_ball_has_it(count, density):
    """The budget test's sphere as the mesh reader fills and fits it: the mass-weighted mean of
    |x|^2 over its Gaussians (|c|^2 + 3 sigma^2) is the uniform ball's 3/5 R^2 = 2.4 within 3 %.
    A fill that moves its surface mass inward darkens the surface at any pass two: its
    billboards take their light deeper than the mass they stand for (flat billboards -9.2 %
    against a 32 000 fill at Density 5.76, -8.9 % with the solve fed the exact ball), and the
    solve sees a medium denser under the surface (the fluence marched through each fill's own
    field, no billboards, 8.5 / 13.5 % below the 32 000 fill's at 1 000 metaballs;
    benchmarks/mesh_budget.py). Now 2.371 / 2.348 at
    8 000 (passes), 2.191 / 2.105 at 1 000 (marked): fit_to_surface moves a coarse surface
    metaball inward until its visible reach ends at the surface, by up to its reach."""
    mb = _fitted_sphere(count, density)
    mass = cm.multiple_scattering.gaussian_mass(mb)
    moment = np.einsum("ij,ij->i", mb.centers, mb.centers) + 3 * mb.sigma**2
    assert np.sum(mass * moment) / mass.sum() == pytest.approx(0.6 * 2.0**2, rel=0.03)


def _very_dense_looks():
    return [_mesh_look(_fitted_sphere(1000, d)) for d in (60.0, 120.0)]


def _sky_of(mb):
    """Each metaball's share of an isotropic sky of 1 (the shipped first pass, the budget test's
    sun and matrix)."""
    res = cm.first_pass(mb, [_BUDGET_SUN], ambient=cm.Ambient(1.0), scale=0.5,
                        pixel_size=cm.budget.matrix_pixel_size(0.108, 0.5, mb.radii),
                        **cm.presets.PHYSICAL_FIRST_PASS)
    return res.ambient[:, 0].astype(np.float64)


@pytest.mark.parametrize("density", [0.01, 1.0, 100.0])
def test_a_lone_metaball_shows_half_the_sky_when_opaque(density):
    """A metaball's own write lets the sky reach the face it shows: all of it when thin, one
    half of the directions when opaque (its two faces, docs/algorithm.md, "Ambient light").
    The middle of the write gave an opaque metaball none (1e-7 at density 100). Not asked of a
    write whose kept depth passes ~87 (density 1e4 here): the sweep's float32 value after it
    underflows to 0, and 0 it stays, as before."""
    mb = cm.Metaballs(np.zeros((1, 3)), np.array([1.0]), density=np.array([density]),
                      albedo=0.99)
    sky = _sky_of(mb)[0]
    tau = 2.0 * float(cm.optics.peak_optical_depth(mb.density, mb.radii)[0])
    if tau < 0.1:
        assert sky == pytest.approx(1.0, abs=0.01)
    elif tau > 50:
        assert sky == pytest.approx(0.5, rel=0.01)
    else:
        assert 0.5 < sky < 1.0


@pytest.mark.parametrize("density", [SPHERE_DENSITY, 3 * SPHERE_DENSITY])
def test_the_sky_per_metaball_does_not_depend_on_the_budget(density):
    """The budget test's sphere at 1 000 and 8 000 metaballs: the mean sky over the metaballs
    within 2 % (measured -0.0 / +0.3 %; with the write's middle as the sample +1.0 / +7.6 %:
    the coarse fill's larger, denser metaballs lost their own sky)."""
    coarse, fine = (_sky_of(_fitted_sphere(n, density)).mean() for n in (1000, 8000))
    assert fine == pytest.approx(coarse, rel=0.02), (coarse, fine)


def test_a_very_dense_hard_surface_renders_finite():
    """The budget test's sphere at 1 000 metaballs with Density 120 (peak optical depth ~80 on
    its shrunk surface metaballs; a larger mesh reaches it at a lower Density): the paper's
    extinction ratio e = 1 - exp(-tau0 / 2) rounds to 1 above tau0 ~ 74, and the first pass took
    tau0 back from it as -2 log(1 - e), so the whole frame's light was NaN. Now the image is
    finite, lit, and covers what it covers at Density 60."""
    (c60, b60), (c120, b120) = _very_dense_looks()
    assert np.isfinite(b120) and np.isfinite(b60)
    assert b120 > 1e-3 and b60 > 1e-3
    assert c120 == pytest.approx(c60, rel=0.03)


@pytest.mark.xfail(strict=True, reason=(
    "not reached: 0.00768 at Density 60, 0.00625 at 120 (-19 %; 0.0148 at 5.76; -22 % before "
    "the sky counted a metaball's own write by its two faces): the solved scattered light at "
    "the centres of a coarse fill's dense surface metaballs falls with the Density (flat "
    "billboards 0.0142 / 0.0064 / 0.0052 at 5.76 / 60 / 120), many mean free paths under the "
    "surface; the ramp of the first pass's light (shipped before) passed, 0.0101 / 0.0093, "
    "with the beam's steep gradient at its clamp; docs/algorithm.md, \"The same look at any "
    "detail: what is left\""))
def test_a_very_dense_hard_surface_looks_alike_at_twice_the_density():
    """A hard surface already opaque within a fraction of a metaball (Density 60 and 120 on
    the budget test's sphere, 1 000 metaballs) must look about the same (15 %): an albedo-0.99
    medium that thick reflects what a semi-infinite one does, whatever its density."""
    (_c60, b60), (_c120, b120) = _very_dense_looks()
    assert b120 == pytest.approx(b60, rel=0.15), (b60, b120)


def _metaball_cloud():
    """Five overlapping ball elements (stiffness 2, threshold 0.6) of about the budget test's
    sphere's size: a metaball object's surface (volume 14.2)."""
    co = [(0, 0, 0), (1.1, 0.3, 0.2), (-1.0, -0.2, 0.3), (0.2, 0.4, 0.9), (0.1, -0.3, -0.8)]
    return cm.fill.MetaElements.balls(co, [2.0, 1.5, 1.6, 1.4, 1.4], stiffness=2.0,
                                      threshold=0.6)


def _metaball_look(el, cap, density, surface=True):
    """(coverage, mean alpha, brightness, optical mass) of ``el`` filled as the metaball reader
    does at a fixed budget of ``cap`` for a cloud with Density seen by ``_FINE_CAMERA``
    (``fill.fill_metaball_surface``; without ``surface`` its fill before, the budget's own
    lattice, not fitted)."""
    vol = cm.fill.metaball_volume(el)
    sp = cm.budget.fill_spacing(vol, cm.budget.Budget(cap))
    fill_cap = cm.budget.CAP_TOLERANCE * min(cap, vol / sp**3)
    if surface:
        c, v, s, _n = cm.fill.fill_metaball_surface(el, sp, fill_cap, 0.0, True, density)
    else:
        c, v, s = cm.fill.fill_metaball_adaptive(el, sp, fill_cap)
    mb = cm.Metaballs(c, s, density=cm.budget.cell_peak_density(density * v, s, 1.0),
                      albedo=0.99)
    res = cm.first_pass(mb, [_BUDGET_SUN], ambient=_BUDGET_SKY, scale=0.5,
                        pixel_size=cm.budget.matrix_pixel_size(_FINE_PIXEL, 0.5, mb.radii),
                        **cm.presets.PHYSICAL_FIRST_PASS)
    img = cm.composite(mb, res, _FINE_CAMERA, phase=cm.presets.PHYSICAL_PHASE)
    return np.array([(img[..., 3] > 0.05).mean(), img[..., 3].mean(), img[..., :3].mean(),
                     cm.multiple_scattering.gaussian_mass(mb).sum()])


@pytest.mark.parametrize("density", [SPHERE_DENSITY, 3 * SPHERE_DENSITY])
def test_a_metaball_object_looks_alike_at_two_budgets_where_neither_holds_the_camera_skin(
        density):
    """A metaball object is a hard surface too (its density a step at the threshold): filled
    as the reader now does (the skin of ``budget.surface_skin``, the rest inside, kept inside
    the field's surface), at 1 000 and 8 000 metaballs seen at 320 x 240 its coverage, mean
    alpha and brightness are within 3 %, its optical mass within 2 % (measured -1.0 / -0.0 /
    +0.6 %, -0.9 / +0.1 / +2.8 %, mass -0.0 %; at three times Convert's Density +3.1 % with
    item 17's hard step at 8 for the peak's depth, +2.8 % with item 17b's ramp from 3 to 9). Its fill before, the budget's lattice
    unfitted, moved by -11.3 / -6.1 / -4.3 % and -13.2 / -8.8 / -6.9 %, mass +0.5 %: checked
    here, so the test sees what it fixes."""
    el = _metaball_cloud()
    a, b = (_metaball_look(el, n, density) for n in (1000, 8000))
    assert a[0] > 0.15 and a[2] > 1e-3
    np.testing.assert_allclose(b[:3], a[:3], rtol=0.03)
    assert b[3] == pytest.approx(a[3], rel=0.02)
    old = [_metaball_look(el, n, density, surface=False) for n in (1000, 8000)]
    assert old[1][0] < 0.9 * old[0][0]  # the unfitted fill's silhouette shrank with the budget


def test_the_metaball_surface_depth_is_the_distance_to_the_field_surface():
    """``fill.metaball_surface_depth`` on one ball element (its surface a sphere of radius R
    sqrt(1 - (threshold / stiffness)^(1/3))): the radial distance and direction, inf beyond
    the limit; ``fill.fit_metaball_to_surface`` keeps the fitted metaballs' reach inside."""
    el = cm.fill.MetaElements.balls([(0.3, -0.2, 0.1)], 2.0, stiffness=2.0, threshold=0.6)
    surface = 2.0 * np.sqrt(1 - 0.3 ** (1 / 3))
    rng = np.random.default_rng(1)
    d = rng.normal(size=(200, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = rng.uniform(0.2, 0.99, 200) * surface
    pts = el.co[0] + d * r[:, None]
    depth, out = cm.fill.metaball_surface_depth(el, pts, 0.5)
    near = surface - r < 0.5
    np.testing.assert_allclose(depth[near], (surface - r)[near], atol=1e-6)
    np.testing.assert_allclose(out[near], d[near], atol=1e-6)
    assert np.isinf(depth[~near]).all() and (~near).any()
    sigma, tau = np.full(200, 0.05), np.full(200, 3.0)
    c, f = cm.fill.fit_metaball_to_surface(el, pts, sigma, tau)
    reach = cm.fill.visible_reach(f * sigma, tau / f**2)
    assert (np.linalg.norm(c - el.co[0], axis=1) + reach <= surface + 1e-6).all()
    assert ((f >= cm.fill.SURFACE_SHRINK - 1e-9) & (f <= 1)).all() and (f < 1).any()
