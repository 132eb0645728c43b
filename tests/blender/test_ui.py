"""The interface (issue 11): sub-panels drawn headless, names and tooltips, Convert's poll messages,
the Object menu, Bake All / Delete All Bakes, stale bakes and an old file's settings."""

from __future__ import annotations

import re
import runpy
import shutil
import sys
from pathlib import Path

import bl_helpers as h
import bpy
import numpy as np
import pytest

PKG = "bl_ext.user_default.cloudmatrix"
DATA = Path(__file__).resolve().parents[1] / "data"


def _mod(name):
    return sys.modules[f"{PKG}.{name}"]


def _check_call(fn: str, kwargs: dict) -> None:
    """The keywords (and icon) are ones the real UILayout function takes: a typo raises there."""
    params = bpy.types.UILayout.bl_rna.functions[fn].parameters
    for k in kwargs:
        assert k in params, f"UILayout.{fn}() has no keyword {k}"
    if "icon" in kwargs:
        assert kwargs["icon"] in params["icon"].enum_items.keys(), kwargs["icon"]


class RecordingLayout:
    """Stands in for UILayout: records prop()/operator()/label() calls (every property must exist
    on its data, every operator must be registered, keywords and icons must be real) and returns
    itself for row()/column()/...; attributes set on it (enabled, use_property_split) are kept,
    the last value wins."""

    def __init__(self):
        self.props, self.ops, self.labels, self.menus = [], [], [], []
        self.disabled_props = []  # properties drawn while the layout was disabled
        self.enabled = True
        self.use_property_split = False

    def _self(self, *a, **k):
        return self

    column = row = box = split = grid_flow = column_flow = _self

    def prop(self, data, name, **k):
        _check_call("prop", k)
        assert name in data.bl_rna.properties, f"{type(data).__name__} has no property {name}"
        self.props.append(name)
        if not self.enabled:
            self.disabled_props.append(name)

    def prop_search(self, data, name, search_data, search_name, **k):
        _check_call("prop_search", k)
        assert search_data.bl_rna.properties[search_name].type == "COLLECTION"
        self.prop(data, name)

    def operator(self, idname, text=None, **k):
        _check_call("operator", k)
        mod, op = idname.split(".")
        getattr(getattr(bpy.ops, mod), op).get_rna_type()  # raises for an unknown operator
        self.ops.append((idname, text))

        class _Props:  # what operator() returns: its properties may be set
            pass

        return _Props()

    def label(self, text="", **k):
        _check_call("label", k)
        self.labels.append(text)

    def menu(self, idname, **k):
        _check_call("menu", k)
        assert hasattr(bpy.types, idname), idname
        self.menus.append(idname)

    def separator(self, **k):
        pass


def draw_panel(cls, context=None):
    """Run a registered Panel's poll and draw on a recording layout; returns the layout."""
    context = context or bpy.context
    panel_cls = getattr(bpy.types, cls.bl_idname)
    assert panel_cls.poll(context) if hasattr(panel_cls, "poll") else True, cls.bl_idname
    stand_in = type("Panel", (), {"layout": RecordingLayout()})()
    cls.draw(stand_in, context)
    return stand_in.layout


def _activate(ob):
    for o in bpy.context.view_layer.objects:
        o.select_set(False)
    bpy.context.view_layer.objects.active = ob
    if ob is not None:
        ob.select_set(True)


def _object_panels():
    return _mod("panels.object_panel").CLASSES


def _draw_all(classes):
    out = {}
    for cls in classes:
        out[cls.bl_idname] = draw_panel(cls)
    return out


COMMON = {
    "CLOUDMATRIX_PT_source": {"source", "source_kind", "radius_scale", "hide_source"},
    "CLOUDMATRIX_PT_shading": {"density", "color", "phase_model", "direct_g"},
    "CLOUDMATRIX_PT_advanced": {"sample_depth"},
    "CLOUDMATRIX_PT_detail": {"budget_mode", "min_pixels", "max_metaballs", "scale", "matrix_mode"},
    "CLOUDMATRIX_PT_lighting": {"use_light", "ambient_mode", "ambient_strength", "live",
                                "live_throttle"},
    "CLOUDMATRIX_PT_object_bake": {"cache_dir", "use_scene_range", "bake_start", "bake_end"},
}
BY_KIND = {
    "Emitter": {"particle_system"},
    "V": {"grid", "grid_multiplier", "density_threshold", "use_source_material"},
    "Meta": {"metaball_mode"},
    "Ball": set(),
}


