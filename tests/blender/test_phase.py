"""The pass-two phase model of a cloud: split (default) or Rayleigh; its attributes, relighting,
the bake signature and cache format, and upgrading an old material."""

from __future__ import annotations

import bl_helpers as h
import bpy
import numpy as np
import pytest


@pytest.fixture
def ball(ext, fresh_scene):
    h.add_sun(rotation=h.sun_from((1, -1, 1)))
    h.look_at(fresh_scene.camera)
    src = h.add_mesh_sphere(radius=2.0)
    assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    return h.cloud_of(src.name)


def _sig(ext, cloud):
    scene = bpy.context.scene
    return ext.blender.lighting.frame_signature(cloud, scene, None)[2]


def test_split_is_the_default_and_writes_its_attributes(ext, ball):
    cloud = ball
    props = ext.blender.properties
    p = cloud.cloudmatrix
    assert p.phase_model == "SPLIT"
    assert (p.direct_g, p.diffuse_g, p.diffuse_gain, p.sample_depth) == pytest.approx(
        (props.SPLIT_DIRECT_G, props.SPLIT_DIFFUSE_G, props.SPLIT_DIFFUSE_GAIN,
         props.SPLIT_SAMPLE_DEPTH)
    )
    n = len(cloud.data.vertices)
    light, direct = h.attr(cloud, "cm_light", 3), h.attr(cloud, "cm_direct", 3)
    assert direct.shape == (n, 3)
    assert direct.max() > 0 and (direct <= light + 1e-6).all() and (direct >= 0).all()
    if ext.cloudmatrix.presets.PHYSICAL_FIRST_PASS.get("forward_fraction") == 0.0:
        np.testing.assert_array_equal(direct, light)  # the suns' sweep: the beam alone
    else:
        assert direct.sum() < light.sum()  # some light has scattered
    if ext.blender.lighting.multiple_scattering_model() is not None:
        assert h.attr(cloud, "cm_scattered", 3).sum() > 0  # and the solve's scattered light
    _check_constants(ext, cloud, **_physical(ext, p))


def _physical(ext, props, **override) -> dict:
    """_check_constants' keywords for a cloud of the Physical model: the split model's
    constants, or with the preset's multiple scattering its own (the split lobes unused, 0)."""
    ms = ext.blender.lighting.multiple_scattering_model()
    kw = {"split": 1.0, "phase": 0.0, "g_direct": props.direct_g, "g_diffuse": props.diffuse_g,
          "gain": props.diffuse_gain}
    if ms is not None:
        kw.update(g_diffuse=0.0, gain=0.0, multiple=1.0, peak_g=ms.peak_g)
    return {**kw, **override}


def _check_constants(ext, cloud, *, split, phase, g_direct, g_diffuse, gain, multiple=0.0,
                     peak_g=0.0, mesh_clean=True):
    """The per-cloud constants reach the shader from the modifier's inputs (the instances carry
    them in the packs' alphas) and are not per-point mesh attributes (catches a relight that
    still broadcasts them)."""
    n = len(cloud.data.vertices)
    shader = h.shader_inputs(cloud)
    np.testing.assert_allclose(shader["cm_tau"], h.attr(cloud, "cm_tau"), rtol=1e-6)
    expect = {"cm_split": split, "cm_multiple": multiple, "cm_albedo": cloud.cloudmatrix.albedo,
              "cm_phase": phase, "cm_g_direct": g_direct, "cm_g_diffuse": g_diffuse,
              "cm_diffuse_gain": gain, "cm_peak_g": peak_g}
    for name, value in expect.items():
        np.testing.assert_allclose(shader[name], np.full(n, value), rtol=1e-6, err_msg=name)
    if mesh_clean:
        mesh_attrs = set(cloud.data.attributes.keys())
        assert not mesh_attrs & set(ext.blender.nodes.OBSOLETE_POINT_FLOATS), mesh_attrs


