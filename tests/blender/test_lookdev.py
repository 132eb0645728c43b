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


def test_lookdev_terms_components_are_four_connected():
    from tools import lookdev_terms

    mask = np.zeros((6, 8), bool)
    mask[1:3, 1:3] = True  # a cloud
    mask[3, 3] = True  # touches it at a corner only: its own part
    mask[1:5, 6] = True  # another cloud
    lab = lookdev_terms.components(mask)
    assert lab.max() == 3
    assert len(np.unique(lab[1:3, 1:3])) == 1 and lab[3, 3] != lab[1, 1]
    assert (lab > 0).sum() == mask.sum()


def test_lookdev_convergence_scores_against_each_half(tmp_path):
    from PIL import Image

    rng = np.random.default_rng(0)
    for name in ("cycles_half_a", "cycles_half_b", "cycles_converged"):
        img = (rng.random((48, 64, 3)) * 255).astype(np.uint8)
        Image.fromarray(img).save(tmp_path / f"{name}.png")
    # CloudMatrix identical to half a, the fast render identical to half b
    Image.open(tmp_path / "cycles_half_a.png").save(tmp_path / "cloudmatrix.png")
    Image.open(tmp_path / "cycles_half_b.png").save(tmp_path / "cycles_4.png")
    (tmp_path / "lookdev.json").write_text(json.dumps({"spp": 8, "fast_spp": 4}))
    rows = {label: (cm, fast) for label, cm, fast in lookdev.convergence(tmp_path)}
    assert list(rows) == ["half a (4 spp)", "half b (4 spp)", "both (8 spp)"]
    assert rows["half a (4 spp)"][0] == 0.0 and rows["half b (4 spp)"][1] == 0.0
    assert rows["half b (4 spp)"][0] > 0.1 and rows["half a (4 spp)"][1] > 0.1


def _saved_variant(blend, path, change):
    """``blend`` opened, changed by ``change(scene)`` and saved as ``path`` (next to its VDBs)."""
    lookdev.bpy.ops.wm.open_mainfile(filepath=str(blend))
    change(lookdev.bpy.context.scene)
    lookdev.bpy.ops.wm.save_as_mainfile(filepath=str(path), copy=True)
    return path


def test_lookdev_reference_from_reuses_only_the_same_medium(ext, tmp_path):
    """``--reference-from``: a run's Cycles renders are reused for the same file (the same
    figures as the run's own), and refused with an error naming what differs for a cloud made
    denser (the medium) or a moved camera, also for a run that recorded no setup (read from its
    scene .blend then)."""
    import shutil

    blend = cumulus.build(tmp_path / "scene", quick=True)
    full = lookdev.lookdev(blend, tmp_path / "full", size=(48, 36), spp=4, fast_spp=2)
    again = lookdev.lookdev(blend, tmp_path / "again", size=(64, 48), spp=64, fast_spp=8,
                            reference_from=tmp_path / "full")
    assert again["size"] == [48, 36] and again["spp"] == 4 and again["fast_spp"] == 2
    assert again["flip_cycles_2"] == full["flip_cycles_2"]
    assert again["flip_halves"] == full["flip_halves"]
    assert again["flip_cloudmatrix"] == pytest.approx(full["flip_cloudmatrix"], abs=0.01)
    assert again["reference_from"] == str((tmp_path / "full").resolve())

    def denser(scene):
        for cloud in lookdev.clouds(scene):
            cloud.cloudmatrix.density *= 1.5

    def camera_moved(scene):
        scene.camera.location.x += 0.5

    dense = _saved_variant(blend, tmp_path / "scene" / "denser.blend", denser)
    with pytest.raises(SystemExit, match=r"the medium differs"):
        lookdev.lookdev(dense, tmp_path / "dense", size=(48, 36), spp=4, fast_spp=2,
                        reference_from=tmp_path / "full")
    # a run from before the setup was recorded: its scene .blend tells the camera
    shutil.copytree(tmp_path / "scene", tmp_path / "full" / "scene",
                    ignore=shutil.ignore_patterns("denser.blend"))
    saved = json.loads((tmp_path / "full" / "lookdev.json").read_text())
    del saved["setup"]
    (tmp_path / "full" / "lookdev.json").write_text(json.dumps(saved))
    moved = _saved_variant(blend, tmp_path / "scene" / "moved.blend", camera_moved)
    with pytest.raises(SystemExit, match=r"(?s)the setup differs.*camera\.matrix"):
        lookdev.lookdev(moved, tmp_path / "moved", size=(48, 36), spp=4, fast_spp=2,
                        reference_from=tmp_path / "full")
    with pytest.raises(SystemExit, match="elsewhere"):
        lookdev.lookdev(blend, tmp_path / "full", size=(48, 36), spp=4, fast_spp=2,
                        reference_from=tmp_path / "full")