def test_sub_panels_draw_each_source_kind(ext, fresh_scene, tmp_path):
    """Every sub-panel draws for each source kind with Blender's label | value split and shows the
    kind's own settings (catches a typo'd property, a panel that raises, a kind that loses its
    settings, Hide Source back in Convert's redo panel only, an Advanced panel drawn open, the
    grid as a text field, Detail without its counts, and the summary not saying what was
    detected)."""
    h.add_sun()
    vdb = h.write_vdb(tmp_path / "v.vdb")
    for src in (h.add_particles(), h.add_volume("V", vdb), h.add_metaball(), h.add_mesh_sphere()):
        fresh_scene.frame_set(1)
        assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
        cloud = h.cloud_of(src.name)
        _activate(cloud)
        drawn = _draw_all(_object_panels())
        for idname, need in COMMON.items():
            assert need <= set(drawn[idname].props), (src.name, idname, drawn[idname].props)
            assert drawn[idname].use_property_split, idname
        # the split model's diffuse lobe only while the preset has no multiple-scattering solve
        # (the solve replaces it: a setting that changes nothing must not be drawn)
        diffuse = {"diffuse_g", "diffuse_gain"} & set(drawn["CLOUDMATRIX_PT_advanced"].props)
        solve = ext.blender.lighting.multiple_scattering_model() is not None
        assert diffuse == (set() if solve else {"diffuse_g", "diffuse_gain"}), src.name
        kind_props = set(drawn["CLOUDMATRIX_PT_source"].props)
        kind_props |= set(drawn["CLOUDMATRIX_PT_shading"].props)
        assert BY_KIND[src.name] <= kind_props, src.name
        for other, props in BY_KIND.items():  # no other kind's settings
            if other != src.name:
                assert not props & kind_props, (src.name, other)
        # a new cloud: Density and Color, not the older clouds' settings
        assert not {"extinction", "albedo", "density_reference", "same_look_at_any_detail"} & (
            kind_props | set(drawn["CLOUDMATRIX_PT_detail"].props)), src.name
        summary = drawn["CLOUDMATRIX_PT_object"].labels
        n = len(cloud.data.vertices)
        assert f"Metaballs: {n}" in summary
        # Detail shows the current counts beside the budget: the metaballs and the lit matrix
        detail = drawn["CLOUDMATRIX_PT_detail"].labels
        assert f"Metaballs: {n}" in detail, detail
        assert any(s.startswith("Matrix: ") and s != "Matrix: -" for s in detail), detail
        if src.name == "Emitter":  # "N of M particles": what of the source the cloud uses
            assert f"{n} of 300 particles from 'Particles'" in summary, summary
        if src.name == "V":
            assert "Volume, grid 'density'" in summary
        # the sidebar's compact card for the same cloud
        side = draw_panel(_mod("panels.sidebar").CLOUDMATRIX_PT_sidebar)
        assert cloud.name in side.labels and f"Metaballs: {n}" in side.labels
        assert ("cloudmatrix.relight", None) in side.ops
    # the split model's constants sit in Advanced, closed until opened (issue 11 item 1)
    assert "DEFAULT_CLOSED" in _mod("panels.object_panel").CLOUDMATRIX_PT_advanced.bl_options
    # the volume's grid is a list of the file's grids, not a text field to type a name into
    assert bpy.types.Object.cloudmatrix.keywords["type"].bl_rna.properties["grid"].type == "ENUM"
    _activate(cloud)
    cloud.cloudmatrix.source.hide_render = True  # a still mesh: fine, but worth knowing
    summary = draw_panel(_mod("panels.object_panel").CLOUDMATRIX_PT_object).labels
    assert "Source disabled in renders (fine while it does not move)" in summary
    particles = h.cloud_of("Emitter")
    particles.cloudmatrix.source.hide_render = True  # particles move: their renders would not
    _activate(particles)
    summary = draw_panel(_mod("panels.object_panel").CLOUDMATRIX_PT_object).labels
    assert "Source disabled in renders: its animation will not render" in summary
    _activate(cloud)
    cloud.cloudmatrix.phase_model = "RAYLEIGH"  # the Rayleigh amount replaces the anisotropy
    shading = draw_panel(_mod("panels.object_panel").CLOUDMATRIX_PT_shading)
    assert "phase_weight" in shading.props and "direct_g" not in shading.props


