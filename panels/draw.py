"""Drawing shared by the panels (no registration here)."""

from __future__ import annotations


def draw_cloud_settings(layout, cloud) -> None:
    p = cloud.cloudmatrix
    col = layout.column()
    col.use_property_split = True
    col.use_property_decorate = False
    col.prop(p, "source")
    col.prop(p, "source_kind")
    kind = p.source_kind
    if p.source is not None and kind == "AUTO":
        from ..blender import sources

        try:
            kind = sources.detect_kind(p.source)
        except ValueError:
            kind = "AUTO"
    if kind == "PARTICLES" and p.source is not None:
        col.prop_search(p, "particle_system", p.source, "particle_systems")
    elif kind in ("VOLUME", "FLUID"):  # H5 (issue 9): grid choice and the source's material
        col.prop(p, "grid")
        col.prop(p, "grid_multiplier")
        col.prop(p, "density_threshold")
        col.prop(p, "use_source_material")
        draw_optics_status(col, p)
        if kind == "FLUID":
            draw_cache_status(col, p.source)
        if not optics_from_material(p):
            col.prop(p, "density_reference")
    elif kind == "METABALL":
        col.prop(p, "metaball_mode")
    col.prop(p, "radius_scale")

    col.separator()
    col.prop(p, "albedo", slider=True)
    col.prop(p, "extinction", slider=True)
    col.prop(p, "phase_model")
    if p.phase_model == "SPLIT":
        box = col.box()
        sub = box.column()
        sub.use_property_split = True
        sub.use_property_decorate = False
        sub.prop(p, "direct_g", slider=True)
        sub.prop(p, "diffuse_g", slider=True)
        sub.prop(p, "diffuse_gain")
        sub.prop(p, "sample_depth", slider=True)
    else:
        col.prop(p, "phase_weight", slider=True)

    col.separator()
    col.prop(p, "scale")
    col.prop(p, "matrix_mode")
    if p.matrix_mode == "CUSTOM":
        col.prop(p, "matrix_resolution")
    col.prop(p, "budget_mode")
    if p.budget_mode == "FIXED":
        col.prop(p, "budget")
    else:
        col.prop(p, "min_pixels")
        col.prop(p, "max_metaballs")
    col.prop(p, "live")
    row = layout.row(align=True)
    row.operator("cloudmatrix.relight", icon="LIGHT_SUN")
    row.operator("cloudmatrix.relight", text="Refit to Camera", icon="CAMERA_DATA").refit = True


def optics_from_material(props) -> bool:
    """H5 (issue 9): whether the cloud's optics come from its source's material now."""
    from ..blender import material_optics

    return material_optics.cloud_optics(props)[0] is not None


def draw_optics_status(layout, props) -> None:
    """H5 (issue 9): one status line: where the cloud's optics come from and, if not from the
    material, why."""
    from ..blender import material_optics

    opt, desc = material_optics.cloud_optics(props)
    layout.label(text=f"Optics: {desc}", icon="MATERIAL" if opt is not None else "INFO")


def draw_cache_status(layout, domain) -> None:
    """H5 (issue 9): how much of a fluid domain's cache is baked, or how to bake it."""
    from ..blender import fluid

    files = fluid.baked_files(domain)
    if files:
        layout.label(text=f"Cache: {len(files)} frames baked", icon="CHECKMARK")
    else:
        layout.label(text=f"Cache not baked: {fluid.HOW_TO_BAKE}", icon="ERROR")


def draw_stats(layout, cloud) -> None:
    from ..blender import lighting

    st = lighting.STATS.get(cloud.name, {})
    box = layout.box()
    col = box.column(align=True)
    col.label(text=f"Metaballs: {st.get('count', len(cloud.data.vertices))}")
    col.label(text=f"Matrix: {st.get('matrix', '-')}")
    ms = st.get("ms")
    col.label(text=f"First pass: {ms:.1f} ms" if ms is not None else "First pass: -")
    status = st.get("status")
    if status and status != "ok":
        col.label(text=status, icon="ERROR" if "Cloud '" in status else "INFO")


def draw_bake(layout, cloud) -> None:
    p = cloud.cloudmatrix
    col = layout.column()
    col.use_property_split = True
    col.use_property_decorate = False
    col.prop(p, "cache_dir")
    row = col.row(align=True)
    row.prop(p, "bake_start")
    row.prop(p, "bake_end")
    row = layout.row(align=True)
    row.operator("cloudmatrix.bake", icon="RENDER_ANIMATION")
    row.operator("cloudmatrix.clear_bake", icon="TRASH")
    if p.baked_end >= p.baked_start:
        layout.label(text=f"Baked frames {p.baked_start}-{p.baked_end}", icon="CHECKMARK")
    else:
        layout.label(text="Not baked: frames are lit live")


def draw_lights(layout, scene) -> None:
    sp = scene.cloudmatrix
    col = layout.column(align=True)
    lights = [o for o in scene.objects if o.type == "LIGHT"]
    if not lights:
        col.label(text="No lights in the scene", icon="INFO")
    for ob in lights:
        row = col.row(align=True)
        ok = ob.data.type in {"SUN", "POINT"}
        row.active = ok
        row.prop(ob.cloudmatrix, "use_light", text=ob.name)
        row.label(text=ob.data.type.title() if ok else f"{ob.data.type.title()} (not supported)")
    layout.operator("cloudmatrix.use_selected_lights")
    col = layout.column()
    col.use_property_split = True
    col.use_property_decorate = False
    col.prop(sp, "ambient_mode")
    if sp.ambient_mode == "CUSTOM":
        col.prop(sp, "ambient_color")
    if sp.ambient_mode != "NONE":
        col.prop(sp, "ambient_strength")
    col.prop(sp, "throttle_ms")
