"""A baked frame brings back the packs the node group stored at the bake (bake format 11, nodes
16): the group keeps them while the view is the baked one and evaluates them again once the
camera or the cloud moves."""

from __future__ import annotations

import bl_helpers as h
import bpy
import numpy as np
from test_render import cloud_scene  # noqa: F401

MARK = 7.0


def _packs(ext, cloud) -> dict:
    """The instances' packs and their transforms (the shape's size is COLOUR_PACK's alpha)."""
    out = {name: h.instance_attr(cloud, name, 4).copy() for name in ext.blender.nodes.PACKS}
    dg = bpy.context.evaluated_depsgraph_get()
    geometry = cloud.evaluated_get(dg).evaluated_geometry()  # kept while read
    pc = geometry.instances_pointcloud()
    out["instance_transform"] = np.zeros(16 * len(pc.points), np.float32)
    pc.attributes["instance_transform"].data.foreach_get("value", out["instance_transform"])
    return out


def _check_shape_size(ext, packs) -> None:
    """COLOUR_PACK's alpha is the shape's size: each instance's scale in its plane over its
    scale along its normal (nodes version 17)."""
    cols = packs["instance_transform"].reshape(-1, 4, 4)  # [instance, column, row]
    sizes = np.linalg.norm(cols[:, :3, :3].astype(np.float64), axis=2)
    shape = packs[ext.blender.nodes.COLOUR_PACK][:, 3]
    np.testing.assert_allclose(sizes[:, 0] / sizes[:, 2], shape, rtol=1e-6)
    assert 0.0 < shape.min() and shape.max() <= 1.0, (shape.min(), shape.max())


def _kept(ext, cloud) -> float:
    mod = cloud.modifiers[ext.blender.nodes.MODIFIER_NAME]
    return mod[mod.node_group.interface.items_tree["Baked Packs"].identifier]


def _mark(ext, cloud) -> None:
    """The mesh's COLOUR_PACK set to MARK: shown on the instances only where the group keeps the
    packs the points carry."""
    a = cloud.data.attributes[ext.blender.nodes.COLOUR_PACK]
    a.data.foreach_set("color", np.full(4 * len(cloud.data.vertices), MARK, np.float32))
    cloud.data.update()


def test_baked_frame_keeps_its_packs_for_its_view_only(ext, cloud_scene, tmp_path):  # noqa: F811
    """The file holds the packs and their view; read back, the instances show them as the
    relight's group stored them (the same to the bit) and the group keeps them (a mark on the
    mesh shows: the formula did not run); a moved camera or a turned cloud gets them evaluated
    again (the mark gone, the values those of the group evaluating them)."""
    import OpenEXR

    scene, cloud = cloud_scene
    bake, lighting = ext.blender.bake, ext.blender.lighting
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "view.blend"))
    cloud = bpy.data.objects[cloud.name]
    relit = _packs(ext, cloud)
    assert np.abs(relit[ext.blender.nodes.BEAM_PACK][:, :3]).max() > 0  # the beam's part too
    _check_shape_size(ext, relit)
    assert _kept(ext, cloud) == 0.0
    assert bpy.ops.cloudmatrix.bake(frame_start=1, frame_end=1) == {"FINISHED"}
    f = OpenEXR.File(bake.frame_path(cloud, 1), separate_channels=True)
    assert len(f.header()[bake.VIEW_KEY].split(",")) == 6
    packs = ext.blender.nodes.PACKS
    assert len(f.parts) == 2 and f.parts[1].name() == bake.PACKS_PART
    assert set(f.parts[1].channels) == set(packs) and not set(packs) & set(f.channels())
    n = len(cloud.data.vertices)
    assert all(c.pixels.size == 4 * n for c in f.parts[1].channels.values())  # RGBA, no padding
    # format 12: one read of the file, each channel a view of it, as OpenEXR reads them
    fast = bake._file_channels(bake.frame_path(cloud, 1))
    slow = bake._exr_channels(bake.frame_path(cloud, 1))
    assert fast is not None and set(fast) == set(slow)
    for name, value in slow.items():
        assert fast[name].flags.aligned, name
        np.testing.assert_array_equal(fast[name], value, err_msg=name)

    lighting.forget()
    scene.frame_set(1)
    assert lighting.STATS[cloud.name]["status"] == "baked frame 1"
    assert _kept(ext, cloud) == 1.0
    baked = _packs(ext, cloud)
    _check_shape_size(ext, baked)
    for name, value in baked.items():
        np.testing.assert_array_equal(value, relit[name], err_msg=name)
    _mark(ext, cloud)
    assert np.all(_packs(ext, cloud)[ext.blender.nodes.COLOUR_PACK] == MARK)

    def evaluated_again():
        got = _packs(ext, cloud)
        assert not np.any(got[ext.blender.nodes.COLOUR_PACK] == MARK)
        return got

    scene.camera.location.x += 0.5
    moved = evaluated_again()
    colour = ext.blender.nodes.COLOUR_PACK
    assert np.abs(moved[colour] - relit[colour]).max() > 1e-6  # the view changed the colours
    scene.camera.location.x -= 0.5
    assert np.all(_packs(ext, cloud)[colour] == MARK)  # back at the baked view: kept again
    cloud.rotation_euler.z += 0.2
    evaluated_again()
    cloud.rotation_euler.z -= 0.2
    # the relight evaluates them (nothing kept), and gives the bake's values at its view
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    assert _kept(ext, cloud) == 0.0
    again = _packs(ext, cloud)  # (the cloud turned back to its rotation to float rounding)
    np.testing.assert_allclose(again.pop("instance_transform"), relit["instance_transform"],
                               rtol=0, atol=1e-6)
    for name, value in again.items():  # that rounding moves a colour by a unit in the last place
        np.testing.assert_allclose(value, relit[name], rtol=1e-6, atol=1e-9, err_msg=name)


