"""Recipe of ``old_ui_settings.blend``: a cloud saved by CloudMatrix before the interface rework
(commit 0d40548, issue 11), with a setting other than the default in every cloud property the
panels show. ``tests/blender/test_ui.py`` opens the file with today's add-on and checks that
every value below survived.

Run once with the *old* extension zip (built from that commit):

    git archive 0d40548 | tar -x -C /tmp/old && .venv/bin/python /tmp/old/tools/build_extension.py \
        --no-wheels --out /tmp/old/dist
    .venv/bin/python tests/data/make_old_ui_file.py /tmp/old/dist/cloudmatrix-0.1.0.zip \
        tests/data/old_ui_settings.blend
"""

from __future__ import annotations

#: cloud ``Object.cloudmatrix`` values written by the old add-on (all differ from the defaults)
OLD_CLOUD_SETTINGS = {
    "source_kind": "MESH",
    "radius_scale": 1.25,
    "albedo": 0.9,
    "extinction": 0.4,
    "phase_model": "RAYLEIGH",
    "direct_g": 0.7,
    "diffuse_g": 0.3,
    "diffuse_gain": 1.5,
    "sample_depth": 0.5,
    "phase_weight": 0.6,
    "scale": 0.4,
    "matrix_mode": "CUSTOM",
    "matrix_resolution": 64,
    "budget_mode": "FIXED",
    "budget": 40,
    "min_pixels": 6.0,
    "max_metaballs": 9000,
    "live": False,
    "cache_dir": "//my_cache/",
    "bake_start": 5,
    "bake_end": 20,
}
#: ``Scene.cloudmatrix`` values
OLD_SCENE_SETTINGS = {
    "ambient_mode": "CUSTOM",
    "ambient_strength": 0.5,
    "throttle_ms": 250,
}
#: the sun's ``Object.cloudmatrix.use_light``
OLD_SUN_USE_LIGHT = False


def main(zip_path: str, out: str) -> None:
    import os
    import tempfile

    os.environ["BLENDER_USER_RESOURCES"] = tempfile.mkdtemp(prefix="cm-old-user-")
    import bpy  # noqa: I001  (bmesh, a module of bpy, imports after it)
    import bmesh

    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.extensions.package_install_files(
        filepath=zip_path, repo="user_default", enable_on_install=True
    )
    scene = bpy.context.scene
    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    cam.location = (0, -12, 0)
    cam.rotation_euler = (1.5708, 0, 0)
    scene.collection.objects.link(cam)
    scene.camera = cam
    scene.render.resolution_x, scene.render.resolution_y = 64, 48
    sun = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", "SUN"))
    scene.collection.objects.link(sun)
    me = bpy.data.meshes.new("Ball")
    bm = bmesh.new()
    bmesh.ops.create_icosphere(bm, subdivisions=1, radius=2.0)
    bm.to_mesh(me)
    bm.free()
    ball = bpy.data.objects.new("Ball", me)
    scene.collection.objects.link(ball)
    bpy.context.view_layer.update()
    bpy.ops.cloudmatrix.convert(source="Ball")
    props = bpy.data.objects["Ball Cloud"].cloudmatrix
    for key, value in OLD_CLOUD_SETTINGS.items():
        setattr(props, key, value)
    for key, value in OLD_SCENE_SETTINGS.items():
        setattr(scene.cloudmatrix, key, value)
    sun.cloudmatrix.use_light = OLD_SUN_USE_LIGHT
    bpy.ops.cloudmatrix.relight(all_clouds=True)
    bpy.ops.wm.save_as_mainfile(filepath=out, compress=True)


if __name__ == "__main__":
    import sys

    main(sys.argv[1], sys.argv[2])
