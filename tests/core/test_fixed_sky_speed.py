"""The fixed sky's fast paths (docs/performance.md, "The cold frame"): its eight sweeps on both
kernels against the paper's loop, swept beside the lights on a worker thread, the NumPy path's
eight sweeps joined into one, one stencil set for the four layouts, the layouts' compiled sort,
the multiple-scattering solve and the pair search while the sky's worker sweeps, and its last
tasks (sweeps, factors) taken by whichever thread is free."""

from __future__ import annotations

import importlib
import os

import numpy as np
import pytest

import cloudmatrix as cm
from cloudmatrix import kernels, layout, own_layer, shapes, sweep
from cloudmatrix.optics import hg_forward_fraction

fp = importlib.import_module("cloudmatrix.first_pass")  # the name is also the function's
needs_numba = pytest.mark.skipif(not kernels.available(), reason="numba cannot be imported here")
KERNELS = ["numpy", pytest.param("numba", marks=needs_numba)]
SUN = cm.DirectionalLight((0.35, 0.25, -1.0), 1.0, (1.0, 0.96, 0.9))
SKY = cm.Ambient(0.4, (0.6, 0.75, 1.0))
CLOUDS = {"cumulus": lambda: shapes.cumulus(700, seed=2),
          "compact": lambda: shapes.cumulus(700, seed=2, width=3.0),
          "mixed": lambda: cm.Metaballs(np.random.default_rng(3).normal(size=(500, 3)) * 1.5,
                                        np.random.default_rng(4).uniform(0.1, 0.6, 500),
                                        extinction=np.random.default_rng(5).uniform(0.1, 0.9, 500),
                                        albedo=np.random.default_rng(6).uniform(0.5, 1.0, 500))}


@pytest.fixture(autouse=True)
def restore():
    fp.clear_sky_cache()
    yield
    kernels.select(os.environ.get(kernels.ENV_VAR) or "auto")
    kernels.select_threads(kernels._threads_from_environment())
    fp.clear_sky_cache()


def _transmittance(mb, kernel, softness=fp.ORDER_SOFTNESS, detail=False):
    """The fixed sky's float64 mean transmittance, as first_pass computes it (scale 0.5;
    ``detail``: exact_mass and own_layer on)."""
    optics = fp._Optics(mb, hg_forward_fraction(0.85, 15.0), detail, detail)
    element = fp.SKY_COARSENING * cm.default_pixel_size(mb) / 0.5
    ring = float(np.tan(np.radians(15.0)))
    fp.clear_sky_cache()
    return fp._fixed_transmittance(mb, optics, element, ring, kernel,
                                   softness * float(np.median(mb.radii)))


@pytest.mark.parametrize("softness", [fp.ORDER_SOFTNESS, 0.0])
@pytest.mark.parametrize("name", sorted(CLOUDS))
@pytest.mark.parametrize("kernel", KERNELS)
def test_the_fixed_sky_equals_the_loop_on_both_kernels(kernel, name, softness):
    """The fixed sky's sweeps on the fast kernels equal the paper's loop to 1e-9 of the incident
    light (catches the NumPy path's joined sweeps mixing two sweeps' matrices, a reverse sweep
    joined in forward order, or a shared stencil set that gives a layout the wrong class)."""
    kernels.select(kernel)
    mb = CLOUDS[name]()
    fast, ref = _transmittance(mb, kernel, softness), _transmittance(mb, "reference", softness)
    np.testing.assert_allclose(fast, ref, rtol=1e-9, atol=1e-10)
    assert 0.01 < ref.min() < 0.9 and ref.max() <= 1.0  # shaded, not trivially equal


@pytest.mark.parametrize("kernel", KERNELS)
def test_the_fixed_sky_with_the_detail_fix_equals_the_loop(kernel):
    """exact_mass and own_layer on (their footprint areas from the sky layouts' shared stencil
    set): still the loop's sky to 1e-9."""
    kernels.select(kernel)
    mb = CLOUDS["cumulus"]()
    fast = _transmittance(mb, kernel, detail=True)
    ref = _transmittance(mb, "reference", detail=True)
    np.testing.assert_allclose(fast, ref, rtol=1e-9, atol=1e-10)
    assert np.abs(ref - _transmittance(mb, "reference")).max() > 1e-3  # the fix really on


