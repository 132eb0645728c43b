"""Renders: the billboard shader against the core's CPU compositor (Cycles and EEVEE), per-frame
lighting in an animation render, and save / reopen / render giving the same pixels."""

from __future__ import annotations

import dataclasses
import math
import os
import subprocess
import sys
import textwrap

import bl_helpers as h
import bpy
import numpy as np
import pytest
from conftest import EXT_MODULE

import cloudmatrix as cm
from cloudmatrix import shading


def _core_camera(scene):
    cam = scene.camera
    m = np.array(cam.matrix_world)
    pos = m[:3, 3]
    r = scene.render
    return cm.Camera(
        pos,
        pos - m[:3, 2],
        up=m[:3, 1],
        fov_deg=math.degrees(cam.data.angle),
        width=r.resolution_x,
        height=r.resolution_y,
    )


def _expected_image(cloud, scene, peak_gradients=None):
    """What the billboards should look like, from the cloud's attributes and the core compositor,
    shaded by the core's steps of the shading formula (cloudmatrix.shading) that the material's
    nodes were generated from: catches a step translated wrongly into nodes (a swapped operand,
    a wrong socket, a constant lost) and an attribute that does not reach the shader; the light
    across each billboard from the written cm_light_grad (the beam's with cm_beam_grad, its
    forward peak's with cm_peak_grad, or ``peak_gradients`` (N, 3) where given: a wrong one for
    a test to tell apart)."""
    p = h.positions(cloud).astype(np.float64)
    radius = h.attr(cloud, "cm_radius").astype(np.float64)
    tau = h.attr(cloud, "cm_tau").astype(np.float64)
    # what the shader reads: the node group's packs of the per-point attributes and the per-cloud
    # constants (modifier inputs)
    shader = h.shader_inputs(cloud)
    for name in sys.modules[EXT_MODULE + ".blender.nodes"].POINT_VECTORS:  # packed unchanged
        if name in shader:  # LIGHT_PACK holds cm_light or (multiple scattering) cm_beam_grad
            np.testing.assert_allclose(shader[name], h.attr(cloud, name, 3), rtol=1e-6,
                                       atol=1e-12, err_msg=name)
    # the node group fades billboards near the camera (its own rule: the extension's core)
    fade = sys.modules[EXT_MODULE + ".cloudmatrix.composite"].near_fade(
        np.linalg.norm(p - _core_camera(scene).position, axis=1), radius)
    # the node group computes the fade in float32 (measured up to 4e-6 relative)
    np.testing.assert_allclose(shader["cm_tau"], tau * fade, rtol=2e-5, atol=1e-9)
    albedo = shader["cm_albedo"]
    density = tau / (0.5 * radius * math.sqrt(2 * math.pi))
    mb = cm.Metaballs(p, radius, density=density, albedo=albedo)
    cam = _core_camera(scene)
    colour, beam, peak = _check_colours(cloud, scene, shader)
    res = cm.first_pass(mb, [cm.DirectionalLight()])  # only its length is used with colours=
    # the light across each billboard from the gradients the add-on wrote (cm_light_grad; the
    # multiple-scattering model's beam part with cm_beam_grad, the shader's LIGHT_PACK RGB, its
    # forward peak with cm_peak_grad, read on the instances)
    grads = h.attr(cloud, "cm_light_grad", 3)
    beam_grads = shader.get("cm_beam_grad", np.zeros_like(grads))
    if "cm_beam_grad" in shader:
        np.testing.assert_allclose(beam_grads, h.attr(cloud, "cm_beam_grad", 3), rtol=1e-6,
                                   atol=1e-9)
    np.testing.assert_array_equal(shader["cm_peak_grad"], h.attr(cloud, "cm_peak_grad", 3))
    if peak_gradients is None:
        peak_gradients = shader["cm_peak_grad"]
    return cm.composite(mb, res, cam, colours=colour.astype(np.float32), gradients=grads,
                        beam_colours=beam.astype(np.float32), beam_gradients=beam_grads,
                        peak_colours=peak.astype(np.float32), peak_gradients=peak_gradients)


