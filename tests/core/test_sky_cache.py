"""The fixed sky (sky_axes="fixed") does not depend on the lights: a relight where only the sun
turned reuses it (first_pass._SKY_CACHE, keyed by the value of every input it depends on)."""

from __future__ import annotations

import importlib

import numpy as np
import pytest

import cloudmatrix as cm
from cloudmatrix import shapes

fp = importlib.import_module("cloudmatrix.first_pass")  # the name is also the function's

SKY = cm.Ambient(0.4, (0.6, 0.75, 1.0))


def _sun(x=0.35):
    return cm.DirectionalLight((x, 0.25, -1.0), 1.0, (1.0, 0.96, 0.9))


@pytest.fixture
def cloud():
    return shapes.cumulus(400, seed=3)


@pytest.fixture(autouse=True)
def cold():
    fp.clear_sky_cache()
    yield
    fp.clear_sky_cache()


def _light(mb, sun=None, **kw):
    kw = {**cm.presets.PHYSICAL_FIRST_PASS, "ambient": SKY, **kw}
    return cm.first_pass(mb, [sun or _sun()], **kw)


def _cold(mb, sun=None, **kw):
    fp.clear_sky_cache()
    res = _light(mb, sun, **kw)
    assert fp.SKY_CACHE_STATS == {"hits": 0, "misses": 1}
    return res


def test_a_turned_sun_reuses_the_sky_and_equals_a_cold_pass(cloud):
    """The sky of the first sun is reused under the second, and the result is exactly what a
    cold first pass gives (catches a cached sky that kept the first sun's light or ambient)."""
    _light(cloud, _sun(0.35))
    other_sky = cm.Ambient(0.9, (1.0, 0.5, 0.2))  # linear in the ambient: still a hit
    warm = _light(cloud, _sun(-0.6), ambient=other_sky)
    assert fp.SKY_CACHE_STATS == {"hits": 1, "misses": 1}
    cold = _cold(cloud, _sun(-0.6), ambient=other_sky)
    np.testing.assert_array_equal(warm.intensity, cold.intensity)
    np.testing.assert_array_equal(warm.ambient, cold.ambient)
    assert np.abs(warm.ambient).max() > 0


@pytest.mark.skipif(not cm.kernels.available(), reason="numba cannot be imported here")
@pytest.mark.parametrize("threads", [1, 2])
def test_the_suns_pass_finding_the_skys_depths_changes_nothing(cloud, monkeypatch, threads):
    """A cold frame's sun pass finds the fixed sky's own-layer depths too, in one pass over the
    pairs (_FixedSkyJob.sun_and_sky_pass; on one thread always, on two where the sky's worker
    has not begun its axes); the light, beam and sky must be those of each axis's own pass, to
    the bit (catches a sky axis given the sun's depths or another axis's, or factors taken
    before the sky's layouts)."""
    monkeypatch.setattr(cm.kernels, "_threads", threads)
    monkeypatch.setattr(cm.kernels, "_choice", "numba")  # the fused pass is numba's
    calls = []
    real = fp._FixedSkyJob.sun_and_sky_pass

    def spy(self, *args):
        calls.append(1)
        return real(self, *args)

    monkeypatch.setattr(fp._FixedSkyJob, "sun_and_sky_pass", spy)
    one = _cold(cloud)
    assert calls == [1] or threads > 1
    taken = len(calls)
    monkeypatch.setattr(fp._FixedSkyJob, "takes_sun", lambda *args: False)
    apart = _cold(cloud)
    assert len(calls) == taken
    for a, b in ((one.intensity, apart.intensity), (one.ambient, apart.ambient),
                 (one.parts[0].direct, apart.parts[0].direct)):
        np.testing.assert_array_equal(a, b)


def _moved_centre(mb):
    mb.centers[7, 0] += 0.05 * mb.radii[7]  # in place: the same object, a new cloud
    return mb, {}