@needs_numba
@pytest.mark.parametrize("name", ["cumulus", "mixed"])
def test_the_sky_beside_the_lights_equals_the_sky_after_them(name):
    """With two threads the fixed sky is swept on a worker thread while the sun sweeps; the
    result must be the one-thread result to the bit (catches a race on the shared stencil
    caches or a sky taken before its thread finished), and it must really run beside
    (``timings["sky_wait"]``, absent on one thread)."""
    kernels.select("numba")
    mb = CLOUDS[name]()
    kw = {**cm.presets.PHYSICAL_FIRST_PASS, "ambient": SKY}
    kernels.select_threads(1)
    one = cm.first_pass(mb, [SUN], **kw)
    assert "sky_wait" not in one.timings
    kernels.select_threads(2)
    for _ in range(3):
        fp.clear_sky_cache()
        two = cm.first_pass(mb, [SUN], **kw)
        assert "sky_wait" in two.timings
        np.testing.assert_array_equal(two.intensity, one.intensity)
        np.testing.assert_array_equal(two.ambient, one.ambient)
    warm = cm.first_pass(mb, [SUN], **kw)  # the cached sky: nothing to wait for
    assert "sky_wait" not in warm.timings and fp.SKY_CACHE_STATS["hits"] == 1
    np.testing.assert_array_equal(warm.intensity, one.intensity)


@needs_numba
@pytest.mark.parametrize("worker_held", [False, True])
def test_each_sky_axis_factor_is_found_once_by_either_thread(monkeypatch, worker_held):
    """The sky's own-layer factors (one pass over the pairs per axis, or all three in the sun's
    pass where the caller gets there first) are taken by whichever thread is free first: with the worker's sweeps held until every axis is found (no sleep:
    the order does not depend on the machine's load) the caller, done with its sun, takes all
    of them; either way each axis once, and the result is the one-thread result to the bit
    (catches an axis computed twice or never, a thread left waiting, or factors put with the
    wrong sweeps; a caller that waited for the worker instead would hold both until the
    timeout, and the worker would then take the axes)."""
    import threading

    kernels.select("numba")
    mb = CLOUDS["mixed"]()
    kw = {**cm.presets.PHYSICAL_FIRST_PASS, "ambient": SKY}
    kernels.select_threads(1)
    one = cm.first_pass(mb, [SUN], **kw)
    calls, both_ways, swept = [], fp._Optics.both_ways, fp._sky_swept
    with_sun = fp._FixedSkyJob.sun_and_sky_pass
    all_found = threading.Event()

    def counted(self, layout, axis, *args):
        calls.append((tuple(np.round(axis, 9)), threading.current_thread().name))
        out = both_ways(self, layout, axis, *args)
        if len(calls) == len(fp.SKY_AXES):
            all_found.set()
        return out

    def counted_with_sun(self, *args):  # the sun's pass finding all three (a cold frame's)
        out = with_sun(self, *args)
        calls.extend((tuple(np.round(-axis, 9)), threading.current_thread().name)
                     for axis in fp.SKY_AXES)
        all_found.set()
        return out

    def slow_sweeps(*args):
        if worker_held:
            all_found.wait(timeout=60.0)
        return swept(*args)

    monkeypatch.setattr(fp._Optics, "both_ways", counted)
    monkeypatch.setattr(fp._FixedSkyJob, "sun_and_sky_pass", counted_with_sun)
    monkeypatch.setattr(fp, "_sky_swept", slow_sweeps)
    kernels.select_threads(2)
    fp.clear_sky_cache()
    two = cm.first_pass(mb, [SUN], **kw)
    assert sorted(axis for axis, _ in calls) == sorted(
        tuple(np.round(-axis, 9)) for axis in fp.SKY_AXES)
    if worker_held:
        assert all(thread == threading.main_thread().name for _, thread in calls), calls
    np.testing.assert_array_equal(two.intensity, one.intensity)
    np.testing.assert_array_equal(two.ambient, one.ambient)


