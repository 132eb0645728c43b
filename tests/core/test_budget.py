"""cloudmatrix.budget: the one place that decides how many metaballs a cloud gets."""

import functools

import numpy as np
import pytest

import cloudmatrix as cm
from cloudmatrix import budget


def test_auto_fill_spacing_never_finer_than_the_camera_shows():
    b = budget.make_budget("AUTO", 5000, 20000, min_pixels=4, pixel_size=0.05)
    assert b.min_radius == pytest.approx(0.2)
    assert budget.fill_spacing(1.0, b) == pytest.approx(0.2, rel=0.01)  # 125 metaballs, not 20000
    assert budget.fill_count(1000.0, b) == 20000  # a big source hits the cap
    fixed = budget.make_budget("FIXED", 1000, 20000, 4, 0.05)
    assert fixed.min_radius is None
    assert budget.fill_spacing(8.0, fixed) == pytest.approx(0.2)


def test_particle_cap_from_camera_and_particle_size():
    """Particles smaller than the smallest useful metaball are merged: the cap holds their
    volume in metaballs of min_radius. It depends on the particle count and size, not on how
    many are alive (so not on the frame a cloud was converted on)."""
    b = budget.make_budget("AUTO", 0, 20000, min_pixels=4, pixel_size=0.1)  # r_min 0.4
    assert budget.particle_cap(b, 1000, 0.4) == 1000  # all visible: one each
    assert budget.particle_cap(b, 1000, 0.2) == 125
    assert budget.particle_cap(budget.Budget(300), 1000, 0.01) == 300  # fixed: the budget


def test_particle_subset_changes_smoothly_as_particles_are_born():
    """Kept particles stay kept while the count rises (births replace members one at a time),
    and the kept volume equals the alive volume."""
    radii = np.full(5000, 0.1)
    prev = None
    for alive in (100, 1000, 1001, 1010, 3000):
        ids = np.arange(alive)
        keep, factor = budget.particle_subset(ids, radii[:alive], 500)
        assert len(keep) == min(alive, 500)
        assert np.sum((radii[keep] * factor) ** 3) == pytest.approx(np.sum(radii[:alive] ** 3))
        if prev is not None and alive - prev[0] <= 10:
            assert len(set(keep) - set(prev[1])) <= alive - prev[0]  # at most one per birth
        prev = (alive, ids[keep])


def test_particle_rank_is_the_same_in_any_process():
    keep, _ = budget.particle_subset(np.arange(20), np.ones(20), 5)
    assert keep.tolist() == budget.particle_subset(np.arange(20), np.ones(20), 5)[0].tolist()
    assert keep.tolist() != [0, 1, 2, 3, 4]  # not the emission order


def test_volume_ladder_is_decided_per_frame():
    """A frame's lattice step depends on that frame alone: the same active volume gives the same
    step whatever came before; a volume grown 3.4x coarsens, keeping the count under the cap."""
    small = budget.volume_block(0.0, 4000, cap=150)
    assert small == budget.volume_block(0.0, 4000, cap=150)
    count = 4000 / small**3
    assert 150 * budget.CAP_TOLERANCE / budget.CAP_STEP**3 < count <= 150 * budget.CAP_TOLERANCE
    grown = budget.volume_block(0.0, 13600, cap=150)
    assert grown > small and 13600 / grown**3 <= 150 * budget.CAP_TOLERANCE
    assert budget.volume_block(3.0, 10, cap=150) == 3.0  # never finer than Auto's min radius


def test_pixel_size_follows_distance_and_resolution():
    mb = cm.shapes.box(200, (2, 2, 2), seed=1)
    near = cm.Camera((0, -10, 0), (0, 0, 0), fov_deg=40, width=200, height=100)
    far = cm.Camera((0, -40, 0), (0, 0, 0), fov_deg=40, width=200, height=100)
    big = cm.Camera((0, -10, 0), (0, 0, 0), fov_deg=40, width=400, height=200)
    p = budget.pixel_size_at(mb.centers, near)
    assert p == pytest.approx(10 * 2 * np.tan(np.radians(20)) / 200, rel=0.05)
    assert budget.pixel_size_at(mb.centers, far) == pytest.approx(4 * p, rel=0.05)
    assert budget.pixel_size_at(mb.centers, big) == pytest.approx(p / 2, rel=1e-6)