def test_switching_phase_model_relights_and_changes_the_signature(ext, ball):
    cloud = ball
    handlers = ext.blender.handlers
    scene = bpy.context.scene
    dg = bpy.context.evaluated_depsgraph_get()
    assert handlers.update_scene(scene, dg, live_only=True) == {cloud.name: "skipped"}
    split_sig = _sig(ext, cloud)
    split_light = h.attr(cloud, "cm_light", 3).copy()

    cloud.cloudmatrix.phase_model = "RAYLEIGH"  # the property update schedules a relight
    assert handlers.flush_pending() == {cloud.name: "relit"}
    ray_sig = _sig(ext, cloud)
    assert ray_sig != split_sig
    np.testing.assert_array_equal(h.attr(cloud, "cm_direct", 3), 0.0)
    _check_constants(ext, cloud, split=0.0, phase=cloud.cloudmatrix.phase_weight, g_direct=0.0,
                     g_diffuse=0.0, gain=0.0)
    # the split model's first pass has the detail fix (cloudmatrix.presets: exact mass, own
    # layer), Rayleigh the paper's plain one: the light differs (by that fix only: the next test)
    assert not np.allclose(h.attr(cloud, "cm_light", 3), split_light, rtol=1e-3)

    # split-only settings do not matter for Rayleigh: no relight, same signature
    cloud.cloudmatrix.direct_g = 0.6
    assert handlers.flush_pending() == {cloud.name: "skipped"}
    assert _sig(ext, cloud) == ray_sig
    cloud.cloudmatrix.phase_model = "SPLIT"
    assert handlers.flush_pending() == {cloud.name: "relit"}
    assert _sig(ext, cloud) not in (ray_sig, split_sig)  # direct_g is 0.6 now
    p = cloud.cloudmatrix
    _check_constants(ext, cloud, **_physical(ext, p, g_direct=0.6))
    # and in the Physical model each of its settings counts (the split lobes only in the split
    # model: multiple scattering does not read them)
    counted = [("sample_depth", 0.5)]
    split_only = [("diffuse_g", 0.3), ("diffuse_gain", 1.2)]
    if ext.blender.lighting.multiple_scattering_model() is None:
        counted, split_only = split_only + counted, []
    for name, value in split_only:
        before = _sig(ext, cloud)
        setattr(cloud.cloudmatrix, name, value)
        assert handlers.flush_pending() == {cloud.name: "skipped"}, name
        assert _sig(ext, cloud) == before, name
    for name, value in counted:
        before = _sig(ext, cloud)
        setattr(cloud.cloudmatrix, name, value)
        assert handlers.flush_pending() == {cloud.name: "relit"}, name
        assert _sig(ext, cloud) != before, name
    # sample_depth 0.5 takes the light halfway into each metaball: more than after it (the
    # default, 1: the paper's I_p); with the sun's depth (the shipped model) a sun takes its beam
    # at each centre whatever it says (sample_depth is the sweep's, for point lights)
    assert cloudmatrix_default_depth(ext) == 1.0
    model = ext.blender.lighting.multiple_scattering_model()
    if model is not None and model.sun_depth:
        np.testing.assert_array_equal(h.attr(cloud, "cm_light", 3), split_light)
    else:
        assert h.attr(cloud, "cm_light", 3).sum() > split_light.sum()


def test_the_phase_models_light_differs_by_the_detail_fix_only(ext, ball, monkeypatch):
    """Rayleigh lights with the paper's plain first pass, the split model with the shipped
    preset, whose detail fix (exact mass, own layer) changes the light: with the fix switched
    off in the preset the two give the same light (catches a Rayleigh path that drifts from the
    split one in anything else: pixel size, scale, sample depth, the light's direction)."""
    cloud = ball
    cloud.cloudmatrix.phase_model = "RAYLEIGH"
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    rayleigh = h.attr(cloud, "cm_light", 3).copy()
    preset = ext.cloudmatrix.presets.PHYSICAL_FIRST_PASS
    monkeypatch.setitem(preset, "exact_mass", False)
    monkeypatch.setitem(preset, "own_layer", False)
    monkeypatch.setitem(preset, "forward_fraction", None)  # Eq. 3's forward share (the preset's
    # suns sweep the beam alone)
    monkeypatch.delitem(preset, "multiple_scattering", raising=False)  # the solve changes no
    # cm_light, but its light gradient (beam and sky)
    cloud.cloudmatrix.phase_model = "SPLIT"
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    np.testing.assert_allclose(h.attr(cloud, "cm_light", 3), rayleigh, rtol=1e-5, atol=1e-7)


