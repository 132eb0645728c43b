"""The own-layer term and the exact footprint mass (docs/algorithm.md, "The light does not
depend on the metaball size"): the same in every kernel, free of the processing order, smooth in
the light direction, and the matrix carrying each metaball's column mass at any footprint size."""

import importlib
import os

import numpy as np
import pytest

import cloudmatrix as cm
from cloudmatrix import own_layer, sweep

fp = importlib.import_module("cloudmatrix.first_pass")  # the name is also the function's

needs_numba = pytest.mark.skipif(not cm.kernels.available(), reason="numba cannot be imported")


def _cloud(n=400, seed=3):
    rng = np.random.default_rng(seed)
    return cm.Metaballs(rng.normal(0, 1.0, (n, 3)), rng.uniform(0.3, 0.6, n), density=2.0)


def _hidden(mb, axis, h=0.1):
    tau0 = -2 * np.log1p(-mb.extinction)
    return own_layer.hidden_depth(mb.centers, mb.radii, tau0, axis, h)


def _with_kernel(name, fn):
    cm.kernels.select(name)
    try:
        return fn()
    finally:
        cm.kernels.select(os.environ.get(cm.kernels.ENV_VAR) or "auto")


@needs_numba
def test_numpy_and_numba_give_the_same_pairs_and_hidden_depth(monkeypatch):
    """The NumPy pair finder and the compiled one find the same pairs, and both paths of the
    hidden depth agree to 1e-6 of the largest depth (catches a path that drifts from the
    other). The compiled pass takes each pair's shares in float32 (the NumPy path in double):
    measured 1.3e-7 of the largest (1.9e-7 of 1.51), 8.8e-6 relative where the depth > 1e-3
    (sums of both signs); a 1e-4 error in its exp's r^2 coefficient fails it."""
    mb = _cloud()
    own_layer._PAIRS.clear()
    fast = own_layer.pairs(mb.centers, mb.radii).by_index()
    own_layer._PAIRS.clear()
    monkeypatch.setattr(own_layer, "_finder", lambda: None)
    slow = own_layer.pairs(mb.centers, mb.radii).by_index()
    monkeypatch.undo()
    own_layer._PAIRS.clear()
    for a, b in zip(fast, slow, strict=True):
        np.testing.assert_array_equal(a, b)
    axis = np.array([0.3, -0.2, -1.0]) / np.linalg.norm([0.3, -0.2, -1.0])
    h_numba = _with_kernel("numba", lambda: _hidden(mb, axis))
    h_numpy = _with_kernel("numpy", lambda: _hidden(mb, axis))
    assert h_numba.max() > 0.1
    np.testing.assert_allclose(h_numba, h_numpy, rtol=1e-6, atol=1e-6 * h_numpy.max())


@needs_numba
def test_the_compiled_float32_exp_is_exp():
    """The shared-axis passes' float32 exp (own_layer._exp32, compiled as they inline it)
    within 2.5e-7 relative of exp over its whole range [-EXP_FLOOR, 0] (measured: 1.8e-7 at
    -43.7, the float32 value of log 2 off by 1.9e-9 times k = -63; 1.2e-7 on [-1, 0], as
    numpy's float32 exp: 2.0e-7), exactly 1 at 0 (catches a wrong coefficient, a k rounded the
    wrong way or 2^k put into the wrong bits)."""
    from numba import njit

    own_layer._compiled()
    exp32 = own_layer._exp32

    @njit(fastmath=True, error_model="numpy")
    def each(xs, out):
        for i in range(xs.shape[0]):
            out[i] = exp32(xs[i])

    xs = np.concatenate([np.linspace(-own_layer.EXP_FLOOR, 0.0, 400_001, dtype=np.float32),
                         (np.arange(-126, 1) * np.log(2) / 2).astype(np.float32)])
    got = np.empty_like(xs)
    each(xs, got)
    want = np.exp(xs.astype(np.float64))
    assert got[400_000] == 1.0
    assert np.abs(got / want - 1).max() < 2.5e-7