#: The shipped model with a sky, and a sun from the side: the threads' tests' frame.
SHIPPED = {**cm.presets.PHYSICAL_FIRST_PASS, "ambient": cm.Ambient(0.3)}
SIDE_SUN = cm.DirectionalLight((0.3, 0.2, -1.0))


def _one_thread(mb, kw=SHIPPED):
    """numba on one thread, no pairs kept: first_pass(mb, [SIDE_SUN], **kw), the reference the
    two-thread frames must equal to the bit."""
    kernels.select("numba")
    kernels.select_threads(1)
    own_layer._PAIRS.clear()
    return cm.first_pass(mb, [SIDE_SUN], **kw)


def _mark_sky_sweepers(monkeypatch):
    """From here on the fixed sky's sweepers carry ``sky = True`` (a sun's do not)."""
    real = fp._sky_sweepers

    def marked(*args):
        sweepers, codes = real(*args)
        for sw in sweepers:
            sw.sky = True
        return sweepers, codes

    monkeypatch.setattr(fp, "_sky_sweepers", marked)


@needs_numba
@pytest.mark.parametrize("task", ["sweep", "factor"])
def test_the_skys_last_tasks_go_to_whichever_thread_is_free(monkeypatch, task):
    """The fixed sky's six sweeps, and its three axes' factors from the sun's pass's depths, are
    taken one at a time by whichever thread is free (_FixedSkyJob._take_sweeps, _take_given).
    Each thread's first task of the kind waits until the other has begun one (no sleep: the
    order does not depend on the machine's load; the worker's sweeps also wait for the sun's
    pass, so that it finds the sky's depths), so both threads take some: each task once, and
    the result the one-thread result to the bit (catches a task taken twice or never, a thread
    left waiting for a task the other will not do, or a value put in another task's place)."""
    import threading

    kernels.select("numba")
    mb = CLOUDS["mixed"]()
    kw = {**cm.presets.PHYSICAL_FIRST_PASS, "ambient": SKY}
    kernels.select_threads(1)
    one = cm.first_pass(mb, [SUN], **kw)
    began = {True: threading.Event(), False: threading.Event()}  # by: on the caller
    sun_pass, taken = threading.Event(), []

    def take(key):
        caller = threading.current_thread() is threading.main_thread()
        first = not any(by == caller for _, by in taken)
        taken.append((key, caller))
        began[caller].set()
        if first:
            assert began[not caller].wait(timeout=60.0), "the other thread took none"

    real_run = fp._Sweeper.run
    real_of, real_pass = fp._Optics.both_ways_of, fp._FixedSkyJob.sun_and_sky_pass

    def run(self, *args, **kwargs):
        if getattr(self, "sky", False):
            assert sun_pass.wait(timeout=60.0)
            if task == "sweep":
                take((id(self), kwargs.get("reverse")))
        return real_run(self, *args, **kwargs)

    def factors_of(self, layout, *args):
        if task == "factor":
            take(id(layout))
        return real_of(self, layout, *args)

    def with_sun(self, *args):
        try:
            return real_pass(self, *args)
        finally:
            sun_pass.set()

    _mark_sky_sweepers(monkeypatch)
    monkeypatch.setattr(fp._Sweeper, "run", run)
    monkeypatch.setattr(fp._Optics, "both_ways_of", factors_of)
    monkeypatch.setattr(fp._FixedSkyJob, "sun_and_sky_pass", with_sun)
    kernels.select_threads(2)
    fp.clear_sky_cache()
    two = cm.first_pass(mb, [SUN], **kw)
    keys = [key for key, _ in taken]
    assert len(keys) == len(set(keys)) == (2 if task == "sweep" else 1) * len(fp.SKY_AXES)
    assert {by for _, by in taken} == {True, False}, taken
    np.testing.assert_array_equal(two.intensity, one.intensity)
    np.testing.assert_array_equal(two.ambient, one.ambient)


