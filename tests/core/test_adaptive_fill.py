"""The multi-level (adaptive) volume fill: mass, refinement where the field changes, the band
that keeps a slightly changed field's refinement, and the budget (issue 13 item 1)."""

import numpy as np
import pytest

from cloudmatrix import budget, fill


def ball(n=48, radius=16.0, soft=3.0, shift=(0.0, 0.0, 0.0)):
    """A dense ball with a soft edge ``soft`` voxels wide, centred in an n^3 grid."""
    x = np.indices((n, n, n)).transpose(1, 2, 3, 0) - (n - 1) / 2 - np.asarray(shift)
    r = np.linalg.norm(x, axis=-1)
    return np.clip((radius - r) / soft, 0.0, 1.0) * 2.0


def test_mass_is_conserved_exactly():
    """Catches a fill that loses the fringe's mass (today's uniform fill drops blocks whose
    centre is below the threshold) or counts a split block's mass twice (both levels kept in the
    band): the blocks' masses, value x side^3, sum to the field's."""
    a = ball(shift=(0.3, -0.2, 0.1))
    c, v, s = fill.adaptive_blocks(a, (5, -3, 2), 2.0)
    assert len(np.unique(s)) == 2
    assert abs((v * s**3).sum() / a.sum() - 1.0) < 1e-9


def test_boundary_blocks_are_finer_than_interior():
    """Catches a criterion that refines everywhere or nowhere: small blocks sit at the edge,
    large ones deep inside."""
    a = ball(n=64, radius=24.0)
    c, v, s = fill.adaptive_blocks(a, (0, 0, 0), 2.0)
    r = np.linalg.norm(c - 31.5, axis=1)
    fine, coarse = s == s.min(), s == s.max()
    assert coarse.sum() > 20 and fine.sum() > 20
    assert np.median(r[fine]) > 20.0 > np.median(r[coarse])
    assert r[coarse].max() < 22.0  # no large block reaches the soft edge (r > 21)


def test_fewer_metaballs_than_uniform_at_the_same_finest_side():
    """Catches a multi-level fill that saves nothing: at the finest side of a uniform lattice it
    needs far fewer blocks (the interior is coarse)."""
    a = ball(n=64, radius=24.0)
    _, v, _ = fill.adaptive_blocks(a, (0, 0, 0), 2.0)
    uniform = fill.fill_volume(a, np.zeros(3), 2.0, np.inf, 0.0, 2.0)[1]
    assert len(v) < 0.7 * len(uniform)