@needs_numba
def test_the_compiled_sky_factors_are_numpys():
    """The sky axis's light factors from its hidden depths (own_layer.shown_sky_factors), one
    compiled loop with the sweep's exp and log, against NumPy's passes: within 1e-13 relative
    over the depths and overlaps a cloud gives (measured ~8e-15); and where NumPy's form loses
    the depth (expm1 rounds to -1 at overlap 1 past a depth of ~37, giving factor 0), the
    compiled one keeps the exact value, overlap 1 showing a depth as itself. Catches a wrong
    formula, a swapped row or a clamp that cuts real depths."""
    rng = np.random.default_rng(5)
    n = 5000
    hidden, back = rng.exponential(1.0, n), rng.exponential(2.5, n)
    hidden[::7] = 0.0
    overlap, tau = rng.uniform(0.3, 1.0, n), rng.uniform(0.0, 6.0, n)
    kept = rng.uniform(0.3, 1.0, n)
    want = _with_kernel("numpy", lambda: own_layer.shown_sky_factors(
        hidden, back, overlap, tau, kept, 600.0))
    got = _with_kernel("numba", lambda: own_layer.shown_sky_factors(
        hidden, back, overlap, tau, kept, 600.0))
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g, w, rtol=1e-13)
    deep = np.array([0.0, 0.5, 40.0, 120.0])
    one = np.ones(4)
    got, _ = _with_kernel("numba", lambda: own_layer.shown_sky_factors(
        deep, deep, one, 2.0, 0.5, 600.0))
    want = 0.5 * (1 + np.exp(-1.0)) * np.exp(0.5 * (2.0 - deep))
    np.testing.assert_allclose(got, want, rtol=1e-13)


def test_shuffling_only_permutes_the_hidden_depth():
    """Order-free: the term depends on the pairs, not on the input or processing order."""
    mb = _cloud()
    perm = np.random.default_rng(0).permutation(len(mb))
    axis = np.array([0.0, 0.0, -1.0])
    np.testing.assert_allclose(_hidden(mb.subset(perm), axis), _hidden(mb, axis)[perm],
                               rtol=1e-12, atol=1e-12)


def test_two_neighbours_at_equal_depth_each_get_half_the_others_column():
    """Two metaballs side by side under the sun: each gets half of the other's column averaged
    over its footprint (Phi(0) = 1/2; the soft order hides all of it; the average of a Gaussian
    of sigma over a disc of radius 2 sigma: a Gaussian of width sqrt 2 sigma, half the peak); a
    neighbour far below adds nothing."""
    r = 0.5
    mb = cm.Metaballs([[0, 0, 0], [0.4, 0, 0], [0, 0, -5]], [r, r, r], density=1.0)
    tau0 = -2 * np.log1p(-mb.extinction)
    got = own_layer.hidden_depth(mb.centers, mb.radii, tau0, np.array([0, 0, -1.0]), 0.1)
    sigma = r / 2
    expect = 0.5 * tau0[1] * 0.5 * np.exp(-0.4**2 / (4 * sigma**2))
    np.testing.assert_allclose(got[:2], expect, rtol=1e-6)
    assert got[2] == 0.0


def test_the_hidden_depth_turns_smoothly_with_the_light():
    """A 0.1-degree turn of the sun changes the term by less than a fifth of a 1-degree turn's
    largest change (catches a term that jumps where neighbours pass each other in depth)."""
    mb = _cloud(300)

    def axis(deg):
        a = np.radians(deg)
        return np.array([np.sin(a), 0.0, -np.cos(a)])

    base, small, big = _hidden(mb, axis(30)), _hidden(mb, axis(30.1)), _hidden(mb, axis(31))
    assert np.abs(small - base).max() < 0.2 * np.abs(big - base).max()


