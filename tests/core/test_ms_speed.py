"""The multiple-scattering solve's compiled loops (issue 14's cost): the vectorised sweeps give
the light of the solve's NumPy forms, an independent array-at-a-time implementation of the same
steps (tests/core/test_multiple_scattering.py holds the NumPy forms equal to the plain loops run
as Python; here the loops run compiled, where numba's unsigned indices and the slab order act).
Speed itself is measured in benchmarks/bench_ms_cost.py, not here.
"""

import numpy as np
import pytest

import cloudmatrix as cm
from cloudmatrix import kernels, shapes
from cloudmatrix import multiple_scattering as ms

pytestmark = pytest.mark.skipif(not kernels.available(), reason="numba is not installed")

#: suns along a lattice axis (the sweeps down z, which read their own row, and across x and y),
#: along a diagonal and in between
SUNS = [(0.0, 0.0, -1.0), (0.0, 0.0, 1.0), (1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (1.0, 1.0, -1.0),
        (0.35, 0.25, -1.0), (-0.7, 0.6, 0.1)]


def _clouds():
    one = shapes.cumulus(1500, seed=4)
    two = cm.Metaballs(np.concatenate([one.centers, one.centers * 0.6 + (14.0, 3.0, 1.0)]),
                       np.concatenate([one.radii, one.radii * 0.8]),
                       density=np.concatenate([one.density, one.density * 2.0]))
    return {"one cloud": one, "two pieces": two}


def _solved(kernel, fn, *args):
    """fn(*args) with ``kernel`` active, every cache of the solve cleared first (the media are kept
    by the cloud's values, not by the kernel that built them)."""
    before = kernels.active()
    kernels.select(kernel)
    try:
        ms._MEDIA.clear()
        ms._SKIES.clear()
        return fn(*args)
    finally:
        kernels.select(before)
        ms._MEDIA.clear()
        ms._SKIES.clear()


def _compiled(*loops) -> tuple:
    """The loops as the numba kernel compiles them (ms._loop with numba selected)."""
    before = kernels.active()
    kernels.select("numba")
    try:
        return tuple(ms._loop(fn) for fn in loops)
    finally:
        kernels.select(before)


def _fields(sc) -> dict:
    out = {"beam": sc.beam, "fluence": sc.fluence, "flux": sc.flux}
    for i, piece in enumerate(sc.pieces):
        out[f"piece {i} moments"] = piece.moments
        if piece.lobe is not None:
            out[f"piece {i} lobe"] = piece.lobe
    return out


def _assert_close(got: dict, want: dict, what: str):
    assert got.keys() == want.keys(), what
    for key, w in want.items():
        scale = max(float(np.abs(w).max()), 1e-300)
        err = float(np.abs(got[key] - w).max()) / scale
        assert err <= 1e-9, f"{what}, {key}: {err:.2e} of its largest value"


@pytest.mark.parametrize("name", ["one cloud", "two pieces"])
def test_compiled_solve_equals_the_numpy_forms(name):
    """Every sun's solve (the beam, the moments, the fitted lobe and the per-metaball readout)
    and the sky's, on the default grid and on a coarse odd one with the lobe's relative weights,
    within 1e-9 of the NumPy forms' (a sweep that reads the wrong upwind slab, drops a face's
    outside rule or runs a row the wrong way; a candidate's sums cut short in the lobe fit; a
    cell left unmarked for the fit)."""
    mb = _clouds()[name]
    for model in (ms.MultipleScattering(), ms.MultipleScattering(resolution=7, iterations=3,
                                                                 lobe_fit=2.0)):
        assert len(ms.pieces(mb, model)) == (2 if name == "two pieces" else 1)
        for s in SUNS:
            light = cm.DirectionalLight(s)
            got = _fields(_solved("numba", ms.solve_light, mb, light, model))
            want = _fields(_solved("numpy", ms.solve_light, mb, light, model))
            _assert_close(got, want, f"{name}, sun {s}, {model.resolution} cells")
        got = _fields(_solved("numba", ms.solve_sky, mb, model))
        want = _fields(_solved("numpy", ms.solve_sky, mb, model))
        _assert_close(got, want, f"{name}, sky, {model.resolution} cells")


@pytest.mark.parametrize("shape", [(4, 3, 2), (2, 5, 6), (6, 6, 6)])
def test_compiled_sweeps_on_small_grids(shape):
    """The source iteration and the radiance sweep, compiled, on grids a step across crosses in
    one or two cells (every cell of a slab at a face) from a non-zero start: the NumPy forms'
    fields to 1e-12."""
    rng = np.random.default_rng(sum(shape))
    sig, alb, q = (rng.uniform(lo, hi, shape) for lo, hi in ((0.0, 3.0), (0.5, 1.0), (0, 1)))
    trans = ms._step_transmittance(sig, 0.7)
    np.testing.assert_allclose(trans, ms._transmittance_numpy(sig, 0.7, ms.OFFSETS,
                                                              np.empty_like(trans)), rtol=1e-12)
    p_sun = ms.sun_phase((0.3, 0.2, -0.9), 0.46)
    start = rng.uniform(0, 1, (4,) + shape)
    iterate, radiance = _compiled(ms._iterate_loop, ms._radiance_loop)

    def run(fn):
        return fn(trans, alb, q, p_sun, ms.DIRECTIONS, ms.solid_angles(), ms.OFFSETS, 1.4, 3,
                  start.copy(), np.zeros(shape), np.zeros(shape))

    np.testing.assert_allclose(run(iterate), run(ms._iterate_numpy), rtol=1e-12)

    def rad(fn):
        return fn(trans, alb, q, p_sun, ms.DIRECTIONS, ms.OFFSETS, 1.4, start,
                  np.zeros((26,) + shape))

    np.testing.assert_allclose(rad(radiance), rad(ms._radiance_numpy), rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("shape", [(4, 3, 2), (2, 5, 6), (6, 6, 6)])
def test_compiled_sky_beam_on_small_grids(shape):
    """The sky's unscattered fluence and flux (every lattice direction's beam from the step
    transmittances, compiled) against its NumPy form's marches, on grids a step crosses in one
    or two cells, with empty cells among them: to 1e-12 of each cell's own value (a face's
    entering rule dropped, a row run the wrong way or a step read from the wrong cell moves
    cells by far more)."""
    rng = np.random.default_rng(7 + sum(shape))
    sig = rng.uniform(0.0, 3.0, shape) * (rng.uniform(0, 1, shape) > 0.2)
    trans = ms._step_transmittance(sig, 0.7)
    weight = ms.solid_angles() / (4 * np.pi)
    (beam,) = _compiled(ms._sky_beam_loop)

    def run(fn):
        return fn(sig, 0.7, trans, ms.DIRECTIONS, weight, ms.OFFSETS, np.zeros((4,) + shape))

    got, want = run(beam), run(ms._sky_beam_numpy)
    assert want[0].min() > 0.0
    np.testing.assert_allclose(got[0], want[0], rtol=1e-12)
    np.testing.assert_allclose(got[1:], want[1:], rtol=1e-12, atol=1e-12 * want[0].max())


def _compiled_and_numpy(fn, *args):
    """fn(*args) with the numba kernel active and with the NumPy forms."""
    before = kernels.active()
    try:
        out = []
        for kernel in ("numba", "numpy"):
            kernels.select(kernel)
            out.append(fn(*args))
        return out
    finally:
        kernels.select(before)


@pytest.mark.parametrize("shape", [(4, 3, 2), (1, 5, 6), (2, 1, 1), (7, 6, 5)])
def test_compiled_transmittances_from_each_cells_half(shape):
    """The step transmittances as the product of the two cells' halves (three exponentials a
    cell): the NumPy form's one exponential a pair to 1e-15, on grids one or two cells thin (a
    half of the wrong length or cell, a face cell's upwind half taken from inside), with empty
    cells among them (their halves' 1.0 taken without an exponential: a pair with one empty cell
    is exactly the other's half, two empty cells exactly 1.0)."""
    rng = np.random.default_rng(len(shape) + sum(shape))
    sig = rng.uniform(0.0, 3.0, shape) * (rng.uniform(size=shape) < 0.6)
    got, want = _compiled_and_numpy(ms._step_transmittance, sig, 0.7)
    np.testing.assert_allclose(got, want, rtol=1e-15, atol=0)
    assert (sig == 0).any() and (got == 1.0).any() and (got < 1.0).any()
    np.testing.assert_array_equal(got == 1.0, want == 1.0)


def _scattered_clusters() -> cm.Metaballs:
    """Seven small clouds apart along z, so that their cells interleave in raster order (some
    near enough to merge by their boxes)."""
    rng = np.random.default_rng(7)
    parts = [rng.normal(0.0, 1.0, (60, 3)) + (0.0, 4.0 * (k % 2), 9.0 * k) for k in range(7)]
    centers = np.concatenate(parts)
    return cm.Metaballs(centers, rng.uniform(0.3, 0.6, len(centers)))


@pytest.mark.parametrize("name", ["one cloud", "two pieces", "seven clusters"])
def test_compiled_grid_build_bitwise(name):
    """The grid's box and the pieces' labels, compiled (one pass for the box; the occupied cells
    numbered and the labels ranked in loops): the NumPy forms' exactly."""
    mb = _scattered_clusters() if name == "seven clusters" else _clouds()[name]
    (lo, hi), (lo_np, hi_np) = _compiled_and_numpy(ms._bounds, mb)
    np.testing.assert_array_equal(lo, lo_np)
    np.testing.assert_array_equal(hi, hi_np)
    got, want = _compiled_and_numpy(ms._touching, mb)
    np.testing.assert_array_equal(got, want)
    assert int(want.max()) + 1 >= {"one cloud": 1, "two pieces": 2, "seven clusters": 4}[name]
    got, want = _compiled_and_numpy(ms.pieces, mb, ms.MultipleScattering())
    assert len(got) == len(want)
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(a, b)


def _iterate_in_place(trans, alb, qs, p_sun, dirs, omega, offsets, g3, iterations, mom, r, src):
    """The source iteration as it was before the steps along y and z were swept on the
    transposed grid: every direction on the grid's own layout, cell by cell in each sweep's
    order (compiled below; the shipped loop must give its bits)."""
    nd, n = offsets.shape[0], alb.size
    tr, al, q = trans.reshape(nd, n), alb.reshape(n), qs.reshape(n)
    m = mom.reshape(4, n)
    rf, sf = r.reshape(n), src.reshape(n)
    c = np.empty((4, n))
    for _ in range(iterations):
        for i in range(n):
            a = al[i] * (1.0 / (4.0 * np.pi))
            c[0, i] = a * m[0, i]
            for k in range(1, 4):
                c[k, i] = a * g3 * m[k, i]
            for k in range(4):
                m[k, i] = 0.0
        for d in range(nd):
            w = dirs[d]
            for i in range(n):
                sf[i] = c[0, i] + w[0] * c[1, i] + w[1] * c[2, i] + w[2] * c[3, i] + q[i] * p_sun[d]
            ms._upwind_rows(rf, sf, tr[d], alb.shape, offsets[d, 0], offsets[d, 1], offsets[d, 2])
            for k, om in enumerate((omega[d], omega[d] * w[0], omega[d] * w[1], omega[d] * w[2])):
                for i in range(n):
                    m[k, i] += om * rf[i]
    return mom


@pytest.mark.parametrize("shape", [(4, 3, 2), (1, 5, 6), (2, 1, 1), (7, 6, 5), (3, 9, 4)])
def test_source_iteration_on_the_transposed_grid_bitwise(shape):
    """The steps that do not cross x swept on the grid laid out (y, z, x): the same bits as every
    step on the grid's own layout (a transpose's rows and columns swapped, the laid-out shape's
    axes out of order, a step's offsets not rotated, the moments not put back before a step
    that crosses x)."""
    import numba

    rng = np.random.default_rng(3 + sum(shape))
    sig, alb, q = (rng.uniform(lo, hi, shape) for lo, hi in ((0.0, 3.0), (0.5, 1.0), (0, 1)))
    trans = ms._step_transmittance(sig, 0.7)
    p_sun = ms.sun_phase((0.3, 0.2, -0.9), 0.46)
    start = rng.uniform(0, 1, (4,) + shape)
    (shipped,), in_place = _compiled(ms._iterate_loop), numba.njit(_iterate_in_place)

    def run(fn):
        return fn(trans, alb, q, p_sun, ms.DIRECTIONS, ms.solid_angles(), ms.OFFSETS, 1.4, 3,
                  start.copy(), np.zeros(shape), np.zeros(shape))

    np.testing.assert_array_equal(run(shipped), run(in_place))


@pytest.mark.parametrize("shape", [(4, 3, 2), (1, 5, 6), (7, 6, 5), (3, 9, 4)])
def test_moments_without_their_zero_weights_bitwise(shape):
    """The moments' sums leave out each lattice step's terms of weight 0 (its components
    across its axis): the bits of every term added, also with moments and radiances of
    either sign, cells of albedo 0 and a sky's start (no sun: q 0), where a +0 and a -0 meet
    (a term of weight 0 kept or one of weight not 0 dropped fails)."""
    import numba

    rng = np.random.default_rng(7 + sum(shape))
    sig, alb, q = (rng.uniform(lo, hi, shape) for lo, hi in ((0.0, 3.0), (0.0, 1.0), (0, 1)))
    alb[rng.uniform(size=shape) < 0.3] = 0.0
    sig[rng.uniform(size=shape) < 0.2] = 0.0
    trans = ms._step_transmittance(sig, 0.7)
    (shipped,), every_term = _compiled(ms._iterate_loop), numba.njit(_iterate_in_place)
    for qs, p_sun, start in ((q, ms.sun_phase((0.3, 0.2, -0.9), 0.46), np.zeros((4,) + shape)),
                             (np.zeros(shape), np.zeros(26), rng.uniform(-1, 1, (4,) + shape))):
        def run(fn, qs=qs, p_sun=p_sun, start=start):
            return fn(trans, alb, qs, p_sun, ms.DIRECTIONS, ms.solid_angles(), ms.OFFSETS, 1.4,
                      3, start.copy(), np.zeros(shape), np.zeros(shape))

        got = run(shipped)
        assert got.tobytes() == run(every_term).tobytes()
        assert (got[1:] < 0).any() and (got[1:] > 0).any()


@pytest.mark.parametrize("count", [5, 3])
def test_gather_takes_each_trilinear_value_bitwise(count):
    """The gather's corner weights taken once per point for all fields, a chunk of points at a
    time (three chunks, the last part-full), the solves' five fields summed side by side and
    any other count one after another: each field's value the bits of the one-field stencil
    ``_trilinear`` (points inside, on the faces and outside the grid: the corners one by one),
    and the NumPy form's to 1e-12 (a corner's cell or weight swapped, a point of another
    chunk's slot, two fields' sums crossed)."""
    rng = np.random.default_rng(11)
    grid = ms.Grid(np.array([-1.0, 0.5, -2.0]), 0.6, (5, 4, 7))
    fields = rng.uniform(-1, 1, (count,) + grid.shape)
    hi = grid.origin + np.asarray(grid.shape) * grid.h
    pts = rng.uniform(grid.origin - 1.0, hi + 1.0, (2 * ms.SPLAT_CHUNK + 100, 3))
    got, want = _compiled_and_numpy(ms.gather, list(fields), grid, pts)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-15)
    u = (pts - grid.origin) / grid.h - 0.5
    one = np.array([[ms._trilinear(f, *p) for f in fields] for p in u])
    np.testing.assert_array_equal(got, one)
    assert (got == 0).all(axis=1).any() and (got != 0).all(axis=1).any()


def test_lobe_fit_asks_for_the_tabled_count():
    """The lobe fit's loop is compiled for LOBE_MUS candidates: a table of another count is an
    error, not a fit over the wrong rows."""
    table = ms._lobe_table(0.7225, 0.46)
    shape = (2, 2, 2)
    unit = np.zeros((3,) + shape)
    unit[2] = 1.0
    args = (np.ones((26,) + shape), unit, np.argwhere(np.ones(shape, bool)), ms.DIRECTIONS,
            ms.solid_angles(), 1.0)
    fit = ms._loop(ms._fit_lobe_loop)
    with pytest.raises(ValueError, match="LOBE_MUS"):
        fit(*args, table[:-1], np.linspace(0, ms.MU_MAX, ms.LOBE_MUS - 1),
            np.zeros((4,) + shape))
    out = fit(*args, table, np.linspace(0, ms.MU_MAX, ms.LOBE_MUS), np.zeros((4,) + shape))
    assert (out[0] > 0).all()


def _splat_cell_by_cell(centers, sigma, values, origin, h, out):
    """The splat as it was before its runs along z were unrolled: every cell of a metaball's box
    in one loop, field by field, its weights by the same recurrence (compiled below; the shipped
    loop must give its bits)."""
    nk = out.shape[3]
    w = np.zeros((3, 64))
    lo = np.zeros(3, np.int64)
    cnt = np.zeros(3, np.int64)
    for i in range(centers.shape[0]):
        se2 = sigma[i] * sigma[i] + 0.25 * h * h
        se = np.sqrt(se2)
        inv = 0.5 / se2
        c2 = np.exp(-2.0 * h * h * inv)
        norm = 1.0
        for a in range(3):
            lo[a] = max(int(np.floor((centers[i, a] - 2.0 * se - origin[a]) / h)), 0)
            hi = min(int(np.floor((centers[i, a] + 2.0 * se - origin[a]) / h)) + 1,
                     out.shape[a])
            cnt[a] = min(max(hi - lo[a], 0), 64)
            d0 = origin[a] + (lo[a] + 0.5) * h - centers[i, a]
            r = np.exp(-(2.0 * d0 + h) * h * inv)
            v, total = 1.0, 0.0
            for j in range(cnt[a]):
                w[a, j] = v
                total += v
                v *= r
                r *= c2
            norm *= total
        if norm <= 0.0:
            continue
        f0 = 1.0 / (h * h * h) / norm
        for x in range(cnt[0]):
            for y in range(cnt[1]):
                fxy = f0 * w[0, x] * w[1, y]
                for z in range(cnt[2]):
                    f = fxy * w[2, z]
                    for k in range(nk):
                        out[lo[0] + x, lo[1] + y, lo[2] + z, k] += values[i, k] * f
    return out


@pytest.mark.parametrize("fields", [1, 2, 3])
def test_splat_runs_unrolled_bitwise(fields):
    """The splat's windows of up to 4 cells an axis added as a fixed 4 x 4 x 4 block (zero
    weights beyond the window, the block moved inside at the grid's faces), its metaballs'
    widths and weights taken a chunk at a time: the bits of the cell-by-cell loop, for one, two
    (the solve's) and three fields, metaballs from a tenth of a cell to three cells wide (runs
    of 1 to 13 cells), some cut by the grid's faces, runs of equal widths (a zero weight left
    non-zero, a block not moved at a face, a cell or field swapped, a product regrouped, an
    exponential reused across widths)."""
    import numba

    rng = np.random.default_rng(5 + fields)
    grid = ms.Grid(np.array([-1.0, 0.5, -2.0]), 0.6, (9, 7, 8))
    hi = grid.origin + np.asarray(grid.shape) * grid.h
    centers = rng.uniform(grid.origin - 0.5, hi + 0.5, (600, 3))
    sigma = grid.h * np.exp(rng.uniform(np.log(0.1), np.log(3.0), 600))
    sigma[100:400:3] = sigma[99:399:3]  # runs of one width (a look-dev sample has two widths)
    values = rng.uniform(0.1, 2.0, (600, fields))
    (shipped,), reference = _compiled(ms._splat_loop), numba.njit(_splat_cell_by_cell)

    def run(fn):
        return fn(centers, sigma, values, grid.origin, grid.h, np.zeros(grid.shape + (fields,)))

    got, want = run(shipped), run(reference)
    assert got.tobytes() == want.tobytes()
    # the recurrence against each cell's own exponential (NumPy's form), runs of up to 13
    # cells: a ratio advanced twice a cell, or from the wrong first cell, is off by far more
    taken = run(ms._splat_numpy)
    assert np.abs(got - taken).max() <= 1e-13 * np.abs(taken).max()
    se = np.sqrt(sigma ** 2 + 0.25 * grid.h ** 2)
    runs = (np.minimum(np.floor((centers[:, 2] + 2 * se - grid.origin[2]) / grid.h) + 1, 8)
            - np.maximum(np.floor((centers[:, 2] - 2 * se - grid.origin[2]) / grid.h), 0))
    assert {1, 2, 3, 4, 5} <= set(runs.astype(int))


def test_labels_on_the_forward_steps():
    """The pieces' union-find over the 13 forward steps (each pair of neighbours met once, the
    finds' paths halved): the labels of all 26 steps, on a random occupancy of many pieces (a
    forward step missing, a path halved to a higher index)."""
    rng = np.random.default_rng(9)
    cells = np.full((16, 13, 11), -1, np.int64)
    inner = rng.uniform(size=(14, 11, 9)) < 0.12
    cells[1:-1, 1:-1, 1:-1][inner] = np.arange(inner.sum())
    (label,) = _compiled(ms._label_loop)
    every = label(cells, ms.OFFSETS, np.zeros(inner.sum(), np.int64))
    forward = label(cells, ms.OFFSETS[13:], np.zeros(inner.sum(), np.int64))
    np.testing.assert_array_equal(forward, every)
    np.testing.assert_array_equal(
        ms._label_numpy(cells, ms.OFFSETS[13:], np.zeros(inner.sum(), np.int64)), every)
    assert 5 < len(np.unique(every)) < inner.sum() / 2
    for missing in (ms.OFFSETS[14:], ms.OFFSETS[13:-1]):
        assert not np.array_equal(label(cells, missing, np.zeros(inner.sum(), np.int64)), every)


def test_the_benchmarks_cold_rows_drop_their_grid():
    """bench_ms_cost.drop_grid drops the cloud's media for the model given (its key the solve's
    own settings) and no other cloud's: a cold row that dropped nothing timed a turned sun."""
    from benchmarks.bench_ms_cost import drop_grid

    one, two = _clouds()["one cloud"], _clouds()["two pieces"]
    model = ms.MultipleScattering()
    try:
        ms._MEDIA.clear()
        for mb in (one, two):
            ms._medium(mb, model)
        assert len(ms._MEDIA) == 2
        drop_grid(ms, one.centers, model)
        assert len(ms._MEDIA) == 1
        assert ms._MEDIA.get((two.centers, two.sigma, two.density, two.albedo),
                             ms.medium_scalars(model)) is not None
        drop_grid(ms, two.centers)
        assert len(ms._MEDIA) == 0
    finally:
        ms._MEDIA.clear()


@pytest.mark.parametrize("mixed", [False, True])
def test_a_cloud_of_one_albedo_splats_its_extinction_alone(mixed):
    """One albedo: the medium's scattering is the extinction's splat x the albedo (one field);
    mixed albedos: both fields splatted. Either way the medium's sigma_t' and albedo are the two
    fields' to 1e-13 (an albedo taken from the wrong metaball, or one albedo assumed for a
    mixed cloud, is off by far more)."""
    cloud = shapes.cumulus(600, seed=3)
    albedo = np.full(len(cloud), 0.9)
    if mixed:
        albedo[::2] = 0.6
    cloud = cm.Metaballs(cloud.centers, cloud.radii, density=cloud.density, albedo=albedo)
    model = ms.MultipleScattering()
    medium = ms._make_medium(cloud, np.arange(len(cloud)), model)
    mass = ms.gaussian_mass(cloud)
    fields = ms.splat(cloud, medium.grid, np.stack([mass, mass * albedo], 1))
    f = model.forward_share
    sig_t = fields[..., 0] - f * fields[..., 1]
    np.testing.assert_allclose(medium.sig_t, sig_t, rtol=1e-13, atol=1e-13 * sig_t.max())
    inside = sig_t > 1e-6 * sig_t.max()
    np.testing.assert_allclose(medium.albedo[inside],
                               ((1 - f) * fields[..., 1] / np.maximum(sig_t, 1e-12))[inside],
                               rtol=1e-12)
    assert np.ptp(medium.albedo[inside]) > (0.1 if mixed else -1.0)


def test_an_empty_cloud_still_solves():
    """No metaballs: no albedo to compare (the one-albedo test must not reduce an empty array);
    the solve gives empty fields, as before."""
    empty = cm.Metaballs(np.zeros((0, 3)), np.zeros(0))
    with np.errstate(invalid="ignore"):
        light = ms.solve_light(empty, cm.DirectionalLight((0.0, 0.0, -1.0)))
    assert light.fluence.shape == (0,) and light.flux.shape == (0, 3)


def _march_by_index(sig, src, s, h, entering, out):
    """The beam's march as it was before its flat indices: each cell and upwind corner read
    through a 3-index array (compiled below; the shipped loop must give its bits)."""
    n = sig.shape
    ax = 0
    for a in range(3):
        if abs(s[a]) > abs(s[ax]):
            ax = a
    b1, b2 = (ax + 1) % 3, (ax + 2) % 3
    dt = h / abs(s[ax])
    step = 1 if s[ax] > 0 else -1
    q1, q2 = -s[b1] * dt / h, -s[b2] * dt / h
    idx = np.zeros(3, np.int64)
    for m in range(n[ax]):
        i = m if step > 0 else n[ax] - 1 - m
        iu = i - step
        for j in range(n[b1]):
            for k in range(n[b2]):
                idx[ax], idx[b1], idx[b2] = i, j, k
                s1 = sig[idx[0], idx[1], idx[2]]
                j1 = src[idx[0], idx[1], idx[2]]
                e1 = entering[idx[0], idx[1], idx[2]]
                l0, s0, j0 = e1, s1, j1
                if 0 <= iu < n[ax]:
                    u1, u2 = j + q1, k + q2
                    j0i, k0i = int(np.floor(u1)), int(np.floor(u2))
                    f1, f2 = u1 - j0i, u2 - k0i
                    l0, s0, j0 = 0.0, 0.0, 0.0
                    for dj in range(2):
                        for dk in range(2):
                            jj, kk = j0i + dj, k0i + dk
                            w = (f1 if dj else 1.0 - f1) * (f2 if dk else 1.0 - f2)
                            if 0 <= jj < n[b1] and 0 <= kk < n[b2]:
                                idx[ax], idx[b1], idx[b2] = iu, jj, kk
                                l0 += w * out[idx[0], idx[1], idx[2]]
                                s0 += w * sig[idx[0], idx[1], idx[2]]
                                j0 += w * src[idx[0], idx[1], idx[2]]
                            else:
                                l0 += w * e1
                                s0 += w * s1
                                j0 += w * j1
                t = np.exp(-0.5 * (s0 + s1) * dt)
                idx[ax], idx[b1], idx[b2] = i, j, k
                out[idx[0], idx[1], idx[2]] = l0 * t + 0.5 * (j0 + j1) * (1.0 - t)
    return out


@pytest.mark.parametrize("shape", [(7, 6, 5), (2, 9, 4), (5, 1, 3)])
def test_march_by_flat_indices_bitwise(shape):
    """The march toward the sun (and the sky's 26) on flat indices from the axes' strides: the
    bits of the 3-index loop, along every lattice direction and four oblique ones, each axis
    dominant either way, on grids one or two cells thin, with an entering field (an upwind
    corner's cell or stride swapped, a weight's factors regrouped, a face's outside rule
    lost)."""
    import numba

    rng = np.random.default_rng(sum(shape))
    sig = rng.uniform(0.0, 3.0, shape) * (rng.uniform(size=shape) < 0.7)
    src, entering = rng.uniform(0, 1, shape), rng.uniform(0.2, 1.0, shape)
    (shipped,), reference = _compiled(ms._march_loop), numba.njit(_march_by_index)
    oblique = [(0.3, 0.2, -0.9), (-0.7, 0.6, 0.1), (0.1, -0.95, 0.3), (0.5, 0.5, 0.45)]
    for s in [*ms.DIRECTIONS, *(np.array(o) / np.linalg.norm(o) for o in oblique)]:
        args = (sig, src, np.asarray(s, np.float64), 0.7, entering)
        got, want = shipped(*args, np.zeros(shape)), reference(*args, np.zeros(shape))
        assert got.tobytes() == want.tobytes(), s
    assert (got > 0).all()  # every cell lit from the entering field


def _radiance_per_direction(trans, alb, qs, p_sun, dirs, offsets, g3, mom, rad):
    """The radiance sweep as it was before three directions' sources were taken in one pass:
    each direction's source in a loop of its own (compiled below; the shipped loop must give
    its bits)."""
    nd = offsets.shape[0]
    n = alb.size
    inv4pi = 1.0 / (4.0 * np.pi)
    tr, out = trans.reshape(nd, n), rad.reshape(nd, n)
    al, q = alb.reshape(n), qs.reshape(n)
    m0, m1, m2, m3 = mom[0].reshape(n), mom[1].reshape(n), mom[2].reshape(n), mom[3].reshape(n)
    src = np.empty(n)
    for d in range(nd):
        wx, wy, wz = dirs[d, 0], dirs[d, 1], dirs[d, 2]
        ps = p_sun[d]
        for i in range(n):
            src[i] = al[i] * inv4pi * (m0[i] + g3 * (wx * m1[i] + wy * m2[i] + wz * m3[i])) \
                + q[i] * ps
        ms._upwind_rows(out[d], src, tr[d], alb.shape, offsets[d, 0], offsets[d, 1], offsets[d, 2])
    return rad


def _fit_lobe_one_pass(target, unit, cells, dirs, omega, power, table, mus, out):
    """The lobe fit as it was before its weights and gains had loops of their own (compiled
    below; the shipped loop must give its bits)."""
    nd = dirs.shape[0]
    nm, nc = ms.LOBE_MUS, table.shape[1]
    w, t, fr = np.empty(nd), np.empty(nd), np.empty(nd)
    j = np.empty(nd, np.int64)
    tab = np.ascontiguousarray(table.T).ravel()  # (cosines, |M|): the candidates side by side
    st, ss = np.empty(nm), np.empty(nm)
    unm = np.uint64(nm)
    for q in range(cells.shape[0]):
        x, y, z = cells[q, 0], cells[q, 1], cells[q, 2]
        mean = 0.0
        for d in range(nd):
            c = dirs[d, 0] * unit[0, x, y, z] + dirs[d, 1] * unit[1, x, y, z] \
                + dirs[d, 2] * unit[2, x, y, z]
            u = (min(max(c, -1.0), 1.0) + 1.0) * 0.5 * (nc - 1)
            j[d] = min(int(u), nc - 2)
            fr[d] = u - j[d]
            t[d] = target[d, x, y, z]
            mean += omega[d] * abs(t[d])
        floor = max(ms.LOBE_FLOOR * mean / (4.0 * np.pi), 1e-300)
        for d in range(nd):  # (x ** 1 is x: the shipped power without pow's cost)
            w[d] = omega[d] / (max(t[d], floor) if power == 1.0 else max(t[d], floor) ** power)
        st[:] = 0.0
        ss[:] = 0.0
        for d in range(nd):  # every candidate at once (its sums in the same order; unsigned
            # indices: no wraparound test, the loop vectorised)
            lo, f, wd, td = np.uint64(j[d] * nm), fr[d], w[d], t[d]
            hi = lo + unm
            for i in range(unm):
                u = np.uint64(i)
                v = tab[lo + u] + f * (tab[hi + u] - tab[lo + u])
                st[i] += wd * v * td
                ss[i] += wd * v * v
        best, best_p, best_m = -1.0, 0.0, 0.0
        for i in range(nm):
            gain = st[i] * st[i] / max(ss[i], 1e-300)  # the residual's fall: sum w t^2 - gain
            if gain > best:
                best, best_p, best_m = gain, st[i] / max(ss[i], 1e-300), mus[i]
        out[0, x, y, z] = best_p
        for k in range(3):
            out[k + 1, x, y, z] = best_p * best_m * unit[k, x, y, z]
    return out


_CORNERS = np.array([(i, j, k) for i in (0, 1) for j in (0, 1) for k in (0, 1)], np.int64)


@pytest.mark.parametrize("shape", [(4, 3, 2), (1, 5, 6), (7, 6, 5)])
def test_radiance_sweep_and_lobe_fit_bitwise(shape):
    """The radiance sweep (three directions' sources a pass) and the lobe fit (its weights and
    gains each in a loop of their own), compiled: the bits of the loops as they were, on grids
    one cell thin and odd, for the shipped power 1 and another (a source of the wrong
    direction, a weight's power dropped, a gain picked from the wrong candidate)."""
    import numba

    rng = np.random.default_rng(3 + sum(shape))
    sig, alb, q = (rng.uniform(lo, hi, shape) for lo, hi in ((0.0, 3.0), (0.5, 1.0), (0, 1)))
    trans = ms._step_transmittance(sig, 0.7)
    p_sun = ms.sun_phase((0.3, 0.2, -0.9), 0.46)
    mom = rng.uniform(0, 1, (4,) + shape)
    radiance, fit = _compiled(ms._radiance_loop, ms._fit_lobe_loop)
    old_radiance, old_fit = numba.njit(_radiance_per_direction), numba.njit(_fit_lobe_one_pass)

    def rad(fn):
        return fn(trans, alb, q, p_sun, ms.DIRECTIONS, ms.OFFSETS, 1.4, mom,
                  np.zeros((26,) + shape))

    got = rad(radiance)
    assert got.tobytes() == rad(old_radiance).tobytes()
    cells = np.argwhere(rng.uniform(size=shape) < 0.7)
    unit = rng.normal(size=(3,) + shape)
    unit /= np.linalg.norm(unit, axis=0)
    target = np.maximum(got, 0.0) + rng.uniform(0.0, 0.1, got.shape)
    for power in (1.0, 2.0):
        args = (target, unit, cells, ms.DIRECTIONS, ms.solid_angles(), power,
                ms._lobe_table(0.7225, 0.46), ms._LOBE_MUS_GRID)
        new, old = fit(*args, np.zeros((4,) + shape)), old_fit(*args, np.zeros((4,) + shape))
        assert new.tobytes() == old.tobytes()
        assert (new[0][tuple(cells.T)] > 0).all()


@pytest.mark.parametrize("shape", [(4, 3, 2), (1, 5, 6), (7, 6, 5)])
def test_lobe_fit_takes_its_targets_in_place_bitwise(shape):
    """The lobe fit with each cell's targets and unit flux taken where it is fitted: the bits of
    the targets' loop then the fit's, compiled, for the shipped power 1 and another, with a
    cell of zero flux and targets clipped at 0 (a target's term, sign or clip dropped, the
    unit flux of the wrong axis); its NumPy form equal to rounding."""
    rng = np.random.default_rng(5 + sum(shape))
    radiance = rng.uniform(-0.05, 1.0, (26,) + shape)
    mom = rng.uniform(-1.0, 1.0, (4,) + shape)
    mom[0] = np.abs(mom[0]) + 0.1
    mom[1:, 0, 0, 0] = 0.0  # no flux: a unit of 0
    cells = np.concatenate([[[0, 0, 0]], np.argwhere(rng.uniform(size=shape) < 0.7)])
    f, gp = 0.7225, 0.46
    targets, fit, in_place = _compiled(ms._fit_target_loop, ms._fit_lobe_loop,
                                       ms._fit_lobe_of_loop)
    for power in (1.0, 2.0):
        target, unit = np.zeros((26,) + shape), np.zeros((3,) + shape)
        targets(radiance, mom, cells, ms.DIRECTIONS, f, gp, target, unit)
        assert (target[:, 0, 0, 0] >= 0).all() and (target == 0).any()
        rest = (ms.DIRECTIONS, ms.solid_angles(), power, ms._lobe_table(f, gp), ms._LOBE_MUS_GRID)
        want = fit(target, unit, cells, *rest, np.zeros((4,) + shape))
        got = in_place(radiance, mom, cells, *rest, f, gp, np.zeros((4,) + shape))
        assert got.tobytes() == want.tobytes()
        assert (got[0][tuple(cells.T)] > 0).all()
        np.testing.assert_allclose(
            ms._fit_lobe_of_numpy(radiance, mom, cells, *rest, f, gp, np.zeros((4,) + shape)),
            got, rtol=1e-12, atol=1e-15)


def test_cubes_by_runs_bitwise():
    """Metaballs' sigma ** 3 taken once per run of equal widths (a look-dev sample's two) and
    one by one where the runs are many: every value the bits of its own power, also for one
    width, one metaball and none."""
    rng = np.random.default_rng(2)
    runs = np.repeat(rng.uniform(0.1, 2.0, 7), rng.integers(1, 900, 7))
    for x in (runs, rng.uniform(0.1, 2.0, 5000), np.full(3000, 0.8825), np.array([0.3]),
              np.zeros(0)):
        assert ms._cubes(x).tobytes() == (x ** 3).tobytes()


def test_gathered_flux_copied_bitwise():
    """The solve's flux, columns 2-4 of its gathered values, copied by the compiled loop and by
    NumPy: the same (N, 3) C-contiguous bits."""
    at = np.random.default_rng(4).normal(size=(1001, 5))
    before = kernels.active()
    for kernel in ("numba", "numpy"):
        kernels.select(kernel)
        try:
            got = ms._flux_of(at)
        finally:
            kernels.select(before)
        assert got.flags.c_contiguous and got.tobytes() == np.ascontiguousarray(at[:, 2:5]).tobytes()


def test_the_benchmarks_turned_rows_keep_their_grid():
    """bench_ms_cost times five clouds (with the two samples) one at a time: each cloud's grid
    is built once for its warm-up and once per cold row, never for a "sun turned" row (all
    clouds interleaved, five cycled through the four kept media and every turned row was cold)."""
    from benchmarks.bench_ms_cost import cloud_by_cloud

    clouds = {f"cloud {k}": (shapes.cumulus(120, seed=k), None, None) for k in range(5)}
    assert len(clouds) > ms._MEDIA.kept
    built, put = [], ms._MEDIA.put

    def counted(*args):
        built.append(args[0][0])
        return put(*args)

    ms._MEDIA.clear()
    ms._MEDIA.put = counted
    try:
        times, _head = cloud_by_cloud({"this tree": cm}, clouds, {}, repeats=2)
    finally:
        del ms._MEDIA.put
        ms._MEDIA.clear()
    assert len(times) == 5 * 5
    for mb, _px, _suns in clouds.values():
        assert sum(np.array_equal(c, mb.centers) for c in built) == 1 + 1 + 2