def _denser(mb):
    return cm.Metaballs(mb.centers, mb.radii, density=mb.density * 1.1, albedo=mb.albedo), {}


def _darker(mb):
    albedo = mb.albedo.copy()
    albedo[3] = 0.5
    return cm.Metaballs(mb.centers, mb.radii, extinction=mb.extinction, albedo=albedo), {}


CHANGES = {
    "one centre moved in place": _moved_centre,
    "density": _denser,
    "albedo": _darker,
    "element size": lambda mb: (mb, {"pixel_size": 0.9 * cm.default_pixel_size(mb)}),
    "scale": lambda mb: (mb, {"scale": 0.8}),
    "softness": lambda mb: (mb, {"sky_order_softness": 0.1}),
    "ring factor": lambda mb: (mb, {"ring_factor": 0.5}),
    "sky forward fraction": lambda mb: (mb, {"sky_forward_fraction": 0.5}),
    "own layer off": lambda mb: (mb, {"own_layer": False}),
    "exact mass off": lambda mb: (mb, {"exact_mass": False}),
}


@pytest.mark.parametrize("change", list(CHANGES))
def test_any_changed_input_recomputes_the_sky(cloud, change):
    """Each input of the fixed sky misses the cache and gives a cold pass's sky (catches a key
    that leaves that input out, or keys by object identity: the moved centre is in place)."""
    _light(cloud)
    mb, kw = CHANGES[change](cloud)
    warm = _light(mb, **kw)
    assert fp.SKY_CACHE_STATS == {"hits": 0, "misses": 2}
    cold = _cold(mb, **kw)
    np.testing.assert_array_equal(warm.ambient, cold.ambient)


def test_the_suns_forward_fraction_is_not_the_skys(cloud):
    """The sky sweeps with its own forward fraction (the preset's suns sweep the beam alone):
    the suns' fraction changed, the sky is the cached one, and that of a cold pass."""
    _light(cloud)
    warm = _light(cloud, forward_fraction=0.5)
    assert fp.SKY_CACHE_STATS == {"hits": 1, "misses": 1}
    np.testing.assert_array_equal(warm.ambient, _cold(cloud, forward_fraction=0.5).ambient)


def test_the_cache_keeps_a_few_clouds_only(cloud):
    """Bounded memory: many clouds keep at most _SKY_KEPT skies, the oldest dropped first."""
    clouds = [shapes.cumulus(60, seed=s) for s in range(fp._SKY_KEPT + 3)]
    for mb in clouds:
        _light(mb)
    assert len(fp._SKY_CACHE) == fp._SKY_KEPT
    _light(clouds[-1], _sun(-0.2))
    assert fp.SKY_CACHE_STATS["hits"] == 1
    _light(clouds[0], _sun(-0.2))
    assert fp.SKY_CACHE_STATS["misses"] == len(clouds) + 1


def test_the_old_sun_axis_sky_is_not_cached(cloud):
    """sky_axes="sun" follows the sun: nothing of it is cached (a stale sky would be wrong)."""
    _light(cloud, sky_axes="sun")
    _light(cloud, _sun(-0.6), sky_axes="sun")
    assert fp.SKY_CACHE_STATS == {"hits": 0, "misses": 0}


def test_a_class_set_larger_than_the_row_bound_still_sweeps(cloud, monkeypatch):
    """sweep._CLASS_ROWS's bound dropped rows of the very set being assembled (a KeyError in
    the benchmark's scale table, whose fixed sky met more classes than the bound): the rows are
    now read before the bound applies, and the result is the same as with room for all."""
    sweep = importlib.import_module("cloudmatrix.sweep")
    full = _cold(cloud)
    monkeypatch.setattr(sweep, "_CLASS_ROWS_KEPT", 8)
    sweep._CLASS_ROWS.clear()
    sweep._STENCILS.clear()
    sweep._FULL_COUNTS.clear()
    np.testing.assert_array_equal(_cold(cloud).intensity, full.intensity)
