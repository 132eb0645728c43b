"""Drawing shared by the panels and the sidebar (no registration here).

Each ``draw_*`` function fills one sub-panel's layout; the panels only pick the cloud and call them,
so the Properties editor, the 3D View sidebar and the tests draw the very same thing.
"""

from __future__ import annotations

import bpy

LIGHT_TYPES = {"SUN", "POINT"}
_KIND_ICONS = {
    "PARTICLES": "PARTICLES",
    "VOLUME": "OUTLINER_OB_VOLUME",
    "FLUID": "MOD_FLUIDSIM",
    "METABALL": "OUTLINER_OB_META",
    "MESH": "OUTLINER_OB_MESH",
}


# --------------------------------------------------------------------------- what to show


def active_cloud(context):
    ob = getattr(context, "object", None)
    return ob if ob is not None and ob.type == "MESH" and ob.cloudmatrix.is_cloud else None


def split_layout(layout):
    """A column with Blender's label | value split and no animation decorators."""
    col = layout.column()
    col.use_property_split = True
    col.use_property_decorate = False
    return col


def kind_of(cloud) -> str:
    """The source kind as read: the set kind, or what Auto detects ('' when it cannot tell)."""
    p = cloud.cloudmatrix
    if p.source_kind != "AUTO":
        return p.source_kind
    if p.source is None:
        return ""
    from ..blender import sources

    try:
        return sources.detect_kind(p.source)
    except ValueError:
        return ""


def counting_lights(scene) -> list:
    """The lights that light clouds: Sun and Point lights ticked and not disabled in renders."""
    return [
        ob
        for ob in scene.objects
        if ob.type == "LIGHT"
        and ob.data.type in LIGHT_TYPES
        and ob.cloudmatrix.use_light
        and not ob.hide_render
    ]


def light_problem(light) -> str:
    """Why a light lights no cloud ('' when it does)."""
    if light.data.type not in LIGHT_TYPES:
        return f"{light.data.type.title()} lights do not light clouds, only Sun and Point"
    if not light.cloudmatrix.use_light:
        return "Light Clouds is off"
    if light.hide_render:
        return "Disabled in renders"
    return ""


def _stats(cloud) -> dict:
    from ..blender import lighting

    return lighting.STATS.get(cloud.name, {})


def metaball_count(cloud) -> int:
    return int(_stats(cloud).get("count", len(cloud.data.vertices)))


def detected_text(cloud) -> str:
    """What the cloud was made from, e.g. "120 of 300 particles from 'Smoke'"."""
    p = cloud.cloudmatrix
    kind = kind_of(cloud)
    if p.source is None:
        return "No source object"
    if kind == "PARTICLES":
        systems = p.source.particle_systems
        psys = p.particle_system or (systems[0].name if len(systems) else "")
        total = f" of {p.measured_count}" if p.measured_count else ""
        return f"{metaball_count(cloud)}{total} particles from '{psys}'"
    if kind == "VOLUME":
        return f"Volume, grid '{p.density_grid}'"
    if kind == "FLUID":
        return f"Fluid domain cache, grid '{p.density_grid}'"
    if kind == "METABALL":
        return "Metaball, one per element" if p.metaball_mode == "ELEMENTS" else "Metaball, filled"
    if kind == "MESH":
        return "Mesh, filled inside"
    return f"'{p.source.name}' cannot become a cloud"


def warnings(cloud, scene) -> list[tuple[str, str]]:
    """(text, icon) of everything the artist should know about: a stale bake, no light, a source
    disabled in renders, the last error."""
    from ..blender import bake, sources

    out = []
    p = cloud.cloudmatrix
    stale = bake.stale_reason(cloud, scene)
    st = _stats(cloud)
    if stale:
        out.append((f"Bake is stale: {stale}", "ERROR"))
    elif (
        bake.is_baked(cloud)
        and p.baked_start <= scene.frame_current <= p.baked_end
        and st.get("frame") == scene.frame_current
        and not str(st.get("status", "")).startswith("baked")
    ):
        out.append(("This frame does not match the bake: it is lit live", "ERROR"))
    if not counting_lights(scene):
        out.append(("No Sun or Point light lights the cloud: sky light only", "INFO"))
    src = p.source
    if src is not None and src.hide_render:
        if sources.is_animated(src):
            out.append(("Source disabled in renders: its animation will not render", "ERROR"))
        else:
            out.append(("Source disabled in renders (fine while it does not move)", "INFO"))
    if st.get("note"):  # the source's fill (a budget under a mesh's skin)
        out.append((str(st["note"]), "INFO"))
    status = str(st.get("status", ""))
    if status.startswith("Cloud '"):
        out.append((status, "ERROR"))
    return out


def clouds_lit_by(light, scene) -> list:
    from ..blender import lighting

    return lighting.clouds(scene) if not light_problem(light) else []


# --------------------------------------------------------------------------- summary