def test_selected_light_shows_its_clouds(ext, fresh_scene):
    """With the sun selected (what an artist does to light a cloud) the sidebar keeps showing the
    cloud and the light's toggle, and the light's own panel lists the clouds it lights (before,
    selecting the sun hid everything)."""
    sun = h.add_sun()
    spot = bpy.data.objects.new("Spot", bpy.data.lights.new("Spot", "SPOT"))
    fresh_scene.collection.objects.link(spot)
    src = h.add_mesh_sphere()
    assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    cloud = h.cloud_of(src.name)
    sidebar = _mod("panels.sidebar")
    _activate(cloud)
    draw_panel(sidebar.CLOUDMATRIX_PT_sidebar)  # remembers the cloud
    _activate(sun)
    side = draw_panel(sidebar.CLOUDMATRIX_PT_sidebar)
    assert "use_light" in side.props and "live" in side.props
    assert cloud.name in side.labels and f"Metaballs: {len(cloud.data.vertices)}" in side.labels
    assert ("cloudmatrix.bake", "Bake All") in side.ops
    light = draw_panel(_mod("panels.light_panel").CLOUDMATRIX_PT_light)
    assert light.props == ["use_light"]
    assert "Lights 1 cloud(s):" in light.labels
    assert any(s.startswith(cloud.name) for s in light.labels)
    sun.cloudmatrix.use_light = False
    assert (
        "Light Clouds is off" in draw_panel(_mod("panels.light_panel").CLOUDMATRIX_PT_light).labels
    )
    _activate(cloud)
    summary = draw_panel(_mod("panels.object_panel").CLOUDMATRIX_PT_object).labels
    assert "No Sun or Point light lights the cloud: sky light only" in summary
    _activate(spot)
    labels = draw_panel(_mod("panels.light_panel").CLOUDMATRIX_PT_light).labels
    assert any("Spot lights do not light clouds" in s for s in labels)


def _ui_override(area_type="VIEW_3D"):
    wm = bpy.context.window_manager
    win = wm.windows[0]
    area = next(a for a in win.screen.areas if a.type == area_type)
    return bpy.context.temp_override(window=win, screen=win.screen, area=area)


def _poll_error(op) -> str:
    with pytest.raises(RuntimeError) as e:
        op()
    return str(e.value)


def test_convert_greys_out_with_the_reason(ext, fresh_scene):
    """In the 3D View Convert is disabled with the reason as its tooltip (poll_message_set) when
    the active object cannot become a cloud (before, it failed only after the click); scripts
    that name the source keep working whatever is active."""
    cam = next(o for o in fresh_scene.objects if o.type == "CAMERA")
    ball = h.add_mesh_sphere()
    empty_mesh = bpy.data.objects.new("Flat", bpy.data.meshes.new("Flat"))
    fresh_scene.collection.objects.link(empty_mesh)
    convert = bpy.ops.cloudmatrix.convert
    cases = {
        None: "Select the object to make a cloud from",
        cam: "'Camera' is a Camera: only particles, volumes, metaballs and meshes become clouds",
        empty_mesh: "Mesh 'Flat' has no faces to fill and no particle system",
    }
    with _ui_override():
        for ob, reason in cases.items():
            _activate(ob)
            assert not convert.poll()
            assert reason in _poll_error(convert)
        _activate(ball)
        assert convert.poll()
        assert convert() == {"FINISHED"}
        assert bpy.context.active_object.cloudmatrix.is_cloud
        assert "is already a cloud" in _poll_error(convert)
    _activate(None)  # the sidebar offers Convert and says what to select
    side = draw_panel(_mod("panels.sidebar").CLOUDMATRIX_PT_sidebar)
    assert ("cloudmatrix.convert", None) in side.ops
    assert "Select particles, a volume, a metaball or a mesh" in side.labels
    _activate(cam)  # outside an editor (a script): the source is named, poll passes
    assert convert.poll()
    assert convert(source="Ball") == {"FINISHED"}


def test_bake_greys_out_until_the_file_is_saved(ext, fresh_scene):
    """An unsaved file cannot hold the relative cache: Bake says so before the click and the Bake
    panel shows the hint."""
    h.add_sun()
    src = h.add_mesh_sphere()
    assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    assert not bpy.ops.cloudmatrix.bake.poll()
    assert "Bake 'Ball Cloud': save the .blend first" in _poll_error(bpy.ops.cloudmatrix.bake)
    bake_panel = draw_panel(_mod("panels.object_panel").CLOUDMATRIX_PT_object_bake)
    assert "Save the .blend file first: the bake is stored next to it" in bake_panel.labels


