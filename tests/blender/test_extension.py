"""Package, registration, node builders and the bake cache."""

from __future__ import annotations

import sys
import tomllib
import zipfile
from pathlib import Path

import bl_helpers as h
import bpy
import numpy as np
import pytest


def test_zip_layout_and_manifest(ext_zip):
    with zipfile.ZipFile(ext_zip) as z:
        names = set(z.namelist())
        manifest = tomllib.loads(z.read("blender_manifest.toml").decode())
    for need in (
        "__init__.py",
        "blender/lighting.py",
        "operators/convert.py",
        "panels/sidebar.py",
        "cloudmatrix/__init__.py",
    ):
        assert need in names
    # only what the add-on runs: no tests, tools, sample scenes, benchmarks (nor the O(N^2)
    # brute-force reference back in the core)
    top = {n.split("/")[0] for n in names}
    assert top <= {"__init__.py", "blender_manifest.toml", "blender", "operators", "panels",
                   "cloudmatrix", "wheels"}, top
    assert "cloudmatrix/brute_force.py" not in names
    assert not any("__pycache__" in n for n in names)
    assert manifest["id"] == "cloudmatrix"
    assert manifest["blender_version_min"] == "5.0.0"
    assert manifest["license"] == ["SPDX:GPL-3.0-or-later"]
    assert set(manifest["permissions"]) == {"files"}
    assert len(manifest.get("platforms", [])) == 1
    for w in manifest.get("wheels", []):  # built offline without wheels there are none
        assert w.lstrip("./") in names


def test_core_is_the_bundled_copy(ext):
    core = sys.modules["bl_ext.user_default.cloudmatrix.cloudmatrix"]
    assert ext.blender.lighting.cm is core
    assert "bpy" not in core.__dict__


def test_unregister_and_register_again(ext):
    import addon_utils

    name = "bl_ext.user_default.cloudmatrix"
    addon_utils.disable(name)
    try:
        assert not hasattr(bpy.types.Object, "cloudmatrix")
        assert not hasattr(bpy.types, "CLOUDMATRIX_OT_convert")
        assert not hasattr(bpy.types, "CLOUDMATRIX_PT_sidebar")
        assert ext.blender.handlers.on_frame_change not in bpy.app.handlers.frame_change_post
    finally:
        addon_utils.enable(name, default_set=True)
    ext = sys.modules[name]
    assert hasattr(bpy.types.Object, "cloudmatrix")
    assert ext.blender.handlers.on_frame_change in bpy.app.handlers.frame_change_post
    assert bpy.app.handlers.frame_change_post.count(ext.blender.handlers.on_frame_change) == 1


def test_nodes_are_get_or_create_and_upgraded_in_place(ext, fresh_scene):
    nodes = ext.blender.nodes
    ng = nodes.ensure_group()
    mat = nodes.ensure_material()
    assert nodes.ensure_group() == ng and nodes.ensure_material() == mat
    ng.name = "renamed by the user"
    assert nodes.ensure_group() == ng  # found by its tag, not its name
    # an old file: older version, stale content -> rebuilt in place, not duplicated
    ng[nodes.VERSION_KEY] = 0
    ng.nodes.clear()
    mat[nodes.VERSION_KEY] = 0
    mat.node_tree.nodes.clear()
    realized = nodes.ensure_material(realized=True)  # the renders' (realized billboards)
    assert realized != mat and nodes.ensure_material(realized=True) == realized
    realized[nodes.VERSION_KEY] = 0
    realized.node_tree.nodes.clear()
    n_groups, n_mats = len(bpy.data.node_groups), len(bpy.data.materials)
    nodes.upgrade_all()
    assert len(bpy.data.node_groups) == n_groups and len(bpy.data.materials) == n_mats
    assert realized[nodes.VERSION_KEY] == nodes.VERSION and len(realized.node_tree.nodes) > 5
    assert ng[nodes.VERSION_KEY] == nodes.VERSION and len(ng.nodes) > 5
    assert mat.surface_render_method == "BLENDED"
    kinds = {n.bl_idname for n in ng.nodes}
    assert {
        "GeometryNodeInstanceOnPoints",
        "FunctionNodeAlignRotationToVector",
        "GeometryNodeInputActiveCamera",
    } <= kinds
    attrs = {
        (n.attribute_name, n.attribute_type)
        for n in mat.node_tree.nodes
        if n.bl_idname == "ShaderNodeAttribute"
    }
    assert ("cm_pack_light", "INSTANCER") in attrs and ("cm_uv", "GEOMETRY") in attrs
    assert ("cm_pack_colour", "INSTANCER") in attrs and ("cm_light_grad", "INSTANCER") in attrs