def draw_summary(layout, cloud, scene) -> None:
    """What the cloud is and how it stands: detected source, counts, warnings."""
    st = _stats(cloud)
    col = layout.column(align=True)
    col.label(text=detected_text(cloud), icon=_KIND_ICONS.get(kind_of(cloud), "QUESTION"))
    col.label(text=f"Metaballs: {metaball_count(cloud)}")
    ms = st.get("ms")
    matrix = st.get("matrix", "-")
    col.label(text=f"Matrix: {matrix}, {ms:.1f} ms" if ms is not None else f"Matrix: {matrix}")
    for text, icon in warnings(cloud, scene):
        col.label(text=text, icon=icon)


def draw_main_buttons(layout, cloud) -> None:
    from ..blender import bake

    row = layout.row(align=True)
    row.operator("cloudmatrix.relight", icon="LIGHT_SUN")
    if bake.is_baked(cloud):
        row.operator("cloudmatrix.delete_bake", text="Delete Bake", icon="TRASH")
    else:
        row.operator("cloudmatrix.bake", text="Bake", icon="RENDER_ANIMATION")


# --------------------------------------------------------------------------- sub-panels


def draw_source(layout, cloud) -> None:
    p = cloud.cloudmatrix
    col = split_layout(layout)
    col.prop(p, "source")
    col.prop(p, "source_kind", text="Kind")
    kind = kind_of(cloud)
    src = p.source
    if kind == "PARTICLES" and src is not None:
        col.prop_search(p, "particle_system", src, "particle_systems")
    elif kind in ("VOLUME", "FLUID"):  # the grid, and optics from the source's material
        col.prop(p, "grid")
        col.prop(p, "grid_multiplier")
        col.prop(p, "density_threshold")
        col.prop(p, "use_source_material")
        draw_optics_status(col, p)
        if kind == "FLUID":
            draw_cache_status(col, src)
    elif kind == "METABALL":
        col.prop(p, "metaball_mode")
    col.prop(p, "radius_scale")
    col.prop(p, "hide_source")


def optics_from_material(props) -> bool:
    """Whether the cloud's optics come from its source's material now."""
    from ..blender import material_optics

    return material_optics.cloud_optics(props)[0] is not None


def draw_optics_status(layout, props) -> None:
    """One status line: where the cloud's optics come from and, if not from the material, why."""
    from ..blender import material_optics

    opt, desc = material_optics.cloud_optics(props)
    layout.label(text=f"Optics: {desc}", icon="MATERIAL" if opt is not None else "INFO")


def draw_cache_status(layout, domain) -> None:
    """How much of a fluid domain's cache is baked, or how to bake it."""
    from ..blender import fluid

    files = fluid.baked_files(domain)
    if files:
        layout.label(text=f"Cache: {len(files)} frames baked", icon="CHECKMARK")
    else:
        layout.label(text=f"Cache not baked: {fluid.HOW_TO_BAKE}", icon="ERROR")


def draw_shading(layout, cloud) -> None:
    p = cloud.cloudmatrix
    col = split_layout(layout)
    if p.optics_version >= 1:  # Density per unit and Color (properties.uses_density)
        sub = col.column()
        sub.active = not optics_from_material(p)  # the material's, while it is read
        sub.prop(p, "density")
        sub.prop(p, "color")
    else:  # a cloud saved before Density: its own settings, as it was saved
        col.prop(p, "extinction", slider=True)
        col.prop(p, "albedo", slider=True)
        if kind_of(cloud) in ("VOLUME", "FLUID") and not optics_from_material(p):
            col.prop(p, "density_reference")
        col.operator("cloudmatrix.use_density", icon="SHADING_RENDERED")
    col.separator()
    col.prop(p, "phase_model")
    if p.phase_model == "SPLIT":
        col.prop(p, "direct_g", text="Anisotropy", slider=True)
    else:
        col.prop(p, "phase_weight", slider=True)


def draw_advanced(layout, cloud) -> None:
    """The split model's constants (fitted against a path tracer; rarely touched)."""
    p = cloud.cloudmatrix
    col = split_layout(layout)
    if p.phase_model != "SPLIT":
        col.label(text="Only for the Physical phase model", icon="INFO")
        return
    from ..blender import lighting

    if lighting.multiple_scattering_model() is None:  # the solve replaces the diffuse lobe
        col.prop(p, "diffuse_g", slider=True)
        col.prop(p, "diffuse_gain")
    model = lighting.multiple_scattering_model()
    if model is not None and model.sun_depth:  # suns take their beam at each centre
        col.prop(p, "sample_depth", slider=True, text="Sample Depth (Point Lights)")
    else:
        col.prop(p, "sample_depth", slider=True)


