"""Lighting follows the lights: the lit side faces the sun, live relight, skipping, ambient."""

from __future__ import annotations

import math

import bl_helpers as h
import bpy
import numpy as np
import pytest


def _lum(cloud):
    return h.attr(cloud, "cm_light", 3).mean(1)


@pytest.fixture
def ball(ext, fresh_scene):
    sun = h.add_sun(rotation=h.sun_from((1, 0, 0)))
    h.look_at(fresh_scene.camera)
    src = h.add_mesh_sphere(radius=2.0)
    assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    return h.cloud_of(src.name), sun


def _lit_side_corr(cloud, axis):
    """Correlation between position along ``axis`` and received light."""
    p = h.positions(cloud) @ np.asarray(axis, float)
    return float(np.corrcoef(p, _lum(cloud))[0, 1])


def test_lit_side_faces_the_sun(ext, ball):
    cloud, sun = ball
    assert _lit_side_corr(cloud, (1, 0, 0)) > 0.5  # sun at +x: the +x side is bright
    # the dominant light direction is stored per point: it travels toward -x
    np.testing.assert_allclose(h.attr(cloud, "cm_light_dir", 3)[0], (-1, 0, 0), atol=1e-5)
    sun.rotation_euler = h.sun_from((-1, 0, 0))
    bpy.context.view_layer.update()
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    assert _lit_side_corr(cloud, (1, 0, 0)) < -0.5
    sun.rotation_euler = h.sun_from((0, 0, 1))
    bpy.context.view_layer.update()
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    assert _lit_side_corr(cloud, (0, 0, 1)) > 0.5
    # front face of a sun-lit cloud gets about the full sun (strength 1, entering the core as
    # 1 / 4 pi: lighting.PHASE_SPHERE), less what lies over its metaballs' middles: half its own
    # and its equal-depth neighbours' columns (the shipped own layer; the Density of the 5 000-
    # metaball default look over this 160-metaball fill, its surface metaballs kept inside the
    # sphere, smaller and denser: fill.fit_to_surface): the shipped suns' beam alone (presets:
    # forward_fraction 0, the solve's scattered light shown beside it) 0.196; with Eq. 3's
    # forward share kept on the path (the split model) 0.43 (0.5-0.6 before the own layer, read
    # after the whole metaball); the far side much less
    # With the sun's depth (the shipped model, docs/evaluation.md item 17) the beam is taken at
    # each centre: exp(-(tau0 / 2 + the depth over it)), at most its own half column's
    # exp(-tau0 / 2); measured 0.064 against 0.113 at the brightest (tau0 4.37: this coarse
    # fill's surface metaballs are optically thick)
    lum = _lum(cloud) * ext.blender.lighting.PHASE_SPHERE
    preset = ext.cloudmatrix.presets.PHYSICAL_FIRST_PASS
    model = preset.get("multiple_scattering")
    if model is not None and model.sun_depth:
        own = float(np.exp(-0.5 * h.attr(cloud, "cm_tau", 1)[int(np.argmax(lum))]))
        assert 0.3 * own < lum.max() <= own * (1 + 1e-4), (lum.max(), own)
    else:
        beam_only = preset.get("forward_fraction") == 0.0
        assert (0.15 if beam_only else 0.35) < lum.max() <= 1.0
    assert lum.min() < 0.5 * lum.max()


def test_live_relight_when_sun_moves_and_skip_otherwise(ext, ball):
    cloud, sun = ball
    handlers, lighting = ext.blender.handlers, ext.blender.lighting
    scene = bpy.context.scene
    dg = bpy.context.evaluated_depsgraph_get()
    # nothing changed: no first pass
    assert handlers.update_scene(scene, dg, live_only=True) == {cloud.name: "skipped"}
    # the camera moves: still nothing to do (the phase is evaluated in the shader)
    h.look_at(scene.camera, location=(12, 0, 3))
    assert handlers.update_scene(scene, dg, live_only=True) == {cloud.name: "skipped"}
    # the sun moves: the depsgraph handler schedules a relight; flushing it relights
    sun.rotation_euler = h.sun_from((-1, 0, 0))
    bpy.context.view_layer.update()
    assert handlers.flush_pending() == {cloud.name: "relit"}
    assert _lit_side_corr(cloud, (1, 0, 0)) < -0.5
    assert lighting.STATS[cloud.name]["ms"] > 0
    # live off: the viewport leaves the cloud alone
    cloud.cloudmatrix.live = False
    sun.rotation_euler = h.sun_from((1, 0, 0))
    bpy.context.view_layer.update()
    assert handlers.flush_pending() == {cloud.name: "not live"}
    assert _lit_side_corr(cloud, (1, 0, 0)) < -0.5