def _check_colours(cloud, scene, shader):
    """The core's (colour, beam colour, peak colour) of each billboard from ``shader`` (the
    shading's inputs, h.shader_inputs), checked against the three the group stored on the
    instances (nodes 13: the
    formula toward the eye from the point's centre, evaluated in the group; nodes 14: the
    cloud's model's steps alone); and the instances carry nothing the material does not read."""
    p = h.positions(cloud).astype(np.float64)
    to_eye = _core_camera(scene).position - p
    to_eye /= np.linalg.norm(to_eye, axis=1)[:, None]
    cos = np.einsum("ij,ij->i", shader["cm_light_dir"], to_eye)
    flux = shader["cm_scattered_flux"]
    values = {"cos": cos, "flux_e": np.einsum("ij,ij->i", flux, to_eye),
              "flux_mu": np.linalg.norm(flux, axis=1), "rayleigh_weight": shader["cm_phase"]}
    values.update({name[3:]: shader[name] for name in (
        "cm_direct", "cm_beam_extra", "cm_scattered", "cm_split", "cm_multiple",
        "cm_g_direct", "cm_g_diffuse", "cm_diffuse_gain", "cm_peak_g")})
    values["light"] = shader.get("cm_light", h.attr(cloud, "cm_light", 3))
    lit, beam_lit, peak_lit = shading.phase_terms(values)
    terms = shading.finish_terms(lit, beam_lit, peak_lit, shader["cm_ambient"],
                                 shader["cm_albedo"])
    nodes = sys.modules[EXT_MODULE + ".blender.nodes"]
    for pack, expected in zip(nodes.COLOUR_PACKS, terms, strict=True):
        stored = h.instance_attr(cloud, pack, 4)
        np.testing.assert_allclose(stored[:, :3], expected, rtol=2e-4, atol=1e-6, err_msg=pack)
    dg = bpy.context.evaluated_depsgraph_get()
    geometry = cloud.evaluated_get(dg).evaluated_geometry()
    carried = set(geometry.instances_pointcloud().attributes.keys())
    assert not carried & set(nodes.UNREAD_ON_INSTANCES), carried
    return terms


def test_blended_model_inputs_run_the_whole_formula(ext, cloud_scene):
    """Split Phase and Multiple Scattering inputs other than 0 and 1 (a user's edit of the
    modifier) blend the models as the core's formula does: the group's switch takes the whole
    formula there, and each model's own steps for 0 and 1 (the relit cloud, checked too)."""
    scene, cloud = cloud_scene
    _check_colours(cloud, scene, h.shader_inputs(cloud))
    nodes = ext.blender.nodes
    mod = cloud.modifiers[nodes.MODIFIER_NAME]
    items = mod.node_group.interface.items_tree
    for label, value in (("Split Phase", 0.5), ("Multiple Scattering", 0.25),
                         ("Rayleigh Phase", 0.7), ("Diffuse Gain", 0.8)):
        mod[items[label].identifier] = value
    cloud.update_tag()
    bpy.context.view_layer.update()
    shader = h.shader_inputs(cloud)
    assert shader["cm_split"][0] == 0.5 and shader["cm_multiple"][0] == 0.25
    _colour, beam, _peak = _check_colours(cloud, scene, shader)
    assert np.abs(beam).max() > 0  # the multiple-scattering model's share
    for label, value in (("Split Phase", 0.0), ("Multiple Scattering", 0.0)):  # Rayleigh's
        mod[items[label].identifier] = value
    cloud.update_tag()
    bpy.context.view_layer.update()
    _check_colours(cloud, scene, h.shader_inputs(cloud))


@pytest.fixture
def cloud_scene(ext, fresh_scene):
    scene = fresh_scene
    h.add_sun(rotation=h.sun_from((1, -1, 1)))
    h.look_at(scene.camera, location=(0, -9, 0))
    src = h.add_metaball()
    src.hide_render = True  # the source renders as itself; only the billboards are compared
    assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    cloud = h.cloud_of(src.name)
    cloud.cloudmatrix.budget_mode = "FIXED"
    cloud.cloudmatrix.budget = 300
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    return scene, cloud


