"""The Physical model with multiple scattering in the add-on (issue 14): a relight writes the
per-point terms, the billboard material renders the core's model (EEVEE against cm.composite of
the same metaballs), a bake holds the terms and one of the older format is never misread, and a
saved file reopens to the same image.

The model is the first-pass preset's (``cm.presets.PHYSICAL_FIRST_PASS['multiple_scattering']``);
the ``ms_cloud`` fixture adds the solve (its defaults) to the split model's first pass when the
preset is still the split model, as s1's flip does, so these tests run on either preset."""

from __future__ import annotations

import math

import bl_helpers as h
import bpy
import numpy as np
import pytest
from test_render import _compare, _core_camera, _expected_image, cloud_scene  # noqa: F401


@pytest.fixture
def ms_cloud(ext, cloud_scene, monkeypatch):  # noqa: F811
    preset = ext.cloudmatrix.presets.PHYSICAL_FIRST_PASS
    if preset.get("multiple_scattering") is None:
        model = ext.cloudmatrix.multiple_scattering.MultipleScattering()
        monkeypatch.setitem(preset, "multiple_scattering", model)
    scene, cloud = cloud_scene
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    return scene, cloud


def _core_result(ext, cloud, scene, split=False):
    """(metaballs, first pass) of the core for the cloud's current sample, as the add-on lights
    it (lighting.first_pass_inputs), independent of the attributes it wrote; ``split``: the
    split model's first pass instead (the unscattered beam, no solve)."""
    lighting, sources = ext.blender.lighting, ext.blender.sources
    dg = bpy.context.evaluated_depsgraph_get()
    smp = sources.sample(cloud.cloudmatrix, dg, scene.frame_current)
    mb, kwargs = lighting.first_pass_inputs(cloud.cloudmatrix, smp)
    if split:
        kwargs = dict(kwargs)
        kwargs.pop("multiple_scattering")
    lights, _ = lighting.gather_lights(scene, dg)
    ambient, _ = lighting.gather_ambient(scene)
    return mb, ext.cloudmatrix.first_pass(mb, lights, ambient=ambient, **kwargs)


def test_relight_writes_the_multiple_scattering_terms(ext, ms_cloud):
    """The mesh gets the core's cm_beam_extra, cm_scattered, cm_scattered_flux (tinted like the
    light), and the shader's constants say multiple scattering (catches a relight that leaves
    the terms at zeros or the model constant at the split model)."""
    scene, cloud = ms_cloud
    mb, res = _core_result(ext, cloud, scene)
    pa = ext.cloudmatrix.point_attributes(res, mb)
    tint = ext.blender.lighting.cloud_tint(cloud.cloudmatrix)
    for name, want in (("cm_beam_extra", pa.beam_extra * tint),
                       ("cm_scattered", pa.scattered * tint),
                       ("cm_scattered_flux", pa.scattered_flux),
                       ("cm_beam_grad", pa.beam_grad),
                       ("cm_peak_grad", pa.peak_grad)):
        got = h.attr(cloud, name, 3)
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-7, err_msg=name)
    assert h.attr(cloud, "cm_scattered", 3).min() >= 0
    assert h.attr(cloud, "cm_scattered", 3).max() > 0
    flux = np.linalg.norm(h.attr(cloud, "cm_scattered_flux", 3), axis=1)
    assert flux.max() > 0.01 and flux.max() <= 1.0 + 1e-5, flux.max()  # flux / fluence <= 1
    shader = h.shader_inputs(cloud)
    model = ext.cloudmatrix.presets.PHYSICAL_FIRST_PASS["multiple_scattering"]
    np.testing.assert_array_equal(shader["cm_multiple"], 1.0)
    np.testing.assert_allclose(shader["cm_peak_g"], model.peak_g, rtol=1e-6)
    np.testing.assert_allclose(shader["cm_g_direct"], cloud.cloudmatrix.direct_g, rtol=1e-6)
    assert np.abs(pa.beam_grad).max() > 0  # the beam's own ramp (docs/evaluation.md item 11)
    # packed unchanged (cm_beam_grad in LIGHT_PACK's RGB: this model's formula reads no cm_light;
    # cm_peak_grad on the instances as it is)
    for name in MS_TERMS:
        np.testing.assert_allclose(shader[name], h.attr(cloud, name, 3), rtol=1e-6, atol=1e-9)