def test_two_clouds_share_one_group(ext, fresh_scene):
    a = h.add_mesh_sphere("A")
    b = h.add_mesh_sphere("B", location=(5, 0, 0))
    h.add_sun()
    for src in (a, b):
        assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    groups = [g for g in bpy.data.node_groups if g.get(ext.blender.nodes.TAG)]
    assert len(groups) == 1
    assert fresh_scene.cycles.transparent_max_bounces >= 64  # raised for Cycles on convert


# The panels are drawn headless for every source kind in test_ui.py.


# ----------------------------------------------------------------------------- bake


@pytest.fixture
def saved_particles(ext, fresh_scene, tmp_path):
    scene = fresh_scene
    h.add_sun(rotation=h.sun_from((1, 0, 1)))
    src = h.add_particles(count=120, velocity=0.5)
    scene.frame_set(1)
    assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "bake.blend"))
    return scene, h.cloud_of(src.name), tmp_path


def test_bake_writes_relative_cache_and_renders_read_it(ext, saved_particles):
    scene, cloud, tmp = saved_particles
    assert bpy.ops.cloudmatrix.bake(frame_start=1, frame_end=3) == {"FINISHED"}
    assert cloud.cloudmatrix.cache_dir.startswith("//")
    files = sorted((tmp / "cloudmatrix_cache").glob("*.exr"))
    assert [f.name for f in files] == [f"Emitter_Cloud_{f:05d}.exr" for f in (1, 2, 3)]
    live = {}
    for f in (1, 2, 3):  # what the frames looked like live
        scene.frame_set(f)
        live[f] = h.positions(cloud).copy(), h.attr(cloud, "cm_light", 3).copy()
    assert ext.blender.lighting.STATS[cloud.name]["status"] == "baked frame 3"
    # frames are read from the cache in any order and match the live result
    for f in (3, 1, 2):
        scene.frame_set(f)
        np.testing.assert_allclose(h.positions(cloud), live[f][0], atol=1e-5)
        np.testing.assert_array_equal(h.attr(cloud, "cm_light", 3), live[f][1])
    # outside the range, or with other settings, the cache is not used
    scene.frame_set(4)
    assert "baked" not in ext.blender.lighting.STATS[cloud.name]["status"]
    cloud.cloudmatrix.albedo = 0.5
    scene.frame_set(2)
    assert "baked" not in ext.blender.lighting.STATS[cloud.name]["status"]
    cloud.cloudmatrix.albedo = 0.99
    scene.frame_set(3)
    assert ext.blender.lighting.STATS[cloud.name]["status"] == "baked frame 3"
    assert bpy.ops.cloudmatrix.clear_bake() == {"FINISHED"}
    assert not (tmp / "cloudmatrix_cache").exists()
    scene.frame_set(2)
    assert "baked" not in ext.blender.lighting.STATS[cloud.name]["status"]


def test_bake_cancel_keeps_complete_frames(ext, saved_particles):
    scene, cloud, tmp = saved_particles
    steps = ext.blender.baking.bake_steps(bpy.context, cloud, 1, 5)
    assert next(steps) == (1, 5)
    assert next(steps) == (2, 5)
    steps.close()  # what Esc does in the modal operator
    assert (cloud.cloudmatrix.baked_start, cloud.cloudmatrix.baked_end) == (1, 2)
    assert len(list((tmp / "cloudmatrix_cache").glob("*.exr"))) == 2
    assert scene.frame_current == 1


