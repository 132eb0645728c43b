"""A render after the point count changed draws the new points, not the mesh as it was before
the change. What looked like a stale render (a test's hand-written points replaced in the render
by the conversion's) was the render relighting the cloud: a render relights every cloud whose
budget inputs changed (here the resolution of an automatic budget), live or not."""

from __future__ import annotations

import bl_helpers as h
import bpy
import numpy as np


def _scene(scene):
    h.add_sun(rotation=h.sun_from((1, -1, 1)))
    h.setup_render(scene, "BLENDER_EEVEE", samples=1, res=(32, 24))
    return scene


def test_render_after_a_relight_at_another_budget_draws_its_points(ext, fresh_scene, tmp_path):
    """Relit at one budget and rendered, the budget changed and relit: the next render is the
    new points' image (the one a render after a second write of them gives), not the old one."""
    scene = _scene(fresh_scene)
    cloud = h.metaball_cloud(budget=300)
    old_count = len(cloud.data.vertices)
    old = h.render_still(scene, tmp_path / "old.exr")
    cloud.cloudmatrix.budget = 12
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    count = len(cloud.data.vertices)
    first = h.render_still(scene, tmp_path / "first.exr")
    assert len(cloud.data.vertices) == count < old_count
    ext.blender.lighting.write_cloud(cloud, ext.blender.lighting.read_cloud(cloud))
    second = h.render_still(scene, tmp_path / "second.exr")
    assert np.abs(first - old).max() > 0.05  # (the two budgets' images are told apart)
    np.testing.assert_allclose(first, second, atol=1e-4)


def test_render_relights_a_cloud_whose_resolution_changed(ext, fresh_scene, tmp_path):
    """An automatic budget converted at 64 x 48, the resolution then set to 32 x 24: F12 relights
    the cloud at the new resolution's budget (live off: a render makes every frame right), and
    its image is the one an explicit relight at that resolution gives."""
    scene = fresh_scene
    h.add_sun(rotation=h.sun_from((1, -1, 1)))
    src = h.add_metaball()
    src.hide_render = True
    assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    cloud = h.cloud_of(src.name)
    cloud.cloudmatrix.live = False
    assert cloud.cloudmatrix.budget_mode == "AUTO"
    converted = len(cloud.data.vertices)
    h.setup_render(scene, "BLENDER_EEVEE", samples=1, res=(32, 24))
    outcomes = []
    ext.blender.handlers.FRAME_LISTENERS.append(
        lambda _scene, updates: outcomes.extend(ext.blender.handlers.outcome(u)
                                                for u in updates.values()))
    try:
        first = h.render_still(scene, tmp_path / "first.exr")
    finally:
        ext.blender.handlers.FRAME_LISTENERS.pop()
    rendered = len(cloud.data.vertices)
    assert outcomes[0] == "relit" and rendered < converted
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    assert len(cloud.data.vertices) == rendered
    second = h.render_still(scene, tmp_path / "second.exr")
    np.testing.assert_allclose(first, second, atol=1e-4)
