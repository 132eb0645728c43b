"""What a baked frame change leaves on a cloud (issue 10: the frame handler's read and writes).

The handler reads a frame's file as views of the mapped file, its header parsed once per path
while the file begins with the same bytes, and sets the modifier only where its inputs change.
Whatever it skips, after a frame change the mesh holds that frame's arrays and nothing else,
as OpenEXR reads them from the file, across mesh sizes, undo, and a file rewritten in place.
"""

from __future__ import annotations

import os

import bl_helpers as h
import bpy
import numpy as np
import pytest


@pytest.fixture
def growing(ext, fresh_scene, tmp_path):
    """A particle cloud whose particles are born over frames 1-3 (each frame another count),
    saved and baked over frames 1-3."""
    scene = fresh_scene
    h.add_sun(rotation=h.sun_from((1, -1, 1)))
    h.look_at(scene.camera, location=(0, -12, 0))
    src = h.add_particles(count=150, velocity=0.5)
    src.particle_systems[0].settings.frame_end = 3
    scene.frame_set(1)
    assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "frames.blend"))
    cloud = h.cloud_of(src.name)
    cloud.cloudmatrix.budget_mode, cloud.cloudmatrix.budget = "FIXED", 300  # every particle
    assert bpy.ops.cloudmatrix.bake(frame_start=1, frame_end=3) == {"FINISHED"}
    return scene, cloud


def _file(ext, cloud, frame: int) -> dict:
    """The frame's file as OpenEXR reads it (not the handler's mapped read): the mesh's
    attributes it should give by name, and the view."""
    import OpenEXR

    bake, nodes = ext.blender.bake, ext.blender.nodes
    path = bake.frame_path(cloud, frame)
    ch, hdr = bake._exr_channels(path), OpenEXR.File(path, header_only=True).header()
    n = int(hdr["cloudmatrix_count"])
    out = {"position": ch["co"][: 3 * n], "view": [float(v) for v in hdr[bake.VIEW_KEY].split(",")]}
    out.update({name: ch[name][:n] for name in nodes.POINT_FLOATS})
    out.update({name: ch[name][: 3 * n] for name in nodes.POINT_VECTORS})
    out.update({name: ch[name][: 4 * n] for name in nodes.PACKS})
    return out


def _mesh(cloud) -> dict:
    """Every attribute the cloud's mesh holds (Blender's own, named with a dot, left out)."""
    key = {"FLOAT": ("value", 1), "FLOAT_VECTOR": ("vector", 3), "FLOAT_COLOR": ("color", 4)}
    n, out = len(cloud.data.vertices), {}
    for a in cloud.data.attributes:
        if not a.name.startswith("."):
            name, width = key[a.data_type]
            out[a.name] = np.zeros(n * width, np.float32)
            a.data.foreach_get(name, out[a.name])
    return out


def _holds(ext, cloud, frame: int) -> int:
    """Assert the cloud holds its baked ``frame`` and nothing else: each array as the file has
    it, the modifier's view that of the file and its constants the settings', the instances
    drawn from these points; returns the count."""
    nodes, lighting = ext.blender.nodes, ext.blender.lighting
    assert lighting.STATS[cloud.name]["status"] == f"baked frame {frame}"
    want, got = _file(ext, cloud, frame), _mesh(cloud)
    view = want.pop("view")
    assert set(got) == set(want), set(got) ^ set(want)
    for name, values in want.items():
        np.testing.assert_array_equal(got[name], values, err_msg=f"frame {frame} {name}")
    mod = cloud.modifiers[nodes.MODIFIER_NAME]
    items = mod.node_group.interface.items_tree
    assert mod[items["Baked Packs"].identifier] == 1.0
    np.testing.assert_allclose(list(mod[items["Baked Camera"].identifier]), view[:3], rtol=1e-6)
    np.testing.assert_allclose(list(mod[items["Baked Turn"].identifier]), view[3:], atol=1e-6)
    consts = lighting.cloud_constants(cloud.cloudmatrix)
    assert nodes.get_constants(cloud) == pytest.approx(consts)
    np.testing.assert_array_equal(h.instance_attr(cloud, "cm_radius"), want["cm_radius"])
    return len(want["cm_radius"])