def _core_image(ext, cloud, scene, phase, split=False):
    mb, res = _core_result(ext, cloud, scene, split)
    return ext.cloudmatrix.composite(mb, res, _core_camera(scene), phase=phase)


def test_eevee_renders_the_cores_multiple_scattering(ext, ms_cloud, tmp_path):
    """EEVEE's billboards match cm.composite's image of the same metaballs with the model's
    pass two (the shader's formula, packs and flux_e end to end), and not the split model's
    image (so the match is no accident of the two models agreeing here)."""
    scene, cloud = ms_cloud
    h.setup_render(scene, "BLENDER_EEVEE", samples=1, res=(64, 48))
    img = h.render_still(scene, tmp_path / "ms.exr")
    _compare(img, _expected_image(cloud, scene), tol_mean=0.005, tol_alpha=0.02)
    p = cloud.cloudmatrix
    model = ext.cloudmatrix.presets.PHYSICAL_FIRST_PASS["multiple_scattering"]
    phase = ext.cloudmatrix.MultipleScatteringPhase(g=p.direct_g, peak_g=model.peak_g)
    ref = _core_image(ext, cloud, scene, phase)
    _compare(img, ref, tol_mean=0.005, tol_alpha=0.02)
    split = _core_image(ext, cloud, scene,
                        ext.cloudmatrix.SplitPhase(p.direct_g, p.diffuse_g, p.diffuse_gain),
                        split=True)
    dense = ref[..., 3] > 0.5
    to_ms, to_split = (np.abs(img - r)[dense, :3].mean() for r in (ref, split))
    assert to_ms < 0.3 * to_split, (to_ms, to_split)
    # the beam's and the peak's own ramps reach the material (docs/evaluation.md items 11, 17):
    # EEVEE is nearer the core's three ramps than the one ramp shipped before (the beam and its
    # peak ramped with light_grad): measured 0.00042 against 0.00122 with nodes 21 (ramping only
    # the beam with light_grad, the peak keeping its own, scored 0.00044: too close to test)
    mb, res = _core_result(ext, cloud, scene)
    light_grad = ext.cloudmatrix.point_attributes(res, mb).light_grad
    one = ext.cloudmatrix.composite(mb, res, _core_camera(scene), phase=phase,
                                    beam_gradients=light_grad, peak_gradients=light_grad)
    to_one = np.abs(img - one)[dense, :3].mean()
    assert to_ms < 0.8 * to_one, (to_ms, to_one)


def test_bake_holds_the_terms(ext, ms_cloud, tmp_path):
    """A baked frame gives back the multiple-scattering terms and the packs the group made of
    them (the peak colour's too; catches channels or a pack left out of the bake: zeros after
    a read)."""
    scene, cloud = ms_cloud
    lighting, nodes = ext.blender.lighting, ext.blender.nodes
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "ms_bake.blend"))
    cloud = bpy.data.objects[cloud.name]
    assert bpy.ops.cloudmatrix.bake(frame_start=1, frame_end=1) == {"FINISHED"}
    live = {name: h.attr(cloud, name, 3).copy() for name in MS_TERMS}
    packs = {name: h.instance_attr(cloud, name, 4).copy() for name in nodes.PACKS}
    assert np.abs(packs[nodes.PEAK_PACK][:, :3]).max() > 0
    for name in ("cm_scattered", "cm_peak_grad"):
        cloud.data.attributes.remove(cloud.data.attributes[name])
    lighting.forget()
    scene.frame_set(1)
    assert lighting.STATS[cloud.name]["status"] == "baked frame 1"
    for name in MS_TERMS:
        np.testing.assert_array_equal(h.attr(cloud, name, 3), live[name], err_msg=name)
    for name, value in packs.items():  # kept as baked (the view is the bake's)
        np.testing.assert_array_equal(cloud_pack(cloud, name), value, err_msg=name)
        np.testing.assert_array_equal(h.instance_attr(cloud, name, 4), value, err_msg=name)


