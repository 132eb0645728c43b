"""Every sample scene builds from nothing (``--quick`` size), saves a .blend that reopens with its
clouds, and its clouds are lit by the scene's sun."""

from __future__ import annotations

import importlib
import math

import bl_helpers as h
import bpy
import numpy as np
import pytest

from sample_scenes import SCENES

#: clouds each scene must have (names made by cloudmatrix.convert: "<source> Cloud")
EXPECTED = {
    "cumulus": ["Cumulus Cloud"],
    "sunset": ["Cloudscape Cloud"],
    "weak_light": ["Storm Cloud Cloud"],
    "stratocumulus": ["Deck Cloud"],
    "cumulonimbus": ["Cumulonimbus Cloud"],
    "animation": ["Drifting Cumulus Cloud"],
    "smoke": ["Smoke Emitter Cloud", "Smoke Puff Cloud"],
}


def _sun_direction(scene) -> np.ndarray:
    sun = next(o for o in scene.objects if o.type == "LIGHT" and o.data.type == "SUN")
    return -np.array(sun.matrix_world)[:3, 2]  # light travel


def _core_sun_light(ext, cloud, travel) -> np.ndarray:
    """(N,) the core's first pass on the cloud's own metaballs (its attributes) for one sun
    travelling along ``travel`` (world space), at the cloud's matrix resolution, with the
    add-on's model (the shipped preset: its detail fix changes the light)."""
    core, props = ext.cloudmatrix, cloud.cloudmatrix
    radius = h.attr(cloud, "cm_radius").astype(np.float64)
    tau = h.attr(cloud, "cm_tau").astype(np.float64)
    mb = core.Metaballs(h.positions(cloud).astype(np.float64), radius,
                        density=tau / (0.5 * radius * math.sqrt(2 * math.pi)))
    local = np.linalg.solve(np.array(cloud.matrix_world)[:3, :3], travel)  # into object space
    pixel = ext.blender.lighting.pixel_size_for(props, mb.centers, mb.radii)
    res = core.first_pass(mb, [core.DirectionalLight(local)], scale=props.scale, pixel_size=pixel,
                          **core.presets.PHYSICAL_FIRST_PASS)
    return res.parts[0].scalar


@pytest.mark.parametrize("name", SCENES)
def test_sample_builds_saves_and_reopens(ext, name, tmp_path):
    module = importlib.import_module(f"sample_scenes.{name}")
    blend = module.build(tmp_path, quick=True)
    assert blend.is_file() and blend.stat().st_size < 5_000_000
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    scene = bpy.context.scene
    scene.frame_set(scene.frame_start)
    names = sorted(o.name for o in scene.objects if o.type == "MESH" and o.cloudmatrix.is_cloud)
    assert names == sorted(EXPECTED[name])
    travel = _sun_direction(scene)
    for cloud_name in names:
        cloud = bpy.data.objects[cloud_name]
        status = ext.blender.lighting.STATS.get(cloud_name, {}).get("status", "ok")
        assert status == "ok", status
        p = h.positions(cloud) @ np.array(cloud.matrix_world)[:3, :3].T
        light = h.attr(cloud, "cm_light", 3).mean(1)
        assert len(p) > 50 and np.isfinite(light).all() and light.max() > 0.1
        # Lit by the scene's sun: the cloud's light follows the core's shadows for the sun read
        # here from the Sun object's own matrix (corr 0.999 and more). Catches the glue reading
        # the sun from the other side (a sign: corr -0.2 to -0.7), with x and y swapped (0.14 to
        # 0.985) or from the transposed rotation (0.1 to 0.62), each checked on every scene;
        # the old "corr > 0.2 with the sunward axis" let the last two through on 4 of 5 / 1 of 5.
        corr = float(np.corrcoef(_core_sun_light(ext, cloud, travel), light)[0, 1])
        assert corr > 0.99, (cloud_name, corr)
    if name == "smoke":  # the VDB sequence is stored next to the .blend, by a relative path
        vol = bpy.data.objects["Smoke Puff"].data
        assert vol.filepath.startswith("//smoke_vdb/"), vol.filepath
    for ob in scene.objects:  # the field-built clouds' VDBs too (a farm node finds them)
        if ob.type == "VOLUME":
            assert ob.data.filepath.startswith("//"), (ob.name, ob.data.filepath)


def test_sample_world_probe_lights_nothing(ext, tmp_path):
    """The samples give the world EEVEE's smallest light probe (``_common.WORLD_PROBE``), which EEVEE
    extracts again at every render (3 of the demo frame's 20 CPU seconds at the default 1024):
    the demo frame renders the same at 1024. Catches the saving changing the image: anything in
    a sample lit by the world (a material with a BSDF, the billboard shader reading world light)
    renders differently at the two probe sizes."""
    from sample_scenes import _common as common
    from sample_scenes import animation

    bpy.ops.wm.open_mainfile(filepath=str(animation.build(tmp_path, quick=True)))
    scene = bpy.context.scene
    assert scene.world.probe_resolution == common.WORLD_PROBE
    scene.frame_set(scene.frame_start)
    h.setup_render(scene, "BLENDER_EEVEE", samples=1, res=(96, 54))
    scene.render.film_transparent = False  # the sky in the frame too
    small = h.render_still(scene, tmp_path / "small.exr")
    scene.world.probe_resolution = "1024"
    large = h.render_still(scene, tmp_path / "large.exr")
    cloud = bpy.data.objects["Drifting Cumulus Cloud"]
    cloud.hide_render = True
    sky = h.render_still(scene, tmp_path / "sky.exr")
    assert np.abs(small - sky).max() > 0.1  # the cloud is in the frame
    assert np.abs(small - large).max() < 1e-6
