"""A density fill's silhouette against its field's (issue 9: the plume fog VDB covered 4.2 %
less of the frame than Cycles renders it, and 6-7 % less with finer fills).

The reference is exact: the column optical depth of the grid's trilinear interpolation (how
Cycles samples a VDB), seen along y by an orthographic camera. The fill's metaballs are drawn
as the compositor draws them, Gaussians of column depth peak x sqrt(2 pi) sigma."""

import numpy as np
import pytest

from cloudmatrix import budget, fill, kernels, shapes, volume_optics

#: the fog of benchmarks/source_vs_cycles.py: the smoke sample's plume on voxels of 0.2, its
#: camera's pixel (0.36 voxel), its Min Radius 4 px (block side 1.42 voxels) and 2 px
VOXEL, PIXEL, SIDES = 0.2, 0.36, (1.42, 0.71)
VISIBLE_TAU = -np.log(0.95)  # alpha 0.05: the benchmark's coverage


@pytest.fixture(scope="module")
def plume():
    field = shapes.plume_field(seed=4, height=9.0, radius=0.5, spread=0.16, bend=2.5,
                               density=1.5, rise=0.6)
    values, _origin = field.grid(VOXEL, 0.0, *field.bounds(0.0))
    return np.where(values > 0.01, values.astype(np.float64), 0.0)


def _pixels(shape, pixel=PIXEL):
    return [np.arange(-3.0, n + 2.0, pixel) for n in (shape[0], shape[2])]


def _exact_depth(a, pixel=PIXEL):
    """Column optical depth of the trilinear field along y: the voxel sums (a piecewise-linear
    function integrates to its samples' sum), interpolated bilinearly across the columns."""
    columns = np.pad(a.sum(1) * VOXEL, 1)
    (gx, gz), out = _pixels(a.shape, pixel), 0.0
    ix, iz = np.floor(gx + 1).astype(int), np.floor(gz + 1).astype(int)
    tx, tz = gx + 1 - ix, gz + 1 - iz
    for dx in (0, 1):
        for dz in (0, 1):
            w = np.outer(tx if dx else 1 - tx, tz if dz else 1 - tz)
            out = out + w * columns[np.ix_(np.clip(ix + dx, 0, columns.shape[0] - 1),
                                           np.clip(iz + dz, 0, columns.shape[1] - 1))]
    return out


def _splat_columns(centres, sigma, depth0, gx, gz):
    """Column optical depth on the pixel grid (gx, gz) of Gaussians of peak depth ``depth0``."""
    out = np.zeros((len(gx), len(gz)))
    for (x, _y, z), sg, d in zip(centres, sigma, depth0, strict=True):
        ix, iz = np.abs(gx - x) < 4 * sg, np.abs(gz - z) < 4 * sg
        out[np.ix_(ix, iz)] += d * np.outer(np.exp(-((gx[ix] - x) ** 2) / (2 * sg * sg)),
                                            np.exp(-((gz[iz] - z) ** 2) / (2 * sg * sg)))
    return out


def _fill_depth(a, side, pixel=PIXEL):
    """Column optical depth of the fill's Gaussians (sigma = radius / 2, radius = side)."""
    c, v, s, _k = fill.fill_volume_adaptive(a, np.zeros(3), side, np.inf, 0.0, budget.CAP_STEP,
                                            k_floor=side)
    sigma = s / 2.0
    peak = volume_optics.block_peak_density(v, s * VOXEL, s * VOXEL)
    depth0 = peak * np.sqrt(2.0 * np.pi) * sigma * VOXEL
    (gx, gz) = _pixels(a.shape, pixel)
    return _splat_columns(c, sigma, depth0, gx, gz)


def test_a_thin_plume_covers_its_field_at_two_detail_levels(plume):
    """Catches the two causes measured: a fill that treated voxels as boxes (its silhouette
    ends half a voxel short of the trilinear field's) and moved its edge blocks to their centres
    of mass (pulling thin wisps in, where alpha is 0.05-0.1). Before: coverage -2.8 % at the
    shipped side and -4.6 % at half of it, the thin edge's depth 0.79 / 0.68 of the field's.
    Now (the boundary's blocks moved inward, ``fill.edge_shape``): within 3 % at both
    (-0.9 / -0.4 %), the thin edge's depth 0.93 / 1.00 (every finest metaball 0.85 wide:
    +0.3 / -0.6 %, 1.05 / 0.98; 0.7 wide: -2.2 / -1.4 %, 0.90 / 0.93)."""
    exact = _exact_depth(plume)
    seen = exact > VISIBLE_TAU
    thin = (1 - np.exp(-exact) > 0.05) & (1 - np.exp(-exact) <= 0.1)
    for side in SIDES:
        depth = _fill_depth(plume, side)
        assert (depth > VISIBLE_TAU).mean() == pytest.approx(seen.mean(), rel=0.03), side
        ratio = depth[thin].sum() / exact[thin].sum()
        print(f"side {side}: coverage {(depth > VISIBLE_TAU).mean() / seen.mean() - 1:+.3f}, "
              f"thin edge depth x{ratio:.3f}")
        assert ratio == pytest.approx(1.0, abs=0.15), side


