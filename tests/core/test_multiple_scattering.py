"""The grid solve of cloudmatrix.multiple_scattering (issue 14): what it keeps, how it turns.

The model and its figures against Mitsuba: docs/evaluation.md, "Multiple scattering by discrete
ordinates"; each test names the bug it catches.
"""

import dataclasses
import math

import numpy as np
import pytest

import cloudmatrix as cm
from cloudmatrix import kernels, shapes
from cloudmatrix import multiple_scattering as ms

EYE = np.array([0.0, -1.0, 0.0])
#: the model's first pass and pass two: the shipped presets (the split model's first pass with
#: the solve)
MODEL_FIRST_PASS = cm.presets.PHYSICAL_FIRST_PASS
MODEL_PHASE = cm.presets.PHYSICAL_PHASE


@pytest.fixture(scope="module")
def cloud():
    return shapes.cumulus(800, seed=3)


def sun(azimuth_deg, elevation_deg=35.0):
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    return cm.DirectionalLight(-np.array([np.sin(az) * np.cos(el), -np.cos(az) * np.cos(el),
                                          np.sin(el)]))


def lit(mb, light, model=None, **kw):
    model = model or ms.MultipleScattering()
    res = cm.first_pass(mb, [light], scale=0.5, forward_fraction=0.0, multiple_scattering=model,
                        **kw)
    return res, ms.colours(mb, res, EYE, model)


def test_splat_keeps_each_metaballs_mass(cloud):
    """The grid carries the cloud's whole extinction (a stencil cut at the grid's edge or a
    normalisation off by the cell volume would make the grid cloud thinner or denser than the
    metaballs)."""
    grid = ms.make_grid(cloud, ms.MultipleScattering())
    mass = ms.gaussian_mass(cloud)
    field = ms.splat(cloud, grid, mass[:, None])
    assert field.sum() * grid.h**3 == pytest.approx(mass.sum(), rel=1e-9)


@pytest.mark.parametrize("direction", [(0, 0, -1), (0.5, 0.5, -0.707), (0.3, -0.9, 0.1)])
def test_discrete_phase_scatters_exactly_what_it_takes(direction):
    """The 26 directions cover the sphere and the first scattering's lattice phase sums to 1
    for any sun (an unnormalised HG on 26 directions creates or loses 5-20 % of the light,
    depending on how the sun sits between them)."""
    assert ms.solid_angles().sum() == pytest.approx(4 * math.pi, rel=1e-12)
    p = ms.sun_phase(np.asarray(direction) / np.linalg.norm(direction), 0.46)
    assert float(p @ ms.solid_angles()) == pytest.approx(1.0, rel=1e-12)


def excess_over_single(mb, light):
    """(scattered light / the beam's single scattering, summed over the metaballs, the lowest
    reduced beam)."""
    res, col = lit(mb, light)
    part = res.parts[0]
    single = part.rgb[:, 0] * cm.optics.henyey_greenstein(float(part.light.direction @ EYE),
                                                          0.85) * mb.albedo / (4 * math.pi)
    assert np.all(col[:, 0] >= single - 1e-12)
    return (col[:, 0] - single).sum() / single.sum(), res.scattering[0].beam.min()


def test_thin_cloud_tends_to_its_single_scattering(cloud):
    """In a thin cloud the light scattered more than once falls with the density relative to
    the single scattering (orders n + 1 / n ~ tau): a term that does not vanish (an offset, a
    source that ignored the beam's attenuation, the peak term on an unattenuated beam) would
    leave a floor."""
    def scaled(k):
        return cm.Metaballs(cloud.centers, cloud.radii, density=cloud.density * k,
                            albedo=cloud.albedo)
    ratio_1, beam_1 = excess_over_single(scaled(0.01), sun(20.0))
    ratio_01, beam_01 = excess_over_single(scaled(0.001), sun(20.0))
    assert beam_1 > 0.97 and beam_01 > 0.997
    assert ratio_01 < 0.02
    assert ratio_01 < 0.15 * ratio_1


def test_dense_cloud_is_finite_and_nonnegative(cloud):
    """Ten times the density: the upwind steps and the march stay bounded (an explicit step
    instead of the exact exponential goes negative and blows up past one optical depth a
    cell)."""
    dense = cm.Metaballs(cloud.centers, cloud.radii, density=cloud.density * 10,
                         albedo=cloud.albedo)
    _, col = lit(dense, sun(10.0))
    assert np.all(np.isfinite(col)) and col.min() >= 0.0


def test_small_sun_turn_changes_the_light_smoothly(cloud):
    """Half a degree moves the colours about half as much as a whole degree, and little (a sun
    source snapped to its nearest lattice direction jumps where the sun crosses from one to the
    next: here the sun sinks through 67.5 degrees, halfway between the vertical and an edge
    diagonal of the grid)."""
    cols = [lit(cloud, sun(90.0, el))[1][:, 0] for el in (67.0, 67.5, 68.0)]
    half = np.abs(cols[1] - cols[0]).mean()
    whole = np.abs(cols[2] - cols[0]).mean()
    assert 0.35 < half / whole < 0.65
    assert whole < 0.03 * cols[0].mean()


def test_compiled_and_python_loops_agree(monkeypatch):
    """numba's kernels and the plain-Python loops give the same light, on one cloud and on two
    pieces, one in the other's shadow (a loop edited in one only, or a numba-only integer
    division, would split them)."""
    if kernels.active() != "numba":
        pytest.skip("numba not active")
    one = shapes.cumulus(120, seed=5)
    two = cm.Metaballs(np.concatenate([one.centers, one.centers + (12.0, 0.0, 0.0)]),
                       np.tile(one.radii, 2), density=np.tile(one.density, 2))  # two pieces
    model = ms.MultipleScattering(resolution=6, iterations=3)
    low = cm.DirectionalLight((-1.0, 0.0, -0.1))  # the right cloud shades the left
    assert len(ms.pieces(two, model)) == 2
    fast = [lit(mb, light, model)[1] for mb, light in ((one, sun(30.0)), (two, low))]
    ms._MEDIA.clear()
    monkeypatch.setattr(ms, "_loop", lambda fn: fn)
    slow = [lit(mb, light, model)[1] for mb, light in ((one, sun(30.0)), (two, low))]
    for f, s in zip(fast, slow, strict=True):
        np.testing.assert_allclose(f, s, rtol=1e-9, atol=1e-15)


def test_option_is_off_by_default_and_adds_without_changing_the_sweep(cloud):
    """first_pass is unchanged unless asked (the shipped model keeps its figures), the option
    without its sun depth does not alter the sweep's light (with it the sun's light is
    exp(-tau) of its depth, docs/evaluation.md item 17), and it refuses a first pass without
    the beam."""
    light = sun(0.0)
    plain = cm.first_pass(cloud, [light], scale=0.5, forward_fraction=0.0)
    assert plain.scattering is None
    res, _ = lit(cloud, light, ms.MultipleScattering(sun_depth=False))
    np.testing.assert_array_equal(res.intensity, plain.intensity)
    res, _ = lit(cloud, light)
    np.testing.assert_allclose(res.intensity, np.exp(-res.parts[0].sun_depth.tau)[:, None]
                               * light.rgb, rtol=1e-6)
    with pytest.raises(ValueError, match="direct=True"):
        cm.first_pass(cloud, [light], scale=0.5, multiple_scattering=ms.MultipleScattering())
    with pytest.raises(ValueError, match="multiple_scattering"):
        ms.colours(cloud, plain, EYE)
    with pytest.raises(ValueError, match="resolution"):
        cm.first_pass(cloud, [light], forward_fraction=0.0,
                      multiple_scattering=ms.MultipleScattering(resolution=1))