def _compare(img, ref, tol_mean, tol_alpha):
    assert img.shape == ref.shape
    a, b = img[..., 3], ref[..., 3]
    assert b.sum() > 50, "the reference shows no cloud"
    assert abs(a.sum() - b.sum()) / b.sum() < tol_alpha, (a.sum(), b.sum())
    err = np.abs(img - ref).mean()
    assert err < tol_mean, err
    # colour where the cloud is: same brightness to a few percent
    mask = b > 0.5
    rel = img[mask, :3].mean() / ref[mask, :3].mean()
    assert abs(rel - 1) < 0.05, rel


def _set_model(cloud, model):
    if cloud.cloudmatrix.phase_model != model:
        cloud.cloudmatrix.phase_model = model
        assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}


def test_billboards_are_parallel_to_the_image_plane_each_in_its_own(cloud_scene):
    """Every billboard's normal is the camera's view axis (in world space, the cloud object
    turned), and no two lie in one plane. Billboards that each faced the camera's position
    crossed one another, and Cycles, which composites fragments in true depth order, drew the
    multiple-scattering model 6.1 % brighter than the core's centre-sorted splats; parallel
    billboards of a fill's lattice in one plane lost a third of Cycles' opacity (holes)."""
    scene, cloud = cloud_scene
    view_axis = np.array(scene.camera.matrix_world)[:3, 2]
    normals, centres = _instance_axes(cloud)
    assert len(centres) == len(cloud.data.vertices)
    # the fill's lattice has rows of points at one depth here (the camera looks along -y)
    assert np.diff(np.sort(h.positions(cloud)[:, 1])).min() == 0.0
    depth = np.sort(centres @ view_axis)
    assert np.diff(depth).min() > 1e-5 * h.attr(cloud, "cm_radius").min(), np.diff(depth).min()
    cloud.rotation_euler = (0.3, -0.2, 0.9)  # the normals in world space, the object turned
    bpy.context.view_layer.update()
    normals, _ = _instance_axes(cloud)
    np.testing.assert_allclose(normals, np.tile(view_axis, (len(normals), 1)), atol=1e-5)


def _instance_axes(cloud):
    """The evaluated billboards' world normals (their +Z) and centres, (N, 3) each."""
    dg = bpy.context.evaluated_depsgraph_get()
    normals, centres = [], []
    for inst in dg.object_instances:
        if inst.is_instance and inst.parent and inst.parent.original == cloud:
            m = np.array(inst.matrix_world)
            normals.append(m[:3, 2] / np.linalg.norm(m[:3, 2]))
            centres.append(m[:3, 3])
    return np.asarray(normals), np.asarray(centres)


@pytest.mark.parametrize("model", ["SPLIT", "RAYLEIGH"])
def test_cycles_matches_core_compositor(cloud_scene, tmp_path, model):
    scene, cloud = cloud_scene
    _set_model(cloud, model)
    h.setup_render(scene, "CYCLES", samples=16, res=(64, 48))
    scene.cycles.filter_width = 0.01
    img = h.render_still(scene, tmp_path / "cycles.exr")
    _compare(img, _expected_image(cloud, scene), tol_mean=0.005, tol_alpha=0.02)


@pytest.mark.parametrize("model", ["SPLIT", "RAYLEIGH"])
def test_eevee_matches_core_compositor(cloud_scene, tmp_path, model):
    scene, cloud = cloud_scene
    _set_model(cloud, model)
    h.setup_render(scene, "BLENDER_EEVEE", samples=1, res=(64, 48))
    img = h.render_still(scene, tmp_path / "eevee.exr")
    _compare(img, _expected_image(cloud, scene), tol_mean=0.005, tol_alpha=0.02)