@needs_numba
@pytest.mark.parametrize("exact_mass", [False, True])
@pytest.mark.parametrize("preset", ["PHYSICAL_FIRST_PASS", "SPLIT_FIRST_PASS"])
def test_the_sky_layouts_share_one_stencil_set(exact_mass, preset):
    """A cold frame builds one stencil set for the sky (each sky layout alone lacks a few
    classes of the others: five sets a frame overran the four-set cache, and every frame
    rebuilt them; with ``exact_mass`` the footprint areas took the layouts' own sets) and one
    for a sun that sweeps (the split model's); the shipped model's sun, its light from its
    depth, none (its own-layer pass once took the sample factors that no sweep reads, and
    built the sun's set for them)."""
    kernels.select("numba")
    sweep._STENCILS.clear()
    fp.clear_sky_cache()  # cold: the other presets' sky is this one's
    cm.first_pass(shapes.cumulus(2000, seed=1), [SUN], ambient=SKY,
                  **{**getattr(cm.presets, preset), "exact_mass": exact_mass})
    assert len(sweep._STENCILS) == (1 if preset == "PHYSICAL_FIRST_PASS" else 2)


@needs_numba
def test_the_compiled_sort_orders_as_numpy():
    """The layouts' radix sort (layout._argsort) against numpy's stable argsort: negative
    values (their bits flipped), -0.0 beside 0.0, ties in index order, values far apart (every
    digit pass) and values close together (passes skipped). Catches a wrong bit flip or a pass
    skipped that was needed."""
    kernels.select("numba")
    rng = np.random.default_rng(0)
    cases = [rng.normal(size=5000), 3.0 + 1e-7 * rng.random(5000),
             np.round(rng.normal(size=3000), 1),  # many ties
             np.array([2.0, -0.0, 0.0, -1e-300, 1e300, -np.inf, np.inf, -2.0, 5e-324]),
             np.exp(rng.uniform(-700, 700, 4000)) * rng.choice([-1, 1], 4000)]
    for values in cases:
        np.testing.assert_array_equal(layout._argsort(values),
                                      np.argsort(values, kind="stable"))
    assert kernels.compiled(layout._radix_argsort_loop) is not None  # the compiled sort ran


def _counted_solves(monkeypatch):
    """(what is handed to the solves' own worker, each solve's (name, thread)) from here on."""
    import threading

    from cloudmatrix import multiple_scattering

    submitted, events = [], []
    solve_lights, solve_sky = multiple_scattering.solve_lights, multiple_scattering.solve_sky

    def recorded(name, solve):
        def run(*args):
            events.append((name, threading.current_thread().name))
            return solve(*args)
        return run

    monkeypatch.setattr(multiple_scattering, "solve_lights", recorded("suns", solve_lights))
    monkeypatch.setattr(multiple_scattering, "solve_sky", recorded("sky", solve_sky))
    worker = fp._worker

    class _Counting:  # counts what is handed to the solves' worker
        def __init__(self, kind):
            self.pool, self.kind = worker(kind), kind

        def submit(self, fn):
            if self.kind == "solve":
                submitted.append(fn)
            return self.pool.submit(fn)

    monkeypatch.setattr(fp, "_worker", _Counting)
    return submitted, events