def test_object_menu_entry(ext, fresh_scene):
    """Object > CloudMatrix > Convert to Cloud exists (the README promised it; it was never
    registered) and goes away with the add-on."""
    import addon_utils

    menu = _mod("panels.menu")
    assert menu.draw_object_menu in bpy.types.VIEW3D_MT_object._dyn_ui_initialize()
    lay = RecordingLayout()
    menu.draw_object_menu(type("M", (), {"layout": lay})(), bpy.context)
    assert lay.menus == ["CLOUDMATRIX_MT_object"]
    sub = RecordingLayout()
    menu.CLOUDMATRIX_MT_object.draw(type("M", (), {"layout": sub})(), bpy.context)
    assert ("cloudmatrix.convert", None) in sub.ops
    assert ("cloudmatrix.bake", "Bake All") in sub.ops
    assert ("cloudmatrix.delete_bake", "Delete All Bakes") in sub.ops
    addon_utils.disable(PKG)
    try:
        assert not hasattr(bpy.types, "CLOUDMATRIX_MT_object")
        names = [f.__name__ for f in bpy.types.VIEW3D_MT_object._dyn_ui_initialize()]
        assert "draw_object_menu" not in names
    finally:
        addon_utils.enable(PKG, default_set=True)


_SMALL = {"a", "an", "and", "as", "at", "for", "in", "of", "on", "or", "the", "to"}


def _title_case(name: str) -> bool:
    words = name.split()
    return all(w[0].isupper() or w.lower() in _SMALL or not w[0].isalpha() for w in words[1:]) and (
        words[0][0].isupper()
    )


def _check_texts(where: str, name: str, description: str) -> list[str]:
    bad = []
    if not _title_case(name):
        bad.append(f"{where}: name '{name}' is not Title Case")
    if re.search(r"\((px|ms|s|paper)\)|\bg\b", name):
        bad.append(f"{where}: name '{name}' has a unit or code name")
    if not description:
        bad.append(f"{where}: no tooltip")
    if description.endswith("."):
        bad.append(f"{where}: tooltip ends with a period")
    if re.search(r"paper|Eq\.|cloudmatrix\.|\n", description):
        bad.append(f"{where}: tooltip '{description}' cites the paper or the code")
    return bad


def test_names_and_tooltips_follow_the_hig(ext):
    """Title Case names without units or paper symbols, a one-line tooltip without a trailing
    period on every visible setting, enum item and operator (catches "Direct g", "Min Radius (px)",
    "Rayleigh (paper)" and docstrings leaking line breaks into tooltips)."""
    bad = []
    for group in (bpy.types.Object.cloudmatrix, bpy.types.Scene.cloudmatrix):
        rna = group.keywords["type"].bl_rna
        for p in rna.properties:
            if p.identifier == "rna_type" or p.is_hidden:
                continue
            bad += _check_texts(p.identifier, p.name, p.description)
            for item in getattr(p, "enum_items", ()):
                bad += _check_texts(
                    f"{p.identifier}.{item.identifier}", item.name, item.description
                )
    ops = [n for n in dir(bpy.types) if n.startswith("CLOUDMATRIX_OT_")]
    assert {"CLOUDMATRIX_OT_bake", "CLOUDMATRIX_OT_delete_bake", "CLOUDMATRIX_OT_convert"} <= set(
        ops
    )
    for n in ops:
        op = getattr(bpy.ops.cloudmatrix, getattr(bpy.types, n).bl_idname.split(".")[1])
        rna = op.get_rna_type()
        bad += _check_texts(n, rna.name, rna.description)
        for p in rna.properties:
            if p.identifier != "rna_type" and not p.is_hidden:
                bad += _check_texts(f"{n}.{p.identifier}", p.name, p.description)
    assert not bad, "\n".join(bad)
    assert bpy.types.Object.cloudmatrix.keywords["type"].bl_rna.properties[
        "min_pixels"
    ].subtype == ("PIXEL")
    assert bpy.types.Object.cloudmatrix.keywords["type"].bl_rna.properties["color"].subtype == (
        "COLOR")
    assert bpy.ops.cloudmatrix.clear_bake.get_rna_type().name == "Delete Bake"


def test_live_throttle_shows_a_time_unit(ext, fresh_scene):
    """Live Throttle is a time in seconds shown with Blender's time unit (its field reads
    "100 ms", not a bare 100), drawn in the sidebar's lights panel and the cloud's Lighting
    panel; the old millisecond setting is hidden."""
    rna = bpy.types.Scene.cloudmatrix.keywords["type"].bl_rna.properties
    throttle = rna["live_throttle"]
    assert (throttle.subtype, throttle.unit) == ("TIME_ABSOLUTE", "TIME_ABSOLUTE")
    assert rna["throttle_ms"].is_hidden
    sp = fresh_scene.cloudmatrix
    assert sp.live_throttle == pytest.approx(0.1)
    units = fresh_scene.unit_settings
    shown = bpy.utils.units.to_string(units.system, throttle.unit, sp.live_throttle)
    assert shown == "100 ms", shown
    sp.live_throttle = 0.25
    assert bpy.utils.units.to_string(units.system, throttle.unit, sp.live_throttle) == "250 ms"
    sidebar = _mod("panels.sidebar").CLOUDMATRIX_PT_sidebar_lights
    assert "live_throttle" in draw_panel(sidebar).props