def cloud_pack(cloud, name) -> np.ndarray:
    """The pack ``name`` (N, 4) on the cloud's mesh (a baked frame's, as read back)."""
    out = np.zeros(4 * len(cloud.data.vertices), np.float32)
    cloud.data.attributes[name].data.foreach_get("color", out)
    return out.reshape(-1, 4)


MS_TERMS = ("cm_beam_extra", "cm_scattered", "cm_scattered_flux", "cm_beam_grad", "cm_peak_grad")


def test_cache_of_format_4_is_reported_and_lit_live(ext, cloud_scene, tmp_path):  # noqa: F811
    """A version-4 bake (no multiple-scattering channels) with a matching signature is never
    read as version 5 (which would leave the terms at zeros, or junk): the frame is lit live and
    the status says to bake again. Junk in the old file's light catches a misread."""
    scene, cloud = cloud_scene
    bake, lighting = ext.blender.bake, ext.blender.lighting
    assert bake.FORMAT_VERSION >= 5
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "old_cache.blend"))
    cloud = bpy.data.objects[cloud.name]
    sig = lighting.frame_signature(cloud, scene, None)[2]
    arrays = lighting.read_cloud(cloud)
    live = {name: arrays[name].copy() for name in ("cm_light", "cm_light_grad")}
    arrays["cm_light"] = np.full_like(arrays["cm_light"], 9.0)
    old_channels = [c for c in bake.CHANNELS if c[0] not in MS_TERMS]
    h.write_old_bake(bake, cloud, 1, arrays, sig, old_channels, 4)
    cloud.cloudmatrix.baked_start, cloud.cloudmatrix.baked_end = 1, 1
    assert bake.read_frame(cloud, 1, sig) is None
    lighting.forget()
    scene.frame_set(1)
    status = lighting.STATS[cloud.name]["status"]
    assert "cache format 4" in status and "bake again" in status, status
    for name, value in live.items():
        np.testing.assert_allclose(h.attr(cloud, name, 3), value, rtol=1e-5, atol=1e-7)


def test_saved_file_reopens_to_the_same_image(ext, ms_cloud, tmp_path):
    """Save, reopen, render: the same attributes and packs before the render, the same pixels
    after it (the packs, constants and terms are all in the file or rebuilt from it; catches a
    modifier input or attribute that does not survive)."""
    scene, cloud = ms_cloud
    h.setup_render(scene, "BLENDER_EEVEE", samples=1, res=(48, 36))
    before = h.render_still(scene, tmp_path / "before.exr")
    nodes = ext.blender.nodes
    name = cloud.name
    vectors = {v: h.attr(cloud, v, 3).copy() for v in nodes.POINT_VECTORS}
    packs = {p: h.instance_attr(cloud, p, 4).copy() for p in nodes.PACKS}
    blend = tmp_path / "ms.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    cloud = bpy.data.objects[name]
    for v, value in vectors.items():
        np.testing.assert_array_equal(h.attr(cloud, v, 3), value, err_msg=v)
    for p, value in packs.items():
        np.testing.assert_array_equal(h.instance_attr(cloud, p, 4), value, err_msg=p)
    after = h.render_still(bpy.context.scene, tmp_path / "after.exr")
    assert before[..., 3].sum() > 20
    np.testing.assert_allclose(after, before, atol=1e-6)
    assert math.isfinite(float(after.sum()))


def _blobs_cloud(name, offsets, budget):
    """h.add_metaball's three elements at each offset, in one metaball source, converted and
    relit at a fixed budget."""
    data = bpy.data.metaballs.new(name)
    for off in offsets:
        for co, r in (((0, 0, 0), 2.0), ((1.5, 0, 0), 1.5), ((-1.2, 0.5, 0.3), 1.2)):
            el = data.elements.new()
            el.co = np.add(co, off)
            el.radius = r
    src = bpy.data.objects.new(name, data)
    bpy.context.scene.collection.objects.link(src)
    src.hide_render = True
    assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    cloud = h.cloud_of(name)
    cloud.cloudmatrix.budget_mode = "FIXED"
    cloud.cloudmatrix.budget = budget
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    return cloud