def test_a_removed_constant_input_is_rebuilt_not_a_crash(ext, ball):
    """A user who deletes or renames one of the group's constant inputs gets the group rebuilt at
    the next relight, not a KeyError in the relight (or in a render's frame handler)."""
    nodes = ext.blender.nodes
    ng = nodes.ensure_group()
    ng.interface.items_tree["Diffuse Gain"].name = "renamed by the user"
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    _check_constants(ext, ball, **_physical(ext, ball.cloudmatrix))


def test_a_group_rebuilt_by_one_clouds_relight_keeps_the_others_constants(ext, ball):
    """The group is shared: rebuilt at one cloud's relight (an input a user renamed), it starts
    every modifier at its defaults; another cloud, not relit, must still get its own constants
    (a frame change that writes nothing must not leave it at the group's defaults)."""
    nodes = ext.blender.nodes
    src = h.add_mesh_sphere(name="Second Ball", radius=1.0, location=(4.0, 0.0, 0.0))
    assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    other = h.cloud_of(src.name)
    assert bpy.ops.cloudmatrix.relight(all_clouds=True) == {"FINISHED"}
    _check_constants(ext, other, **_physical(ext, other.cloudmatrix))
    nodes.ensure_group().interface.items_tree["Diffuse Gain"].name = "renamed by the user"
    bpy.ops.object.select_all(action="DESELECT")
    ball.select_set(True)
    bpy.context.view_layer.objects.active = ball
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}  # this cloud only: the group rebuilt
    _check_constants(ext, ball, **_physical(ext, ball.cloudmatrix))
    _check_constants(ext, other, **_physical(ext, other.cloudmatrix))


def test_bake_holds_the_split_channels_and_follows_the_model(ext, ball, tmp_path):
    cloud = ball
    bake, lighting, nodes = ext.blender.bake, ext.blender.lighting, ext.blender.nodes
    assert bake.FORMAT_VERSION >= 3
    names = {name for name, _ in bake.CHANNELS}
    assert "cm_direct" in names
    assert not names & set(nodes.OBSOLETE_POINT_FLOATS)  # per-cloud constants: not in the files
    scene = bpy.context.scene
    cloud.location, cloud.rotation_euler = (0.3, -0.2, 0.1), (0.2, 0.0, 0.7)  # a moved cloud
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "phase.blend"))
    cloud = bpy.data.objects[cloud.name]
    assert bpy.ops.cloudmatrix.bake(frame_start=1, frame_end=1) == {"FINISHED"}
    live_direct = h.attr(cloud, "cm_direct", 3).copy()
    live_co = h.positions(cloud).copy()
    lighting.forget()
    scene.frame_set(1)
    assert lighting.STATS[cloud.name]["status"] == "baked frame 1"
    np.testing.assert_array_equal(h.attr(cloud, "cm_direct", 3), live_direct)
    # the baked positions are the mesh's own (format 8: in the cloud's space), bit for bit
    np.testing.assert_array_equal(h.positions(cloud), live_co)
    cloud.cloudmatrix.phase_model = "RAYLEIGH"  # another signature: lit live, not from the bake
    scene.frame_set(1)
    assert "baked" not in lighting.STATS[cloud.name]["status"]
    np.testing.assert_array_equal(h.attr(cloud, "cm_direct", 3), 0.0)
    cloud.cloudmatrix.phase_model = "SPLIT"
    scene.frame_set(1)
    assert lighting.STATS[cloud.name]["status"] == "baked frame 1"
    # the constants of a baked frame come from the settings (modifier inputs), not the file
    _check_constants(ext, cloud, **_physical(ext, cloud.cloudmatrix))