def _grid_arrays(x, y, z, radius, tau, light):
    """Write-ready cloud arrays: billboards on the grid x * y * z, all of one radius, peak
    optical depth and light (no gradient, straight-down light)."""
    p = np.stack(np.meshgrid(x, y, z, indexing="ij"), -1).reshape(-1, 3)
    n = len(p)
    rgb = np.full((n, 3), light, np.float32)
    return {"P": p, "cm_radius": np.full(n, radius), "cm_tau": np.full(n, tau), "cm_light": rgb,
            "cm_direct": 0.5 * rgb, "cm_light_dir": np.tile([0.0, 0.0, -1.0], (n, 1)),
            "cm_ambient": 0.1 * rgb, "cm_light_grad": np.zeros((n, 3)),
            "cm_beam_extra": np.zeros((n, 3)), "cm_scattered": np.zeros((n, 3)),
            "cm_scattered_flux": np.zeros((n, 3)), "cm_beam_grad": np.zeros((n, 3)),
            "cm_peak_grad": np.zeros((n, 3))}


def test_eevee_draws_faint_billboards_as_the_core(ext, cloud_scene, tmp_path):
    """Faint billboards (peak optical depth 0.02, a fine fill's fringe) have the opacity the core
    compositor gives them. In EEVEE each fragment of opacity ~0 took about 3e-4 of the light
    behind it (about half-float's 2^-11 step below 1), and the quad's far corners counted (the core stops at
    optical depth TAU_CUTOFF): before, these billboards summed to 21 % more opacity than the
    core's, and a fine fill's many faint quad corners darkened its interior (the fog VDB at
    8 000 metaballs 3.2 % darker than the core, 1.0 % after; docs/sources.md)."""
    scene, cloud = cloud_scene
    cloud.cloudmatrix.live = False
    h.setup_render(scene, "BLENDER_EEVEE", samples=1, res=(64, 48))
    faint = _grid_arrays(np.arange(-2.4, 2.41, 1.2), [0.0], np.arange(-1.8, 1.81, 1.2), 0.25,
                         0.02, 0.05)
    ext.blender.lighting.write_cloud(cloud, faint)
    bpy.context.view_layer.update()
    img = h.render_still(scene, tmp_path / "faint.exr")
    ref = _expected_image(cloud, scene)
    assert ref[..., 3].sum() > 1.0  # the billboards are in the picture
    assert img[..., 3].sum() == pytest.approx(ref[..., 3].sum(), rel=0.05)
    assert img[..., :3].sum() == pytest.approx(ref[..., :3].sum(), rel=0.05)


def _core_physical_image(ext, cloud, scene):
    """The core's own pass two for the cloud's metaballs: the physical model's first pass
    (``cm.presets.PHYSICAL_FIRST_PASS``) and composite with its pass two and the cloud's
    settings: SplitPhase, or MultipleScatteringPhase once the preset has multiple scattering (its
    solve with the cloud's anisotropy, as the add-on runs it); independent of the shader's
    attributes other than the metaballs themselves."""
    props, lighting = cloud.cloudmatrix, ext.blender.lighting
    core = ext.cloudmatrix  # the add-on's copy of the core: its light classes are gathered here
    p = h.positions(cloud).astype(np.float64)
    radius = h.attr(cloud, "cm_radius").astype(np.float64)
    tau = h.attr(cloud, "cm_tau").astype(np.float64)
    density = tau / (0.5 * radius * math.sqrt(2 * math.pi))
    mb = core.Metaballs(p, radius, density=density, albedo=props.albedo)
    lights, _ = lighting.gather_lights(scene)
    ambient, _ = lighting.gather_ambient(scene)
    kwargs = {**core.presets.PHYSICAL_FIRST_PASS, "sample_depth": props.sample_depth}
    ms = kwargs.get("multiple_scattering")
    if ms is None:
        phase = core.SplitPhase(props.direct_g, props.diffuse_g, props.diffuse_gain)
    else:
        kwargs["multiple_scattering"] = dataclasses.replace(ms, g=props.direct_g)
        phase = core.MultipleScatteringPhase(g=props.direct_g, peak_g=ms.peak_g)
    res = core.first_pass(mb, lights, ambient=ambient, scale=props.scale,
                          pixel_size=lighting.pixel_size_for(props, p, radius), **kwargs)
    return core.composite(mb, res, _core_camera(scene), phase=phase)