def _sphere(n=40_000):
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    r = np.sqrt(1.0 - z * z)
    phi = math.pi * (3.0 - math.sqrt(5.0)) * k
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)


@pytest.mark.parametrize("mu", [0.0, 0.2, 0.6, 0.9])
def test_lobe_keeps_the_fluence_and_its_mean_direction(mu):
    """The shipped toward-eye lobe (4 pi L(e) / phi) averages 1 over the sphere (it scatters the
    fluence it is given: a wrong normalisation brightens or darkens all of it) and its mean
    cosine along the flux is mu (Banerjee's inverse of the Langevin function: within 2 %)."""
    dirs = _sphere()
    m = np.array([0.36, -0.48, 0.8]) * mu
    shape = np.array([ms.lobe_radiance(m[None], e)[0] for e in dirs[::20]])
    assert abs(shape.mean() - 1.0) < 2e-3
    along = dirs[::20] @ np.array([0.36, -0.48, 0.8])
    assert abs((shape * along).mean() - mu) <= 0.02 * mu + 1e-3


def test_shipped_path_is_the_direct_evaluation(cloud):
    """composite's pass two with MultipleScatteringPhase (the per-point terms through
    cloudmatrix.shading's formula, as the node group runs it) equals multiple_scattering.colours'
    own evaluation of the same form to float32 (the terms are stored as float32): catches a term
    dropped or mis-summed in point_terms, the mean direction's clip, or the formula and colours
    drifting apart."""
    light = cm.DirectionalLight((0.4, 0.3, -0.8), 1.5, (1.0, 0.8, 0.6))
    res, _ = lit(cloud, light)
    want = ms.colours(cloud, res, EYE)
    got = cm.shade(cloud, res, EYE, phase=cm.MultipleScatteringPhase(), orthographic=True)
    np.testing.assert_allclose(got / (4 * math.pi), want, rtol=2e-5, atol=2e-6 * want.max())
    back = cm.DirectionalLight((0.1, -0.9, -0.3))  # toward the eye: the lobe's forward side
    res, _ = lit(cloud, back)
    got = cm.shade(cloud, res, EYE, phase=cm.MultipleScatteringPhase(), orthographic=True)
    np.testing.assert_allclose(got / (4 * math.pi), ms.colours(cloud, res, EYE), rtol=2e-5,
                               atol=2e-6 * got.max())