def _write_format_10(bake, cloud, path, junk: float) -> None:
    """Rewrite ``cloud``'s baked file at ``path`` as format 10 wrote it: one part, each pack's 4N
    values flat over two H x 3K channels ``name`` and ``name_rest`` (here ``junk``)."""
    import OpenEXR

    f = OpenEXR.File(path, separate_channels=True)
    header = {k: v for k, v in f.header().items() if k.startswith("cloudmatrix_")}
    header.update(compression=OpenEXR.NO_COMPRESSION, type=OpenEXR.scanlineimage)
    header["cloudmatrix_version"] = 10
    chans = {k: c.pixels for k, c in f.channels().items()}
    shape = next(iter(chans.values())).shape
    for name in f.parts[1].channels:
        chans[name] = chans[name + "_rest"] = np.full(shape, junk, np.float32)
    OpenEXR.File(header, chans).write(path)


def test_format_10_bake_is_reported_and_lit_live(ext, cloud_scene, tmp_path):  # noqa: F811
    """A format-10 file (the packs over two channels each) with a matching signature is never
    read as format 11: the frame is lit live (its packs evaluated, none of the file's junk) and
    the status says to bake again; baking again reads back."""
    scene, cloud = cloud_scene
    bake, lighting = ext.blender.bake, ext.blender.lighting
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "format10.blend"))
    cloud = bpy.data.objects[cloud.name]
    relit = _packs(ext, cloud)
    assert bpy.ops.cloudmatrix.bake(frame_start=1, frame_end=1) == {"FINISHED"}
    _write_format_10(bake, cloud, bake.frame_path(cloud, 1), MARK)
    sig = lighting.frame_signature(cloud, scene, None)[2]
    assert bake.read_frame(cloud, 1, sig) is None
    lighting.forget()
    scene.frame_set(1)
    status = lighting.STATS[cloud.name]["status"]
    assert "cache format 10" in status and "bake again" in status, status
    assert _kept(ext, cloud) == 0.0
    for name, value in _packs(ext, cloud).items():
        np.testing.assert_array_equal(value, relit[name], err_msg=name)
    assert bpy.ops.cloudmatrix.bake(frame_start=1, frame_end=1) == {"FINISHED"}  # re-baked
    lighting.forget()
    scene.frame_set(1)
    assert lighting.STATS[cloud.name]["status"] == "baked frame 1"
    assert _kept(ext, cloud) == 1.0


def test_a_bake_of_another_node_tree_version_is_reported_and_lit_live(ext, cloud_scene, tmp_path):  # noqa: F811
    """The kept packs are what the bake's node tree computed: a file baked for another tree
    version (its formula may differ) is never read; the frame is lit live and the status says
    which version and to bake again."""
    import OpenEXR

    scene, cloud = cloud_scene
    bake, lighting, nodes = ext.blender.bake, ext.blender.lighting, ext.blender.nodes
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "nodes_version.blend"))
    cloud = bpy.data.objects[cloud.name]
    assert bpy.ops.cloudmatrix.bake(frame_start=1, frame_end=1) == {"FINISHED"}
    sig = lighting.frame_signature(cloud, scene, None)[2]
    assert bake.read_frame(cloud, 1, sig) is not None
    path = bake.frame_path(cloud, 1)
    f = OpenEXR.File(path, separate_channels=True)
    assert f.header()[bake.NODES_KEY] == nodes.VERSION
    f.parts[0].header[bake.NODES_KEY] = nodes.VERSION - 1
    f.write(path)
    assert bake.read_frame(cloud, 1, sig) is None
    lighting.forget()
    scene.frame_set(1)
    status = lighting.STATS[cloud.name]["status"]
    assert f"node tree version {nodes.VERSION - 1}" in status and "bake again" in status, status
    assert _kept(ext, cloud) == 0.0