def test_cloud_in_a_cloudscape_scatters_as_it_does_alone(ext, fresh_scene, monkeypatch):
    """A metaball cloud and its copy 40 units away in one source, made and lit with the add-on's
    operators (the sun high: neither shades the other): the scattered light the relight writes on
    each copy is the core's for that copy's metaballs alone (the solve gives each separate cloud
    its own grid, issue 13); with one grid over the pair (max_pieces=1, the model before) its
    cells are several times larger and the scattered light moves by far more than that
    tolerance (7.5 % with make_grid's thin-axis rule; catches the pieces lost between the add-on
    and the core)."""
    scene = fresh_scene
    h.add_sun(rotation=h.sun_from((0.3, -0.2, 1)))
    pair = _blobs_cloud("Pair", [(0, 0, 0), (40, 0, 0)], 600)
    mb, res = _core_result(ext, pair, scene)
    assert len(res.scattering[0].pieces) == 2
    left = mb.centers[:, 0] < 20
    assert 0.4 < left.mean() < 0.6
    tint = ext.blender.lighting.cloud_tint(pair.cloudmatrix)
    lighting = ext.blender.lighting
    dg = bpy.context.evaluated_depsgraph_get()
    smp = ext.blender.sources.sample(pair.cloudmatrix, dg, scene.frame_current)
    kwargs = lighting.first_pass_inputs(pair.cloudmatrix, smp)[1]
    lights, _ = lighting.gather_lights(scene, dg)
    ambient, _ = lighting.gather_ambient(scene)
    scattered = h.attr(pair, "cm_scattered", 3)
    for side in (left, ~left):
        alone = mb.subset(side)
        res = ext.cloudmatrix.first_pass(alone, lights, ambient=ambient, **kwargs)
        want = ext.cloudmatrix.point_attributes(res, alone).scattered * tint
        assert want.mean() > 0
        np.testing.assert_allclose(scattered[side], want, rtol=1e-5, atol=1e-8)
    preset = ext.cloudmatrix.presets.PHYSICAL_FIRST_PASS
    one = ext.cloudmatrix.multiple_scattering.MultipleScattering(max_pieces=1)
    monkeypatch.setitem(preset, "multiple_scattering", one)
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}  # the active object: the pair's cloud
    before = h.attr(pair, "cm_scattered", 3)[left].mean() / scattered[left].mean()
    assert abs(before - 1) > 0.03, before


def _set_instanced(ext, cloud, value: bool) -> None:
    nodes = ext.blender.nodes
    mod = cloud.modifiers[nodes.MODIFIER_NAME]
    mod[mod.node_group.interface.items_tree[nodes.INSTANCED_INPUT].identifier] = value
    cloud.update_tag()
    bpy.context.view_layer.update()


def _set_vectors(cloud, name, values) -> None:
    """The mesh's point vector ``name`` set to ``values`` (N, 3), as an edit of the written
    attributes (the cloud not relit)."""
    cloud.data.attributes[name].data.foreach_set("vector", np.ascontiguousarray(
        values, np.float32).ravel())
    cloud.data.update()
    bpy.context.view_layer.update()


#: the peak's own gradient, the beam's plus this across the image (1 / world units x the radius)
PEAK_TILT = (1.6, 0.0, 0.9)


@pytest.fixture
def peak_cloud(ext, ms_cloud):
    """The multiple-scattering cloud seen against the sun (its forward peak a good share of the
    light), relit at the render's size with the add-on's operators, then its cm_peak_grad made
    unlike cm_beam_grad (the beam's plus PEAK_TILT / radius: the core's two are one until the
    peak's depth has its own ramp, issue 14), the cloud not relit: whatever the core makes of
    the peak's gradient, the material must ramp the peak with the one written."""
    scene, cloud = ms_cloud
    h.look_at(scene.camera, location=(-5.0, 6.0, -3.0))  # the sun is at (1, -1, 1)
    h.setup_render(scene, "BLENDER_EEVEE", samples=1, res=(64, 48))
    cloud.cloudmatrix.live = False
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    beam = h.attr(cloud, "cm_beam_grad", 3).astype(np.float64)
    radius = h.attr(cloud, "cm_radius").astype(np.float64)
    _set_vectors(cloud, "cm_peak_grad", beam + np.multiply(PEAK_TILT, 1.0 / radius[:, None]))
    return scene, cloud


