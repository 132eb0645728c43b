"""Renders leave out the billboards hidden whole behind the cloud (nodes 22, ``culling``): the
image stays within an 8-bit step, and a view other than the one they were found for culls
nothing."""

from __future__ import annotations

import bl_helpers as h
import bpy
import numpy as np
import pytest
from test_render import _grid_arrays


@pytest.fixture
def block(ext, fresh_scene):
    """A dense block of 125 billboards (peak optical depth 30), each its own colour, written
    directly (not lit live); EEVEE, 1 sample, 64 x 48; the camera on -y."""
    scene = fresh_scene
    cloud = h.written_cloud(scene, (64, 48))
    side = np.linspace(-1.0, 1.0, 5)
    arrays = _grid_arrays(side, side, side, 0.5, 30.0, 0.5)
    rgb = np.random.default_rng(0).uniform(0.05, 0.9, (len(arrays["P"]), 3))
    arrays["cm_light"], arrays["cm_direct"], arrays["cm_ambient"] = rgb, 0.5 * rgb, 0.1 * rgb
    ext.blender.lighting.write_cloud(cloud, arrays)
    h.look_at(scene.camera, location=(0.5, -9.0, 0.8))
    return scene, cloud


def _render(scene, path, cull=True):
    scene.cloudmatrix.cull_hidden = cull
    return h.render_still(scene, path)


def test_render_culls_hidden_billboards_within_an_8_bit_step(ext, block, tmp_path):
    """With Cull Hidden Billboards on (the default) a render culls the block's far billboards
    and its image is the one with it off to under 1/255 (linear; the brightest billboard's
    colour is under 1). Catches a pass or a group that culls a billboard that shows."""
    scene, cloud = block
    assert scene.cloudmatrix.cull_hidden
    on = _render(scene, tmp_path / "on.exr")
    culled = ext.blender.lighting.STATS[cloud.name]["culled"]
    off = _render(scene, tmp_path / "off.exr", cull=False)
    assert ext.blender.lighting.STATS[cloud.name]["culled"] is None
    assert 20 <= culled < 125, culled
    assert off[..., 3].sum() > 300.0
    assert np.abs(on - off).max() < 1.0 / 255.0


def test_a_view_other_than_the_culls_draws_every_billboard(ext, block, tmp_path):
    """The group leaves out the marked billboards only for the view they were found for: every
    point marked (the frame handler held off, as after a camera move without a frame change)
    empties the image from that view, and draws them all from a moved camera or at another
    aspect; the block's own marks from -y, stale from +y, draw the +y image as it is without
    culling. Catches a group that drops marked points from any view (a stale, wrong image), or
    none (nothing culled)."""
    scene, cloud = block
    culling, handlers = ext.blender.culling, ext.blender.handlers
    _render(scene, tmp_path / "a.exr")  # marks the block's hidden billboards, the view from -y
    marks = h.attr(cloud, ext.blender.nodes.HIDDEN).astype(bool)
    assert marks.sum() >= 20
    h.look_at(scene.camera, location=(-0.4, 9.0, 0.6))
    behind = _render(scene, tmp_path / "behind_off.exr", cull=False)
    h.look_at(scene.camera, location=(0.5, -9.0, 0.8))
    _render(scene, tmp_path / "a_again.exr")
    with handlers.suspended():
        culling._write_hidden(cloud, np.ones(len(marks), bool))
        bpy.context.view_layer.update()
        assert h.render_still(scene, tmp_path / "all.exr")[..., 3].max() < 1e-3
        scene.render.resolution_y = 40
        assert h.render_still(scene, tmp_path / "aspect.exr")[..., 3].sum() > 250.0
        scene.render.resolution_y = 48
        h.look_at(scene.camera, location=(0.5, -9.0, 1.3))
        assert h.render_still(scene, tmp_path / "moved.exr")[..., 3].sum() > 300.0
        culling._write_hidden(cloud, marks)
        h.look_at(scene.camera, location=(-0.4, 9.0, 0.6))
        stale = h.render_still(scene, tmp_path / "stale.exr")
    np.testing.assert_array_equal(stale, behind)


def test_a_saved_file_reopens_and_renders_the_same(ext, block, tmp_path):
    """The file saved after a culled render keeps the mark and its view; reopened (every cached
    state forgotten), its render culls the same billboards and gives the same image, and the
    scene's setting comes back as saved. Catches a mark or a view input that is not saved, or a
    load that leaves a stale one for the next render."""
    scene, cloud = block
    cloud.cloudmatrix.source = None  # the reopened file's render must not relight the block
    first = _render(scene, tmp_path / "first.exr")
    marks = h.attr(cloud, ext.blender.nodes.HIDDEN).astype(bool)
    assert marks.sum() >= 20
    path, name = tmp_path / "culled.blend", cloud.name
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.open_mainfile(filepath=str(path))
    scene, cloud = bpy.context.scene, bpy.data.objects[name]
    np.testing.assert_array_equal(h.attr(cloud, ext.blender.nodes.HIDDEN).astype(bool), marks)
    assert scene.cloudmatrix.cull_hidden
    again = h.render_still(scene, tmp_path / "again.exr")
    np.testing.assert_array_equal(h.attr(cloud, ext.blender.nodes.HIDDEN).astype(bool), marks)
    np.testing.assert_array_equal(again, first)