@needs_numba
def test_multiple_scattering_is_solved_once_by_a_free_thread(monkeypatch):
    """On two threads the multiple-scattering solves (suns' and then sky's) run once and give
    the one-thread result to the bit. On a cold frame they go to no thread of their own (a
    third thread took a core from the pair search both others wait for: docs/performance.md)
    but to the fixed sky's worker or the caller, whichever is free first; on a relight whose
    sky is cached, to their own worker while the caller lights the sun (catches a second
    solve, the solves on a third thread beside the sky's worker, or a part the sky changes
    read). Which thread finally runs them depends on the machine's load, so that is not
    asserted here."""
    from cloudmatrix.first_pass import point_attributes

    kernels.select("numba")
    mb = shapes.cumulus(600, seed=4)
    kw = {**cm.presets.PHYSICAL_FIRST_PASS, "ambient": cm.Ambient(0.3)}
    sun, turned = cm.DirectionalLight((0.3, 0.2, -1.0)), cm.DirectionalLight((0.2, 0.3, -1.0))
    kernels.select_threads(1)
    one, one_turned = cm.first_pass(mb, [sun], **kw), cm.first_pass(mb, [turned], **kw)
    submitted, events = _counted_solves(monkeypatch)
    kernels.select_threads(2)
    fp.clear_sky_cache()
    two = cm.first_pass(mb, [sun], **kw)
    assert not submitted and [name for name, _ in events] == ["suns", "sky"], events
    assert not any(thread.startswith("cloudmatrix-solve") for _, thread in events), events
    assert "multiple_scattering" in two.timings and "sky_scattering" in two.timings
    np.testing.assert_array_equal(two.intensity, one.intensity)
    a, b = point_attributes(one, mb), point_attributes(two, mb)
    for name in ("beam_extra", "scattered", "scattered_flux"):
        np.testing.assert_array_equal(getattr(b, name), getattr(a, name))
    assert np.abs(a.scattered).max() > 0  # the solve really ran
    events.clear()
    two_turned = cm.first_pass(mb, [turned], **kw)  # the sky cached (its solve kept too)
    assert len(submitted) == 1 and [name for name, _ in events] == ["suns", "sky"], events
    np.testing.assert_array_equal(two_turned.intensity, one_turned.intensity)


@needs_numba
def test_the_sky_worker_takes_the_solves_once_it_has_the_pairs(monkeypatch):
    """On a cold frame the fixed sky's worker, done with the pairs, takes the solves, the
    longest task left, while the caller runs its own-layer pass (held here until the solves
    have begun: without the worker taking them the caller's hold times out and it solves them
    itself after the pass, which the test catches); the result is the one-thread result to
    the bit."""
    import threading

    mb = shapes.cumulus(600, seed=7)
    one = _one_thread(mb)
    submitted, events = _counted_solves(monkeypatch)
    solving, real_pass = threading.Event(), fp._FixedSkyJob.sun_and_sky_pass
    from cloudmatrix import multiple_scattering
    solve_lights = multiple_scattering.solve_lights

    def marked(*args):
        solving.set()
        return solve_lights(*args)

    def held_pass(self, *args, **kwargs):
        solving.wait(10.0)
        return real_pass(self, *args, **kwargs)

    monkeypatch.setattr(multiple_scattering, "solve_lights", marked)
    monkeypatch.setattr(fp._FixedSkyJob, "sun_and_sky_pass", held_pass)
    kernels.select_threads(2)
    fp.clear_sky_cache()
    two = cm.first_pass(mb, [SIDE_SUN], **SHIPPED)
    assert not submitted
    assert [thread.split("_")[0] for _, thread in events] == ["cloudmatrix-sky"] * 2, events
    np.testing.assert_array_equal(two.intensity, one.intensity)
    np.testing.assert_array_equal(two.ambient, one.ambient)


