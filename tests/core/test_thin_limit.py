"""The shipped model in the optically thin limit, where single scattering is analytic.

A medium of optical depth tau << 1 along a view ray, albedo a, lit by a sun of irradiance E (the
core takes E / 4 pi, blender/lighting.PHASE_SPHERE) and a uniform sky of radiance L, sends toward
the eye a * tau * (E / 4 pi * HG(g, cos) + L): every point sees the whole sun and the whole sky.
Summed over the image (premultiplied, alpha ~ tau): sum(rgb) = a * sum(alpha) * (...).
"""

import numpy as np
import pytest

import cloudmatrix as cm
from cloudmatrix.optics import henyey_greenstein, luminance
from cloudmatrix.volume_optics import block_peak_density, split_lobes

SUN_E = 3.0 / (4.0 * np.pi)  # a Blender sun of strength 3, as the add-on hands it to the core
SKY = (0.16, 0.2, 0.28)      # benchmarks/source_vs_cycles.py's uniform world
SUN_TRAVEL = np.array([-0.627, 0.526, -0.574])  # azimuth 50, elevation 35 (roughly)


def _thin_ball(extinction, albedo=0.5, radius=2.0, spacing=0.25):
    """A ball of uniform extinction per unit, filled as the volume fill does: one Gaussian per
    lattice block (sigma = the spacing) carrying its block's optical mass."""
    ax = np.arange(-radius, radius + 1e-9, spacing)
    pts = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
    pts = pts[np.linalg.norm(pts, axis=1) <= radius]
    r = np.full(len(pts), 2.0 * spacing)
    return cm.Metaballs(pts, r, density=block_peak_density(extinction, spacing, r), albedo=albedo)


def _image_ratio(g, sky, model="shipped"):
    """sum(luminance) / (a sum(alpha) (E/4pi HG + L)) on a thin ball: the shipped model (the
    multiple-scattering one, its medium's g) or the split model (presets.SPLIT_*, its lobes
    moved to g as the add-on's volume optics does)."""
    mb = _thin_ball(0.01)
    cam = cm.Camera((0, -20, 3), (0, 0, 0), fov_deg=30, width=96, height=72)
    sun = cm.DirectionalLight(SUN_TRAVEL, SUN_E)
    ambient = cm.Ambient(1.0, SKY) if sky else None
    if model == "split":
        res = cm.first_pass(mb, [sun], ambient=ambient, **cm.presets.SPLIT_FIRST_PASS)
        fit = cm.presets.SPLIT_PHASE
        phase = cm.SplitPhase(*split_lobes(g, fit.direct_g, fit.diffuse_g), fit.diffuse_gain)
    else:
        res = cm.first_pass(mb, [sun], ambient=ambient, **cm.presets.PHYSICAL_FIRST_PASS)
        phase = cm.MultipleScatteringPhase(g=g, peak_g=cm.presets.PHYSICAL_PHASE.peak_g)
    img = cm.composite(mb, res, cam, phase=phase).astype(np.float64)
    to_eye = cam.position / np.linalg.norm(cam.position)
    cos = float(SUN_TRAVEL @ to_eye / np.linalg.norm(SUN_TRAVEL))
    per_alpha = SUN_E * henyey_greenstein(cos, g) + (luminance(np.array(SKY)) if sky else 0.0)
    return luminance(img[..., :3]).sum() / (0.5 * img[..., 3].sum() * per_alpha)


@pytest.mark.parametrize("model", ["shipped", "split"])
@pytest.mark.parametrize("g", [0.0, 0.3])
def test_thin_medium_under_the_sun_is_single_scattering(g, model):
    """The sun's share alone: the direct beam with the medium's lobe (the split model's diffuse
    share and gain, the solve's scattered light and forward peak vanish as tau -> 0)."""
    assert _image_ratio(g, sky=False, model=model) == pytest.approx(1.0, abs=0.05)


@pytest.mark.parametrize("model", ["shipped", "split"])
@pytest.mark.parametrize("g", [0.0, 0.3])
def test_thin_medium_sees_the_whole_sky(g, model):
    """Bug caught: the paper's capped supplementary sky (first_pass sky="supplement") adds
    nothing where the sun already gives more than the sky, so a thin medium under a sun and a
    sky of similar strength (Blender's sun 3 and a grey-blue world) got only the sun's share:
    0.55 of the analytic value at g = 0 (Quick Smoke at density 1: -31 % against Cycles)."""
    assert _image_ratio(g, sky=True, model=model) == pytest.approx(1.0, abs=0.05)


def test_transmitted_sky_in_a_dense_slab():
    """A dense slab: the sky reaches its sunlit face from one half of the directions, the face
    away from the sun from the other half (the same light, whichever side the sun is on), the
    inside hardly at all. The outer layer's centres lie inside the medium (their Gaussians
    reach above them), so they get less than half: the brute-force average over 128 directions
    (benchmarks/sky_directions.py, the sweep's kept density) is 0.023 there; the sun's axis
    alone gave 0.125, the fixed axes 0.045 (before the own layer: light taken at the end of
    each metaball's write)."""
    ax = np.arange(-3.0, 3.0 + 1e-9, 0.25)
    z = np.arange(-2.0, 0.0 + 1e-9, 0.25)
    pts = np.stack(np.meshgrid(ax, ax, z, indexing="ij"), -1).reshape(-1, 3)
    r = np.full(len(pts), 0.5)
    mb = cm.Metaballs(pts, r, density=block_peak_density(20.0, 0.25, r), albedo=0.9)
    sun = cm.DirectionalLight((0.3, 0.2, -1.0), 1.0)
    res = cm.first_pass(mb, [sun], ambient=cm.Ambient(1.0), **cm.presets.PHYSICAL_FIRST_PASS)
    inner = (np.abs(pts[:, 0]) < 1) & (np.abs(pts[:, 1]) < 1)
    sky = res.ambient[:, 0]
    top, bottom = inner & (pts[:, 2] == 0.0), inner & (pts[:, 2] == -2.0)
    middle = inner & (pts[:, 2] == -1.0)
    assert sky[top].mean() == pytest.approx(sky[bottom].mean(), rel=0.1)
    assert 0.01 < sky[top].mean() <= 0.5
    assert sky[middle].mean() < sky[top].mean() / 5


def test_sky_rule_leaves_a_cloud_without_sky_unchanged():
    """The dense-cloud evaluation (docs/evaluation.md) lights without a sky: the rule must not
    change a single value there."""
    mb = cm.shapes.box(600, seed=3, extinction=0.5)
    sun = cm.DirectionalLight((0.2, 0.1, -1.0))
    kw = {k: v for k, v in cm.presets.PHYSICAL_FIRST_PASS.items() if k != "sky"}
    a = cm.first_pass(mb, [sun], sky="supplement", **kw)
    b = cm.first_pass(mb, [sun], sky="transmitted", **kw)
    np.testing.assert_array_equal(a.intensity, b.intensity)
    np.testing.assert_array_equal(a.parts[0].direct, b.parts[0].direct)


def test_unknown_sky_rule_is_refused():
    mb = cm.shapes.box(10, seed=1)
    with pytest.raises(ValueError, match="sky = 'bright'"):
        cm.first_pass(mb, [cm.DirectionalLight()], sky="bright")
