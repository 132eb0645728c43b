"""The look-dev's fragment and silhouette measures (tools/lookdev_overdraw.py, lookdev.edge_width,
the medium's splat cutoff) on hand-made inputs: no render."""

from __future__ import annotations

import numpy as np

from cloudmatrix import Camera, Metaballs, shapes
from tools import lookdev, lookdev_overdraw


def _row(depths, tau, radius=1.0):
    """Metaballs on the camera's axis at these distances, each of peak optical depth ``tau``
    and of ``radius`` (one, or one each)."""
    centers = np.array([[0.0, d, 0.0] for d in depths])
    radii = np.broadcast_to(np.asarray(radius, float), (len(depths),)).copy()
    sigma = 0.5 * radii
    return Metaballs(centers, radii, density=np.full(len(depths), tau) / (sigma * np.sqrt(2 * np.pi)))


def test_a_billboard_behind_opaque_ones_is_hidden_and_one_in_front_is_not():
    """Three dense billboards one behind the other (peak optical depth 40 each), the back one
    half the others' size: the front one shows everywhere, the back one lies behind a
    transmittance under 1/255 at its every fragment (at its rim the two in front hold 2 x 40
    e^-2); a faint one (tau 0.01) in front of them all is not hidden, and reaches less far.
    Billboards of the same size never hide each other's rims (there the front's depth is
    tau e^-8), so the back one is smaller."""
    cam = Camera((0.0, -20.0, 0.0), (0.0, 0.0, 0.0), fov_deg=20.0, width=64, height=64)
    mb = _row([0.0, 0.5, 1.0], 40.0, radius=[2.0, 2.0, 1.0])
    frags, hidden, covered = lookdev_overdraw.hidden_billboards(mb, cam)
    front, back = 0, 2  # the row's metaballs are at y = 0, 0.5, 1 from a camera at y = -20
    assert frags.min() > 50 and covered > 0.0
    assert hidden[front] == 0
    assert hidden[back] == frags[back], (hidden, frags)
    faint = _row([-1.0], 0.01)
    both = Metaballs(np.concatenate([mb.centers, faint.centers]),
                     np.concatenate([mb.radii, faint.radii]),
                     density=np.concatenate([mb.density, faint.density]))
    frags2, hidden2, _ = lookdev_overdraw.hidden_billboards(both, cam)
    assert hidden2[3] == 0 and frags2[3] > 0
    # the faint one's fragments reach only where its own depth is above the cutoff: fewer
    assert frags2[3] < frags2[front]


def test_fragments_shrink_with_the_cutoff():
    """The disc area at cutoffs 1e-3 / 1e-2 / 1e-1 of a billboard of peak depth 1: reach
    sigma sqrt(2 ln(1 / c)), areas in the ratio ln(1000) : ln(100) : ln(10)."""
    cam = Camera((0.0, -20.0, 0.0), (0.0, 0.0, 0.0), fov_deg=20.0, width=64, height=64)
    out = lookdev_overdraw.cutoff_fragments(_row([0.0], 1.0), cam, [1e-3, 1e-2, 1e-1])
    a = np.array([out["0.001"], out["0.01"], out["0.1"]])
    assert np.allclose(a / a[0], [1.0, 2.0 / 3.0, 1.0 / 3.0], rtol=1e-6), a


def test_edge_width_grows_with_a_softer_silhouette():
    """A disc of alpha with a ramp 2 pixels wide against one 8 pixels wide: the measure follows
    the ramp's width in pixels (1.9 and 7.1 here: 0.8 of it from alpha 0.1 to 0.9, over an
    outline of pixels a little longer than the circle) and is 0 without an outline."""
    y, x = np.mgrid[0:96, 0:96] + 0.5
    r = np.hypot(x - 48, y - 48)
    widths = []
    for ramp in (2.0, 8.0):
        rgba = np.zeros((96, 96, 4), np.float32)
        rgba[..., 3] = np.clip((30.0 - r) / ramp + 0.5, 0.0, 1.0)
        widths.append(lookdev.edge_width(rgba))
    assert 1.5 < widths[0] < 2.3 and 6.0 < widths[1] < 8.0, widths
    assert lookdev.edge_width(np.zeros((8, 8, 4), np.float32)) == 0.0


def test_splat_cutoff_keeps_the_tail():
    """shapes.splat at 4.5 sigma keeps the metaball's mass beyond 3 sigma (0.8 % of a Gaussian's
    outside the 3-sigma cube) and the same field inside it."""
    mb = _row([0.0], 1.0, radius=2.0)
    a, oa = shapes.splat(mb, 0.1)
    b, ob = shapes.splat(mb, 0.1, pad_sigmas=4.5, cutoff=4.5)
    assert b.sum() > a.sum() * 1.005
    assert np.isclose(b.sum() * 0.1**3, mb.density[0] * (2 * np.pi) ** 1.5 * 1.0**3, rtol=2e-3)
    off = np.round((oa - ob) / 0.1).astype(int)
    inner = b[off[0]:off[0] + a.shape[0], off[1]:off[1] + a.shape[1], off[2]:off[2] + a.shape[2]]
    assert np.allclose(inner[a > 0], a[a > 0], rtol=1e-5)