def test_point_terms_are_the_solves_fields_at_the_metaballs(cloud):
    """point_attributes' fields: zeros without the solve; with it, scattered = phi x rgb, the mean
    direction F / phi no longer than MU_MAX, beam_extra >= 0 (catches the light's colour or the
    flux's normalisation lost)."""
    light = cm.DirectionalLight((0.4, 0.3, -0.8), 2.0, (1.0, 0.5, 0.25))
    plain = cm.point_attributes(cm.first_pass(cloud, [light], scale=0.5, forward_fraction=0.0),
                                cloud)
    for a in (plain.beam_extra, plain.scattered, plain.scattered_flux):
        assert a.shape == (len(cloud), 3) and a.dtype == np.float32 and not a.any()
    np.testing.assert_allclose(plain.direct, plain.light)  # forward_fraction 0: all is beam
    res, _ = lit(cloud, light)
    pa = cm.point_attributes(res, cloud)
    sc = res.scattering[0]
    got = ms.gather(list(sc.pieces[0].lobe), sc.grid, cloud.centers)  # the fitted lobe's
    phi, flux = got[:, 0], got[:, 1:4]
    np.testing.assert_allclose(sc.fluence, phi, rtol=1e-12)
    np.testing.assert_allclose(sc.flux, flux, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(pa.scattered, phi[:, None] * light.rgb, rtol=1e-6)
    mu = np.linalg.norm(pa.scattered_flux, axis=1)
    assert mu.max() <= ms.MU_MAX + 1e-6 and mu.max() > 0.3
    free = np.linalg.norm(flux, axis=1) < ms.MU_MAX * phi * 0.999
    np.testing.assert_allclose(pa.scattered_flux[free], (flux / phi[:, None])[free],
                               rtol=1e-5, atol=1e-7)
    assert (pa.beam_extra >= 0).all() and pa.beam_extra.any()
    # two light ramps (docs/evaluation.md item 11): light_grad is the gradient of the light pass
    # two shows (beam, forward peak, scattered fluence, sky), not the first pass's
    # (docs/algorithm.md, "The same look at any detail"); beam_grad that of the beam alone, which
    # ramps the beam and its forward peak (the whole light's took a dense back-lit rim's light)
    from cloudmatrix.light_gradient import light_gradients
    assert not plain.beam_grad.any()  # without the solve one ramp, light_grad's
    res = cm.first_pass(cloud, [light], scale=0.5, ambient=cm.Ambient(0.3),
                        **MODEL_FIRST_PASS)
    pa = cm.point_attributes(res, cloud)
    shown = pa.direct + pa.beam_extra + pa.scattered + pa.ambient
    want = light_gradients(cloud.centers, cloud.radii, shown)
    np.testing.assert_allclose(pa.light_grad, want, rtol=1e-6)
    # the beam's ramp is its exact log-gradient, -grad tau of the sun depth (docs/evaluation.md
    # item 17); the model before took the least-squares gradient of the matrix's beam
    beam = -res.parts[0].sun_depth.gradient
    np.testing.assert_allclose(pa.beam_grad, beam, rtol=1e-5, atol=1e-6)
    before = cm.first_pass(cloud, [light], scale=0.5, ambient=cm.Ambient(0.3), **{
        **MODEL_FIRST_PASS, "multiple_scattering": ms.MultipleScattering(sun_depth=False)})
    pb = cm.point_attributes(before, cloud)
    np.testing.assert_allclose(pb.beam_grad, light_gradients(cloud.centers, cloud.radii,
                                                             pb.direct), rtol=1e-6)
    for other in (res.intensity, pa.direct.astype(np.float64) + res.ambient):
        assert not np.allclose(want, light_gradients(cloud.centers, cloud.radii, other), rtol=0.05)
    assert not np.allclose(beam, want, rtol=0.05)


def test_turned_sun_reuses_the_clouds_grid_and_a_changed_cloud_does_not(monkeypatch):
    """The medium (splat, step transmittances) is kept per cloud: a second sun on the same cloud
    splats nothing and gives what a fresh solve gives; a cloud changed in place (one density)
    is splatted again (catches a cache keyed by identity, or one that ignores the density)."""
    mb = shapes.cumulus(150, seed=8)
    model = ms.MultipleScattering(resolution=6, iterations=3)
    calls = []
    real = ms.splat
    monkeypatch.setattr(ms, "splat", lambda *a: calls.append(1) or real(*a))
    ms._MEDIA.clear()
    ms.solve_light(mb, sun(0.0), model)
    turned = ms.solve_light(mb, sun(40.0), model)
    assert len(calls) == 1
    ms._MEDIA.clear()
    fresh = ms.solve_light(mb, sun(40.0), model)
    np.testing.assert_array_equal(turned.moments, fresh.moments)
    mb.density[3] *= 2.0
    changed = ms.solve_light(mb, sun(40.0), model)
    assert len(calls) == 3 and not np.array_equal(changed.moments, fresh.moments)


def test_model_renders_a_sky_alone_and_a_point_light(cloud):
    """The model on scenes without a sun: the sky alone (no light parts, nothing
    solved) and a point light (not solved: its beam with the medium's lobe) render finite and
    lit, not an error asking for the solve (catches result.scattering == [] taken for "not
    run")."""
    cam = cm.Camera((0.0, -40.0, 2.0), (0.0, 0.0, 0.0), width=24, height=16)
    sky = cm.first_pass(cloud, [], ambient=cm.Ambient(0.5), **MODEL_FIRST_PASS)
    img = cm.composite(cloud, sky, cam, phase=MODEL_PHASE)
    assert np.isfinite(img).all() and img[..., :3].max() > 0
    lamp = cm.PointLight((0.0, -3.0, 1.0), 50.0)
    res = cm.first_pass(cloud, [lamp], **MODEL_FIRST_PASS)
    assert res.scattering == [None]
    img = cm.composite(cloud, res, cam, phase=MODEL_PHASE)
    assert np.isfinite(img).all() and img[..., :3].max() > 0


def test_model_renders_a_slab_alike_at_two_spacings():
    """The budget test's slab (tests/core/test_detail_invariance.py's lattice, 1.5 extinction per
    unit): its sunlit face rendered with the model at lattice spacing 0.5 and 0.25.
    Measured +4.6 % (0.345 -> 0.360; the split model -1.8 %): over the budget test's 3 %, so the
    bound here is 6 %, a guard against it growing (a solve that depended on the metaball count,
    e.g. a splat losing mass, moves it by far more). What is left is pass two's: the beam's
    gradient across each billboard is applied to the scattered light too (the whole light's
    gradient: +3.7 %, flat billboards: +2.9 %)."""
    import test_detail_invariance as slab

    def face(spacing):
        mb = slab._lattice(spacing, lambda c: np.ones(len(c), bool))
        res = cm.first_pass(mb, [cm.DirectionalLight((0.5, 0.5, -1.0))],
                            pixel_size=slab.PIXEL_SIZE, scale=slab.SCALE,
                            **MODEL_FIRST_PASS)
        cam = cm.Camera((0, -8, 8), (0, 0, 0), fov_deg=20, width=48, height=48)
        img = cm.composite(mb, res, cam, phase=MODEL_PHASE)
        return float(img[16:32, 16:32, :3].mean())

    coarse, fine = face(0.5), face(0.25)
    assert fine == pytest.approx(coarse, rel=0.06), (coarse, fine)


def test_numpy_forms_equal_the_loops():
    """Without numba the solve runs its NumPy forms (the plain loops took 11 s a sun on the 24k
    cumulus): each equals its loop to rounding on random fields, every march direction class
    (a dominant axis either way, a diagonal, an axis itself), every lattice step of the source
    iteration from a non-zero start, points outside the grid for the gather (catches a shifted
    slab, a lost boundary rule, an entering field read at the wrong cell or a window cut short)."""
    rng = np.random.default_rng(1)
    mb = shapes.cumulus(300, seed=2)
    grid = ms.make_grid(mb, ms.MultipleScattering(resolution=7))
    vals = rng.uniform(0, 1, (len(mb), 2))

    def splat(fn):
        return fn(np.ascontiguousarray(mb.centers), np.ascontiguousarray(mb.sigma), vals,
                  grid.origin, grid.h, np.zeros(grid.shape + (2,)))

    np.testing.assert_allclose(splat(ms._splat_numpy), splat(ms._splat_loop), rtol=1e-12)
    sig, src = rng.uniform(0, 3, grid.shape), rng.uniform(0, 1, grid.shape)
    entering = rng.uniform(0.2, 1, grid.shape)  # the other pieces' shadows, per cell
    for s in [(0.3, 0.2, -0.9), (-0.7, 0.6, 0.1), (0.1, -0.95, 0.3), (0, 0, 1.0), (1, 1, -1)]:
        s = np.array(s, float) / np.linalg.norm(s)
        want = ms._march_loop(sig, src, s, grid.h, entering, np.zeros_like(sig))
        got = ms._march_numpy(sig, src, s, grid.h, entering, np.zeros_like(sig))
        np.testing.assert_allclose(got, want, rtol=1e-12)
    alb, q = rng.uniform(0.5, 1, grid.shape), rng.uniform(0, 1, grid.shape)
    trans = ms._step_transmittance(sig, grid.h)
    cells = np.full((14, 12, 10), -1, np.int64)  # the pieces' labelling: a random occupancy
    inner = rng.uniform(size=(12, 10, 8)) < 0.08
    cells[1:-1, 1:-1, 1:-1][inner] = np.arange(inner.sum())

    def label(fn):
        return fn(cells, ms.OFFSETS, np.zeros(inner.sum(), np.int64))

    want = label(ms._label_loop)
    assert 1 < len(np.unique(want)) < inner.sum() / 2
    np.testing.assert_array_equal(label(ms._label_numpy), want)
    centres = rng.uniform(-5, 7, (200, 3))
    flats = [np.zeros(200, np.int64) for _ in range(2)]
    forms = (ms._cells_loop, ms._cells_numpy)
    shapes_ = [fn(centres, 0.7, f) for fn, f in zip(forms, flats, strict=True)]
    np.testing.assert_array_equal(shapes_[0], shapes_[1])
    np.testing.assert_array_equal(flats[0], flats[1])

    def iterate(fn):
        return fn(trans, alb, q, ms.sun_phase((0.3, 0.2, -0.9), 0.46), ms.DIRECTIONS,
                  ms.solid_angles(), ms.OFFSETS, 1.4, 3, np.full((4,) + grid.shape, 0.1),
                  np.zeros(grid.shape), np.zeros(grid.shape))

    np.testing.assert_allclose(iterate(ms._iterate_numpy), iterate(ms._iterate_loop),
                               rtol=1e-12)

    def radiance(fn):
        return fn(trans, alb, q, ms.sun_phase((0.3, 0.2, -0.9), 0.46), ms.DIRECTIONS,
                  ms.OFFSETS, 1.4, rng_mom, np.zeros((26,) + grid.shape))

    rng_mom = rng.uniform(0, 1, (4,) + grid.shape)
    np.testing.assert_allclose(radiance(ms._radiance_numpy), radiance(ms._radiance_loop),
                               rtol=1e-12)
    cells = np.argwhere(rng.uniform(size=grid.shape) < 0.5)
    unit = rng.normal(size=(3,) + grid.shape)
    unit /= np.linalg.norm(unit, axis=0)
    target = rng.uniform(0.05, 3, (26,) + grid.shape)
    for power in (0.0, 2.0):
        args = (target, unit, cells, ms.DIRECTIONS, ms.solid_angles(), power,
                ms._lobe_table(0.7225, 0.46), np.linspace(0, ms.MU_MAX, ms.LOBE_MUS))
        want = ms._fit_lobe_loop(*args, np.zeros((4,) + grid.shape))
        np.testing.assert_allclose(ms._fit_lobe_numpy(*args, np.zeros((4,) + grid.shape)),
                                   want, rtol=1e-12, atol=1e-15)
        assert (want[0][tuple(cells.T)] > 0).all()
    fields = rng.uniform(0, 1, (3,) + grid.shape)
    pts = mb.centers + rng.normal(0, 2, mb.centers.shape)
    want = ms._gather_loop(fields, grid.origin, grid.h, pts, np.zeros((len(pts), 3)))
    got = ms._gather_numpy(fields, grid.origin, grid.h, pts, np.zeros((len(pts), 3)))
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-15)
    assert (want == 0).any(axis=1).any()  # some points fell outside the grid