@pytest.mark.parametrize("instanced", [False, True], ids=["realized", "instanced"])
def test_material_ramps_the_peak_with_its_own_gradient(ext, peak_cloud, tmp_path, instanced):
    """EEVEE (realized, as renders draw, and instanced, as the viewport draws) matches
    cm.composite of the cloud's attributes with the peak colour ramped by cm_peak_grad, and is
    far from the same image with the peak ramped by cm_beam_grad or not ramped: catches a
    material (or the realized mesh's FRAG_PEAK) that ramps the peak with the beam's gradient,
    with none, or drops the peak colour."""
    scene, cloud = peak_cloud
    peak_grad = h.attr(cloud, "cm_peak_grad", 3).copy()
    _set_instanced(ext, cloud, instanced)
    img = h.render_still(scene, tmp_path / "peak.exr")
    np.testing.assert_array_equal(h.attr(cloud, "cm_peak_grad", 3), peak_grad)  # not relit
    ref = _expected_image(cloud, scene)
    _compare(img, ref, tol_mean=0.005, tol_alpha=0.02)
    peak = h.instance_attr(cloud, ext.blender.nodes.PEAK_PACK, 4)[:, :3]
    colours = h.instance_attr(cloud, ext.blender.nodes.COLOUR_PACK, 4)[:, :3]
    assert peak.sum() > 0.05 * colours.sum(), (peak.sum(), colours.sum())  # (measured 0.12)
    dense = ref[..., 3] > 0.2
    to_ref = np.abs(img - ref)[dense, :3].mean()
    shader = h.shader_inputs(cloud)
    for wrong in (shader["cm_beam_grad"], np.zeros_like(peak_grad)):
        other = _expected_image(cloud, scene, peak_gradients=wrong)
        to_other = np.abs(img - other)[dense, :3].mean()
        assert to_ref < 0.25 * to_other, (to_ref, to_other)  # measured 0.07, 0.04


def test_old_format_cache_without_the_peak_is_reported_and_lit_live(ext, ms_cloud, tmp_path):
    """A format-12 bake (no cm_peak_grad channel) with a matching signature is never read as
    format 13 (which would leave the peak's gradient at zeros, or junk): the frame is lit live
    (cm_peak_grad and the packs the relight's) and the status says to bake again."""
    scene, cloud = ms_cloud
    bake, lighting, nodes = ext.blender.bake, ext.blender.lighting, ext.blender.nodes
    assert bake.FORMAT_VERSION == 13
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "format12.blend"))
    cloud = bpy.data.objects[cloud.name]
    sig = lighting.frame_signature(cloud, scene, None)[2]
    arrays = lighting.read_cloud(cloud)
    live = {name: arrays[name].copy() for name in MS_TERMS}
    packs = {name: h.instance_attr(cloud, name, 4).copy() for name in nodes.PACKS}
    assert np.abs(live["cm_peak_grad"]).max() > 0
    for name in MS_TERMS:
        arrays[name] = np.full_like(arrays[name], 9.0)  # junk a misread would show
    old_channels = [c for c in bake.CHANNELS if c[0] != "cm_peak_grad"]
    h.write_old_bake(bake, cloud, 1, arrays, sig, old_channels, 12)
    cloud.cloudmatrix.baked_start, cloud.cloudmatrix.baked_end = 1, 1
    assert bake.read_frame(cloud, 1, sig) is None
    lighting.forget()
    scene.frame_set(1)
    status = lighting.STATS[cloud.name]["status"]
    assert "cache format 12" in status and "bake again" in status, status
    for name, value in live.items():
        np.testing.assert_allclose(h.attr(cloud, name, 3), value, rtol=1e-5, atol=1e-7,
                                   err_msg=name)
    for name, value in packs.items():
        np.testing.assert_allclose(h.instance_attr(cloud, name, 4), value, rtol=1e-5, atol=1e-7,
                                   err_msg=name)