def test_a_baked_frame_change_leaves_that_frame_alone_on_the_mesh(ext, growing):
    """Frame changes in any order, each to a mesh of another size: after each, every attribute
    the mesh holds is that frame's, as the file holds it, and only those."""
    scene, cloud = growing
    counts = {}
    for frame in (3, 1, 2, 3, 2, 1, 3):
        scene.frame_set(frame)
        counts.setdefault(frame, set()).add(_holds(ext, cloud, frame))
    assert all(len(c) == 1 for c in counts.values()), counts
    assert len({c.pop() for c in counts.values()}) == 3, "each frame another count"


def test_undo_between_a_live_and_a_baked_frame(ext, growing):
    """Undo from a baked frame back to a live one (the packs evaluated, none on the mesh): the
    next baked frame change sets the modifier anew (undo forgets what was set), so it holds its
    frame and keeps its packs."""
    scene, cloud = growing
    nodes, name = ext.blender.nodes, cloud.name
    bpy.ops.ed.undo_push(message="start")  # background mode starts without an undo stack
    scene.frame_set(4)  # after the bake: lit live
    assert ext.blender.lighting.STATS[name]["status"] != "baked frame 4"
    mod = cloud.modifiers[nodes.MODIFIER_NAME]
    assert mod[mod.node_group.interface.items_tree["Baked Packs"].identifier] == 0.0
    assert not set(nodes.PACKS) & set(_mesh(cloud))
    bpy.ops.ed.undo_push(message="live")
    scene.frame_set(3)
    _holds(ext, cloud, 3)
    bpy.ops.ed.undo_push(message="baked")
    bpy.ops.ed.undo()
    scene, cloud = bpy.context.scene, bpy.data.objects[name]
    assert scene.frame_current == 4 and not set(nodes.PACKS) & set(_mesh(cloud))
    for frame in (3, 2, 3):  # 3 again: the same view as before the undo
        scene.frame_set(frame)
        _holds(ext, cloud, frame)


def test_a_file_rewritten_in_place_is_read_as_it_is_now(ext, growing):
    """The handler keeps a file's parsed header while the file begins with the same bytes, and
    no values: a file rewritten in place at the same size reads its new values, and its new
    signature (another frame's, the old one no longer matches)."""
    import OpenEXR

    scene, cloud = growing
    bake, lighting = ext.blender.bake, ext.blender.lighting
    scene.frame_set(2)
    sig = lighting.frame_signature(cloud, scene, bpy.context.evaluated_depsgraph_get())[2]
    path = bake.frame_path(cloud, 2)
    size = os.path.getsize(path)
    tau = np.array(bake.read_frame(cloud, 2, sig)["cm_tau"])  # a copy: the read is a view

    def rewrite(signature, factor):
        f = OpenEXR.File(path, separate_channels=True)
        f.parts[0].header["cloudmatrix_signature"] = signature
        c = f.parts[0].channels["cm_tau"]
        c.pixels = c.pixels * np.float32(factor)
        f.write(path)
        assert os.path.getsize(path) == size and bake._file_channels(path) is not None

    rewrite(sig, 2.0)  # the same header, other values
    np.testing.assert_array_equal(bake.read_frame(cloud, 2, sig)["cm_tau"], 2 * tau)
    other = "0" * len(sig)
    rewrite(other, 1.0)  # another signature, the same length: only the bytes differ
    assert bake.read_frame(cloud, 2, sig) is None
    np.testing.assert_array_equal(bake.read_frame(cloud, 2, other)["cm_tau"], 2 * tau)


def test_a_read_outlives_a_bake_over_its_file(ext, growing):
    """A frame's arrays are views of its mapped file: a bake replaces the files under them (a
    new file, never the old one rewritten), so they keep their values and the next read
    gives the new bake's."""
    scene, cloud = growing
    bake, lighting = ext.blender.bake, ext.blender.lighting
    scene.frame_set(1)
    sig = lighting.frame_signature(cloud, scene, bpy.context.evaluated_depsgraph_get())[2]
    old = bake.read_frame(cloud, 1, sig)
    light = np.array(old["cm_light"])
    cloud.cloudmatrix.density *= 2.0
    assert bpy.ops.cloudmatrix.bake(frame_start=1, frame_end=3) == {"FINISHED"}
    np.testing.assert_array_equal(old["cm_light"], light)
    scene.frame_set(2)
    scene.frame_set(1)
    assert lighting.STATS[cloud.name]["status"] == "baked frame 1"
    assert np.abs(h.attr(cloud, "cm_light", 3) - light).max() > 1e-4  # the denser bake's
    _holds(ext, cloud, 1)