@pytest.mark.parametrize("tau", [0.0, 0.3, 3.0, 20.0])
def test_forward_series_keeps_the_reduced_beam_and_tends_to_single_scattering(tau):
    """forward_series (the study's beam term): averaged over the sphere it is the light delta-M
    keeps in the beam, D' = exp(-(1 - f a) tau) (a wrong Legendre weight, a sign in the peak's
    coefficients or a missing albedo would change it), and at tau = 0 it is the unscattered
    beam's HG(cos, g) (a series starting at the wrong order would double it)."""
    model = ms.MultipleScattering()
    albedo = 0.95
    cos = np.linspace(-1.0, 1.0, 4001)
    vals = np.array([ms.forward_series(np.array([tau]), c, model, albedo)[0] for c in cos])
    mean = float(np.sum(0.5 * (vals[1:] + vals[:-1]) * np.diff(cos)) / 2.0)
    assert mean == pytest.approx(math.exp(-(1 - model.forward_share * albedo) * tau), rel=2e-3)
    if tau == 0.0:
        np.testing.assert_allclose(vals, cm.optics.henyey_greenstein(cos, model.g), rtol=1e-6)
    else:  # the peak's light spreads with depth: flatter than the beam's own lobe
        assert vals[-1] / mean < cm.optics.henyey_greenstein(1.0, model.g)


def test_series_beam_term_renders_and_rejects_unknown_forms(cloud):
    """colours(beam_term="series") gives finite, nonnegative colours within 30 % of the shipped
    beam terms' in total (a series summed without the Legendre weights 2l + 1, or on an optical
    depth of the wrong sign, is off by orders), and an unknown form is a clear error."""
    model = ms.MultipleScattering()
    res = cm.first_pass(cloud, [sun(30.0)], scale=0.5, **MODEL_FIRST_PASS)
    peak = ms.colours(cloud, res, EYE, model)
    series = ms.colours(cloud, res, EYE, model, beam_term="series")
    assert np.all(np.isfinite(series)) and series.min() >= 0.0
    assert 0.7 < series.sum() / peak.sum() < 1.3
    with pytest.raises(ValueError, match="beam_term"):
        ms.colours(cloud, res, EYE, model, beam_term="octaves")


def test_forward_peak_table_is_the_series():
    """forward_peak (the table the per-point weight reads) equals forward_series at cos = 1 to
    0.1 % over depths and albedos (a coarse albedo step gave 1 % at albedo 0.99, where the
    series is steep in the albedo)."""
    model = ms.MultipleScattering()
    tau = np.concatenate([np.linspace(0.0, 70.0, 701), [1e-4, 0.37, 5.5, 13.1]])
    for albedo in (0.99, 0.9, 0.5, 1.0):
        exact = ms.forward_series(tau, 1.0, model, albedo)
        got = ms.forward_peak(tau, albedo, model)
        np.testing.assert_allclose(got, exact, rtol=1e-3, atol=1e-6 * exact.max())


def test_beam_terms_equal_the_forward_series_straight_ahead(cloud):
    """The shipped weight of the peak lobe (beam_extra / rgb): looking straight into the sun
    (cos = 1) the beam's two terms, D HG(1, g) + w peak(1), are the forward series on the grid's
    optical depth wherever that exceeds the matrix's single scattering. The model as first
    shipped (w = D' - D, delta-M's excess) was off by up to 178 % there. (The model before
    item 17, whose beam is the matrix's and whose peak is on the grid's depth; the shipped one's
    weight on its sun depth: tests/core/test_sun_depth.py.)"""
    model = ms.MultipleScattering(sun_depth=False)
    light = cm.DirectionalLight((0.3, -1.0, -0.2), color=(1.0, 0.8, 0.6))
    res = cm.first_pass(cloud, [light], scale=0.5, **{**MODEL_FIRST_PASS,
                                                      "multiple_scattering": model})
    pa = cm.point_attributes(res, cloud)
    rgb = np.asarray(light.rgb)
    w = pa.beam_extra / rgb
    d = pa.direct / rgb
    np.testing.assert_allclose(w, w[:, :1].repeat(3, 1), rtol=1e-5, atol=1e-7)
    sc = res.scattering[0]
    series = ms.forward_series(ms._grid_depth(sc, cloud, model), 1.0, model, cloud.albedo)
    hg1 = cm.optics.henyey_greenstein(1.0, model.g)
    beam_terms = d[:, 0] * hg1 + w[:, 0] * float(ms.peak_lobe(1.0, model))
    np.testing.assert_allclose(beam_terms, np.maximum(series, d[:, 0] * hg1), rtol=2e-3,
                               atol=1e-5 * series.max())
    first = dataclasses.replace(model, forward_weight=False)  # the model as first shipped
    res = cm.first_pass(cloud, [light], scale=0.5, **{**MODEL_FIRST_PASS,
                                                      "multiple_scattering": first})
    pa = cm.point_attributes(res, cloud)
    matrix_beam = ms.unit_beam(res.parts[0], model)
    np.testing.assert_allclose(pa.beam_extra[:, 0] / rgb[0], np.maximum(
        res.scattering[0].beam - matrix_beam, 0.0), rtol=1e-5, atol=1e-7)


def test_peak_weight_spreads_with_depth(cloud):
    """The peak's light spreads with the number of peak scatterings, so its weight per unit of
    delta-M's excess beam, w / (D' - D), falls from the lit side into the cloud (the first
    shipped model held it at 1 at every depth: too dim a rim, too bright an interior when
    back-lit)."""
    model = ms.MultipleScattering()
    res = cm.first_pass(cloud, [sun(0.0, 60.0)], scale=0.5, **MODEL_FIRST_PASS)
    sc = res.scattering[0]
    matrix_beam = ms.unit_beam(res.parts[0], ms.MultipleScattering(sun_depth=False))
    excess = np.maximum(sc.beam - matrix_beam, 0.0)
    w = ms.peak_weight(sc, res.parts[0], cloud, model)
    tau = ms._grid_depth(sc, cloud, model)
    ok = excess > 1e-3
    shallow, deep = ok & (tau < np.quantile(tau[ok], 0.2)), ok & (tau > np.quantile(tau[ok], 0.8))
    ratio = w / np.maximum(excess, 1e-30)
    assert np.median(ratio[shallow]) > 1.5 * np.median(ratio[deep])
    assert np.median(ratio[deep]) < 1.0


# ------------------------------------------------------------------ the grid sized by the clouds
# (issue 13: one grid over a scattered cloudscape made its cells as big as a cloud: the sunset's
# glow; docs/algorithm.md "Multiple scattering in pass two", "One grid per cloud")

def joined(clouds) -> cm.Metaballs:
    return cm.Metaballs(np.concatenate([c.centers for c in clouds]),
                        np.concatenate([c.radii for c in clouds]),
                        density=np.concatenate([c.density for c in clouds]),
                        albedo=np.concatenate([c.albedo for c in clouds]))


LONE = [shapes.cumulus(150, seed=s) for s in (4, 5, 6)]


def scape(spread, axis=0):
    """The three LONE clouds in a row, ``spread`` apart along ``axis``."""
    offset = np.zeros(3)
    return joined([c.translated(np.where(np.arange(3) == axis, spread * (i - 1), 0.0) + offset)
                   for i, c in enumerate(LONE)])


def test_scattered_cloudscape_gets_cells_sized_by_its_clouds():
    """Three clouds spread over ~15 of their widths: each is a piece with its own grid, the
    grid it would get alone (cells ~1/16 of its size, a few per cloud's thickness), where one
    grid over all had cells about as big as a whole cloud's thickness (catches the pieces not
    found, or a grid sized by the whole box)."""
    mb = scape(60.0)
    model = ms.MultipleScattering()
    parts = ms.pieces(mb, model)
    assert [p.tolist() for p in parts] == [list(range(150 * i, 150 * (i + 1))) for i in range(3)]
    thickness = min(float(np.ptp(c.centers, 0).min() + 6 * c.sigma.max()) for c in LONE)
    for lone, media in zip(LONE, ms._medium(mb, model), strict=True):
        own = ms.make_grid(lone, model)
        assert media.grid.shape == own.shape and media.grid.h == pytest.approx(own.h, rel=1e-12)
        assert media.grid.h < thickness / 4
    assert ms.make_grid(mb, model).h > thickness / 2  # the one grid: a cell per half a cloud