@pytest.mark.parametrize("engine", ["CYCLES", "BLENDER_EEVEE"])
def test_split_cloud_matches_core_split_phase(ext, cloud_scene, tmp_path, engine):
    scene, cloud = cloud_scene
    props = cloud.cloudmatrix
    assert props.phase_model == "SPLIT"  # the default
    if engine == "BLENDER_EEVEE":  # other values than the defaults reach the shader too
        props.direct_g, props.diffuse_g, props.diffuse_gain = 0.7, 0.3, 1.3
        props.sample_depth = 0.5
        assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    h.setup_render(scene, engine, samples=16 if engine == "CYCLES" else 1, res=(64, 48))
    scene.cycles.filter_width = 0.01
    img = h.render_still(scene, tmp_path / "split.exr")
    _compare(img, _core_physical_image(ext, cloud, scene), tol_mean=0.005, tol_alpha=0.02)


def test_back_lit_split_is_much_brighter(cloud_scene, tmp_path):
    """The sun behind the cloud, shining toward the camera: the split model's forward lobe makes
    it far brighter than front-lit; Rayleigh (symmetric) does not. A sign error in the shader's
    cos would swap that."""
    scene, cloud = cloud_scene
    sun = bpy.data.objects["Sun"]
    scene.world = None  # no ambient: only the sun's phase counts
    h.setup_render(scene, "BLENDER_EEVEE", samples=1, res=(32, 24))
    cam = np.array(scene.camera.location)
    toward_camera = cam / np.linalg.norm(cam)
    brightness = {}
    for model in ("SPLIT", "RAYLEIGH"):
        cloud.cloudmatrix.phase_model = model
        for side, to_sun in (("front", toward_camera), ("back", -toward_camera)):
            sun.rotation_euler = h.sun_from(tuple(to_sun))
            bpy.context.view_layer.update()
            assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
            img = h.render_still(scene, tmp_path / f"{model}_{side}.exr")
            brightness[model, side] = img[..., :3].sum()
    split = brightness["SPLIT", "back"] / brightness["SPLIT", "front"]
    rayleigh = brightness["RAYLEIGH", "back"] / brightness["RAYLEIGH", "front"]
    # about 9 here with the split model; the core's first pass on a converged matrix gives 8.3
    # (at 0.8 elements per metaball radius, coarser than budget.MIN_FOOTPRINT, it let 1.4x the
    # beam through: 12). The Physical preset's multiple scattering: above 5 as first shipped,
    # 4.7 with the forward peak weighted by depth (docs/evaluation.md item 9); 3.2 (Rayleigh
    # 0.17) since a metaball object with Density is filled as a hard surface (its rim's
    # metaballs kept inside the surface, denser: less light through the edge; docs/algorithm.md,
    # *metaball objects: a hard surface too*). A sign error swaps front and back: under 1
    assert split > 2.5, brightness
    assert split > 10.0 * rayleigh, brightness  # Rayleigh: about 0.2-0.5 (the shadowed side)


def _animate_sun(scene, sun):
    for f, d in ((1, (0, -1, 0.2)), (2, (1, 0, 0.2)), (3, (0, 1, 0.2))):
        sun.rotation_euler = h.sun_from(d)
        sun.keyframe_insert("rotation_euler", frame=f)
    scene.frame_start, scene.frame_end = 1, 3


def test_animation_render_gets_per_frame_lighting(cloud_scene, tmp_path):
    scene, cloud = cloud_scene
    _animate_sun(scene, bpy.data.objects["Sun"])
    h.setup_render(scene, "CYCLES", samples=2, res=(32, 24))
    scene.frame_set(1)
    scene.render.filepath = str(tmp_path / "anim_")
    bpy.ops.render.render(animation=True)
    anim = [h.read_exr(tmp_path / f"anim_{f:04d}.exr") for f in (1, 2, 3)]
    # the sun goes from behind the camera to the side to behind the cloud: three different frames
    # (pixel by pixel: with multiple scattering the first two are about as bright in all)
    for i, j in ((0, 1), (1, 2), (0, 2)):
        change = np.abs(anim[i] - anim[j])[..., :3].sum()
        assert change > 0.1 * max(anim[i][..., :3].sum(), anim[j][..., :3].sum()), (i, j, change)
    # and each animation frame is exactly the still render of that frame
    for f in (1, 2, 3):
        scene.frame_set(f)
        still = h.render_still(scene, tmp_path / f"still_{f}.exr")
        np.testing.assert_allclose(anim[f - 1], still, atol=1e-6)


