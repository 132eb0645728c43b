"""Camera inside the cloud: the node group fades out the billboards the camera is inside, by the
same rule as the core compositor (cm.composite.near_fade), so the view is not a wall."""

from __future__ import annotations

import sys

import bl_helpers as h
import bpy
import numpy as np
import pytest
from test_render import _expected_image


@pytest.fixture
def inside_scene(ext, fresh_scene):
    scene = fresh_scene
    h.add_sun(rotation=h.sun_from((1, -1, 1)))
    cloud = h.metaball_cloud(budget=300)
    # thin (an extinction ratio of 0.03 per metaball): from inside, the view is not opaque anyway
    r = float(np.median(h.attr(cloud, "cm_radius")))
    cloud.cloudmatrix.density = ext.cloudmatrix.budget.default_density(r, 1.0, "CUBE", 0.03)
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    h.look_at(scene.camera, target=(0.0, 5.0, 0.2), location=(0.0, -0.6, 0.2))  # inside
    h.setup_render(scene, "BLENDER_EEVEE", samples=1, res=(32, 24))
    return scene, cloud


def test_eevee_fades_billboards_the_camera_is_inside(inside_scene, tmp_path, monkeypatch):
    """Catches a node group without the fade (the view was a wall: every billboard around the
    camera drawn at full opacity) or with another rule than the core's."""
    scene, cloud = inside_scene
    img = h.render_still(scene, tmp_path / "inside.exr").reshape(24, 32, 4)[::-1]
    faded = _expected_image(cloud, scene)
    monkeypatch.setattr(sys.modules["cloudmatrix.composite"], "NEAR_FADE", (-2.0, -1.0))
    wall = _expected_image(cloud, scene)
    a_img, a_faded, a_wall = (im[..., 3].mean() for im in (img, faded, wall))
    assert a_wall > a_faded + 0.05  # the fade does matter here (measured: 0.38 against 0.28)
    assert abs(a_img - a_faded) < 0.3 * (a_wall - a_faded)  # EEVEE: 0.275
    assert np.abs(img - faded).mean() < np.abs(img - wall).mean()