@pytest.mark.parametrize("radius_elements", [0.6, 1.16, 2.31, 3.1])
def test_the_matrix_carries_the_metaballs_column_mass(radius_elements):
    """One thin metaball: the optical depth its write leaves on the matrix, summed over the
    elements, is its column mass 2 pi sigma^2 tau0 (2 %) whatever its radius in elements.
    Catches e spread over the disc while the drawn footprint's area differs (radius 1.16
    elements is drawn as 1.25, 0.6 as at least one whole element): before, the carried mass
    was +61 %, +26 %, -4 %, -7 % of it at these radii."""
    r = 1.0
    mb = cm.Metaballs([[0.0, 0.0, 0.0]], [r], density=0.02)
    res = cm.first_pass(mb, [cm.DirectionalLight((0, 0, -1))], pixel_size=r / radius_elements,
                        scale=1.0, **{**cm.presets.PHYSICAL_FIRST_PASS, "exact_mass": True,
                                      "multiple_scattering": None})  # (with it: no sun sweep)
    part = res.parts[0]
    element = part.layout.element_size
    tau0 = 2 * -np.log1p(-mb.extinction[0])
    mass = 2 * np.pi * (r / 2) ** 2 * tau0
    carried = -np.log(part.matrix).sum() * element**2
    # the matrix holds the light with the forward-scattered share kept: exp(-(1 - albedo r) tau)
    kept = 1 - mb.albedo[0] * res.forward_fraction
    assert carried == pytest.approx(kept * mass, rel=0.02)