# ----------------------------------------------------------------------------- bake


@pytest.fixture
def two_saved_clouds(ext, fresh_scene, tmp_path):
    scene = fresh_scene
    h.add_sun(rotation=h.sun_from((1, 0, 1)))
    a = h.add_mesh_sphere("A", radius=1.0)
    b = h.add_particles(count=60, velocity=0.5)
    scene.frame_start, scene.frame_end = 2, 3
    scene.frame_set(2)
    for src in (a, b):
        assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "two.blend"))
    return scene, [h.cloud_of("A"), h.cloud_of("Emitter")], tmp_path


def test_bake_all_bakes_every_cloud_over_the_scene_range(ext, two_saved_clouds):
    """Bake All bakes every cloud, by default over the scene's frame range (before: only the
    active cloud, and a range of 1-250 for clouds made before the range changed); Delete All
    Bakes removes them all."""
    scene, clouds, tmp = two_saved_clouds
    scene.frame_end = 4  # the scene's range changed after convert: the bake follows it
    _activate(clouds[0])
    assert bpy.ops.cloudmatrix.bake(all_clouds=True) == {"FINISHED"}
    names = sorted(f.name for f in (tmp / "cloudmatrix_cache").glob("*.exr"))
    assert names == [f"A_Cloud_{f:05d}.exr" for f in (2, 3, 4)] + [
        f"Emitter_Cloud_{f:05d}.exr" for f in (2, 3, 4)
    ]
    for c in clouds:
        assert (c.cloudmatrix.baked_start, c.cloudmatrix.baked_end) == (2, 4)
    # baked settings are greyed out, the bake panel offers Delete Bake
    drawn = _draw_all(_object_panels())
    for idname in ("CLOUDMATRIX_PT_source", "CLOUDMATRIX_PT_shading", "CLOUDMATRIX_PT_detail"):
        assert drawn[idname].enabled is False, idname
    assert drawn["CLOUDMATRIX_PT_lighting"].enabled is True
    bake_panel = drawn["CLOUDMATRIX_PT_object_bake"]
    assert "cache_dir" in bake_panel.disabled_props
    assert ("cloudmatrix.delete_bake", "Delete Bake") in bake_panel.ops
    assert "Baked frames 2-4" in bake_panel.labels
    assert bpy.ops.cloudmatrix.delete_bake(all_clouds=True) == {"FINISHED"}
    assert not (tmp / "cloudmatrix_cache").exists()
    assert not any(c.cloudmatrix.baked_end >= c.cloudmatrix.baked_start for c in clouds)
    assert draw_panel(_mod("panels.object_panel").CLOUDMATRIX_PT_source).enabled is True


def test_delete_bake_acts_on_the_active_cloud_and_keeps_the_old_name(ext, two_saved_clouds):
    """Delete Bake deletes the active cloud's bake only; the old idname clear_bake still works."""
    scene, clouds, tmp = two_saved_clouds
    assert bpy.ops.cloudmatrix.bake(all_clouds=True) == {"FINISHED"}
    _activate(clouds[0])
    assert bpy.ops.cloudmatrix.delete_bake() == {"FINISHED"}
    assert sorted(f.name for f in (tmp / "cloudmatrix_cache").glob("*.exr")) == [
        "Emitter_Cloud_00002.exr",
        "Emitter_Cloud_00003.exr",
    ]
    _activate(clouds[1])
    assert bpy.ops.cloudmatrix.clear_bake() == {"FINISHED"}
    assert not (tmp / "cloudmatrix_cache").exists()