@needs_numba
def test_the_caller_sweeps_the_sky_while_its_pass_waits_for_the_pairs(monkeypatch):
    """The shipped model's caller, done with its depth matrix and the sky's layouts before the
    worker has found the pairs its own-layer pass needs, sweeps sky sweeps meanwhile, each
    begun only while the pairs are still missing. The worker's search is held here until the
    caller has begun one (without it the hold times out and the caller's first sweep comes
    after the pairs, which the test catches); each sweep once, the result the one-thread
    result to the bit."""
    import threading

    mb = shapes.cumulus(600, seed=8)
    one = _one_thread(mb)
    swept, began, found = [], threading.Event(), threading.Event()
    search, real_run = own_layer._searched_pairs, fp._Sweeper.run

    def held_search(*args):
        began.wait(10.0)
        try:
            return search(*args)
        finally:
            found.set()

    def run(self, *args, **kwargs):
        if getattr(self, "sky", False):
            caller = threading.current_thread() is threading.main_thread()
            swept.append((id(self), kwargs.get("reverse"), caller, found.is_set()))
            if caller:
                began.set()
        return real_run(self, *args, **kwargs)

    monkeypatch.setattr(own_layer, "_searched_pairs", held_search)
    _mark_sky_sweepers(monkeypatch)
    monkeypatch.setattr(fp._Sweeper, "run", run)
    kernels.select_threads(2)
    fp.clear_sky_cache()
    own_layer._PAIRS.clear()
    two = cm.first_pass(mb, [SIDE_SUN], **SHIPPED)
    assert len({key[:2] for key in swept}) == len(swept) == 2 * len(fp.SKY_AXES), swept
    assert swept[0][2:] == (True, False), swept  # the caller's, before the pairs
    np.testing.assert_array_equal(two.intensity, one.intensity)
    np.testing.assert_array_equal(two.ambient, one.ambient)


def _raised_in_time(error, mb, sun, kw, seconds=120.0):
    """The ``error`` first_pass(mb, [sun], **kw) raises, called on a thread of its own (a
    first pass left waiting for a worker fails the test instead of hanging the run)."""
    import threading

    raised = []

    def light():
        try:
            cm.first_pass(mb, [sun], **kw)
        except error as exc:
            raised.append(exc)

    caller = threading.Thread(target=light, daemon=True)
    caller.start()
    caller.join(seconds)
    assert not caller.is_alive(), "first_pass waits for a worker that failed"
    assert len(raised) == 1, "first_pass did not raise the worker's error"
    return raised[0]


@needs_numba
@pytest.mark.parametrize("threads", [1, 2])
def test_a_failed_solve_is_raised_by_the_first_pass(monkeypatch, threads):
    """A solve that fails on either thread (on two, the fixed sky's worker takes it) is raised
    by first_pass as itself, not lost with the worker nor left waiting for, and the workers
    light the next cloud as before."""

    from cloudmatrix import multiple_scattering

    kernels.select("numba")
    kernels.select_threads(threads)
    mb = shapes.cumulus(400, seed=9)
    kw = {**cm.presets.PHYSICAL_FIRST_PASS, "ambient": cm.Ambient(0.3)}
    sun = cm.DirectionalLight((0.3, 0.2, -1.0))
    solve_lights = multiple_scattering.solve_lights

    def failing(*args):
        raise ArithmeticError("the solve failed here")

    monkeypatch.setattr(multiple_scattering, "solve_lights", failing)
    fp.clear_sky_cache()
    assert "solve failed here" in str(_raised_in_time(ArithmeticError, mb, sun, kw))
    monkeypatch.setattr(multiple_scattering, "solve_lights", solve_lights)
    fp.clear_sky_cache()
    assert cm.first_pass(mb, [sun], **kw).scattering is not None


@needs_numba
def test_the_sky_worker_searches_the_pairs_while_the_sun_sweeps(monkeypatch):
    """On a cold frame with two threads the fixed sky's worker searches the own layer's
    neighbour pairs first (the caller's sun sweeps meanwhile and takes its own-layer factor
    after the sweep), once, and the result is the one-thread result to the bit (catches the
    search back on the caller, a second search, or a factor taken before its pairs). The
    shipped model, whose sun is not swept (its depth: docs/evaluation.md item 17), searches
    once too, on whichever thread asks first, with the same result as on one thread."""
    import threading

    from cloudmatrix import own_layer
    from cloudmatrix.multiple_scattering import MultipleScattering

    kernels.select("numba")
    mb = shapes.cumulus(600, seed=5)
    shipped = {**cm.presets.PHYSICAL_FIRST_PASS, "ambient": cm.Ambient(0.3)}
    swept = {**shipped, "multiple_scattering": MultipleScattering(sun_depth=False)}
    sun = cm.DirectionalLight((0.3, 0.2, -1.0))
    searched, search = [], own_layer._searched_pairs
    kernels.select_threads(1)
    ones = []
    for kw in (swept, shipped):
        own_layer._PAIRS.clear()
        ones.append(cm.first_pass(mb, [sun], **kw))
    monkeypatch.setattr(own_layer, "_searched_pairs", lambda *a: searched.append(
        threading.current_thread().name) or search(*a))
    kernels.select_threads(2)
    for kw, one in zip((swept, shipped), ones, strict=True):
        for _ in range(2):
            fp.clear_sky_cache()
            own_layer._PAIRS.clear()
            two = cm.first_pass(mb, [sun], **kw)
            np.testing.assert_array_equal(two.intensity, one.intensity)
            np.testing.assert_array_equal(two.ambient, one.ambient)
    assert len(searched) == 4
    assert all(name.startswith("cloudmatrix-sky") for name in searched[:2])