def test_save_reopen_render_same_pixels(cloud_scene, tmp_path):
    scene, cloud = cloud_scene
    _animate_sun(scene, bpy.data.objects["Sun"])
    h.setup_render(scene, "CYCLES", samples=2, res=(32, 24))
    scene.frame_set(2)
    blend = tmp_path / "scene.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    before = {f: None for f in (2, 3)}
    for f in before:
        scene.frame_set(f)
        before[f] = h.render_still(scene, tmp_path / f"before_{f}.exr")
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    scene = bpy.context.scene
    after = h.render_still(scene, tmp_path / "after_2.exr")  # as saved, no frame change
    np.testing.assert_array_equal(after, before[2])
    scene.frame_set(3)
    np.testing.assert_array_equal(h.render_still(scene, tmp_path / "after_3.exr"), before[3])


def test_undo_after_convert(ext, fresh_scene):
    bpy.ops.ed.undo_push(message="start")  # background mode starts without an undo stack
    src = h.add_mesh_sphere()
    bpy.ops.ed.undo_push(message="add sphere")
    # from Python an operator pushes an undo step when asked (the UI always asks)
    assert bpy.ops.cloudmatrix.convert("EXEC_DEFAULT", True, source=src.name) == {"FINISHED"}
    assert "Ball Cloud" in bpy.data.objects
    bpy.ops.ed.undo()
    assert "Ball Cloud" not in bpy.data.objects
    assert "Ball" in bpy.data.objects  # the source is untouched
    bpy.ops.ed.redo()
    cloud = bpy.data.objects["Ball Cloud"]
    assert cloud.cloudmatrix.source.name == "Ball" and len(cloud.data.vertices) > 0


BATCH = textwrap.dedent("""
    import os, sys
    import bpy
    import addon_utils
    addon_utils.enable("bl_ext.user_default.cloudmatrix", default_set=True)
    bpy.ops.wm.open_mainfile(filepath=sys.argv[1])
    scene = bpy.context.scene
    scene.render.filepath = sys.argv[2]
    scene.frame_start, scene.frame_end = 1, 3
    ext = sys.modules["bl_ext.user_default.cloudmatrix"]
    seen = []
    def record(scene, depsgraph=None):  # runs after the add-on's handler
        seen.append(ext.blender.lighting.STATS["Meta Cloud"]["status"])
    bpy.app.handlers.frame_change_post.append(record)
    bpy.ops.render.render(animation=True)
    print("STATUS", seen)
""")


