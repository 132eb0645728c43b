"""A turning sun changes the lighting smoothly: half the step, half the change.

Catches the flicker of issue 10 ("Smooth as well as fast"): on a lattice cloud (a fog volume
as the add-on fills it) the lighting moved in jumps against the sun direction. The matrix axes
jumped where two components of the light direction crossed, centres snapped to a quarter of an
element, and neighbours at nearly equal depth shaded each other in full or not at all depending on
which the sort put first; a 0.5-degree step then carried 60-70 % of a 1-degree step's change (99th
percentile) and one half step carried up to 97 % of a whole degree's change.
"""

import numpy as np
import pytest

import cloudmatrix as cm
from benchmarks.stability import fog_ball
from cloudmatrix.layout import light_basis


def sun(azimuth_deg, elevation_deg=40.0):
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    return cm.DirectionalLight(-np.array([np.sin(az) * np.cos(el), -np.cos(az) * np.cos(el),
                                          np.sin(el)]), 1.6)


def sweep(mb, step, degrees, start=-50.0, **kw):
    """Light of every metaball at each frame of a sun turning ``step`` degrees a frame, with the
    artist's defaults (scale 0.5, the footprint ~2 elements in radius, the shipped model)."""
    pix = 2 * float(np.median(mb.radii)) / 9.0
    return np.array([
        cm.first_pass(mb, [sun(start + step * f)], ambient=cm.Ambient(0.3), pixel_size=pix,
                      scale=0.5, **cm.presets.PHYSICAL_FIRST_PASS, **kw).intensity.sum(1)
        for f in range(int(round(degrees / step)) + 1)
    ])


def test_half_a_step_changes_the_light_half_as_much():
    mb = fog_ball()
    # -48 to -42 degrees crosses -45, where the sun is square to the lattice's diagonals: whole
    # rows of neighbours reach equal depth there and trade places in the processing order.
    full, half = sweep(mb, 1.0, 6, start=-48.0), sweep(mb, 0.5, 6, start=-48.0)
    d_full, d_half = np.abs(np.diff(full, axis=0)), np.abs(np.diff(half, axis=0))
    assert 0.4 < d_half.mean() / d_full.mean() < 0.6
    assert 0.4 < np.percentile(d_half, 99) / np.percentile(d_full, 99) < 0.6
    # neither half of a degree carries most of it
    first = np.abs(half[1::2] - half[0:-1:2]).mean(1)
    second = np.abs(half[2::2] - half[1::2]).mean(1)
    whole = np.abs(half[2::2] - half[0:-1:2]).mean(1)
    assert (np.maximum(first, second) / whole).max() < 0.7


def test_the_sky_keeps_the_soft_order():
    """The sky's reverse sweep follows the sun's processing order, so where lattice neighbours
    trade places the sharp order makes the sky's light jump too. Catches a default that sweeps
    the sky sharp (it is 3x cheaper; issue 10): on a denser lattice with a strong sky (a fifth of
    the light) one half step then carried 95 % of a degree's sky change, against under 60 %
    with the soft order."""
    fog = fog_ball()
    mb = cm.Metaballs(fog.centers, fog.radii, extinction=0.6, albedo=0.99)
    pix = 2 * float(np.median(mb.radii)) / 9.0

    def sky(step, **kw):
        return np.array([
            cm.first_pass(mb, [sun(-48.0 + step * f)], ambient=cm.Ambient(0.5), pixel_size=pix,
                          scale=0.5, **{**cm.presets.PHYSICAL_FIRST_PASS, **kw}).ambient.sum(1)
            for f in range(int(round(6 / step)) + 1)])

    def worst_half(half):
        first = np.abs(half[1::2] - half[0:-1:2]).mean(1)
        second = np.abs(half[2::2] - half[1::2]).mean(1)
        return (np.maximum(first, second) / np.abs(half[2::2] - half[0:-1:2]).mean(1)).max()

    assert worst_half(sky(0.5, sky="supplement")) < 0.7
    assert worst_half(sky(0.5, sky="supplement", sky_order_softness=0.0)) > 0.8  # sharp order
    # the "transmitted" sky along the sun's axis adds the sun sweep's own light, which on this
    # dense lattice still steps (0.76 measured; 0.95 with a sharp sky): the soft order must keep
    # it below the sharp one
    one_axis = {"sky_axes": "sun"}
    assert (worst_half(sky(0.5, **one_axis)) < 0.85
            < worst_half(sky(0.5, sky_order_softness=0.0, **one_axis)))
    # the shipped sky's directions are fixed: a turning sun does not move it at all
    fixed = sky(0.5)
    assert np.array_equal(fixed, np.broadcast_to(fixed[0], fixed.shape))


def test_neighbours_at_equal_depth_trade_places_without_a_jump():
    """Two overlapping metaballs side by side under the sun: as the sun turns through the
    direction where they are at equal depth, the sort swaps them; the light of each changes
    continuously (the paper's sharp order jumps by the whole shadow one casts on the other)."""
    mb = cm.Metaballs([[-0.15, 0.0, 0.0], [0.15, 0.0, 0.0]], [0.3, 0.3], extinction=0.6)
    tilts = np.radians(np.linspace(-2.0, 2.0, 21))
    def light(softness):
        return np.array([cm.first_pass(mb, [cm.DirectionalLight((np.sin(t), 0.0, -np.cos(t)))],
                                       pixel_size=0.03, order_softness=softness).intensity[:, 0]
                         for t in tilts])
    soft, sharp = light(0.25), light(0.0)
    jump = np.abs(np.diff(sharp, axis=0)).max()
    assert jump > 0.05  # the sharp order does jump (by the shadow one casts on the other)
    assert np.abs(np.diff(soft, axis=0)).max() < 0.1 * jump
    np.testing.assert_allclose(soft[10], soft[10][::-1], rtol=1e-6)  # equal depth: symmetric


@pytest.mark.parametrize("step", [1e-4, 0.5])
def test_matrix_axes_turn_continuously_with_the_light(step):
    """The in-plane axes move by about the light's own turn, also where two of its components
    cross (|x| = |y| here; the old basis jumped by 45-90 degrees there)."""
    d0 = np.array([-0.5, 0.5, -0.7])
    a = np.radians(step)
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    for d in (d0, rot @ d0, rot.T @ d0):
        u, v = light_basis(d)
        assert abs(u @ d) < 1e-12 and abs(v @ d) < 1e-12 and abs(u @ v) < 1e-12
    u0, _ = light_basis(rot.T @ d0)
    u1, _ = light_basis(rot @ d0)
    assert np.degrees(np.arccos(np.clip(u0 @ u1, -1, 1))) < 3 * 2 * step
