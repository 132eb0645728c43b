"""``cm.point_attributes``: a first pass -> the billboard shader's per-metaball arrays.

The add-on's glue writes these arrays to the cloud mesh unchanged, so what is tested here is what
the shader gets.
"""

from __future__ import annotations

import numpy as np

import cloudmatrix as cm
from cloudmatrix import optics


def _part(light, rgb, direct=None) -> cm.LightPart:
    """A hand-made light part: only ``light``, ``rgb`` and ``direct`` are read."""
    rgb = np.asarray(rgb, np.float32)
    return cm.LightPart(light, rgb, np.ones(len(rgb)), None, None,
                        direct=None if direct is None else np.asarray(direct, np.float32))


def _result(parts, n, ambient=None) -> cm.FirstPassResult:
    return cm.FirstPassResult(np.zeros((n, 3), np.float32), parts, ambient, (0, 0), 1.0,
                              "fast", 0.5)


def _two_balls():
    return cm.Metaballs([[0.0, 0.0, 0.0], [3.0, 0.0, 1.0]], [0.5, 1.5], extinction=[0.2, 0.6])


def test_dominant_light_is_ranked_by_luminance_not_the_channel_sum():
    """Catches the glue's old rule (``rgb.sum(1)``): a red light adding (0.9, 0, 0) has the larger
    channel sum, a green one adding (0, 0.5, 0) the larger luminance (0.36 against 0.19), which is
    how ``first_pass`` ranks lights; the shader must get the green light's direction."""
    mb = _two_balls()
    red = cm.DirectionalLight((1.0, 0.0, 0.0), 1.0, (1.0, 0.0, 0.0))
    green = cm.DirectionalLight((-1.0, 0.0, 0.0), 1.0, (0.0, 1.0, 0.0))
    res = _result([_part(red, [[0.9, 0, 0], [0.9, 0, 0]]),
                   _part(green, [[0, 0.5, 0], [0, 0.1, 0]])], 2)
    pa = cm.point_attributes(res, mb)
    np.testing.assert_array_equal(pa.light_dir[0], [-1.0, 0.0, 0.0])  # green: more luminance
    np.testing.assert_array_equal(pa.light_dir[1], [1.0, 0.0, 0.0])   # red: 0.19 against 0.07
    np.testing.assert_allclose(pa.light, [[0.9, 0.5, 0.0], [0.9, 0.1, 0.0]], rtol=1e-6)


def test_point_light_direction_runs_from_the_light_to_each_metaball():
    """Catches a reversed or unnormalised direction (light toward the eye flips the phase lobe)."""
    mb = _two_balls()
    lamp = cm.PointLight((0.0, 0.0, 5.0), 10.0)
    pa = cm.point_attributes(_result([_part(lamp, np.ones((2, 3)))], 2), mb)
    expect = mb.centers - lamp.position
    expect /= np.linalg.norm(expect, axis=1, keepdims=True)
    np.testing.assert_allclose(pa.light_dir, expect, rtol=1e-6)
    assert pa.light_dir.dtype == np.float32 and pa.light_dir.shape == (2, 3)


def test_optical_depth_radius_and_the_defaults_without_lights():
    """tau is the core's peak optical depth of each metaball (catches a sigma = radius slip);
    without lights the direction is straight down and light, direct and ambient are zero."""
    mb = _two_balls()
    pa = cm.point_attributes(_result([], 2), mb)
    np.testing.assert_array_equal(pa.tau, optics.peak_optical_depth(mb.density, mb.radii))
    np.testing.assert_allclose(pa.tau, mb.density * 0.5 * mb.radii * np.sqrt(2 * np.pi))
    np.testing.assert_array_equal(pa.radius, mb.radii)
    np.testing.assert_array_equal(pa.light_dir, [[0, 0, -1], [0, 0, -1]])
    for a in (pa.light, pa.direct, pa.ambient):
        assert a.shape == (2, 3) and not a.any()


def test_a_real_first_pass_sums_its_parts_and_keeps_direct_and_ambient():
    """On a real first pass with two suns, direct=True and a sky: light and direct are the sums
    over the parts, ambient the result's own (catches a part or the sky dropped)."""
    mb = cm.shapes.box(300, (3.0, 3.0, 3.0), seed=4)
    suns = [cm.DirectionalLight((0.3, 0.2, -1.0), 2.0), cm.DirectionalLight((-1.0, 0.1, -0.2), 0.8)]
    res = cm.first_pass(mb, suns, ambient=cm.Ambient(0.4), direct=True)
    pa = cm.point_attributes(res, mb)
    np.testing.assert_allclose(pa.light, res.parts[0].rgb + res.parts[1].rgb, rtol=1e-6)
    np.testing.assert_allclose(pa.direct, res.parts[0].direct + res.parts[1].direct, rtol=1e-6)
    np.testing.assert_array_equal(pa.ambient, res.ambient)
    assert pa.direct.any() and (pa.direct <= pa.light + 1e-6).all()