def splat_blocks(res, shape):
    """The blocks' mass, summed per voxel of a 4x coarser grid (what a viewer sees, blurred)."""
    c, v, s = res
    idx = np.clip((c // 4).astype(int), 0, np.array(shape) // 4 - 1)
    out = np.zeros(tuple(np.array(shape) // 4))
    np.add.at(out, tuple(idx.T), v * s**3)
    return out


def test_noisy_field_keeps_its_refinement():
    """Catches a refinement score that follows voxel noise (e.g. taken from single voxels' min and
    max rather than block means): a field changed by 0.5 % noise keeps which blocks are split, and
    the metaballs' mass moves by about as much as the field's."""
    a = ball(n=48, radius=15.0, soft=6.0)
    rng = np.random.default_rng(1)
    b = a * (1.0 + 0.005 * rng.standard_normal(a.shape))
    ra, rb = fill.adaptive_blocks(a, (0, 0, 0), 2.0), fill.adaptive_blocks(b, (0, 0, 0), 2.0)
    keys = [set(map(tuple, np.round(np.column_stack([r[0], r[2]]) * 2).astype(int)))
            for r in (ra, rb)]
    changed = len(keys[0] ^ keys[1]) / len(keys[0])
    assert changed < 0.02
    da = np.abs(splat_blocks(ra, a.shape) - splat_blocks(rb, a.shape)).sum()
    assert da / splat_blocks(ra, a.shape).sum() < 0.02


#: the band's middle, and the step g whose blocks score it (score = 1 - 2 / (1 + g), see fine_share)
MIDDLE = sum(fill.REFINE_BAND) / 2
G_MIDDLE = 2.0 / (1.0 - MIDDLE) - 1.0


def test_field_at_the_threshold_does_not_pop():
    """Catches popping (the hysteresis the issue asks for): a step field whose blocks sit right at
    the refinement threshold (the band's middle) changed by 0.5 % moves only a sliver of its mass
    between the levels; a hard threshold moves every block of the step at once."""
    gs = (G_MIDDLE * 0.9995, G_MIDDLE * 1.0045)
    share = [fine_share(g) for g in gs]
    hard = [fine_share(g, band=(MIDDLE, MIDDLE + 1e-9)) for g in gs]
    assert abs(hard[1] - hard[0]) > 0.05  # the control: a hard switch pops here
    assert abs(share[1] - share[0]) < 0.01


def fine_share(g, band=fill.REFINE_BAND):
    """Share of the mass on the fine level for a field that steps from 1 to 1 + g at x = 16 (a
    coarse block boundary): the blocks on the dense side of the step score 1 - 2 / (1 + g) (their
    face neighbour across the step has 1 / (1 + g) of their mean)."""
    a = np.ones((32, 32, 32))
    a[16:] += g
    _, v, s = fill.adaptive_blocks(a, (0, 0, 0), 2.0, band=band, centroid=False)
    return float((v * s**3)[s == 2.0].sum() / (v * s**3).sum())


def test_band_shares_mass_continuously():
    """Catches a hard switch at the refinement threshold (popping as a source evolves): as the
    step grows, the share of the mass on the fine level changes in small steps inside the band,
    where a single threshold moves it all at once."""
    gs = np.linspace(1.2, 3.6, 25)
    band = np.diff([fine_share(g) for g in gs])
    hard = np.diff([fine_share(g, band=(MIDDLE, MIDDLE + 1e-9)) for g in gs])
    assert np.abs(hard).max() > 0.05
    assert np.abs(band).max() < 0.3 * np.abs(hard).max()


def test_budget_is_kept_and_used():
    """Catches a fill that exceeds the cap, or stops far below it: the finest rung is the
    finest whose count is within the cap."""
    a = ball(n=64, radius=24.0)
    for cap in (300, 3000):
        k0 = budget.adaptive_block(0.0, int((a > 0).sum()), cap)
        ijk, v, s, k = fill.fill_volume_adaptive(a, (0, 0, 0), k0, cap, 0.0, budget.CAP_STEP,
                                                 k_floor=0.5)
        assert len(v) <= cap
        kf = k / budget.CAP_STEP  # the next rung, filled alone (the same field: trilinear)
        finer = fill.fill_volume_adaptive(a, (0, 0, 0), kf, np.inf, 0.0, budget.CAP_STEP,
                                          k_floor=kf)
        assert finer[3] == pytest.approx(kf) and len(finer[1]) > cap
        assert abs((v * s**3).sum() / a.sum() - 1.0) < 1e-9


def test_edge_blocks_sit_at_their_mass():
    """Catches fringe blocks drawn at their block centre, half a block out in empty space (the
    Gaussian blur that made converted smoke cover 13 % too much): each block is placed at its
    centre of mass, inside the field's support."""
    a = ball(n=48, radius=15.0, soft=1.0)
    c, v, s = fill.adaptive_blocks(a, (0, 0, 0), 3.0)
    r = np.linalg.norm(c - 23.5, axis=1)
    assert r.max() < 15.0  # the support is the ball r < 15: a centre of mass lies inside
    c0, _, _ = fill.adaptive_blocks(a, (0, 0, 0), 3.0, centroid=False)
    assert np.linalg.norm(c0 - 23.5, axis=1).max() > 15.0


def test_occupancy_blocks_keep_the_filled_volume_and_refine_the_surface():
    """Meshes and metaball objects: catches a two-level fill that changes the filled volume (the
    inside cells' count) or draws large blocks at the surface: the masses sum to the count of
    inside cells, and every 2-cell block is surrounded by inside cells."""
    x = np.indices((30, 30, 30)).transpose(1, 2, 3, 0) - 14.5
    inside = np.linalg.norm(x, axis=-1) < 12.0
    c, v, s = fill.occupancy_blocks(inside, (-3, 4, 0))
    assert abs((v * s**3).sum() - inside.sum()) < 1e-6
    assert (s == 2.0).sum() > 50 and len(v) < 0.5 * inside.sum()
    big = c[s == 2.0] - (-3, 4, 0)  # back to mask indices
    r = np.linalg.norm(big - 14.5, axis=1)
    assert r.max() < 12.0 - 1.0


def test_metaball_fill_two_levels_within_cap():
    """Catches a metaball fill that ignores its cap or loses volume: the two-level fill of a
    ball element stays within the cap, is finer than the uniform spacing where the cap allows,
    and its blocks' volumes add up to the uniform lattice's filled volume (within a lattice
    cell's layer)."""
    el = fill.MetaElements.balls([(0.0, 0.0, 0.0)], 1.0, stiffness=2.0, threshold=0.6)
    sp = 0.03  # the ball's surface is 19 cells out
    uniform = len(fill.fill_metaball(el, sp))
    pts, share, side = fill.fill_metaball_adaptive(el, sp, cap=uniform)
    assert len(pts) <= uniform
    assert side.min() < sp
    vol = float((share * side**3).sum())
    assert abs(vol / (uniform * sp**3) - 1.0) < 0.05


def test_folding_light_children_is_continuous():
    """Catches a hard fold (a child below a threshold moved whole to its heaviest sibling): that
    popped as a smoke evolved (lit flicker 0.0024 against the uniform fill's 0.0023; continuous:
    0.0020). A child's mass crossing the fold threshold changes the result by about as much; the
    sum is kept."""
    base = np.array([[1.0, 0.8, 0.6, 0.3, 0.2, 0.1, 0.05, 0.0]])
    for i in (3, 4):  # children near light (0.25) and twice that
        lo, hi = base.copy(), base.copy()
        lo[0, i] -= 1e-4
        hi[0, i] += 1e-4
        a, b = fill.fold_light_children(lo, 0.25), fill.fold_light_children(hi, 0.25)
        assert np.abs(a - b).max() < 1e-2
        assert abs(a.sum() - lo.sum()) < 1e-12
    assert fill.fold_light_children(base, 0.25)[0, 5] == 0.0  # a speck is folded whole


def test_compiled_box_means_equal_numpy():
    """Catches a compiled box-mean loop that drifts from the NumPy path (a corner's sign, the
    clamp at the array's edge, a summation order changed): both kernels give the same fill, to
    the bit, on a field that touches the array's border."""
    import pytest

    from cloudmatrix import kernels

    if not kernels.available():
        pytest.skip("numba cannot be imported here")
    a = ball(n=40, radius=19.0, shift=(0.7, -0.4, 0.2))  # reaches the border
    before = kernels.active()
    out = {}
    try:
        for name in ("numpy", "numba"):
            kernels.select(name)
            out[name] = fill.fill_volume_adaptive(a, (2, -1, 0), 2.5, 1e9, 0.0, budget.CAP_STEP)
    finally:
        kernels.select("auto" if before == "numba" else "numpy")
    for x, y in zip(out["numpy"], out["numba"], strict=True):
        assert np.array_equal(np.asarray(x), np.asarray(y))


def _sphere_fill(radius: float, count: int):
    """A two-level occupancy fill of a sphere at the finest spacing that keeps about ``count``
    metaballs (as the mesh reader makes it): (centres (M, 3), share (M,), radius (M,))."""

    def blocks(spacing):
        i0 = np.floor(-radius / spacing - 0.5)
        ax = (np.arange(i0, -i0 + 1) + 0.5) * spacing
        x, y, z = np.meshgrid(ax, ax, ax, indexing="ij")
        c, v, s = fill.occupancy_blocks(x**2 + y**2 + z**2 < radius**2, np.full(3, i0))
        return len(v), ((c - i0) * spacing + ax[0], v, s * spacing)

    volume = 4.0 / 3.0 * np.pi * radius**3
    return fill.finer_fill(blocks, (volume / count) ** (1 / 3), 1.1 * count, 0.0)


def _coverage(centres, sigma, tau, px=0.04, half=3.0) -> float:
    """Area seen with alpha > 0.05 along z (the billboards' Gaussian opacity, summed)."""
    g = np.arange(-half, half, px) + px / 2
    img = np.zeros((len(g), len(g)))
    for (x, y, _z), t, s in zip(centres, tau, sigma, strict=True):
        ix, iy = np.abs(g - x) < 4 * s, np.abs(g - y) < 4 * s
        img[np.ix_(ix, iy)] += t * np.outer(np.exp(-((g[ix] - x) ** 2) / (2 * s * s)),
                                            np.exp(-((g[iy] - y) ** 2) / (2 * s * s)))
    return float((img > fill.VISIBLE_TAU).sum() * px * px)


def _sphere_coverage(count: int, fit: bool, radius=2.0, density=6.0) -> float:
    c, v, r = _sphere_fill(radius, count)
    sigma = r / 2
    tau = budget.cell_peak_density(density * v, r, 1.0) * sigma * np.sqrt(2 * np.pi)
    if fit:
        dist = np.linalg.norm(c, axis=1)
        depth, f = fill.fit_to_surface(radius - dist, sigma, tau)
        c = c / dist[:, None] * (radius - depth)[:, None]
        sigma, tau = sigma * f, tau / f**2  # the mass (tau sigma^2) kept
    return _coverage(c, sigma, tau)


def test_a_hard_surface_looks_the_same_at_any_spacing():
    """Issue 11: a mesh's fill blurred its surface outward by a few of its metaballs' sigma, so
    1 000 metaballs covered 14 % more than 8 000 (EEVEE: 0.311 vs 0.270). Kept inside the
    surface (``fit_to_surface``), a sphere of radius 2 (Density 6, the default's order) covers its
    disk within 3 % at both counts; without it the coarse fill is > 10 % over the fine one."""
    disk = np.pi * 2.0**2
    before = [_sphere_coverage(n, fit=False) for n in (1000, 8000)]
    after = [_sphere_coverage(n, fit=True) for n in (1000, 8000)]
    assert before[0] > 1.1 * before[1]
    assert after[0] == pytest.approx(after[1], rel=0.03)
    assert after[0] == pytest.approx(disk, rel=0.03) and after[1] == pytest.approx(disk, rel=0.03)


def test_fit_to_surface_keeps_deep_metaballs_and_is_continuous():
    """Catches a fit that moves metaballs deep inside (their reach does not pass the surface) or
    that jumps as a deforming mesh moves its surface past a metaball: depth and size change
    continuously, and no metaball is left reaching beyond the surface."""
    sigma, tau = np.full(2001, 0.1), np.full(2001, 1.0)
    depth = np.linspace(-0.2, 0.6, 2001)
    new, f = fill.fit_to_surface(depth, sigma, tau)
    reach = fill.visible_reach(sigma, tau)
    deep = depth >= reach
    assert deep.any() and np.all(new[deep] == depth[deep]) and np.all(f[deep] == 1.0)
    assert np.all(fill.visible_reach(sigma * f, tau / f**2) <= new + 1e-6)
    assert np.all(f >= fill.SURFACE_SHRINK) and np.all(new >= depth - 1e-12)
    assert np.abs(np.diff(new)).max() < 5 * (depth[1] - depth[0])
    assert np.abs(np.diff(f)).max() < 0.01


def _coarse_share_seen(band, soft=6.0):
    """Share of what an orthographic camera sees of a soft-edged ball that comes from coarse
    metaballs (each metaball coloured 1 if coarse, 0 if fine; the opaque pixels' mean)."""
    import cloudmatrix as cm
    from cloudmatrix import volume_optics

    a = ball(n=64, radius=26.0, soft=soft)
    c, v, s = fill.adaptive_blocks(a, (0, 0, 0), 2.0, band=band)
    mb = cm.Metaballs(c, s, density=volume_optics.block_peak_density(0.5 * v, s, s))
    cam = cm.Camera((31.5, -200.0, 31.5), (31.5, 0.0, 31.5), width=64, height=64,
                    ortho_width=64.0)
    res = cm.FirstPassResult(np.zeros((len(mb), 3), np.float32), [], None, (1, 1), 1.0, "", 0.0)
    coarse = np.repeat((s == s.max()).astype(float)[:, None], 3, 1)
    img = cm.composite(mb, res, cam, colours=coarse, smooth_light=False)
    return float(img[..., 0][img[..., 3] > 0.99].mean())


def test_coarse_blocks_hide_under_the_fine_layer():
    """The dotted lattice in the demo (docs/lookdev.md): coarse metaballs just under the fine
    boundary layer showed through it, and their light (one value per large billboard, ramped
    across it by the light gradient) read as dots on the coarse lattice. With the band at
    [0.25, 0.5] coarse metaballs gave 10.5 % of what the camera sees of a soft ball (edge 6
    voxels wide); the band at [0.15, 0.35] splits the blocks near the edge, and they give < 7 %."""
    assert _coarse_share_seen((0.25, 0.5)) > 0.09  # the control: the old band shows them
    assert _coarse_share_seen(fill.REFINE_BAND) < 0.07