def test_tent_means_are_the_trilinear_fields_means(monkeypatch):
    """The fill's box means of the trilinear field, checked against the field itself averaged
    on a fine grid inside each cube (both kernels): cubes inside, across the edge and reaching
    the field's end one voxel beyond the last voxel's centre."""
    rng = np.random.default_rng(3)
    a = rng.random((5, 6, 4))
    centres = np.array([[1.3, 2.2, 0.4], [0.0, 0.0, 0.0], [4.5, 5.5, 3.5], [-0.6, 2.0, 1.0]])
    sides = np.array([1.7, 2.0, 1.0, 0.8])
    brute = []
    for c, s in zip(centres, sides, strict=True):
        g = [c[i] - s / 2 + (np.arange(48) + 0.5) * s / 48 for i in range(3)]
        pts = np.stack(np.meshgrid(*g, indexing="ij"), -1).reshape(-1, 3)
        brute.append(fill.trilinear(a, pts).mean())
    for kernel in ("numpy", "numba") if kernels.available() else ("numpy",):
        monkeypatch.setattr(kernels, "active", lambda k=kernel: k)
        got = fill._TentSums(a).mean(centres, sides)
        np.testing.assert_allclose(got, brute, rtol=2e-3, err_msg=kernel)
        whole = fill._TentSums(a).mean(np.array([[2.0, 2.5, 1.5]]), 12.0)[0] * 12.0**3
        assert whole == pytest.approx(a.sum(), rel=1e-12), kernel


def test_fill_keeps_the_mass_with_its_edge_moved_in(plume, monkeypatch):
    """The boundary's finest metaballs move inward (fill.edge_shape) and may be narrower
    (EDGE_WIDTH): catches a shift outward (the silhouette would grow instead of shrinking), one
    beyond EDGE_SHIFT sides, and a narrowing that does not raise the value (mass value x side^3
    lost)."""
    k, shift = 1.42, fill.EDGE_SHIFT
    c0, v0, s0, _ = fill.fill_volume_adaptive(plume, np.zeros(3), k, np.inf, 0.0,
                                              budget.CAP_STEP, k_floor=k)
    assert (v0 * s0**3).sum() == pytest.approx(plume.sum(), rel=1e-9)
    monkeypatch.setattr(fill, "EDGE_SHIFT", 0.0)
    c1, _v, _s, _ = fill.fill_volume_adaptive(plume, np.zeros(3), k, np.inf, 0.0,
                                              budget.CAP_STEP, k_floor=k)
    moved = np.linalg.norm(c0 - c1, axis=1)
    assert moved.max() <= shift * k * (1 + 1e-9)
    assert (moved > 0.5 * shift * k).mean() > 0.2  # a plume is mostly boundary
    sel = moved > 1e-6
    assert (fill.trilinear(plume, c0[sel]) >= fill.trilinear(plume, c1[sel])).mean() > 0.9
    monkeypatch.setattr(fill, "EDGE_WIDTH", 0.8)
    _c, v, s, _ = fill.fill_volume_adaptive(plume, np.zeros(3), k, np.inf, 0.0,
                                            budget.CAP_STEP, k_floor=k)
    assert np.isclose(s.min(), 0.8 * k)
    assert (v * s**3).sum() == pytest.approx(plume.sum(), rel=1e-9)


def _lattice_ripple(a, depth, exact, k, pixel, bins=6):
    """RMS over the finest lattice's phase (``bins`` x ``bins`` bins across the view; the finest
    blocks' centres sit at (m + 1/2) k - 1/2) of the fill's column depth over the exact one, at
    the pixels where the exact depth is 0.3-10 (inside the cloud, where a ripple shows), over
    its mean: the lattice-locked part of the fill's error, what draws rows of dots."""
    (gx, gz) = _pixels(a.shape, pixel)
    sel = (exact > 0.3) & (exact < 10.0)
    px, pz = (np.floor(np.mod((g + 0.5) / k - 0.5, 1.0) * bins).astype(int) for g in (gx, gz))
    key = (px[:, None] * bins + pz[None, :])[sel]
    ratio = (depth / np.maximum(exact, 1e-12))[sel]
    count = np.bincount(key, minlength=bins * bins)
    mean = np.bincount(key, ratio, minlength=bins * bins) / np.maximum(count, 1)
    mu = (count * mean).sum() / count.sum()
    return float(np.sqrt((count * (mean - mu) ** 2).sum() / count.sum()) / mu)