def test_scale_never_finer_than_the_screen():
    mb = cm.shapes.box(200, seed=1, radius=0.3)
    assert budget.choose_scale(mb.radii, pixel_size=0.3 / 10) == pytest.approx(0.5, rel=0.1)
    assert budget.choose_scale(mb.radii, pixel_size=0.3 / 2) == 1.0  # 2-px metaballs: full res


def test_density_per_unit_keeps_the_optical_mass_at_any_budget():
    """Issue 11: a fill's metaballs each carry Density x their cell's volume, so the total optical
    mass (sum of peak optical depth x radius^2) of a 1 000 and an 8 000 metaball fill of the same
    volume agree (with the extinction ratio kept per metaball it doubled)."""
    from cloudmatrix.optics import peak_optical_depth

    volume = 8.0
    masses = []
    for n, cell, scale in ((1000, budget.CELL_CUBE, 1.0), (8000, budget.CELL_CUBE, 1.0),
                           (1000, budget.CELL_CUBE, 1.5), (8000, budget.CELL_BALL, 1.0)):
        side = (volume / n) ** (1.0 / 3.0)
        if cell == budget.CELL_BALL:  # n balls holding the same volume
            side = (volume / n / (4.0 * np.pi / 3.0)) ** (1.0 / 3.0)
        r = np.full(n, side * scale)
        tau = peak_optical_depth(budget.cell_peak_density(2.0, r, scale, cell), r)
        masses.append(float(np.sum(tau * r**2)))  # a Radius Scale widens, adds no medium
    np.testing.assert_allclose(masses, masses[0], rtol=1e-9)


def test_default_density_gives_the_former_default_extinction():
    """A new cloud without a material gets the Density whose metaball at the reference detail
    has the former default extinction ratio 0.3 (it looks as Convert made it before)."""
    from cloudmatrix.optics import extinction_ratio

    for cell in (budget.CELL_CUBE, budget.CELL_BALL):
        for r, scale in ((0.1, 1.0), (0.5, 2.0)):
            d = budget.default_density(r, scale, cell)
            e = extinction_ratio(budget.cell_peak_density(d, r, scale, cell), r)
            assert e == pytest.approx(budget.DEFAULT_EXTINCTION)


def test_colour_albedo_splits_into_grey_albedo_and_tint():
    """albedo x tint gives back the colour; the grey albedo is its luminance, the tint has
    luminance 1; black scatters nothing (no division by zero)."""
    from cloudmatrix.optics import LUMA, albedo_and_tint

    a, tint = albedo_and_tint((1.0, 0.5, 0.25))
    np.testing.assert_allclose(a * tint, (1.0, 0.5, 0.25))
    assert float(tint @ LUMA) == pytest.approx(1.0) and a == pytest.approx(0.58825)
    assert albedo_and_tint((0.0, 0.0, 0.0))[0] == 0.0


def test_matrix_follows_metaballs_smaller_than_its_element():
    """The first pass's pixel size: the camera's where the median metaball covers at least
    MIN_FOOTPRINT elements in radius, finer where it would cover fewer (never coarser)."""
    radii = np.full(10, 0.5)
    assert budget.matrix_pixel_size(0.1, 0.5, radii) == 0.1  # 2.5 elements: the screen's
    fine = budget.matrix_pixel_size(0.108, 0.5, np.full(10, 0.08))  # 0.37 elements
    assert fine / 0.5 == pytest.approx(0.08 / budget.MIN_FOOTPRINT)
    assert budget.matrix_pixel_size(0.1, 0.5, np.zeros(0)) == 0.1  # no metaballs: no change


#: the Blender budget test's scene (tests/blender/test_sources.py): default camera 12 units away,
#: 80 x 60 pixels (pixel 0.108 at the cloud), Scale Factor 0.5, its sun and default world
_CAMERA = dict(position=(0, -12, 0), look_at=(0, 0, 0), up=(0, 0, 1), fov_deg=39.6, width=80,
               height=60)
_SUN = cm.DirectionalLight((-2 / 3, 1 / 3, -2 / 3), intensity=0.0796)
_SKY = cm.Ambient(1.0, (0.0509,) * 3)