def test_old_cache_format_is_reported_and_lit_live(ext, ball, tmp_path):
    """A version-2 file (constants per point, 23 channels) with a matching signature is never read
    as version 3: the frame is lit live and the status says to bake again."""
    cloud = ball
    bake, lighting = ext.blender.bake, ext.blender.lighting
    scene = bpy.context.scene
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "old_cache.blend"))
    cloud = bpy.data.objects[cloud.name]
    assert bpy.ops.cloudmatrix.bake(frame_start=1, frame_end=1) == {"FINISHED"}
    sig = _sig(ext, cloud)
    arrays = lighting.read_cloud(cloud)
    live_light = arrays["cm_light"].copy()
    n = len(arrays["P"])
    # what a version-2 bake wrote: the constants as channels (junk here, to catch a misread)
    old_channels = bake.CHANNELS + [(name, None) for name in OLD_CONSTANT_CHANNELS]
    arrays.update({name: np.full(n, 7.0, np.float32) for name in OLD_CONSTANT_CHANNELS})
    arrays["cm_light"] = np.full((n, 3), 9.0, np.float32)
    h.write_old_bake(bake, cloud, 1, arrays, sig, old_channels, 2)
    assert bake.read_frame(cloud, 1, sig) is None
    lighting.forget()
    scene.frame_set(1)
    status = lighting.STATS[cloud.name]["status"]
    assert "cache format 2" in status and "bake again" in status, status
    np.testing.assert_allclose(h.attr(cloud, "cm_light", 3), live_light, rtol=1e-6)
    assert bpy.ops.cloudmatrix.bake(frame_start=1, frame_end=1) == {"FINISHED"}  # re-baked
    lighting.forget()
    scene.frame_set(1)
    assert lighting.STATS[cloud.name]["status"] == "baked frame 1"


#: the per-point constant channels of bake format 2
OLD_CONSTANT_CHANNELS = (
    "cm_albedo", "cm_phase", "cm_split", "cm_g_direct", "cm_g_diffuse", "cm_diffuse_gain"
)


def _attribute_names(mat):
    return {
        n.attribute_name for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeAttribute"
    }


#: what the version-13 shader reads that version 11 did not (the colours the group computes)
NEW_ATTRS = {"cm_pack_colour", "cm_pack_beam_colour"}


def test_material_fits_eevee_uniform_attribute_limit(ext, fresh_scene):
    """EEVEE gives a material at most 8 instancer (uniform) attributes (GPU_MAX_UNIFORM_ATTR);
    beyond that it renders wrong. The shader reads per instance the colour, the beam colour and
    the peak colour the group computed (the shading formula runs once per billboard, in the
    group), the light pack (the beam's gradient with multiple scattering, the near-faded tau),
    the light's gradient and the peak's; of the shape mesh (GEOMETRY) only its quad
    coordinates."""
    nodes = ext.blender.nodes
    mat = nodes.ensure_material()
    reads = {(n.attribute_name, n.attribute_type) for n in mat.node_tree.nodes
             if n.bl_idname == "ShaderNodeAttribute"}
    inst = {name for name, kind in reads if kind == "INSTANCER"}
    assert len(inst) <= 8, inst
    assert inst == {nodes.COLOUR_PACK, nodes.BEAM_PACK, nodes.PEAK_PACK, nodes.LIGHT_PACK,
                    "cm_light_grad", "cm_peak_grad"}, inst
    assert {name for name, kind in reads if kind == "GEOMETRY"} == {"cm_uv"}
    assert set(nodes.INSTANCE_VECTORS) | set(nodes.PACKED_VECTORS) == set(nodes.POINT_VECTORS)
    # every constant is an input of the group (its formula reads them there)
    ng = nodes.ensure_group()
    inputs = [i.name for i in ng.interface.items_tree if i.in_out == "INPUT"]
    assert inputs == ["Geometry"] + [label for _name, label, _default in nodes.CLOUD_CONSTANTS] + [
        label for label, _type in nodes.VIEW_INPUTS] + [nodes.INSTANCED_INPUT] + [
        label for label, _type in nodes.CULL_INPUTS]  # and the view of a baked frame's packs,
    # whether renders draw the billboards instanced, and the view of the culled billboards
    # the realized billboards' material (renders) reads the colours and the optical depth from
    # the mesh's points, and the terms linear across a billboard that the group stored on its
    # vertices (a realized mesh has no instance transform)
    realized = nodes.ensure_material(realized=True)
    reads = {(n.attribute_name, n.attribute_type) for n in realized.node_tree.nodes
             if n.bl_idname == "ShaderNodeAttribute"}
    assert {kind for _name, kind in reads} == {"GEOMETRY"}, reads
    assert {name for name, _kind in reads} == {*nodes.COLOUR_PACKS, nodes.LIGHT_PACK,
                                               *nodes.FRAGMENT_PACKS}, reads