def test_dragging_the_sun_relights_on_every_update(ext, ball, monkeypatch):
    """While the sun is dragged, a cloud whose relight fits inside the throttle relights at every
    depsgraph update (the old throttle skipped every update within the throttle of the last
    relight, however fast it was). The timer Blender runs is called directly: timers do not run
    in the bpy module."""
    cloud, sun = ball
    handlers = ext.blender.handlers
    scene = bpy.context.scene
    scene.cloudmatrix.live_throttle = 5.0  # seconds, far longer than this small cloud's relight
    seen = []
    for step in range(4):  # one drag step each: sun turned, depsgraph updated, timer fired
        sun.rotation_euler = h.sun_from((math.cos(step), math.sin(step), 0.3))
        bpy.context.view_layer.update()
        assert handlers._timer() is None, f"step {step}: the relight was put off"
        seen.append(h.attr(cloud, "cm_light", 3).copy())
        assert ext.blender.lighting.STATS[cloud.name]["status"] == "ok"
    for a, b in zip(seen[:-1], seen[1:], strict=True):
        assert np.abs(a - b).max() > 1e-3  # each step lit the cloud anew
    # a cloud slower than the throttle still waits for it after its last relight
    monkeypatch.setattr(handlers, "_last_cost", 10.0)
    sun.rotation_euler = h.sun_from((1, 1, 1))
    bpy.context.view_layer.update()
    assert 0 < handlers._timer() <= 5.0
    assert handlers.live_delay(100.0, 0.1, 99.0, 0.5) == 0.0  # slow, but its throttle has passed
    assert handlers.live_delay(100.0, 0.1, 99.95, 0.5) == pytest.approx(0.05)
    assert handlers.live_delay(100.0, 0.1, 99.95, 0.05) == 0.0  # fast: no wait


def test_settings_and_light_choice(ext, ball):
    cloud, sun = ball
    before = _lum(cloud).mean()
    sun.data.energy = 2.0
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    assert _lum(cloud).mean() == pytest.approx(2 * before, rel=1e-3)
    cloud.cloudmatrix.density *= 3.0  # denser: the far side gets darker
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    assert _lum(cloud).mean() < 2 * before
    sun.cloudmatrix.use_light = False  # the user excludes the sun
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    assert _lum(cloud).max() == 0


def test_point_light_and_world_ambient(ext, fresh_scene):
    scene = fresh_scene
    data = bpy.data.lights.new("Bulb", "POINT")
    data.energy = 4 * math.pi * 25  # intensity 25: irradiance 1 at 5 units
    bulb = bpy.data.objects.new("Bulb", data)
    bulb.location = (0, 0, 5)
    scene.collection.objects.link(bulb)
    bg = scene.world.node_tree.nodes["Background"]
    bg.inputs["Color"].default_value = (0.2, 0.3, 0.6, 1)
    bg.inputs["Strength"].default_value = 1.0
    src = h.add_mesh_sphere(radius=1.0)
    assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    cloud = h.cloud_of(src.name)
    assert _lit_side_corr(cloud, (0, 0, 1)) > 0.5
    d = h.attr(cloud, "cm_light_dir", 3)
    p = h.positions(cloud)
    expect = (p - (0, 0, 5)) / np.linalg.norm(p - (0, 0, 5), axis=1)[:, None]
    np.testing.assert_allclose(d, expect, atol=1e-4)
    amb = h.attr(cloud, "cm_ambient", 3)
    assert amb.max() > 0
    ratio = amb[amb[:, 2] > 1e-4]
    np.testing.assert_allclose(ratio[:, 0] / ratio[:, 2], 0.2 / 0.6, rtol=1e-3)  # world colour
    scene.cloudmatrix.ambient_mode = "NONE"
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    assert h.attr(cloud, "cm_ambient", 3).max() == 0


def test_use_selected_lights(ext, fresh_scene):
    a = h.add_sun("A")
    b = h.add_sun("B")
    for ob in fresh_scene.objects:
        ob.select_set(ob is b)
    assert bpy.ops.cloudmatrix.use_selected_lights() == {"FINISHED"}
    assert not a.cloudmatrix.use_light and b.cloudmatrix.use_light