@functools.cache  # the brightness and the coverage tests render the same clouds
def _particle_render(count, cap, pixel_size, gather=True, edge=True):
    """Mean brightness of ``count`` particles of size 0.08 jittered through a cube of side 3
    (one at random in each cell of a lattice, as Blender's Jittered volume emission spreads
    them; Density 3.34 over each particle's ball), converted at ``cap`` metaballs as the
    particle reader does (``budget.particle_subset``; with ``edge`` ``budget.kept_particles``,
    the edge kept first and each kept particle's own volume; with ``gather`` drawn where
    ``budget.subset_centres`` puts them), lit with the first pass at
    ``pixel_size(camera pixel, scale, radii)`` and rendered by the core compositor: (coverage,
    alpha > 0.05; mean brightness)."""
    rng = np.random.default_rng(7)
    n = round(count ** (1 / 3))
    cells = np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), -1).reshape(-1, 3)
    centers = (cells + rng.uniform(0, 1, cells.shape)) * (3.0 / n) - 1.5
    count = len(centers)
    r0 = np.full(count, 0.08)
    if edge:  # the reader's subset: the edge kept first, each its own share of the volume
        keep, factor, grow = budget.kept_particles(np.arange(count), r0, cap, centers)
    else:
        keep, factor = budget.particle_subset(np.arange(count), r0, cap)
        grow = np.full(len(keep), factor)
    radii = 0.08 * grow
    peak = budget.cell_peak_density(3.34, radii, 1.0, budget.CELL_BALL)
    drawn = (budget.subset_centres(centers, np.full(count, 0.08), keep, factor) if gather
             else centers[keep])
    mb = cm.Metaballs(drawn, radii, density=peak, albedo=0.99)
    res = cm.first_pass(mb, [_SUN], ambient=_SKY, pixel_size=pixel_size(0.108, 0.5, radii),
                        scale=0.5, **cm.presets.PHYSICAL_FIRST_PASS)
    img = cm.composite(mb, res, cm.Camera(**_CAMERA), phase=cm.presets.PHYSICAL_PHASE)
    lum = img[..., :3] @ np.array([0.2126, 0.7152, 0.0722])
    return float((img[..., 3] > 0.05).mean()), float(lum.mean())


def test_particles_at_two_budgets_render_alike():
    """8 000 particles at budgets 1 000 (a subset of twice the radius) and 8 000 (all of them):
    the same brightness within 3 % (the budget test's criterion; now +2.7 % with the edge kept
    first, +2.5 % with the plain rank, +2.3 % before the fitted lobe of docs/evaluation.md item
    10). Catches the
    matrix coarser than the metaballs: at the camera's pixel the 8 000 particles were 0.37
    elements in radius and rendered 30 % darker (the Blender budget test: -29.2 %); and the
    first pass's own dependence on the metaball size, which the shipped detail fix removes
    (tests/core/test_detail_invariance.py): without it -11.5 %. (The coverage, alpha > 0.05,
    is -5.8 % here: the subset's larger radii, not the light.)"""
    _, coarse = _particle_render(8000, 1000, budget.matrix_pixel_size)
    _, fine = _particle_render(8000, 8000, budget.matrix_pixel_size)
    assert fine == pytest.approx(coarse, rel=0.03), (coarse, fine)


def test_particles_at_two_budgets_cover_alike():
    """The same two renders' coverage (alpha > 0.05) within 3 % (the budget test's criterion).
    Catches the kept particles drawn where they are: each grown to keep the volume, their
    Gaussians blurred the cloud's edge out further, 1 000 of 8 000 covered 5.8 % more; drawn at
    the mean of their neighbours (``budget.subset_centres``: inward at the edge) -2.7 % (and the
    brightness -2.3 % -> +0.4 %)."""
    c_coarse, _ = _particle_render(8000, 1000, budget.matrix_pixel_size)
    c_fine, _ = _particle_render(8000, 8000, budget.matrix_pixel_size)
    c_before, _ = _particle_render(8000, 1000, budget.matrix_pixel_size, gather=False)
    print(c_before, c_coarse, c_fine)
    assert c_fine == pytest.approx(c_coarse, rel=0.03), (c_coarse, c_fine)
    assert c_fine < 0.97 * c_before  # the test can fail: the subset drawn in place does