def test_old_material_is_upgraded_on_load(ext, ball, tmp_path):
    """A material of version 1 (the Rayleigh-only shader, no split attributes) in a saved file is
    rebuilt in place when the file is opened, and not duplicated."""
    nodes = ext.blender.nodes
    ng = nodes.ensure_group()
    mat = nodes.ensure_material()
    assert nodes.VERSION >= 2 and NEW_ATTRS <= _attribute_names(mat)
    for node in list(mat.node_tree.nodes):  # make it look like version 1
        if node.bl_idname == "ShaderNodeAttribute" and node.attribute_name in NEW_ATTRS:
            mat.node_tree.nodes.remove(node)
    cloud = bpy.data.objects["Ball Cloud"]
    cloud.cloudmatrix.phase_model = "RAYLEIGH"
    cloud.cloudmatrix.optics_version = 0  # a cloud from before Density and Color, too
    cloud.cloudmatrix.albedo = 0.5
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    mat[nodes.VERSION_KEY] = 1
    ng[nodes.VERSION_KEY] = 1
    assert not NEW_ATTRS & _attribute_names(mat)
    # a group from before the constants were modifier inputs: no such sockets, constants per point
    for item in [i for i in ng.interface.items_tree if i.name != "Geometry"]:
        ng.interface.remove(item)
    for name in nodes.OBSOLETE_POINT_FLOATS:
        cloud.data.attributes.new(name, "FLOAT", "POINT")
    blend = tmp_path / "old.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    bpy.ops.wm.open_mainfile(filepath=str(blend))  # load_post upgrades
    mats = [m for m in bpy.data.materials if m.get(nodes.TAG) == "billboard_material"]
    assert len(mats) == 1
    mat = mats[0]
    assert mat[nodes.VERSION_KEY] == nodes.VERSION
    assert NEW_ATTRS <= _attribute_names(mat)
    ng = [g for g in bpy.data.node_groups if g.get(nodes.TAG) == "billboard_group"]
    assert len(ng) == 1 and ng[0][nodes.VERSION_KEY] == nodes.VERSION
    cloud = bpy.data.objects["Ball Cloud"]
    assert cloud.data.materials[0] == mat
    # load_post gave the upgraded modifier the cloud's constants, not the sockets' defaults
    kw = {"split": 0.0, "phase": cloud.cloudmatrix.phase_weight, "g_direct": 0.0,
          "g_diffuse": 0.0, "gain": 0.0}
    _check_constants(ext, cloud, mesh_clean=False, **kw)
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}  # the next write drops the old attributes
    _check_constants(ext, cloud, **kw)


def cloudmatrix_default_depth(ext) -> float:
    return ext.blender.properties.SPLIT_SAMPLE_DEPTH
