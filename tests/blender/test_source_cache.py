"""A relight where only a light moved reuses the cloud's sampled source (``sources.sample``'s
per-cloud cache) and the core's fixed sky (``first_pass.SKY_CACHE_STATS``); any change of what
the fill depends on reads the source again."""

from __future__ import annotations

import importlib

import bl_helpers as h
import bpy
import numpy as np
import pytest


@pytest.fixture
def meta_cloud(ext, fresh_scene):
    """A FILL metaball cloud of a few hundred metaballs, lit by a sun."""
    sun = h.add_sun(rotation=h.sun_from((1, -0.5, 1)))
    h.look_at(fresh_scene.camera)
    src = h.add_metaball()
    assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    cloud = h.cloud_of(src.name)
    assert cloud.cloudmatrix.metaball_mode == "FILL"
    cloud.cloudmatrix.budget_mode = "FIXED"
    cloud.cloudmatrix.budget = 400
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    return cloud, src, sun


def _reads(ext, kind="METABALL") -> int:
    return ext.blender.sources.READS[kind]


def _relight(ext, cloud) -> bool:
    """Relight; whether the source sample was reused."""
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    return ext.blender.lighting.STATS[cloud.name]["source_cached"]


def _turn_sun(sun, direction):
    sun.rotation_euler = h.sun_from(direction)
    bpy.context.view_layer.update()


def test_sun_only_relight_does_not_read_the_source(ext, meta_cloud):
    """The bug: a metaball FILL cloud re-sampled its field on every relight (75 % of a 24k
    relight) though only the sun moved. The light still changes."""
    cloud, _src, sun = meta_cloud
    pts, light = h.positions(cloud).copy(), h.attr(cloud, "cm_light", 3).copy()
    reads = _reads(ext)
    _turn_sun(sun, (-1, 0.5, 1))
    assert _relight(ext, cloud)
    assert _reads(ext) == reads
    np.testing.assert_array_equal(h.positions(cloud), pts)
    turned = h.attr(cloud, "cm_light", 3)
    # by a tenth of the brightest light at least (measured 0.86 of it with the sun's depth:
    # 0.0079 of 0.0092; an absolute 1e-2 held only for the brighter beam before it)
    assert np.abs(turned - light).max() > 0.1 * max(light.max(), turned.max())
    cloud.cloudmatrix.albedo = 0.5  # a lighting setting: relit, not read
    assert _relight(ext, cloud)
    assert _reads(ext) == reads


def test_element_edit_move_and_setting_read_the_source_again(ext, meta_cloud):
    """Each input of the fill re-samples: an element's radius, another element type, the
    object's transform, the threshold, a cloud setting (budget); the result follows it."""
    cloud, src, _sun = meta_cloud
    pts = h.positions(cloud).copy()

    def changed(edit) -> np.ndarray:
        nonlocal pts
        reads = _reads(ext)
        edit()
        bpy.context.view_layer.update()
        assert not _relight(ext, cloud)
        assert _reads(ext) == reads + 1
        new = h.positions(cloud).copy()
        assert new.shape != pts.shape or np.abs(new - pts).max() > 1e-4
        pts = new
        return new

    changed(lambda: setattr(src.data.elements[2], "radius", 1.5))
    changed(lambda: setattr(src.data.elements[0], "type", "CUBE"))
    before = pts.copy()
    moved = changed(lambda: setattr(src, "location", (0.37, 0.0, 0.0)))
    np.testing.assert_allclose(np.sort(moved[:, 0]) - 0.37, np.sort(before[:, 0]), atol=1e-5)
    changed(lambda: setattr(src.data, "threshold", 0.9))
    changed(lambda: setattr(cloud.cloudmatrix, "budget", 900))


def test_keyed_element_follows_frames_and_returns_to_the_same_cloud(ext, meta_cloud):
    """A keyframed element re-samples on a frame change (the cache must not hold frame 1's
    fill), and going back to frame 1 gives frame 1's cloud again."""
    cloud, src, _sun = meta_cloud
    scene = bpy.context.scene
    el = src.data.elements[2]
    scene.frame_set(1)
    el.radius = 0.6
    el.keyframe_insert("radius", frame=1)
    el.radius = 1.6
    el.keyframe_insert("radius", frame=10)
    scene.frame_set(1)
    first = h.positions(cloud).copy()
    scene.frame_set(10)
    assert not ext.blender.lighting.STATS[cloud.name]["source_cached"]
    assert len(h.positions(cloud)) > len(first)
    scene.frame_set(1)
    np.testing.assert_array_equal(h.positions(cloud), first)