def test_baked_file_renders_the_same_in_another_process_and_folder(cloud_scene, tmp_path):
    scene, cloud = cloud_scene
    _animate_sun(scene, bpy.data.objects["Sun"])
    h.setup_render(scene, "CYCLES", samples=2, res=(32, 24))
    blend = tmp_path / "here" / "shot.blend"
    blend.parent.mkdir()
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    cloud = bpy.data.objects[cloud.name]
    assert bpy.ops.cloudmatrix.bake(frame_start=1, frame_end=3) == {"FINISHED"}
    bpy.ops.wm.save_mainfile()
    ref = {}
    for f in (1, 2, 3):
        scene.frame_set(f)
        ref[f] = h.render_still(scene, tmp_path / f"ref_{f}.exr")
    # move the .blend and its cache elsewhere (a render-farm node), render in a new process
    farm = tmp_path / "farm"
    os.rename(blend.parent, farm)
    script = tmp_path / "batch.py"
    script.write_text(BATCH)
    env = dict(os.environ, BLENDER_USER_RESOURCES=os.environ["BLENDER_USER_RESOURCES"])
    out = subprocess.run(
        [sys.executable, str(script), str(farm / "shot.blend"), str(tmp_path / "farm_")],
        capture_output=True,
        text=True,
        env=env,
        timeout=240,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    for f in (1, 2, 3):  # every frame came from the cache, not from a live first pass
        assert f"baked frame {f}" in out.stdout, out.stdout[-2000:]
    for f in (1, 2, 3):
        np.testing.assert_array_equal(h.read_exr(tmp_path / f"farm_{f:04d}.exr"), ref[f])


def _record_cloud(cloud_name, seen):
    """A frame_change_post handler (after the add-on's) that keeps the cloud's points per frame."""

    def record(scene, depsgraph=None):
        ob = bpy.data.objects[cloud_name]
        seen[scene.frame_current] = (h.positions(ob).copy(), h.attr(ob, "cm_radius").copy())

    return record


def _moving_metaball(scene, **convert):
    h.add_sun(rotation=h.sun_from((1, -1, 1)))
    h.look_at(scene.camera, location=(0, -12, 0))
    src = h.add_metaball()
    for f, x in ((1, -1.0), (2, 0.3), (3, 1.5)):  # moves and grows
        src.location = (x, 0.0, 0.2 * f)
        src.keyframe_insert("location", frame=f)
        src.data.elements[0].radius = 1.6 + 0.3 * f
        src.data.elements[0].keyframe_insert("radius", frame=f)
    scene.frame_start, scene.frame_end = 1, 3
    scene.frame_set(1)
    assert bpy.ops.cloudmatrix.convert(source=src.name, **convert) == {"FINISHED"}
    cloud = h.cloud_of(src.name)
    cloud.cloudmatrix.budget_mode = "FIXED"
    cloud.cloudmatrix.budget = 150
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    scene.render.engine = "BLENDER_WORKBENCH"  # only the handler's output is compared
    scene.render.resolution_x, scene.render.resolution_y = 8, 6
    return src, cloud


def test_animation_render_follows_an_animated_source(ext, fresh_scene, tmp_path):
    """In render(animation=True) the handler reads the render's evaluated source (the originals
    are not updated): each frame's points equal those of frame_set at that frame."""
    scene = fresh_scene
    src, cloud = _moving_metaball(scene, hide_source=True)
    assert not src.visible_camera and not src.visible_shadow and not src.hide_render
    seen = {}
    rec = _record_cloud(cloud.name, seen)
    bpy.app.handlers.frame_change_post.append(rec)
    try:
        scene.render.filepath = str(tmp_path / "anim_")
        bpy.ops.render.render(animation=True)
    finally:
        bpy.app.handlers.frame_change_post.remove(rec)
    assert sorted(seen) == [1, 2, 3]
    assert np.abs(seen[3][0].mean(0) - seen[1][0].mean(0)).max() > 1.0  # the cloud moved
    for f in (3, 1, 2):
        scene.frame_set(f)
        np.testing.assert_allclose(seen[f][0], h.positions(cloud), atol=1e-5, err_msg=f"{f}")
        np.testing.assert_array_equal(seen[f][1], h.attr(cloud, "cm_radius"))


def test_animated_source_disabled_in_renders_is_reported(ext, fresh_scene, tmp_path):
    """'Disable in Renders' drops the source from the render's depsgraph: a clear report, and
    the frames go on (a static source disabled in renders still renders as converted)."""
    scene = fresh_scene
    src, cloud = _moving_metaball(scene)
    src.hide_render = True
    stats = ext.blender.lighting.STATS
    seen = []

    def record(scene, depsgraph=None):
        seen.append(stats[cloud.name]["status"])

    bpy.app.handlers.frame_change_post.append(record)
    try:
        scene.render.filepath = str(tmp_path / "anim_")
        bpy.ops.render.render(animation=True)
        assert len(seen) >= 3
        for status in seen[:3]:
            assert f"Source '{src.name}' is disabled in renders" in status, seen
            assert "ray visibility" in status
        src.animation_data_clear()
        src.data.animation_data_clear()
        ext.blender.lighting.forget()
        seen.clear()
        bpy.ops.render.render(animation=True)
        assert seen[:3] == ["ok"] * 3
    finally:
        bpy.app.handlers.frame_change_post.remove(record)