def test_a_sharp_edge_without_the_lattice_ripple(plume):
    """Issue 9: the edge's correction must not draw the lattice. Catches narrowing every
    finest-level metaball: at 0.7 wide (the silhouette right, coverage -0.5 %) the lattice
    ripple was 16 % and the demo showed rows of dots; at 0.85 (shipped before) 5.4 %, and a
    faint grid remained. Full width at the block centres has no ripple (1.6 %) but covers
    +3.1 %. Now (full width, the boundary's blocks moved inward, ``fill.edge_shape``): ripple
    1.4 %, coverage -0.6 %. Pixels a sixth of the finest side, orthographic along y, the
    shipped side 1.42 voxels."""
    side, pixel = SIDES[0], SIDES[0] / 6.0
    exact = _exact_depth(plume, pixel)
    depth = _fill_depth(plume, side, pixel)
    ripple = _lattice_ripple(plume, depth, exact, side, pixel)
    cover = (depth > VISIBLE_TAU).mean() / (exact > VISIBLE_TAU).mean() - 1.0
    print(f"ripple {ripple:.3f}, coverage {cover:+.3f}")
    assert ripple < 0.03
    assert abs(cover) < 0.025


def _fog_ball(radius_vox=15):
    """The Blender budget test's fog VDB (tests/blender/bl_helpers.write_vdb): a ball of value
    1 - r / radius_vox, cropped at its threshold 0.01."""
    half = radius_vox + 1
    ijk = np.indices((2 * half + 1,) * 3).transpose(1, 2, 3, 0) - half
    a = np.clip(1.0 - np.linalg.norm(ijk, axis=-1) / radius_vox, 0.0, None)
    return np.where(a > 0.01, a, 0.0)


def _fill_depth_of(a, side, extinction, known: bool):
    """:func:`_fill_depth` for a medium of ``extinction`` per unit value, the fill told its
    optical depth (``known``) or not (the boundary moves EDGE_SHIFT)."""
    dpv = fill.column_depth_per_value(extinction, VOXEL) if known else None
    origin = -(np.array(a.shape) // 2)  # the ball's centre at index 0, as in the VDB
    c, v, s, _k = fill.fill_volume_adaptive(a, origin, side, np.inf, 0.0, budget.CAP_STEP,
                                            k_floor=side, depth_per_value=dpv)
    c = c - origin
    sigma = s / 2.0
    depth0 = extinction * v * s * VOXEL * 2.0 / np.pi  # mass / (2 pi sigma^2), in world units
    (gx, gz) = _pixels(a.shape)
    return _splat_columns(c, sigma, depth0, gx, gz)


@pytest.mark.parametrize("extinction", [1.0, 4.0, 16.0])
def test_a_dense_fog_keeps_its_silhouette_at_two_budgets(extinction):
    """Issue 11: the budget test's fog VDB (extinction 4 per unit) covered 4.5 % more at 1 000
    metaballs (blocks of 2.52 voxels) than at 8 000 (1.26): one inward move (EDGE_SHIFT sides)
    for every boundary block, whatever its optical depth, while a Gaussian's tail is seen out
    to sigma sqrt(2 ln(tau / 0.05)), further for a denser block. With the optical depth known
    (``fill.edge_shift``) both sides cover the exact field's silhouette within 3 % at
    extinctions 1, 4 and 16 (now -0.9 / -0.3, +0.2 / +0.5, +2.4 / +2.0 %); the single move is
    > 3 % over at the coarse side from 4 up (+3.8 %, +10.8 %: the fill before). The lattice's
    phase against the ball (here the VDB's, its centre at index 0) moves the coarse side's
    figure by up to 5 points (docs/algorithm.md, "The fill's edge and the optical depth")."""
    a = _fog_ball()
    exact = _exact_depth(a) * extinction
    seen = (exact > VISIBLE_TAU).mean()
    for side in (2.52, 1.26):
        cover = (_fill_depth_of(a, side, extinction, True) > VISIBLE_TAU).mean() / seen - 1
        print(f"extinction {extinction}, side {side}: coverage {cover:+.3f}")
        assert abs(cover) < 0.03, (extinction, side, cover)
    if extinction >= 4.0:
        old = (_fill_depth_of(a, 2.52, extinction, False) > VISIBLE_TAU).mean() / seen - 1
        assert old > 0.03, old