def draw_detail(layout, cloud) -> None:
    p = cloud.cloudmatrix
    col = split_layout(layout)
    col.prop(p, "budget_mode")
    if p.budget_mode == "FIXED":
        col.prop(p, "budget")
    else:
        col.prop(p, "min_pixels")
        col.prop(p, "max_metaballs")
    if p.optics_version < 1:  # Density is the same at any detail; older clouds opt in
        col.prop(p, "same_look_at_any_detail")
    col.separator()
    col.prop(p, "scale")
    col.prop(p, "matrix_mode")
    if p.matrix_mode == "CUSTOM":
        col.prop(p, "matrix_resolution")
    st = _stats(cloud)
    info = layout.column(align=True)
    info.label(text=f"Metaballs: {metaball_count(cloud)}")
    info.label(text=f"Matrix: {st.get('matrix', '-')}")
    ms = st.get("ms")
    if ms is not None:
        kernel = f" ({st['kernel']})" if "kernel" in st else ""
        info.label(text=f"First Pass: {ms:.1f} ms{kernel}")
    if "total_ms" in st:  # the last relight, end to end, and its source read
        info.label(text=f"Relight: {st['total_ms']:.1f} ms (source {st['source_ms']:.1f} ms)")
    layout.operator("cloudmatrix.relight", text="Refit to Camera", icon="CAMERA_DATA").refit = True


def draw_light_list(layout, scene) -> None:
    col = layout.column(align=True)
    lights = [o for o in scene.objects if o.type == "LIGHT"]
    if not lights:
        col.label(text="No lights in the scene", icon="INFO")
    for ob in lights:
        row = col.row(align=True)
        problem = light_problem(ob)
        row.active = not problem
        row.prop(ob.cloudmatrix, "use_light", text=ob.name)
        off = ob.data.type in LIGHT_TYPES and not ob.cloudmatrix.use_light  # the box says it
        row.label(text=ob.data.type.title() if off or not problem else problem)
    layout.operator("cloudmatrix.use_selected_lights", icon="RESTRICT_SELECT_OFF")


def draw_sky(layout, scene) -> None:
    sp = scene.cloudmatrix
    col = split_layout(layout)
    col.prop(sp, "ambient_mode")
    if sp.ambient_mode == "CUSTOM":
        col.prop(sp, "ambient_color")
    if sp.ambient_mode != "NONE":
        col.prop(sp, "ambient_strength")


def draw_lighting(layout, cloud, scene) -> None:
    draw_light_list(layout, scene)
    draw_sky(layout, scene)
    col = split_layout(layout)
    col.prop(cloud.cloudmatrix, "live")
    sub = col.column()
    sub.active = cloud.cloudmatrix.live
    sub.prop(scene.cloudmatrix, "live_throttle")
    col.prop(scene.cloudmatrix, "cull_hidden")


def draw_bake(layout, cloud, scene) -> None:
    from ..blender import bake

    p = cloud.cloudmatrix
    baked = bake.is_baked(cloud)
    col = split_layout(layout)
    col.enabled = not baked  # like Blender's caches: delete the bake to change what it holds
    col.prop(p, "cache_dir")
    col.prop(p, "use_scene_range")
    sub = col.column(align=True)
    sub.active = not p.use_scene_range
    sub.prop(p, "bake_start", text="Frame Start")
    sub.prop(p, "bake_end", text="End")
    if p.cache_dir.startswith("//") and not bpy.data.filepath:
        layout.label(text="Save the .blend file first: the bake is stored next to it", icon="INFO")
    if baked:
        layout.label(text=f"Baked frames {p.baked_start}-{p.baked_end}", icon="CHECKMARK")
        stale = bake.stale_reason(cloud, scene)
        if stale:
            layout.label(text=f"Bake is stale: {stale}", icon="ERROR")
    row = layout.row(align=True)
    if baked:
        row.operator("cloudmatrix.delete_bake", text="Delete Bake", icon="TRASH")
    else:
        row.operator("cloudmatrix.bake", text="Bake", icon="RENDER_ANIMATION")
    row = layout.row(align=True)
    row.operator("cloudmatrix.bake", text="Bake All").all_clouds = True
    row.operator("cloudmatrix.delete_bake", text="Delete All Bakes").all_clouds = True


def settings_enabled(cloud) -> bool:
    """Baked settings are greyed out until the bake is deleted (as Blender's fluid bakes)."""
    from ..blender import bake

    return not bake.is_baked(cloud)


# --------------------------------------------------------------------------- lights


def draw_light(layout, light, scene) -> None:
    """A light's own CloudMatrix settings: its toggle and the clouds it lights."""
    layout.prop(light.cloudmatrix, "use_light")
    problem = light_problem(light)
    lit = clouds_lit_by(light, scene)
    col = layout.column(align=True)
    if problem:
        col.label(text=problem, icon="INFO")
    elif not lit:
        col.label(text="No cloud in the scene", icon="INFO")
    else:
        col.label(text=f"Lights {len(lit)} cloud(s):")
        for cloud in lit:
            col.label(text=f"{cloud.name} ({metaball_count(cloud)} metaballs)", icon="MESH_DATA")
