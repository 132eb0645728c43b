"""Light across a billboard (no discs): the add-on writes each metaball's log-light gradient
(``cm_light_grad``), the shader applies it at the fragment's world position as the core's
compositor does, and a bake of the older format (without the channel) is never misread."""

from __future__ import annotations

import math

import bl_helpers as h
import bpy
import numpy as np
import pytest
from test_render import _compare, _expected_image


@pytest.fixture
def dense_cloud(ext, fresh_scene):
    """A metaball cloud dense enough that the light drops by large factors across a metaball
    (the weak-light sample's regime), so a billboard's gradient shows in the image."""
    scene = fresh_scene
    h.add_sun(rotation=h.sun_from((1, -1, 1)))
    h.look_at(scene.camera, location=(0, -9, 0))
    cloud = h.metaball_cloud(budget=300)
    cloud.cloudmatrix.extinction = 6.0
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    return scene, cloud


def test_gradient_attribute_is_the_cores_fit(ext, dense_cloud):
    """cm_light_grad is written, is the core's fit of the light pass two shows (with the
    multiple-scattering solve: the written beam, forward peak, scattered light and sky;
    without it the light plus sky) (catches a gradient of the wrong array, or one left at
    zeros), and points into the light: toward the sun the light grows."""
    _scene, cloud = dense_cloud
    grad = h.attr(cloud, "cm_light_grad", 3)
    p = h.positions(cloud).astype(np.float64)
    scattered = h.attr(cloud, "cm_scattered", 3)
    assert scattered.any()  # the shipped model solves the scattered light
    light = (h.attr(cloud, "cm_direct", 3) + h.attr(cloud, "cm_beam_extra", 3) + scattered
             + h.attr(cloud, "cm_ambient", 3))
    expect = ext.cloudmatrix.light_gradient.light_gradients(p, h.attr(cloud, "cm_radius"), light)
    np.testing.assert_allclose(grad, expect, rtol=1e-4, atol=1e-4)
    to_sun = np.array([1.0, -1.0, 1.0]) / math.sqrt(3.0)
    assert np.median(grad @ to_sun) > 0.2, np.median(grad @ to_sun)  # a sign flip: < 0


def test_eevee_applies_the_gradient_as_the_core(dense_cloud, tmp_path):
    """The EEVEE billboards match the core compositor with the written gradients, and not the
    flat-disc image (the shader's P - instance location, sign and clamp are checked here)."""
    scene, cloud = dense_cloud
    h.setup_render(scene, "BLENDER_EEVEE", samples=1, res=(64, 48))
    img = h.render_still(scene, tmp_path / "eevee.exr")
    ref = _expected_image(cloud, scene)
    _compare(img, ref, tol_mean=0.005, tol_alpha=0.02)
    flat = _flat_image(cloud, scene)
    dense = ref[..., 3] > 0.5  # colour where the cloud is: closer to the shaded than the flat
    to_ref = np.abs(img - ref)[dense, :3].mean()
    to_flat = np.abs(img - flat)[dense, :3].mean()
    assert to_ref < 0.5 * to_flat, (to_ref, to_flat)


def _flat_image(cloud, scene):
    """The expected image with every gradient zero (one colour per billboard)."""
    saved = h.attr(cloud, "cm_light_grad", 3).copy()
    mesh = cloud.data
    mesh.attributes["cm_light_grad"].data.foreach_set("vector", np.zeros(saved.size, np.float32))
    try:
        return _expected_image(cloud, scene)
    finally:
        mesh.attributes["cm_light_grad"].data.foreach_set("vector", saved.ravel())


def test_cache_without_the_gradient_is_reported_and_lit_live(ext, dense_cloud, tmp_path):
    """A version-3 bake (no cm_light_grad channels) with a matching signature is never read
    as version 4 (which would leave the gradient at zeros or junk): lit live, and the status
    says to bake again."""
    scene, cloud = dense_cloud
    bake, lighting = ext.blender.bake, ext.blender.lighting
    assert bake.FORMAT_VERSION >= 4
    assert ("cm_light_grad", 0) in bake.CHANNELS
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "old_cache.blend"))
    cloud = bpy.data.objects[cloud.name]
    assert bpy.ops.cloudmatrix.bake(frame_start=1, frame_end=1) == {"FINISHED"}
    sig = lighting.frame_signature(cloud, scene, None)[2]
    arrays = lighting.read_cloud(cloud)
    live_grad = arrays["cm_light_grad"].copy()
    old_channels = [c for c in bake.CHANNELS if c[0] != "cm_light_grad"]
    h.write_old_bake(bake, cloud, 1, arrays, sig, old_channels, 3)
    assert bake.read_frame(cloud, 1, sig) is None
    lighting.forget()
    scene.frame_set(1)
    status = lighting.STATS[cloud.name]["status"]
    assert "cache format 3" in status and "bake again" in status, status
    np.testing.assert_allclose(h.attr(cloud, "cm_light_grad", 3), live_grad, rtol=1e-5, atol=1e-6)

