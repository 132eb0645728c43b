"""The transmitted sky against a brute-force average of transmittance over the whole sphere.

Bug caught (issue 13, the demo's dark notch at a low sun): the sky was estimated along the sun's
axis only, both ways, so a point deep along a low sun's axis got almost no sky even just under
the cloud's top, which the sky reaches from above. On a wide flat slab under a sun 10 degrees up
the top layer and the one under it got 0.48 and 0.64 of the brute-force sky with that rule (the
fixed axes: 0.90 and 1.19; deeper down both exceed it, 1.09 and 1.97 in the middle: the sweep's
own transmittance, not the directions).
"""

import math

import numpy as np
import pytest

import cloudmatrix as cm
from benchmarks.brute_force import optical_depth
from cloudmatrix.optics import hg_forward_fraction
from cloudmatrix.volume_optics import block_peak_density


def _sphere(k):
    i = np.arange(k) + 0.5
    z = 1.0 - 2.0 * i / k
    phi = i * np.pi * (3.0 - np.sqrt(5.0))
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _brute_force_sky(mb, points, k=64):
    """Mean over k directions of the whole sphere of exp(-optical depth) to infinity, with the
    density the sweep's beam sees (Eq. 3 keeps albedo x r of the extinguished light forward)."""
    kept = cm.Metaballs(mb.centers, mb.radii, albedo=mb.albedo,
                        density=mb.density * (1 - mb.albedo * hg_forward_fraction(0.85, 15.0)))
    dirs = _sphere(k)
    origins = np.repeat(points, k, axis=0)
    tau = optical_depth(kept, origins, np.tile(dirs, (len(points), 1))).reshape(len(points), k)
    return np.exp(-tau).mean(axis=1)


@pytest.fixture(scope="module")
def wide_slab():
    ax = np.arange(-4.0, 4.0 + 1e-9, 0.25)
    z = np.arange(0.0, 2.0 + 1e-9, 0.25)
    pts = np.stack(np.meshgrid(ax, ax, z, indexing="ij"), -1).reshape(-1, 3)
    r = np.full(len(pts), 0.5)
    return cm.Metaballs(pts, r, density=block_peak_density(2.0, 0.25, r), albedo=0.99)


def _low_sun(elevation_deg=10.0):
    el = math.radians(elevation_deg)
    return cm.DirectionalLight((-math.cos(el), -0.3 * math.cos(el), -math.sin(el)), 2.0)


def _sky(mb, sun, **kw):
    res = cm.first_pass(mb, [sun], ambient=cm.Ambient(1.0), scale=0.5,
                        **{**cm.presets.PHYSICAL_FIRST_PASS, **kw})
    return res.ambient[:, 0].astype(float)


def test_just_under_the_top_of_a_wide_cloud_sees_the_sky(wide_slab):
    mb, sun = wide_slab, _low_sun()
    c = mb.centers
    middle = (np.abs(c[:, 0]) < 0.6) & (np.abs(c[:, 1]) < 0.6)
    sky = _sky(mb, sun)
    for level in (2.0, 1.75):  # the top layer and the one under it
        at = np.flatnonzero(middle & (c[:, 2] == level))
        truth = _brute_force_sky(mb, c[at])
        ratio = sky[at].mean() / truth.mean()
        assert 0.8 < ratio < 1.5, f"layer z = {level}: sky / brute force = {ratio:.2f}"


def test_the_sky_does_not_follow_the_sun(wide_slab):
    """The fixed directions: the same sky under a low and a high sun (catches a sky that moves
    with the sun, as the sun's axis did)."""
    low, high = _sky(wide_slab, _low_sun(10.0)), _sky(wide_slab, _low_sun(70.0))
    np.testing.assert_array_equal(low, high)


def test_the_sun_axis_rule_stays_available(wide_slab):
    """sky_axes="sun" is the old rule (one reverse sweep): deep along a low sun it is darker."""
    sun = _low_sun()
    assert _sky(wide_slab, sun, sky_axes="sun").mean() < 0.8 * _sky(wide_slab, sun).mean()


def test_unknown_sky_axes_are_refused(wide_slab):
    with pytest.raises(ValueError, match="sky_axes = 'up'"):
        cm.first_pass(wide_slab, [_low_sun()], ambient=cm.Ambient(1.0), sky_axes="up")


def test_the_shipped_suns_sweep_the_beam_alone_and_the_sky_keeps_its_share(wide_slab):
    """The preset's suns sweep Eq. 3 without its scattered term (the solve replaces it in pass
    two), while the sky keeps the split model's forward share: its sky is the split first pass's
    to rounding (catches the sky following the suns' fraction: inside the slab it then falls
    to about half)."""
    sun = _low_sun()
    preset = cm.presets.PHYSICAL_FIRST_PASS
    assert preset["forward_fraction"] == 0.0
    res = cm.first_pass(wide_slab, [sun], ambient=cm.Ambient(1.0), scale=0.5, **preset)
    split = cm.first_pass(wide_slab, [sun], ambient=cm.Ambient(1.0), scale=0.5,
                          **cm.presets.SPLIT_FIRST_PASS)
    np.testing.assert_allclose(res.ambient, split.ambient, rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(res.parts[0].rgb, res.parts[0].direct)  # the light: the beam
    # the beam the sweep gives is the split pass's; the shipped model takes it from the sun's
    # depth and leaves the sweep out (docs/evaluation.md item 17)
    before = cm.first_pass(wide_slab, [sun], ambient=cm.Ambient(1.0), scale=0.5, **{
        **preset, "multiple_scattering": cm.multiple_scattering.MultipleScattering(
            sun_depth=False)})
    np.testing.assert_allclose(before.parts[0].direct, split.parts[0].direct, rtol=1e-6,
                               atol=1e-9)
    assert res.parts[0].matrix is None and res.parts[0].sun_depth is not None
    c = wide_slab.centers
    inside = (np.abs(c[:, 0]) < 2) & (np.abs(c[:, 1]) < 2) & (c[:, 2] == 1.0)
    beam_sky = _sky(wide_slab, sun, sky_forward_fraction=0.0)
    assert beam_sky[inside].mean() < 0.8 * res.ambient[inside, 0].mean()