def _sky_cache(ext) -> dict:
    """The core's fixed-sky cache counters, in the installed extension's copy of the core."""
    return importlib.import_module(ext.blender.lighting.cm.__name__ + ".first_pass").SKY_CACHE_STATS


def _forget_skies(ext) -> None:
    """Empty the core's sky cache: an earlier test may have lit the very same cloud (the cache
    keys by value, so that cloud's sky would rightly be a hit)."""
    importlib.import_module(ext.blender.lighting.cm.__name__ + ".first_pass").clear_sky_cache()


def test_turned_sun_reuses_the_sky_and_a_new_frame_does_not(ext, meta_cloud):
    """The fixed sky does not depend on the sun: turning it and relighting (the operator, then
    the live handler) reuses the cached sky; a keyed element's next frame is another cloud and
    computes it again (catches a cache keyed so that a drag always misses, or that keeps frame
    1's sky for frame 2)."""
    cloud, src, sun = meta_cloud
    scene = bpy.context.scene
    scene.world.node_tree.nodes["Background"].inputs["Strength"].default_value = 1.0
    el = src.data.elements[2]
    el.radius = 0.6
    el.keyframe_insert("radius", frame=1)
    el.radius = 1.6
    el.keyframe_insert("radius", frame=10)
    scene.frame_set(1)
    _forget_skies(ext)
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    sky = _sky_cache(ext)
    hits, misses = sky["hits"], sky["misses"]
    assert h.attr(cloud, "cm_ambient", 3).max() > 0
    _turn_sun(sun, (-1, 0.5, 1))
    assert _relight(ext, cloud)
    assert (sky["hits"], sky["misses"]) == (hits + 1, misses)
    _turn_sun(sun, (0.2, 1, 1))
    assert ext.blender.handlers.flush_pending() == {cloud.name: "relit"}
    assert (sky["hits"], sky["misses"]) == (hits + 2, misses)
    scene.frame_set(10)
    assert not ext.blender.lighting.STATS[cloud.name]["source_cached"]
    assert (sky["hits"], sky["misses"]) == (hits + 2, misses + 1)


def test_undo_of_an_element_edit_gives_the_cloud_back(ext, meta_cloud):
    """Undo swaps the metaball data back under the cache: the next relight matches the cloud
    before the edit, not the cached edited one."""
    cloud, src, _sun = meta_cloud
    name, src_name = cloud.name, src.name
    bpy.ops.ed.undo_push(message="before")
    first = h.positions(cloud).copy()
    src.data.elements[2].radius = 1.5
    bpy.ops.ed.undo_push(message="edit")
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    assert len(h.positions(bpy.data.objects[name])) != len(first)
    bpy.ops.ed.undo()
    assert bpy.data.objects[src_name].data.elements[2].radius != 1.5
    cloud = bpy.data.objects[name]
    for ob in bpy.context.view_layer.objects:
        ob.select_set(ob == cloud)
    bpy.context.view_layer.objects.active = cloud
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    np.testing.assert_array_equal(h.positions(cloud), first)


def test_volume_reads_again_only_on_a_new_frame_file(ext, fresh_scene, tmp_path):
    """A VDB sequence cloud: turning the sun reuses the sample; the next frame's file reads."""
    sun = h.add_sun(rotation=h.sun_from((1, -0.5, 1)))
    h.look_at(fresh_scene.camera)
    for f, dx in ((1, -4), (2, 4)):
        h.write_vdb(tmp_path / f"smoke_{f:04d}.vdb", offset=(dx, 0, 0), radius_vox=8)
    src = h.add_volume("SmokeSeq", tmp_path / "smoke_0001.vdb", sequence=True, frames=2)
    fresh_scene.frame_set(1)
    assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    cloud = h.cloud_of(src.name)
    reads = _reads(ext, "VOLUME")
    _turn_sun(sun, (-1, 0.5, 1))
    assert _relight(ext, cloud)
    assert _reads(ext, "VOLUME") == reads
    x1 = h.positions(cloud)[:, 0].mean()
    fresh_scene.frame_set(2)
    assert _reads(ext, "VOLUME") == reads + 1
    assert h.positions(cloud)[:, 0].mean() > x1 + 1.0


def test_forget_drops_the_cached_samples(ext, meta_cloud):
    cloud, _src, _sun = meta_cloud
    sources = ext.blender.sources
    assert cloud.session_uid in sources._SAMPLES
    ext.blender.lighting.forget(cloud)
    assert cloud.session_uid not in sources._SAMPLES
    assert not _relight(ext, cloud)
    assert len(sources._SAMPLES) == 1  # one entry per cloud