@pytest.mark.parametrize("kernel", ["numpy", pytest.param("numba", marks=needs_numba)])
def test_both_ways_in_one_pass_equal_each_way_alone(kernel):
    """The sun's sweep and the sky's reverse sweep get their terms from one pass over the pairs;
    each must equal the term computed alone (the reverse: the axis turned round), with the sky's
    soft depth the same as the sun's and different (catches a reverse that reuses the forward's
    exps where the soft depths differ, or takes the wrong side as nearer)."""
    mb = _cloud()
    tau0 = -2 * np.log1p(-mb.extinction)
    axis = np.array([0.2, 0.4, -1.0]) / np.linalg.norm([0.2, 0.4, -1.0])

    def run():
        out = []
        for back_h in (0.1, 0.05):
            fwd, back = own_layer.hidden_depth(mb.centers, mb.radii, tau0, axis, 0.1, back_h)
            alone = own_layer.hidden_depth(mb.centers, mb.radii, tau0, -axis, back_h)
            out.append((fwd, back, alone, _hidden(mb, axis)))
        return out

    for fwd, back, alone, fwd_alone in _with_kernel(kernel, run):
        assert back.max() > 0.1 and not np.allclose(back, fwd)
        np.testing.assert_allclose(back, alone, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(fwd, fwd_alone, rtol=1e-12, atol=1e-14)


@needs_numba
@pytest.mark.parametrize("kernel", ["numpy", pytest.param("numba", marks=needs_numba)])
def test_four_axes_in_one_pass_equal_each_axis_alone(kernel):
    """A cold frame's sun and the fixed sky's three axes share one pass over the pairs
    (own_layer.hidden_depths, the compiled four-axis loop); each axis, both ways, must be what
    its own pass gives, to the bit (catches axes or scratch rows mixed up, a reverse sum taken
    from the forward's, or partners' sums added to the wrong axis)."""
    mb = _cloud()
    tau0 = -2 * np.log1p(-mb.extinction)
    sun = np.array([0.2, 0.4, -1.0]) / np.linalg.norm([0.2, 0.4, -1.0])
    axes = np.vstack([sun, -fp.SKY_AXES])

    def run():
        alone = [own_layer.hidden_depth(mb.centers, mb.radii, tau0, axis, 0.1, 0.1)
                 for axis in axes]
        return own_layer.hidden_depths(mb.centers, mb.radii, tau0, axes, 0.1), alone

    (forward, back), alone = _with_kernel(kernel, run)
    assert forward.shape == back.shape == (4, len(mb))
    for k, (fwd_k, back_k) in enumerate(alone):
        assert fwd_k.max() > 0.1 and not np.allclose(fwd_k, back_k)
        np.testing.assert_array_equal(forward[k], fwd_k)
        np.testing.assert_array_equal(back[k], back_k)


@pytest.mark.parametrize("n, spread", [(300, 0.4), (1500, 0.5)])
def test_a_dense_cloud_finds_the_same_pairs_past_the_first_guess(monkeypatch, n, spread):
    """~200 (300 metaballs) and ~370 (1 500) neighbours a metaball, past the compiled
    finder's first guess (set to 32 pairs a metaball here; it is the last cloud's density),
    and for 1 500 past its first 1 024 candidates a cell: its arrays grow and the search goes
    on from the reader where it stopped; the pairs must still be the NumPy finder's (catches a
    reader whose pairs are lost or written twice there, or candidates lost when the scratch
    grows)."""
    rng = np.random.default_rng(5)
    mb = cm.Metaballs(rng.normal(0, spread, (n, 3)), rng.uniform(0.3, 0.6, n), density=2.0)
    monkeypatch.setattr(own_layer, "_LAST_DENSITY", [32.0])
    own_layer._PAIRS.clear()
    fast = own_layer.pairs(mb.centers, mb.radii).by_index()
    assert len(fast[0]) > 100 * len(mb)
    own_layer._PAIRS.clear()
    monkeypatch.setattr(own_layer, "_finder", lambda: None)
    slow = own_layer.pairs(mb.centers, mb.radii).by_index()
    own_layer._PAIRS.clear()
    for a, b in zip(fast, slow, strict=True):
        np.testing.assert_array_equal(a, b)


def _numpy_grid(centers, radii):
    """The compiled finder's grid as NumPy computes it (floor, bincount, stable argsort)."""
    reach = own_layer.PAIR_RADII * np.sqrt(2.0) * float(radii.max())
    lo = centers.min(0)
    best = None
    for split in (1, 2, 3):
        ijk = np.floor((centers - lo) / (reach / split)).astype(np.int64)
        dims = ijk.max(0) + 1
        keys = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
        fill = len(centers) / len(np.unique(keys))
        score = abs(np.log(fill / own_layer.CELL_FILL))
        if best is None or score < best[0]:
            best = (score, split, ijk, dims)
    _, split, ijk, dims = best
    ijk, dims = ijk + split + 1, dims + 2 * (split + 1)
    keys = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    order = np.argsort(keys, kind="stable")
    first = np.zeros(int(np.prod(dims)) + 1, np.int64)
    np.cumsum(np.bincount(keys, minlength=len(first) - 1), out=first[1:])
    return reach / split, ijk[order], dims, order, first


@needs_numba
@pytest.mark.parametrize("spread", [0.3, 1.0, 4.0])
def test_the_compiled_grid_is_numpys(spread):
    """The compiled finder's cells, their sort and each cell's start (a counting sort) are
    NumPy's floor, stable argsort and bincount, on clouds whose best cells are 1, 2 or 3 to
    the search radius, and on a lattice, where many metaballs share a cell and the sort's
    stability decides the order (catches a cell off by one or an unstable order: the pairs
    would come in another order and the sums change)."""
    own_layer._finder()  # compiles the grid's loops
    rng = np.random.default_rng(7)
    lattice = np.stack(np.meshgrid(*[np.arange(12.0)] * 3, indexing="ij"), -1).reshape(-1, 3)
    clouds = [(rng.normal(0, spread, (3000, 3)), rng.uniform(0.3, 0.6, 3000)),
              (spread * lattice, np.full(len(lattice), 0.5))]
    splits = set()
    for centers, radii in clouds:
        got, want = own_layer._pair_grid(centers, radii), _numpy_grid(centers, radii)
        assert got[0] == want[0]
        splits.add(round(own_layer.PAIR_RADII * np.sqrt(2.0) * radii.max() / got[0]))
        for a, b in zip(got[1:], want[1:], strict=True):
            np.testing.assert_array_equal(a, b)
    assert splits


def _new_clouds(count, n=500, seed=11):
    rng = np.random.default_rng(seed)
    base = rng.normal(0, 0.8, (n, 3))
    radii = rng.uniform(0.3, 0.6, n)
    return [(base + 0.02 * rng.normal(size=base.shape), radii) for _ in range(count)]


@needs_numba
def test_the_next_cloud_reuses_a_dropped_clouds_pair_arrays(monkeypatch):
    """A cold frame's search writes into the arrays of the cloud the pair cache dropped (fresh
    memory cost the compact 24k cloud 20-70 ms of page faults a frame), and what it finds there
    is what a search into new arrays finds (catches stale pairs left from the dropped cloud, or
    a spare too short for the new one)."""
    clouds = _new_clouds(own_layer._PAIRS.kept + 2)
    monkeypatch.setattr(own_layer, "_LAST_DENSITY", [32.0])
    own_layer._PAIRS.clear()
    own_layer.pairs(*clouds[-1])  # the first guess from a cloud like these (an animation's)
    own_layer._PAIRS.clear()
    monkeypatch.setattr(own_layer, "_SPARE", [])
    first_src = own_layer.pairs(*clouds[0]).src.ctypes.data  # where its memory is, not a ref
    for centers, radii in clouds[1:-1]:  # the last of these drops the first cloud
        own_layer.pairs(centers, radii)
    assert own_layer._SPARE and own_layer._SPARE[0][0].ctypes.data == first_src
    reused = own_layer.pairs(*clouds[-1])
    assert reused.src.ctypes.data == first_src
    own_layer._PAIRS.clear()
    monkeypatch.setattr(own_layer, "_SPARE", [])
    fresh = own_layer.pairs(*clouds[-1])
    own_layer._PAIRS.clear()
    for a, b in zip(reused.by_index(), fresh.by_index(), strict=True):
        np.testing.assert_array_equal(a, b)


@needs_numba
def test_pairs_still_in_use_are_not_reused(monkeypatch):
    """Pairs the cache drops while someone still reads them (the fixed sky's worker in a pass,
    or a caller holding them) keep their memory: the next search must not write into them."""
    clouds = _new_clouds(own_layer._PAIRS.kept + 2, seed=12)
    monkeypatch.setattr(own_layer, "_LAST_DENSITY", [32.0])
    own_layer._PAIRS.clear()
    own_layer.pairs(*clouds[-1])  # the first guess from a cloud like these: the held arrays fit
    own_layer._PAIRS.clear()
    monkeypatch.setattr(own_layer, "_SPARE", [])
    held = own_layer.pairs(*clouds[0])
    kept = [np.array(a, copy=True) for a in held]
    for centers, radii in clouds[1:]:
        own_layer.pairs(centers, radii)
    own_layer._PAIRS.clear()
    for a, b in zip(held, kept, strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("radius_elements", [0.6, 1.77, 3.1])
def test_a_dense_write_is_shown_as_the_matrix_shows_it(radius_elements):
    """Two coaxial metaballs of the same size, sharp order, the first dense (optical depth 6 on
    its footprint): the light the second reads is what own_layer.as_shown makes of the first's
    write, exp(-as_shown(q tau, q)) = 1 - q (1 - exp(-tau)), q = sweep.footprint_overlap (1 %).
    Catches a bound on the hidden depth that is not the matrix's: summed as optical depth the
    read would be exp(-q tau) = 0.009 at 1.77 elements, where the matrix shows 0.22."""
    r = 1.0
    mb = cm.Metaballs([[0.0, 0.0, 0.5], [0.0, 0.0, -0.5]], [r, r], density=[18.0, 1e-6])
    res = cm.first_pass(mb, [cm.DirectionalLight((0, 0, -1))], pixel_size=r / radius_elements,
                        scale=1.0, direct=True, sample_depth=0.0, order_softness=0.0,
                        exact_mass=True, own_layer=False)
    part = res.parts[0]
    q = sweep.footprint_overlap(part.layout)
    tau = 0.5 * -2 * np.log1p(-mb.extinction[0]) * np.pi * part.layout.radius_elements[0] ** 2 / (
        sweep.footprint_area(part.layout)[0])
    assert tau > 5.0
    arriving = part.direct[1, 0]  # sample_depth 0: the beam as it arrives at the second
    shown = own_layer.as_shown(q[1] * tau, q[1])
    assert arriving == pytest.approx(np.exp(-shown), rel=0.01), (arriving, q[1], tau)
    assert shown < -np.log(1 - q[1]) + 1e-9


def test_the_hidden_depth_is_bounded_as_shown():
    """as_shown: the depth itself where it is thin (to 1 %), at most -log(1 - q) where it is
    dense, increasing, and nothing changed without an overlap (catches a bound that alters the
    thin slabs the own layer was made for, or lets a dense sum through)."""
    q = np.array([0.78])
    x = np.array([0.0, 0.01, 0.5, 3.0, 50.0])
    shown = own_layer.as_shown(x[:, None], q)[:, 0]
    assert shown[1] == pytest.approx(0.01, rel=0.01)
    assert (np.diff(shown) > 0).all() and shown[0] == 0.0
    assert shown[-1] <= -np.log(1 - q[0]) + 1e-12
    np.testing.assert_array_equal(own_layer.as_shown(x, None), x)


def _ordered_hidden(found, axis, tau0, inv_h, inv_back):
    """The pass as it was before each pair was visited once: every ordered pair (writer j,
    reader i) on its own, two exps each, summed by reader (positions of ``found``)."""
    src, dst, offset, amp, inv_wide, inv_width = (np.asarray(v, np.float64) if k > 1 else v
                                                  for k, v in enumerate(found.directed()))
    a = np.einsum("ij,ij->i", offset, axis[dst] if len(axis) > 1 else np.broadcast_to(
        axis[0], offset.shape))
    lateral = np.maximum(np.einsum("ij,ij->i", offset, offset) - a * a, 0.0) * inv_wide
    t = np.abs(a) * inv_width
    k = 1.0 / (1.0 + own_layer._ERF_P * t)
    a1, a2, a3, a4, a5 = own_layer._ERF_A
    tail = 0.5 * ((((a5 * k + a4) * k + a3) * k + a2) * k + a1) * k * np.exp(
        np.maximum(-lateral - t * t, -own_layer.EXP_FLOOR))
    weight = tau0[src] * amp

    def total(inv, nearer_side):
        nearer = np.exp(np.maximum(-lateral - np.abs(a) * inv, -own_layer.EXP_FLOOR)) - tail
        return np.bincount(dst, weight * np.where(nearer_side, nearer, tail), len(tau0))

    return total(inv_h, a > 0), total(inv_back, a < 0)


@pytest.mark.parametrize("kernel", ["numpy", pytest.param("numba", marks=needs_numba)])
@pytest.mark.parametrize("per_ball", [False, True])
def test_each_pair_once_equals_the_ordered_pass(kernel, per_ball):
    """The pass that visits each unordered pair once (its two directions sharing the pair's
    geometry and the soft order's exp) equals the pass over every ordered pair to 1e-12, both
    ways, with the back soft depth the same and different, one axis and an axis per metaball
    (a point light's). Catches a direction taken from the wrong side of the pair (a sign of a,
    the writer's width or amplitude swapped), a pair dropped or counted twice by the half
    search, j's share lost in the scatter, and the compiled pass's lanes past a reader's last
    pair (whole vectors: :data:`own_layer.LANES`) not weighed 0; the arrays copied to end where
    the pairs do, as a trimmed search leaves them. The compiled shared-axis pass to 1e-6 of
    the largest sum (its pairs' shares in float32: measured 1.2-1.3e-7 of it), the rest to
    1e-12."""
    mb = _cloud(600, seed=8)
    tau0 = -2 * np.log1p(-mb.extinction)
    axis = np.array([[0.3, -0.2, -1.0]]) / np.linalg.norm([0.3, -0.2, -1.0])
    if per_ball:  # toward a point light above the cloud
        axis = mb.centers - np.array([1.0, 2.0, 6.0])
        axis /= np.linalg.norm(axis, axis=1, keepdims=True)

    def run():
        own_layer._PAIRS.clear()
        found = own_layer.pairs(mb.centers, mb.radii)
        found = found._replace(src=found.src.copy(), terms=found.terms.copy())
        order = found.order
        at = axis[order] if per_ball else axis
        out = []
        for inv_back in (10.0, 25.0):
            got = own_layer._hidden_in_order(found, at, tau0[order], 10.0, inv_back)
            out.append((got, _ordered_hidden(found, at, tau0[order], 10.0, inv_back)))
        own_layer._PAIRS.clear()
        return found, out

    found, out = _with_kernel(kernel, run)
    assert len(found.src) * 2 == len(found.by_index()[0]) > 20 * len(mb)
    assert (found.src > found.dst).all()
    for got, want in out:
        for g, w in zip(got, want, strict=True):
            assert w.max() > 0.5 and (w < 0).any()  # sums of both signs: a real cancellation
            tol = 1e-6 if kernel == "numba" and not per_ball else 1e-12
            np.testing.assert_allclose(g, w, rtol=tol, atol=tol * np.abs(w).max())