def test_subset_centres_move_inward_at_the_edge_and_continuously():
    """Catches a gather that jumps (a particle changing which kept one it belongs to, as a
    nearest-neighbour assignment would: the cloud would flicker as particles move), one that
    moves the kept particles outward or when every particle is kept (a pop where the count
    crosses the cap), and one that moves the inside on the whole (there a kept particle moves
    only toward its own neighbours' random clumps)."""
    rng = np.random.default_rng(3)
    pts = rng.uniform(-1.5, 1.5, (8000, 3))
    radii = np.full(len(pts), 0.08)
    keep, factor = budget.particle_subset(np.arange(len(pts)), radii, 1000)
    moved = budget.subset_centres(pts, radii, keep, factor) - pts[keep]
    edge = np.abs(pts[keep]).max(1) > 1.35
    inward = -(moved * np.sign(pts[keep]) * (np.abs(pts[keep]) > 1.35)).sum(1)
    assert np.median(inward[edge]) > 0.02  # the edge's move, ~the added reach 0.14 / 5
    assert np.abs(moved[~edge].mean(0)).max() < 0.2 * np.median(inward[edge])  # noise inside
    all_kept = budget.subset_centres(pts, radii, np.arange(len(pts)), 1.0)
    np.testing.assert_array_equal(all_kept, pts)
    nudged = pts + rng.normal(0.0, 1e-4, pts.shape)  # a tiny motion of every particle
    step = budget.subset_centres(nudged, radii, keep, factor) - (moved + pts[keep])
    assert np.abs(step).max() < 2e-3, np.abs(step).max()


def test_subset_centres_of_a_far_spread_system_equal_the_dense_gather():
    """A particle far away makes the gather's lattice too large to hold (the sparse path, only
    the occupied corners): catches that path giving other centres than the dense lattice's
    (a corner key packed wrongly, a kept particle's corner missed)."""
    rng = np.random.default_rng(5)
    pts = rng.uniform(-1.0, 1.0, (4000, 3))
    radii = np.full(len(pts), 0.06)
    keep, factor = budget.particle_subset(np.arange(len(pts)), radii, 500)
    dense = budget.subset_centres(pts, radii, keep, factor)
    far = np.vstack([pts, [[2e3, -2e3, 2e3]]])
    sparse = budget.subset_centres(far, np.append(radii, 0.06), keep, factor)
    assert np.abs(dense - pts[keep]).max() > 1e-3  # the gather moved them
    np.testing.assert_allclose(sparse, dense, rtol=0, atol=1e-12)


def test_kept_particles_build_one_lattice_for_the_edge_and_the_volumes(monkeypatch):
    """``budget.kept_particles`` (the particle reader's subset) builds the tent lattice once a
    frame, where the reader built it twice (the edge score's and the volumes' widths, equal for
    particles of one size), and keeps what the two calls keep: the same subset and factor, the
    same radius factors for particles of one size, within 5 % where the sizes vary (the volumes'
    width now twice the grown median radius, not the median x the factor). Figures (200 000
    alive kept at 20 000, fastest / median of 5): 0.511 / 0.567 s -> 0.321 / 0.333 s."""
    rng = np.random.default_rng(3)
    pts, ids = rng.uniform(-1.5, 1.5, (8000, 3)), np.arange(8000)
    built = []
    real = budget._tent_lattice
    monkeypatch.setattr(budget, "_tent_lattice", lambda *a: built.append(a[1]) or real(*a))
    for size in (np.full(8000, 0.08), rng.uniform(0.04, 0.12, 8000)):
        built.clear()
        keep, factor, grow = budget.kept_particles(ids, size, 1000, pts)
        assert len(built) == 1
        k2, f2 = budget.particle_subset(ids, size, 1000, pts)
        vol = budget.subset_volumes(pts, size, k2, 2.0 * float(np.median(size)) * f2)
        np.testing.assert_array_equal(keep, k2)
        assert factor == f2
        np.testing.assert_allclose(grow, np.cbrt(vol), rtol=1e-12 if np.ptp(size) == 0 else 0.05)
    assert budget.kept_particles(ids[:500], size[:500], 1000, pts[:500])[2].tolist() == [1.0] * 500
