"""tools/lookdev.py end to end on the quick cumulus, tiny and with few samples: CloudMatrix and
Cycles see the same cloud in the same place, and the figures are written."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sample_scenes import cumulus
from tools import lookdev

pytest.importorskip("flip_evaluator")


def test_lookdev_medium_lines_up_with_the_billboards(ext, tmp_path):
    """The Cycles medium (the clouds' splatted metaballs, as a VDB) covers the same pixels as the
    CloudMatrix render: alpha masks agree (IoU > 0.8). Catches the grid handed to OpenVDB in
    [z, y, x] order (as benchmarks.refs' Grid stores it) instead of [x, y, z]: the Cycles cloud
    then stands on its end beside the billboards."""
    blend = cumulus.build(tmp_path / "scene", quick=True)
    res = lookdev.lookdev(blend, tmp_path / "ld", size=(64, 48), spp=4, fast_spp=2)
    assert res["coverage_ref"] > 0.05 and res["coverage_iou"] > 0.8, res
    assert 0.0 < res["flip_cloudmatrix"] < 1.0 and 0.0 < res["flip_cycles_2"] < 1.0
    saved = json.loads((tmp_path / "ld" / "lookdev.json").read_text())
    assert saved["metaballs"] == res["metaballs"] > 50
    assert (tmp_path / "ld" / "side_by_side.png").stat().st_size > 1000


def test_lookdev_cycles_cloud_is_no_brighter_than_a_white_surface(ext, tmp_path):
    """Energy: a cloud of albedo < 1, lit by the sun from the side and above, is on average no
    brighter than a white Lambertian surface facing that sun (E / pi). Catches the samples' lights
    (``use_shadow`` off, for EEVEE) handed to Cycles as they are: a light without shadows is not
    attenuated by the medium, so the whole cloud gets the full sun and renders several times too
    bright (the demo: 2.3x E / pi on average, 16x at its peak)."""
    blend = cumulus.build(tmp_path / "scene", quick=True)
    res = lookdev.lookdev(blend, tmp_path / "ld", size=(48, 36), spp=4, fast_spp=2)
    assert res["white_radiance"] > 0.0 and res["shadowed_lights"]
    assert 0.05 < res["radiance_cycles"] / res["white_radiance"] < 1.0, res


def test_lookdev_cycles_medium_has_the_clouds_albedo(ext, tmp_path):
    """The Cycles medium scatters with the cloud's albedo as its first pass uses it (its Color),
    not the Albedo property a cloud with Color no longer reads. Catches the weak-light sample
    (Color 0.9, Albedo left at 0.99) rendered in Cycles at albedo 0.99: a dense cloud's multiple
    scattering is then several times brighter than the cloud CloudMatrix lights."""
    from sample_scenes import weak_light

    lookdev.bpy.ops.wm.open_mainfile(filepath=str(weak_light.build(tmp_path / "scene", quick=True)))
    cloud = lookdev.clouds(lookdev.bpy.context.scene)[0]
    assert abs(cloud.cloudmatrix.albedo - 0.9) > 0.05  # what the old code handed Cycles
    color, g = lookdev.cycles_optics(cloud)
    np.testing.assert_allclose(color, 0.9, atol=1e-6)
    assert g == pytest.approx(cloud.cloudmatrix.direct_g)