def test_frame_handler_reports_what_each_update_wrote(ext, saved_particles):
    """The frame handler hands ``handlers.FRAME_LISTENERS`` what ``update_cloud`` did and wrote
    (``tools/render.py`` logs its frames from it). Catches the handler dropping the result again,
    and an update whose arrays or signature are not those of the mesh and frame (the bake writes
    them as they are)."""
    scene, cloud, _tmp = saved_particles
    handlers, lighting = ext.blender.handlers, ext.blender.lighting
    heard = []
    handlers.FRAME_LISTENERS.append(lambda _scene, updates: heard.append(updates[cloud.name]))
    try:
        scene.frame_set(2)
        assert [u.outcome for u in heard] == ["relit"]
        update = heard[0]
        np.testing.assert_allclose(update.arrays["P"], h.positions(cloud), atol=1e-5)
        np.testing.assert_array_equal(update.arrays["cm_light"], h.attr(cloud, "cm_light", 3))
        dg = bpy.context.evaluated_depsgraph_get()
        assert update.signature == lighting.frame_signature(cloud, scene, dg)[2]
        assert update.first_pass_ms > 0
        assert bpy.ops.cloudmatrix.bake(frame_start=1, frame_end=3) == {"FINISHED"}
        heard.clear()
        scene.frame_set(3)
        assert [u.outcome for u in heard] == ["cache"]
        np.testing.assert_array_equal(heard[0].arrays["cm_light"], h.attr(cloud, "cm_light", 3))
    finally:
        handlers.FRAME_LISTENERS.pop()


def test_bake_needs_a_saved_file(ext, fresh_scene):
    h.add_sun()
    src = h.add_mesh_sphere()
    assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    with pytest.raises(RuntimeError, match=r"Bake 'Ball Cloud': save the .blend first"):
        bpy.ops.cloudmatrix.bake()


ROOT = Path(__file__).resolve().parents[2]


def _build_tool():
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    from tools import build_extension

    return build_extension


def _fake_wheels(folder, be):
    """Tiny stand-ins, named as pip names the pinned wheels, for every platform that has them."""
    pinned = {be._normal(k): v for k, v in be.pins().items()}
    folder.mkdir()
    for plat, tag in be.PIP_PLATFORMS.items():
        for dist in be.BUNDLED:
            if dist not in be.MISSING.get(plat, ()):
                name = f"{dist.lower()}-{pinned[be._normal(dist)]}-cp311-cp311-{tag}.whl"
                with zipfile.ZipFile(folder / name, "w") as z:
                    z.writestr(f"{dist.lower()}/__init__.py", "")


def test_split_build_gives_each_platform_its_own_wheels(tmp_path):
    """--all-platforms: one zip per manifest platform through Blender's split build and validator,
    each holding only its own OpenEXR/numba/llvmlite wheels (catches a zip that ships another
    platform's wheels, or a numba without its llvmlite); macos-x64 has no numba wheel."""
    be = _build_tool()
    _fake_wheels(tmp_path / "wheels", be)
    argv = ["--all-platforms", "--offline", "--wheels-cache", str(tmp_path / "wheels")]
    zips = be.build(be.parse_args([*argv, "--out", str(tmp_path / "dist")]))
    manifest = tomllib.loads((ROOT / "blender_manifest.toml").read_text())
    expect_names = sorted(be.zip_name(manifest, p) for p in manifest["platforms"])
    assert sorted(z.name for z in zips) == expect_names
    for z in zips:
        plat = z.stem.rsplit("-", 1)[1].replace("_", "-")
        with zipfile.ZipFile(z) as f:
            inside = [n.split("/")[1] for n in f.namelist() if n.startswith("wheels/")]
            generated = tomllib.loads(f.read("blender_manifest.toml").decode())["build"]
        assert generated["generated"]["platforms"] == [plat]
        dists = sorted(w.split("-")[0] for w in inside)
        assert dists == (["openexr"] if plat == "macos-x64" else ["llvmlite", "numba", "openexr"])
        assert {be.wheel_platform(w) for w in inside} == {plat}


def test_wheel_platform_reads_compressed_tags():
    """pip names llvmlite's Linux wheel with two tags; both must map to one Blender platform."""
    be = _build_tool()
    name = "llvmlite-0.50.0-cp311-cp311-manylinux_2_27_x86_64.manylinux_2_28_x86_64.whl"
    assert be.wheel_platform(name) == "linux-x64"
    assert be.wheel_platform("numba-0.68.1-cp311-cp311-macosx_12_0_arm64.whl") == "macos-arm64"
    assert be.wheel_platform("x-1.0-py3-none-any.whl") is None
    assert be.pins()["numba"] and be.pins()["llvmlite"]  # bundled versions come from the pins