def test_stale_bake_is_marked(ext, two_saved_clouds):
    """After a bake, a changed setting, another light, a moved light or an edited source is shown as
    a stale bake (before, nothing said the bake no longer matched; a source edit even kept
    rendering the old bake)."""
    scene, clouds, tmp = two_saved_clouds
    bake = ext.blender.bake
    cloud = clouds[0]
    _activate(cloud)
    assert bpy.ops.cloudmatrix.bake() == {"FINISHED"}
    assert bake.stale_reason(cloud, scene) == ""
    assert not any(
        "stale" in s for s in draw_panel(_mod("panels.object_panel").CLOUDMATRIX_PT_object).labels
    )
    cloud.cloudmatrix.scale = 0.3  # a setting changed from Python (the panel greys it out)
    assert bake.stale_reason(cloud, scene) == "settings or lights changed after the bake"
    summary = draw_panel(_mod("panels.object_panel").CLOUDMATRIX_PT_object).labels
    assert "Bake is stale: settings or lights changed after the bake" in summary
    cloud.cloudmatrix.scale = 0.5
    assert bake.stale_reason(cloud, scene) == ""
    cloud.cloudmatrix.live = False  # not something a bake holds
    assert bake.stale_reason(cloud, scene) == ""
    sun = bpy.data.objects["Sun"]
    sun.cloudmatrix.use_light = False
    assert bake.stale_reason(cloud, scene) != ""
    sun.cloudmatrix.use_light = True
    # a moved sun: the frame is lit live, and the panel says the frame does not match the bake
    sun.rotation_euler = h.sun_from((-1, 0, 1))
    scene.frame_set(3)
    summary = draw_panel(_mod("panels.object_panel").CLOUDMATRIX_PT_object).labels
    assert "This frame does not match the bake: it is lit live" in summary
    sun.rotation_euler = h.sun_from((1, 0, 1))
    scene.frame_set(2)
    assert ext.blender.lighting.STATS[cloud.name]["status"] == "baked frame 2"
    # hiding and showing the source sends updates but edits nothing
    src = cloud.cloudmatrix.source
    for hidden in (True, False):
        src.hide_viewport = hidden
        bpy.context.view_layer.update()
    src.select_set(True)
    bpy.context.view_layer.update()
    assert not cloud.cloudmatrix.bake_stale
    # an edited source (through the depsgraph update the edit sends)
    src.location.x += 0.5
    bpy.context.view_layer.update()
    assert cloud.cloudmatrix.bake_stale
    assert bake.stale_reason(cloud, scene) == "the source changed after the bake"
    assert not clouds[1].cloudmatrix.bake_stale  # another cloud's source was not touched
    assert bpy.ops.cloudmatrix.delete_bake() == {"FINISHED"}
    assert not cloud.cloudmatrix.bake_stale and bake.stale_reason(cloud, scene) == ""


def test_source_data_edits_mark_the_bake_stale(ext, two_saved_clouds):
    """Edits to a source's data (mesh vertices, particle settings) mark the bake stale: a render
    would otherwise go on reading the old bake, since the frame signature does not see them."""
    scene, clouds, tmp = two_saved_clouds
    assert bpy.ops.cloudmatrix.bake(all_clouds=True) == {"FINISHED"}
    ball, emitter = (c.cloudmatrix.source for c in clouds)
    ball.data.vertices[0].co.x += 0.3
    ball.data.update()
    bpy.context.view_layer.update()
    assert [c.cloudmatrix.bake_stale for c in clouds] == [True, False]
    emitter.particle_systems[0].settings.particle_size *= 2.0
    bpy.context.view_layer.update()
    assert [c.cloudmatrix.bake_stale for c in clouds] == [True, True]


def test_playback_and_reopening_do_not_mark_a_bake_stale(ext, two_saved_clouds):
    """Frame changes move an animated source without an edit, and a reopened file recomputes the
    same digests (no set order or session value in them): no stale mark either way."""
    scene, clouds, tmp = two_saved_clouds
    assert bpy.ops.cloudmatrix.bake(all_clouds=True) == {"FINISHED"}
    for f in (2, 3, 2):
        scene.frame_set(f)
    assert not any(c.cloudmatrix.bake_stale for c in clouds)
    assert all(ext.blender.bake.stale_reason(c, scene) == "" for c in clouds)
    bpy.ops.wm.save_mainfile()
    bpy.ops.wm.open_mainfile(filepath=str(tmp / "two.blend"))
    scene = bpy.context.scene
    clouds = [bpy.data.objects["A Cloud"], bpy.data.objects["Emitter Cloud"]]
    for c in clouds:  # an update that touches each source: the fingerprints are compared
        c.cloudmatrix.source.hide_viewport = True
        bpy.context.view_layer.update()
        c.cloudmatrix.source.hide_viewport = False
        bpy.context.view_layer.update()
    assert not any(c.cloudmatrix.bake_stale for c in clouds)
    assert all(ext.blender.bake.stale_reason(c, scene) == "" for c in clouds)


# ----------------------------------------------------------------------------- old files