def test_same_cloud_at_two_spreads_gets_the_same_scattered_light():
    """The sun overhead, nothing between the clouds: each cloud's scattered light (and the
    study's march of it toward the eye) is its own whatever the spread (and what the cloud gets
    alone), where one grid over all, its cells
    grown with the spread, gave the wider row 0.21x the fluence (the clouds thinned out over
    cells larger than they are)."""
    light = cm.DirectionalLight((0.0, 0.3, -1.0))
    model = ms.MultipleScattering(iterations=4)
    near, far = (ms.solve_light(scape(d), light, model) for d in (30.0, 90.0))
    np.testing.assert_allclose(far.fluence, near.fluence, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(far.beam, near.beam, rtol=1e-9)
    alone = ms.solve_light(LONE[0], light, model)
    np.testing.assert_allclose(near.fluence[:150], alone.fluence, rtol=1e-9, atol=1e-12)
    marched = ms.toward_eye(near, scape(30.0), EYE, model.g_prime)[0]  # the study's march
    want = ms.toward_eye(alone, LONE[0], EYE, model.g_prime)[0]
    np.testing.assert_allclose(marched[:150], want, rtol=1e-9, atol=1e-12)
    one = dataclasses.replace(model, max_pieces=1)
    old_near, old_far = (ms.solve_light(scape(d), light, one) for d in (30.0, 90.0))
    assert not 0.5 < old_far.fluence.mean() / old_near.fluence.mean() < 2.0


def halfline_depth(cloud, points, toward, model) -> np.ndarray:
    """The metaballs' reduced optical depth sigma_t' = d (1 - f albedo) along the half-lines
    from the points toward ``toward`` (unit), exactly (a Gaussian's line integral)."""
    rel = cloud.centers[None] - points[:, None]            # (P, N, 3)
    t = rel @ toward                                        # along the ray
    b2 = (rel * rel).sum(-1) - t * t                        # squared distance off the ray
    s = cloud.sigma[None]
    peak = cloud.density * (1 - model.forward_share * cloud.albedo)
    erf = np.vectorize(math.erf)
    return (peak * s * math.sqrt(2 * math.pi) * np.exp(-b2 / (2 * s * s))
            * 0.5 * (1 + erf(t / (s * math.sqrt(2))))).sum(1)


def test_upsun_cloud_shades_the_next_ones_beam():
    """A horizontal sun along the row: the downsun clouds' reduced beam D' is their lone D'
    dimmed by the clouds upsun, as one grid of the same cells over the row dims it (measured:
    optical depth 3.53 against 3.62; both 0.78x the metaballs' exact 4.55, the grid's blur: its
    Gaussians widened by half a cell, read trilinear); the first cloud's is its own (catches the
    shadows left out, or taken on the wrong side)."""
    s = np.array([1.0, 0.0, 0.0])
    model = ms.MultipleScattering(iterations=2)
    mb = scape(12.0)
    row = ms.solve_light(mb, cm.DirectionalLight(s), model)
    assert len(row.pieces) == 3
    last = ms.solve_light(LONE[2].translated((12.0, 0.0, 0.0)), cm.DirectionalLight(s), model)
    first = ms.solve_light(LONE[0].translated((-12.0, 0.0, 0.0)), cm.DirectionalLight(s), model)
    np.testing.assert_allclose(row.beam[:150], first.beam, rtol=1e-12)
    upsun = joined([c.translated((12.0 * (i - 1), 0.0, 0.0)) for i, c in enumerate(LONE[:2])])
    exact = halfline_depth(upsun, mb.centers[300:], -s, model)
    shaded = exact > 0.3
    assert shaded.mean() > 0.5
    got = np.log(last.beam / row.beam[300:])[shaded]
    h = row.pieces[2].grid.h
    box = (mb.centers + 3 * mb.sigma[:, None]).max(0) - (mb.centers - 3 * mb.sigma[:, None]).min(0)
    fine = dataclasses.replace(model, max_pieces=1, resolution=round(float(box.max()) / h))
    one = np.log(last.beam / ms.solve_light(mb, cm.DirectionalLight(s), fine).beam[300:])[shaded]
    assert got.mean() == pytest.approx(one.mean(), rel=0.05)
    assert np.corrcoef(got, one)[0, 1] > 0.95
    assert got.mean() == pytest.approx(exact[shaded].mean(), rel=0.3)


def test_pieces_in_one_anothers_box_and_too_many_pieces_share_one_grid():
    """A blob inside an L-shaped cloud's box, apart from it, is solved with it (a grid holding
    another piece's cloud would leave that cloud out of its shadows); more pieces than
    max_pieces get the one grid over all (the cost stays bounded)."""
    arm = np.linspace(0.0, 10.0, 21)
    zeros = np.zeros_like(arm)
    ell = np.concatenate([np.stack([arm, zeros, zeros], 1), np.stack([zeros, arm, zeros], 1),
                          [[8.0, 8.0, 0.0]]])
    mb = cm.Metaballs(ell, 1.0, density=1.0)
    assert len(ms.pieces(mb, ms.MultipleScattering())) == 1
    row = scape(60.0)
    assert len(ms.pieces(row, ms.MultipleScattering(max_pieces=3))) == 3
    for model in (ms.MultipleScattering(max_pieces=2), ms.MultipleScattering(max_pieces=1)):
        (whole,) = ms.pieces(row, model)
        np.testing.assert_array_equal(whole, np.arange(len(row)))
    with pytest.raises(ValueError, match="max_pieces"):
        ms.MultipleScattering(max_pieces=0).check()


def test_one_cloud_is_solved_as_before(cloud):
    """A single cloud is one piece: its solve is exactly the one-grid solve (the test clouds'
    figures, docs/evaluation.md item 9, stand)."""
    light = sun(30.0)
    model = ms.MultipleScattering(iterations=3)
    a = ms.solve_light(cloud, light, model)
    b = ms.solve_light(cloud, light, dataclasses.replace(model, max_pieces=1))
    np.testing.assert_array_equal(a.fluence, b.fluence)
    np.testing.assert_array_equal(a.moments, b.moments)
    one = ms.make_grid(cloud, model)
    assert len(a.pieces) == 1 and (a.grid.shape, a.grid.h) == (one.shape, one.h)
    np.testing.assert_array_equal(a.grid.origin, one.origin)


@pytest.mark.parametrize("power", [0.0, 2.0])
def test_fitted_lobe_recovers_a_lobe_of_the_shaders_form(power):
    """Radiances that are the shader's own shape (a fluence and a mean cosine on the fit's
    grid, along a random direction per cell) are fitted back to that fluence and flux, in either
    weighting (catches the table's cosine axis reversed, the lerp off by a cell, or the fluence
    solved with the wrong weights)."""
    rng = np.random.default_rng(4)
    shape = (3, 4, 2)
    f, gp = 0.7225, 0.46
    table, mus = ms._lobe_table(f, gp), np.linspace(0, ms.MU_MAX, ms.LOBE_MUS)
    unit = rng.normal(size=(3,) + shape)
    unit /= np.linalg.norm(unit, axis=0)
    phi = rng.uniform(0.2, 2.0, shape)
    m = mus[rng.integers(0, 15, shape)]  # |M| <= 0.7: the P1 part >= 0 straight back
    cos = np.tensordot(ms.DIRECTIONS, unit, 1)
    mean_dir = np.moveaxis(m * unit, 0, -1).reshape(-1, 3)
    target = np.stack([phi * (f * ms.lobe_radiance(mean_dir, e).reshape(shape)
                              + (1 - f) * (1 + 3 * gp * m * c)) for e, c in
                       zip(ms.DIRECTIONS, cos, strict=True)])
    cells = np.argwhere(np.ones(shape, bool))
    out = ms._loop(ms._fit_lobe_loop)(target, unit, cells, ms.DIRECTIONS, ms.solid_angles(),
                                      power, table, mus, np.zeros((4,) + shape))
    np.testing.assert_allclose(out[0], phi, rtol=2e-3)
    np.testing.assert_allclose(out[1:], phi * m * unit, rtol=2e-3, atol=2e-3)


def test_fitted_lobe_is_nearer_the_solves_radiance_than_the_moments(cloud):
    """The shipped lobe (lobe_fit 1) is fitted to the solve's in-scatter toward the 26 lattice
    directions: in its weighted norm (the fit's own) it is nearer them than the moment-matched
    lobe of the model before (lobe_fit None), whose fluence it stays close to (within 25 % at the
    metaballs: catches a target missing its 4 pi, its f, or the P1 part); None keeps the
    moments at the metaballs as before."""
    model = ms.MultipleScattering()
    assert model.lobe_fit == 1.0
    light = cm.DirectionalLight((0.4, 0.3, -0.8))
    sc = ms.solve_light(cloud, light, model)
    old = ms.solve_light(cloud, light, dataclasses.replace(model, lobe_fit=None))
    piece = sc.pieces[0]
    assert old.pieces[0].lobe is None
    want = ms.gather(list(old.pieces[0].moments), old.grid, cloud.centers)
    np.testing.assert_allclose(old.fluence, want[:, 0], rtol=1e-12)
    np.testing.assert_array_equal(piece.moments, old.pieces[0].moments)
    rel = np.abs(sc.fluence / old.fluence - 1)
    assert np.median(rel) < 0.1 and rel.max() < 0.25
    medium = ms._medium(cloud, model)[0]
    cells = ms._read_cells(piece.grid, cloud.centers)
    rad = ms.directional_radiance(piece, medium.trans, light.direction, model.g_prime)
    f, gp = model.forward_share, model.g_prime
    mom = piece.moments
    target = np.maximum(4 * math.pi * f * rad + (1 - f) * (mom[0] + 3 * gp * np.tensordot(
        ms.DIRECTIONS, mom[1:], 1)), 0.0)
    t = target[(slice(None), *cells.T)]
    omega = ms.solid_angles()[:, None]
    weight = omega / np.maximum(t, ms.LOBE_FLOOR * (omega * t).sum(0) / (4 * math.pi)) \
        ** model.lobe_fit

    def residual(fields):
        phi, flux = fields[0][tuple(cells.T)], fields[1:][(slice(None), *cells.T)].T
        mean_dir = ms._limited(flux / phi[:, None])
        fit = np.stack([phi * (f * ms.lobe_radiance(mean_dir, e) + (1 - f)
                               * (1 + 3 * gp * (mean_dir @ e))) for e in ms.DIRECTIONS])
        return float((weight * (fit - t) ** 2).sum())

    assert residual(piece.lobe) < 0.97 * residual(mom)  # 0.93 here (a grid of 20 |M|)


def test_beam_and_its_peak_ramp_with_the_beams_gradient():
    """The shipped path's billboards: the beam and its forward peak (shade_terms' beam and peak
    parts) ramp with PointAttributes.beam_grad and peak_grad, the rest with light_grad, in one
    composite; a dense
    cloud seen toward the sun gets a brighter rim than with the one ramp shipped before
    (docs/evaluation.md item 11: the dense back-lit silver lining was drawn flat). Catches the
    second ramp lost (the two images equal) or applied to the wrong part."""
    mb = shapes.cumulus(600, seed=5)
    mb = cm.Metaballs(mb.centers, mb.radii, density=mb.density * 4.0, albedo=0.99)
    c = mb.centers.mean(0)
    cam = cm.Camera(c + np.array([0.0, -40.0, 0.0]), c, width=96, height=64, ortho_width=1.3
                    * float(np.ptp(mb.centers[:, 0]) + 4 * mb.radii.max()))
    back = cm.DirectionalLight((0.0, -0.97, -0.24))  # travelling toward the camera
    res = cm.first_pass(mb, [back], scale=0.5, **{k: v for k, v in MODEL_FIRST_PASS.items()
                                                  if k != "sky"})
    pa = cm.point_attributes(res, mb)
    shipped = cm.composite(mb, res, cam, phase=MODEL_PHASE)
    rest, beam, peak = cm.shade_terms(mb, res, -cam.forward, phase=MODEL_PHASE,
                                      orthographic=True, attributes=pa)
    np.testing.assert_allclose(rest + beam + peak, cm.shade(
        mb, res, -cam.forward, phase=MODEL_PHASE, orthographic=True, attributes=pa))
    explicit = cm.composite(mb, res, cam, colours=rest, beam_colours=beam, peak_colours=peak,
                            gradients=pa.light_grad, beam_gradients=pa.beam_grad,
                            peak_gradients=pa.peak_grad)
    np.testing.assert_allclose(shipped, explicit, rtol=1e-5, atol=1e-7)
    one = cm.composite(mb, res, cam, phase=MODEL_PHASE, beam_gradients=pa.light_grad,
                       peak_gradients=pa.light_grad)
    np.testing.assert_allclose(one, cm.composite(mb, res, cam, colours=rest + beam + peak,
                                                 gradients=pa.light_grad), rtol=1e-5, atol=1e-7)
    np.testing.assert_array_equal(shipped[..., 3], one[..., 3])  # the ramps move no opacity
    rim = (shipped[..., 3] > 0.05) & (shipped[..., 3] < 0.6)
    two_rim, one_rim = (float(i[..., :3][rim].mean()) for i in (shipped, one))
    assert two_rim > 1.1 * one_rim, (two_rim, one_rim)


@pytest.mark.parametrize("kernel", ["numpy", "numba"])
def test_composite_is_linear_in_per_point_weights_of_a_term(cloud, kernel):
    """The premise of the term fits (benchmarks.ms_terms_fit, ms_view_fit, ms_rim_fit): with
    the ramps fixed, the composite of a term times per-point weights w1 + w2 is the sum of the
    two weighted composites, and the beam part's and the rest's images add to the shipped one,
    so a term m(x) written in a hat basis of a per-point x is scored exactly from one composite
    per hat. Catches a composite whose colour path is not linear (a clamp or a normalisation
    that reads the colours) in either kernel."""
    if kernel == "numba":
        pytest.importorskip("numba")
    back = cm.DirectionalLight((0.1, -0.95, -0.3))  # toward the camera: the rim's light
    res = cm.first_pass(cloud, [back], scale=0.5, **{k: v for k, v in MODEL_FIRST_PASS.items()
                                                     if k != "sky"})
    c = cloud.centers.mean(0)
    cam = cm.Camera(c + np.array([0.0, -40.0, 0.0]), c, width=64, height=48, ortho_width=1.3
                    * float(np.ptp(cloud.centers[:, 0]) + 4 * cloud.radii.max()))
    pa = cm.point_attributes(res, cloud)
    rest, beam, peak = cm.shade_terms(cloud, res, -cam.forward, phase=MODEL_PHASE,
                                      orthographic=True, attributes=pa)
    rng = np.random.default_rng(4)
    w1, w2 = rng.uniform(0.0, 2.0, (2, len(cloud), 1))
    zero = np.zeros_like(beam)

    def comp(colours, beam_colours, peak_colours=zero):
        return cm.composite(cloud, res, cam, colours=colours, beam_colours=beam_colours,
                            peak_colours=peak_colours, gradients=pa.light_grad,
                            beam_gradients=pa.beam_grad, peak_gradients=pa.peak_grad,
                            kernel=kernel)

    for weighted in (lambda w: (zero, beam * w), lambda w: (rest * w, zero),
                     lambda w: (zero, zero, peak * w)):
        both = comp(*weighted(w1 + w2))[..., :3]
        parts = comp(*weighted(w1))[..., :3] + comp(*weighted(w2))[..., :3]
        np.testing.assert_allclose(both, parts, rtol=1e-5, atol=1e-6 * both.max())
        assert both.max() > 0
    shipped = cm.composite(cloud, res, cam, phase=MODEL_PHASE, kernel=kernel)[..., :3]
    np.testing.assert_allclose(comp(zero, beam)[..., :3] + comp(rest, zero)[..., :3]
                               + comp(zero, zero, peak)[..., :3], shipped,
                               rtol=1e-5, atol=1e-6 * shipped.max())


def _sky_alone(mb, strength=1.0):
    cam = cm.Camera((0.0, -40.0, 2.0), (0.0, 0.0, 0.0), width=48, height=32)
    res = cm.first_pass(mb, [], ambient=cm.Ambient(strength), **MODEL_FIRST_PASS)
    img = cm.composite(mb, res, cam, phase=MODEL_PHASE)
    opaque = img[..., 3] >= 0.9
    return res, float((img[..., :3][opaque] / img[..., 3:][opaque]).mean())


@pytest.mark.parametrize("thicker", [1.0, 4.0])
def test_a_cloud_under_the_sky_alone_scatters_its_light_on(cloud, thicker):
    """Under a uniform sky alone an albedo-0.99 cloud sends back most of the sky's light (Cycles:
    0.78 of the sky on the look-dev's demo, docs/lookdev.md), no more than the sky (to 5 %: the
    radiance toward the eye is the shader's lobe of the fluence and flux, not the solve's own;
    1.002x on the thinner cloud); the sky's light transmitted to each metaball and scattered once
    gave 0.37x / 0.36x here (catches the sky left out of the solve, or added twice)."""
    mb = cm.Metaballs(cloud.centers, cloud.radii, density=cloud.density * thicker, albedo=0.99)
    res, radiance = _sky_alone(mb, 2.0)
    print(radiance / 2.0)
    assert 0.6 * 2.0 < radiance <= 1.05 * 2.0
    sky = res.sky_scattering
    # per metaball the sky's unscattered and scattered fluence stay within the sky's own
    assert (sky.fluence > 0).all() and (sky.beam + sky.fluence).max() <= 1.0 + 1e-9
    np.testing.assert_allclose(cm.point_attributes(res, mb).scattered,
                               sky.fluence[:, None] * res.sky_scattering.light.rgb, rtol=1e-6)


def test_the_skys_scattered_light_needs_scattering_and_is_kept_for_a_turned_sun(cloud):
    """A cloud that scatters nothing (albedo 0) gets no sky light scattered on; the sky's solve
    depends on the cloud alone, so a second sun on the same cloud reuses it (the same object's
    arrays) and a changed cloud solves again."""
    black = cm.Metaballs(cloud.centers, cloud.radii, density=cloud.density, albedo=0.0)
    res = cm.first_pass(black, [], ambient=cm.Ambient(1.0), **MODEL_FIRST_PASS)
    assert not res.sky_scattering.fluence.any() and res.sky_scattering.beam.min() > 0
    ms._SKIES.clear()
    a = cm.first_pass(cloud, [sun(0.0)], ambient=cm.Ambient(1.0), **MODEL_FIRST_PASS)
    b = cm.first_pass(cloud, [sun(60.0)], ambient=cm.Ambient(1.0), **MODEL_FIRST_PASS)
    assert b.sky_scattering.fluence is a.sky_scattering.fluence
    assert "sky_scattering" in a.timings
    thick = cm.Metaballs(cloud.centers, cloud.radii, density=cloud.density * 2, albedo=0.99)
    c = cm.first_pass(thick, [sun(60.0)], ambient=cm.Ambient(1.0), **MODEL_FIRST_PASS)
    assert not np.allclose(c.sky_scattering.fluence, a.sky_scattering.fluence)


@pytest.mark.parametrize("name", ["tower", "cumulus_b"])
def test_the_evaluation_camera_frames_the_image_as_the_truth_does(name):
    """The Mitsuba truth's ortho width spans the image's width, cm.Camera's its larger side: the
    evaluation's camera (benchmarks.evaluate.camera) must put each truth pixel's ray on the same
    pixel centre, also for the portrait tower (128 x 152: it was magnified 152 / 128, every
    tower figure of items 14-15 wrong; docs/evaluation.md item 15, part 4)."""
    from benchmarks.evaluate import camera, make_cloud
    from benchmarks.refs import scene

    truth_cam = scene.study_camera(make_cloud(name), width=128)
    origins, forward = truth_cam.ortho_rays()
    cam = camera(name, 128)
    x, y, _, _ = cam.project(origins + 40.0 * forward)
    w, h = truth_cam.width, truth_cam.height
    jj, ii = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    np.testing.assert_allclose(x, jj.ravel(), atol=1e-6)
    np.testing.assert_allclose(y, ii.ravel(), atol=1e-6)


@pytest.mark.skipif(not kernels.available(), reason="the oracle's depth loops need numba")
def test_the_beam_oracles_exact_depth_is_the_truths_half_line_depth():
    """benchmarks.ms_beam_oracle's exact optical depth toward the sun (docs/evaluation.md item
    16) is benchmarks.refs.clouds.halfline_optical_depth at each centre, its gradient that
    depth's central difference, and the split prototype (far blobs on maps) within 2 % (its
    gradient for 99 % of the centres: the maps' bilinear read blurs a few sharp ones)."""
    from benchmarks.evaluate import make_cloud, metaballs
    from benchmarks.ms_beam_oracle import sun_depths, sun_depths_split
    from benchmarks.refs import clouds

    c, mb = make_cloud("cumulus_b"), metaballs("cumulus_b")
    toward = np.array([0.3, 0.8, 0.52])
    toward /= np.linalg.norm(toward)
    pick = np.argsort(mb.centers @ toward)[::97]  # deep to shallow along the sun
    tau, grad = sun_depths(mb.centers, mb.radii, mb.density, toward)
    ref = clouds.halfline_optical_depth(c, mb.centers[pick], toward)
    assert ref.max() > 4.0 and ref.min() < 0.5
    np.testing.assert_allclose(tau[pick], ref, rtol=2e-3, atol=1e-3)
    h = 1e-3
    for axis in range(3):
        dp = np.zeros(3)
        dp[axis] = h
        fd = (clouds.halfline_optical_depth(c, mb.centers[pick] + dp, toward)
              - clouds.halfline_optical_depth(c, mb.centers[pick] - dp, toward)) / (2 * h)
        np.testing.assert_allclose(grad[pick, axis], fd, rtol=5e-3, atol=5e-3)
    tau_s, grad_s = sun_depths_split(mb.centers, mb.radii, mb.density, toward)
    np.testing.assert_allclose(tau_s, tau, rtol=0.02, atol=1e-3)
    off = np.linalg.norm(grad_s - grad, axis=1) / np.linalg.norm(grad, axis=1).max()
    assert np.quantile(off, 0.99) < 0.02


@pytest.mark.skipif(not kernels.available(), reason="the oracle's depth loops need numba")
def test_the_additive_matrixs_depth_is_near_the_exact_and_a_top_hat_write_flattens_its_slope():
    """benchmarks.ms_beam_oracle's cheap depth (docs/evaluation.md item 16, the additive
    matrix): each metaball's Gaussian column summed on a second matrix in the sweep order, read
    bilinearly at the centre, plus its own half column and the hidden neighbours' depth, is within
    5 % of the exact depth at 80 % of the centres deeper than 0.5 and keeps the gradient's slope
    (median 0.9-1.1); written as the transmittance write's top hat its slope falls below."""
    from benchmarks.evaluate import metaballs
    from benchmarks.ms_beam_oracle import sun_depths, sun_depths_matrix

    mb = metaballs("cumulus_b")
    toward = np.array([0.3, 0.8, 0.52])
    toward /= np.linalg.norm(toward)
    tau, grad = sun_depths(mb.centers, mb.radii, mb.density, toward)
    deep = tau > 0.5
    n2 = (grad[deep] ** 2).sum(1)

    def slope(g):
        return float(np.median((g[deep] * grad[deep]).sum(1) / n2))

    est, g_est = sun_depths_matrix(mb.centers, mb.radii, mb.density, toward)
    assert np.quantile(np.abs(est[deep] / tau[deep] - 1.0), 0.8) < 0.05
    assert 0.9 < slope(g_est) < 1.1
    _, g_hat = sun_depths_matrix(mb.centers, mb.radii, mb.density, toward, profile="tophat")
    assert slope(g_hat) < 0.9


def test_the_peak_ramp_blends_only_the_peaks_of_suns_without_a_depth(cloud, monkeypatch):
    """PointAttributes.peak_grad: a sun lit from its depth alone ramps its forward peak with
    beam_terms' own log-gradient, exactly (its float32 beam_extra less w left w's rounding on
    half the metaballs, which took it through the gradients of a zero light); a second sun
    whose depth is not read (depth_read patched off for it) has its peaks in other_peaks,
    which equal beam_extra less w to float32's rounding, and its ramp blended in."""
    sun = cm.DirectionalLight((0.3, 0.2, -1.0))
    res = cm.first_pass(cloud, [sun], **MODEL_FIRST_PASS)
    assert ms.other_peaks(cloud, res) is None
    _d, _d_grad, w, w_grad = ms.beam_terms(cloud, res)
    pa = cm.point_attributes(res, cloud)
    np.testing.assert_array_equal(pa.peak_grad, np.asarray(w_grad, np.float32))
    other = cm.DirectionalLight((-0.6, 0.1, -0.8), 0.7)
    both = cm.first_pass(cloud, [sun, other], **MODEL_FIRST_PASS)
    read = ms.depth_read
    monkeypatch.setattr(ms, "depth_read", lambda part, sc: read(part, sc)
                        and part.light is not both.parts[1].light)
    peaks = ms.other_peaks(cloud, both)
    assert peaks is not None and peaks.max() > 0
    extra = ms.point_terms(cloud, both)[0].astype(np.float64)
    _d, _d_grad, w_sun, w_sun_grad = ms.beam_terms(cloud, both)
    np.testing.assert_allclose(w_sun + peaks, extra, rtol=1e-6, atol=1e-9 * extra.max())
    assert not np.allclose(cm.point_attributes(both, cloud).peak_grad, w_sun_grad, atol=1e-4)


@pytest.mark.skipif(not kernels.available(), reason="numba cannot be imported here")
def test_the_compiled_forward_peak_lookup_is_numpys(monkeypatch):
    """forward_peak's compiled lookup gives NumPy's values to the bit: depths past the table and
    below 0 (clipped), albedos over many table steps, at 0 and 1 (the last step's row and the
    next), and one albedo for all (one step, found without a sort)."""
    model = ms.MultipleScattering()
    rng = np.random.default_rng(3)
    tau = np.concatenate([rng.uniform(0.0, 70.0, 3000), [0.0, 64.0, 64.5, 1e9, -2.0]])
    mixed = rng.uniform(0.0, 1.0, tau.shape)
    mixed[:4] = (0.0, 1.0, 0.999, 0.5)
    for albedo in (mixed, np.where(mixed > 0.5, 1.0, 0.0), 0.99, np.full(tau.shape, 0.9)):
        monkeypatch.setattr(kernels, "active", lambda: "numpy")
        want = ms.forward_peak(tau, albedo, model)
        monkeypatch.setattr(kernels, "active", lambda: "numba")
        got = ms.forward_peak(tau, albedo, model)
        np.testing.assert_array_equal(got, want)
        assert len(np.unique(got)) > 2000  # the points read their own places in the table


def test_point_terms_share_the_peak_weights_they_are_given(cloud):
    """point_terms, beam_terms and other_peaks given peak_weights (what point_attributes
    passes, computed once) give what they compute on their own, and read what they are given
    (a weight doubled doubles beam_extra and w); a model beside weights is refused."""
    suns = [cm.DirectionalLight((0.3, 0.2, -1.0)), cm.DirectionalLight((-0.6, 0.1, -0.8), 0.7)]
    res = cm.first_pass(cloud, suns, **MODEL_FIRST_PASS)
    weights = ms.peak_weights(cloud, res)
    assert len(weights) == 2 and all(w.max() > 0 for w in weights)
    for own, shared in ((ms.point_terms(cloud, res), ms.point_terms(cloud, res, weights=weights)),
                        (ms.beam_terms(cloud, res), ms.beam_terms(cloud, res, weights))):
        for a, b in zip(own, shared, strict=True):
            np.testing.assert_array_equal(a, b)
    doubled = [2.0 * w for w in weights]
    np.testing.assert_allclose(ms.point_terms(cloud, res, weights=doubled)[0],
                               2.0 * ms.point_terms(cloud, res)[0], rtol=1e-6)
    np.testing.assert_allclose(ms.beam_terms(cloud, res, doubled)[2],
                               2.0 * ms.beam_terms(cloud, res)[2], rtol=1e-12)
    with pytest.raises(ValueError, match="model or weights"):
        ms.point_terms(cloud, res, model=ms.MultipleScattering(), weights=weights)


@pytest.mark.skipif(not kernels.available(), reason="numba cannot be imported here")
def test_the_compiled_mean_direction_is_numpys(monkeypatch):
    """mean_direction's compiled loop gives NumPy's where / norm / shortening to the bit: zero
    and negative fluence (0), a fluence below 1e-300, directions longer than MU_MAX (shortened
    to it) and shorter (kept)."""
    rng = np.random.default_rng(5)
    flux = rng.normal(size=(4000, 3))
    fluence = rng.uniform(0.0, 3.0, 4000)
    fluence[:4] = (0.0, -1.0, 1e-310, 1e-300)
    flux[:4] *= 1e-300  # a flux as faint as its fluence (no overflow in NumPy's norm)
    monkeypatch.setattr(kernels, "active", lambda: "numpy")
    want = ms.mean_direction(flux, fluence)
    monkeypatch.setattr(kernels, "active", lambda: "numba")
    got = ms.mean_direction(flux, fluence)
    np.testing.assert_array_equal(got, want)
    length = np.linalg.norm(got, axis=1)
    assert np.all(got[:2] == 0.0) and np.isclose(length.max(), ms.MU_MAX)
    assert np.any(length < 0.5 * ms.MU_MAX)
