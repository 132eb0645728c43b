"""Renders draw the billboards realized into one mesh, sorted far to near (nodes 19): EEVEE
draws a realized mesh in index order, so the order must be the group's; the image must be the
instanced one's (the viewport's, and a render with Instanced in Renders on)."""

from __future__ import annotations

import math

import bl_helpers as h
import bpy
import numpy as np
import pytest
from test_render import _grid_arrays


def _set_instanced(ext, cloud, value: bool) -> None:
    nodes = ext.blender.nodes
    mod = cloud.modifiers[nodes.MODIFIER_NAME]
    mod[mod.node_group.interface.items_tree[nodes.INSTANCED_INPUT].identifier] = value
    cloud.update_tag()
    bpy.context.view_layer.update()


@pytest.fixture
def pair(ext, fresh_scene):
    """Two opaque billboards on the y axis, index 0 at y = -1 (bright), index 1 at y = +1
    (dark), written directly (not lit live), the camera on -y looking at them."""
    scene = fresh_scene
    cloud = h.written_cloud(scene, (32, 24))  # (its resolution first: test_point_count_render)
    arrays = _grid_arrays([0.0], [-1.0, 1.0], [0.0], 0.5, 50.0, 1.0)
    arrays["cm_light"][1] = arrays["cm_direct"][1] = arrays["cm_ambient"][1] = 0.02
    return scene, cloud, arrays


def _render_alone(ext, scene, cloud, arrays, keep, path):
    one = {k: v.copy() for k, v in arrays.items()}
    one["cm_tau"][1 - keep] = 0.0  # below TAU_CUTOFF: drawn nowhere
    ext.blender.lighting.write_cloud(cloud, one)
    bpy.context.view_layer.update()
    return h.render_still(scene, path)


@pytest.mark.parametrize("side", [-1.0, 1.0])
def test_near_billboard_is_drawn_over_the_far_one(ext, pair, tmp_path, side):
    """From either side of the pair the near billboard covers the far one where it is opaque:
    the pair's image there is the near one's alone, not the far one's. From -y the near one is
    index 0, so a realized mesh drawn in index order (unsorted: checked, it fails) shows the
    far, dark one there; an order reversed would fail from +y."""
    scene, cloud, arrays = pair
    h.look_at(scene.camera, location=(0.0, 9.0 * side, 0.0))
    near = 0 if side < 0 else 1
    alone = [_render_alone(ext, scene, cloud, arrays, k, tmp_path / f"alone{k}.exr")
             for k in (0, 1)]
    ext.blender.lighting.write_cloud(cloud, arrays)
    bpy.context.view_layer.update()
    both = h.render_still(scene, tmp_path / "both.exr")
    core = alone[near][..., 3] > 0.999  # where the near billboard is opaque
    assert core.sum() >= 8, core.sum()
    bright, dark = (alone[k][core, :3].mean() for k in (0, 1))
    assert bright > 5.0 * dark  # (the two are told apart)
    np.testing.assert_allclose(both[core], alone[near][core], atol=2e-3)


def test_renders_draw_the_realized_mesh(ext, pair, tmp_path):
    """A render draws the realized billboards with their own material (its emission off, the
    picture's colour goes, its opacity stays), unless Instanced in Renders is on; the viewport's
    evaluation (what the bake and the tests read) keeps the instances, one a point."""
    scene, cloud, arrays = pair
    h.look_at(scene.camera, location=(0.0, -9.0, 0.0))
    ext.blender.lighting.write_cloud(cloud, arrays)
    bpy.context.view_layer.update()
    geometry = cloud.evaluated_get(bpy.context.evaluated_depsgraph_get()).evaluated_geometry()
    assert len(geometry.instances_pointcloud().points) == 2
    lit = h.render_still(scene, tmp_path / "lit.exr")
    emit = next(nd for nd in ext.blender.nodes.ensure_material(realized=True).node_tree.nodes
                if nd.type == "EMISSION")
    emit.inputs["Strength"].default_value = 0.0
    try:
        dark = h.render_still(scene, tmp_path / "dark.exr")
        _set_instanced(ext, cloud, True)
        instanced = h.render_still(scene, tmp_path / "instanced.exr")
    finally:
        emit.inputs["Strength"].default_value = 1.0
        _set_instanced(ext, cloud, False)
    assert lit[..., 3].sum() > 10.0 and lit[..., :3].sum() > 1.0
    np.testing.assert_allclose(dark[..., 3], lit[..., 3], atol=1e-3)
    assert dark[..., :3].sum() < 1e-3 * lit[..., :3].sum()
    np.testing.assert_allclose(instanced, lit, atol=2e-3)


def test_realized_render_is_the_instanced_one(ext, fresh_scene, tmp_path):
    """A lit cloud (the shipped model: light ramps across billboards, near fade off, shapes of
    every size), turned, moved and scaled: the realized render equals the instanced one to a
    half-float step. Catches a realized material reading the cloud's origin for the
    billboards' centre (the ramps), its scale for the quad's side or the shape's size (the
    Gaussian), and a depth order unlike EEVEE's sort of the instances."""
    scene = fresh_scene
    h.add_sun(rotation=h.sun_from((1, -1, 1)))
    h.look_at(scene.camera, target=(1.0, 0.5, 0.3), location=(4.0, -10.0, 2.0))
    src = h.add_metaball()
    src.hide_render = True
    assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    cloud = h.cloud_of(src.name)
    cloud.cloudmatrix.budget_mode = "FIXED"
    cloud.cloudmatrix.budget = 400
    cloud.rotation_euler = (0.3, -0.2, math.radians(35.0))
    cloud.location = (1.0, 0.5, 0.3)
    cloud.scale = (1.3, 1.3, 1.3)
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    grad = h.attr(cloud, "cm_light_grad", 3)
    assert np.abs(grad).max() > 0.05  # (the light ramps across billboards)
    h.setup_render(scene, "BLENDER_EEVEE", samples=1, res=(80, 60))
    realized = h.render_still(scene, tmp_path / "realized.exr")
    _set_instanced(ext, cloud, True)
    try:
        instanced = h.render_still(scene, tmp_path / "instanced.exr")
    finally:
        _set_instanced(ext, cloud, False)
    assert instanced[..., 3].sum() > 200.0  # the cloud fills part of the picture
    diff = np.abs(realized - instanced)
    # measured 1.7e-10 / 9.5e-7; the billboards' centre read as the cloud's origin: 2.2e-3 / 0.057
    assert diff.mean() < 1e-5, diff.mean()
    assert diff.max() < 2e-3, diff.max()