def test_old_file_opens_with_its_settings(ext, tmp_path):
    """A .blend saved by the add-on before this interface (tests/data/make_old_ui_file.py) opens
    with every setting it had: no identifier was renamed, and the new frame-range switch keeps the
    old file's own bake range (5-20, not the scene's)."""
    recipe = runpy.run_path(str(DATA / "make_old_ui_file.py"))
    path = tmp_path / "old.blend"
    shutil.copy(DATA / "old_ui_settings.blend", path)
    bpy.ops.wm.open_mainfile(filepath=str(path))
    scene = bpy.context.scene
    cloud = bpy.data.objects["Ball Cloud"]
    props = cloud.cloudmatrix
    assert props.is_cloud and props.source == bpy.data.objects["Ball"]
    for key, value in recipe["OLD_CLOUD_SETTINGS"].items():
        got = getattr(props, key)
        assert got == pytest.approx(value) if isinstance(value, float) else got == value, key
    old_scene = dict(recipe["OLD_SCENE_SETTINGS"])
    # the throttle was milliseconds (throttle_ms) and is seconds now (live_throttle): moved on load
    assert scene.cloudmatrix.live_throttle == pytest.approx(old_scene.pop("throttle_ms") / 1000)
    assert not scene.cloudmatrix.is_property_set("throttle_ms")
    for key, value in old_scene.items():
        got = getattr(scene.cloudmatrix, key)
        assert got == pytest.approx(value) if isinstance(value, float) else got == value, key
    assert bpy.data.objects["Sun"].cloudmatrix.use_light == recipe["OLD_SUN_USE_LIGHT"]
    assert not props.use_scene_range
    assert ext.blender.bake.bake_range(cloud, scene) == (5, 20)
    _activate(cloud)
    drawn = _draw_all(_object_panels())  # and the panels draw it
    assert props.optics_version == 0  # saved before Density: its Extinction and Albedo
    assert {"extinction", "albedo"} <= set(drawn["CLOUDMATRIX_PT_shading"].props)
    assert "density" not in drawn["CLOUDMATRIX_PT_shading"].props
    assert "phase_weight" in drawn["CLOUDMATRIX_PT_shading"].props
    assert "matrix_resolution" in drawn["CLOUDMATRIX_PT_detail"].props
    assert drawn["CLOUDMATRIX_PT_source"].enabled is True
    assert bpy.ops.cloudmatrix.relight(all_clouds=True) == {"FINISHED"}  # and it still lights
    assert len(cloud.data.vertices) > 0


def test_old_file_keeps_its_look(ext, tmp_path):
    """A cloud saved before Density keeps its optics: every metaball the optical depth of its
    saved Extinction ratio (0.4, as the old add-on wrote it into the file) and its grey Albedo
    0.9, after a relight too (catches the new Density or Color reaching an older cloud, which
    would thin it to the default look and change its budget rule)."""
    path = tmp_path / "old.blend"
    shutil.copy(DATA / "old_ui_settings.blend", path)
    bpy.ops.wm.open_mainfile(filepath=str(path))
    cloud = bpy.data.objects["Ball Cloud"]
    tau_saved = h.attr(cloud, "cm_tau").astype(np.float64)
    tau_of_ratio = -2.0 * np.log1p(-0.4)  # cm.optics.extinction_ratio's inverse
    np.testing.assert_allclose(tau_saved, tau_of_ratio, rtol=1e-5)
    assert bpy.ops.cloudmatrix.relight(all_clouds=True) == {"FINISHED"}
    np.testing.assert_allclose(h.attr(cloud, "cm_tau"), tau_of_ratio, rtol=1e-5)
    mod = cloud.modifiers[ext.blender.nodes.MODIFIER_NAME]
    items = {i.name: i.identifier for i in mod.node_group.interface.items_tree
             if getattr(i, "in_out", "") == "INPUT"}
    assert mod[items["Albedo"]] == pytest.approx(0.9)
    light = h.attr(cloud, "cm_light", 3)
    assert np.allclose(light[:, 0], light[:, 1]) and np.allclose(light[:, 1], light[:, 2])


def test_old_cloud_switches_to_density_keeping_its_look(ext, tmp_path):
    """Use Density and Color (the Shading panel's button for a cloud saved before Density) gives
    it a Density and Color with the look it has now: the same optical mass and albedo at its
    detail (catches a switch that jumps to the default look), then the new rule (the mass stays
    when the budget changes)."""
    path = tmp_path / "old.blend"
    shutil.copy(DATA / "old_ui_settings.blend", path)
    bpy.ops.wm.open_mainfile(filepath=str(path))
    cloud = bpy.data.objects["Ball Cloud"]
    _activate(cloud)
    shading = draw_panel(_mod("panels.object_panel").CLOUDMATRIX_PT_shading)
    assert ("cloudmatrix.use_density", None) in shading.ops
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    tau = h.attr(cloud, "cm_tau").astype(np.float64)
    radius0 = h.attr(cloud, "cm_radius").astype(np.float64)
    assert bpy.ops.cloudmatrix.use_density() == {"FINISHED"}
    props = cloud.cloudmatrix
    assert props.optics_version == 1
    np.testing.assert_allclose(props.color, 0.9)
    # the same optical mass (sum of tau r^2) at its detail: with Density the mesh's metaballs
    # are kept inside its surface (fill.fit_to_surface), smaller and denser, the mass kept
    mass0 = float(np.sum(tau * radius0**2))
    mass1 = float(np.sum(h.attr(cloud, "cm_tau") * h.attr(cloud, "cm_radius") ** 2))
    assert mass1 == pytest.approx(mass0, rel=1e-4)
    shading = draw_panel(_mod("panels.object_panel").CLOUDMATRIX_PT_shading)
    assert {"density", "color"} <= set(shading.props) and "extinction" not in shading.props
    mass = float(np.sum(h.attr(cloud, "cm_tau") * h.attr(cloud, "cm_radius") ** 2))
    props.budget = 320  # 8 x the saved 40
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    mass8 = float(np.sum(h.attr(cloud, "cm_tau") * h.attr(cloud, "cm_radius") ** 2))
    assert mass8 == pytest.approx(mass, rel=0.1)  # (a 40-metaball lattice: a coarse volume)
    assert bpy.ops.cloudmatrix.use_density() == {"CANCELLED"}  # nothing left to switch