@needs_numba
def test_the_caller_builds_the_sky_layouts_while_the_worker_searches_the_pairs(monkeypatch):
    """The shipped model's sun is lit from its depth (no sweep), so on a cold frame with two
    threads the caller, done with its depth matrix before the worker has found the pairs,
    builds the fixed sky's layouts meanwhile: once, on the caller's thread (the worker, the
    frame's longer thread, goes on to its sweeps), the result the one-thread result to the bit.
    The worker's search is held here until the layouts are built (without the caller building
    them it waits out its timeout and builds them itself, which the test catches)."""
    import threading

    mb = shapes.cumulus(600, seed=6)
    one = _one_thread(mb)
    built, ready = [], threading.Event()
    search, sweepers = own_layer._searched_pairs, fp._sky_sweepers

    def held_search(*args):
        ready.wait(5.0)
        return search(*args)

    def recorded(*args):
        built.append(threading.current_thread().name)
        ready.set()
        return sweepers(*args)

    monkeypatch.setattr(own_layer, "_searched_pairs", held_search)
    monkeypatch.setattr(fp, "_sky_sweepers", recorded)
    kernels.select_threads(2)
    fp.clear_sky_cache()
    own_layer._PAIRS.clear()
    two = cm.first_pass(mb, [SIDE_SUN], **SHIPPED)
    assert built == ["MainThread"], built
    np.testing.assert_array_equal(two.intensity, one.intensity)
    np.testing.assert_array_equal(two.ambient, one.ambient)


@needs_numba
@pytest.mark.parametrize("preset", ["PHYSICAL_FIRST_PASS", "SPLIT_FIRST_PASS"])
def test_a_pair_search_failing_on_the_worker_is_raised_not_waited_for(monkeypatch, preset):
    """The fixed sky's worker searching the pairs first: where its search fails (memory, say)
    and the caller's own works, the worker builds no sky, and first_pass raises its error
    instead of the caller waiting for the sky's layouts (which it did); the next cloud is lit
    as before."""
    import threading

    from cloudmatrix import own_layer

    kernels.select("numba")
    kernels.select_threads(2)
    mb = shapes.cumulus(400, seed=10)
    kw = {**getattr(cm.presets, preset), "ambient": cm.Ambient(0.3)}
    sun = cm.DirectionalLight((0.3, 0.2, -1.0))
    search = own_layer._searched_pairs

    def failing_on_the_worker(*args):
        if threading.current_thread().name.startswith("cloudmatrix-sky"):
            raise MemoryError("the worker's search failed here")
        return search(*args)

    monkeypatch.setattr(own_layer, "_searched_pairs", failing_on_the_worker)
    fp.clear_sky_cache()
    own_layer._PAIRS.clear()
    assert "search failed here" in str(_raised_in_time(MemoryError, mb, sun, kw))
    monkeypatch.setattr(own_layer, "_searched_pairs", search)
    fp.clear_sky_cache()
    own_layer._PAIRS.clear()
    assert cm.first_pass(mb, [sun], **kw).ambient.max() > 0