def test_color_tints_the_scattered_light(ext, fresh_scene, tmp_path):
    """Color is the scattering albedo as a colour: the first pass scatters on its luminance and
    the light a metaball scatters is tinted by it, so a white sun on a (1, 0.5, 0.25) cloud
    renders in those proportions (catches a Color that is not used, or used twice)."""
    h.add_sun(rotation=h.sun_from((0, -1, 0.3)), energy=3.0)
    fresh_scene.cloudmatrix.ambient_mode = "NONE"
    h.look_at(fresh_scene.camera)
    src = h.add_mesh_sphere(radius=1.5)
    assert bpy.ops.cloudmatrix.convert(source=src.name, hide_source=True) == {"FINISHED"}
    cloud = h.cloud_of(src.name)
    # thin enough that the render's light is well above EEVEE's half-float film precision:
    # at Density 1 this coarse fill (32 metaballs, each tau0 7.3) lights its centres with the
    # sun's depth exp(-tau) ~ 1e-3 and the frame's pixels ~1e-8 (quantised: the ratio read 0.43)
    cloud.cloudmatrix.density = 0.1
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    grey = h.attr(cloud, "cm_light", 3).astype(np.float64)
    cloud.cloudmatrix.color = (1.0, 0.5, 0.25)
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    albedo = 0.2126 + 0.7152 * 0.5 + 0.0722 * 0.25
    mod = cloud.modifiers[ext.blender.nodes.MODIFIER_NAME]
    items = {i.name: i.identifier for i in mod.node_group.interface.items_tree
             if getattr(i, "in_out", "") == "INPUT"}
    assert mod[items["Albedo"]] == pytest.approx(albedo, rel=1e-4)
    light = h.attr(cloud, "cm_light", 3).astype(np.float64)
    lit = light[:, 0] > 1e-4
    np.testing.assert_allclose(light[lit, 1] / light[lit, 0], 0.5, rtol=1e-4)
    np.testing.assert_allclose(light[lit, 2] / light[lit, 0], 0.25, rtol=1e-4)
    assert not np.allclose(light, grey)
    h.setup_render(fresh_scene, "BLENDER_EEVEE", samples=1, res=(32, 24))
    img = h.render_still(fresh_scene, tmp_path / "tint.exr")
    rgb = img[..., :3].reshape(-1, 3).sum(0)
    assert rgb[1] / rgb[0] == pytest.approx(0.5, rel=0.02)
    assert rgb[2] / rgb[0] == pytest.approx(0.25, rel=0.02)


def test_density_and_color_do_not_stale_an_older_clouds_bake(ext, fresh_scene):
    """A cloud saved before Density does not use Density or Color, so they stay out of its bake's
    settings digest (catches every bake of an older file reading as stale after the update); a
    new cloud's digest follows them."""
    src = h.add_mesh_sphere(radius=1.0)
    assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    cloud = h.cloud_of(src.name)
    digest = ext.blender.bake.settings_digest
    new = digest(cloud, fresh_scene)
    cloud.cloudmatrix.density *= 2.0
    assert digest(cloud, fresh_scene) != new
    cloud.cloudmatrix.optics_version = 0  # as a file saved before Density reads
    old = digest(cloud, fresh_scene)
    cloud.cloudmatrix.density *= 2.0
    cloud.cloudmatrix.color = (0.5, 0.5, 0.5)
    assert digest(cloud, fresh_scene) == old
    cloud.cloudmatrix.extinction = 0.5  # what it does use
    assert digest(cloud, fresh_scene) != old
