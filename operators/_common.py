"""Small helpers shared by the operators."""

from __future__ import annotations


def target_clouds(context, all_clouds: bool = False) -> list:
    """The clouds an operator acts on: all in the scene, else the selected ones, else the active."""
    from ..blender import lighting

    scene_clouds = lighting.clouds(context.scene)
    if all_clouds:
        return scene_clouds
    sel = [o for o in (getattr(context, "selected_objects", None) or []) if o in scene_clouds]
    act = getattr(context, "active_object", None)
    if act is not None and act in scene_clouds and act not in sel:
        sel.insert(0, act)
    return sel


def active_cloud(context):
    ob = getattr(context, "active_object", None) or getattr(context, "object", None)
    return ob if ob is not None and ob.type == "MESH" and ob.cloudmatrix.is_cloud else None


#: editors whose buttons and menus show Convert to Cloud; elsewhere (scripts, the Python console,
#: headless runs) the operator may name its source with ``source=``, so poll cannot judge it
UI_AREAS = frozenset({"VIEW_3D", "PROPERTIES", "OUTLINER"})


def in_ui(context) -> bool:
    area = getattr(context, "area", None)
    return area is not None and area.type in UI_AREAS


def convert_problem(ob) -> str:
    """Why ``ob`` cannot become a cloud ('' when it can): a sentence for the greyed-out button."""
    if ob is None:
        return "Select the object to make a cloud from: particles, a volume, a metaball or a mesh"
    if ob.cloudmatrix.is_cloud:
        return f"'{ob.name}' is already a cloud; select its source to convert it"
    if ob.type not in {"MESH", "VOLUME", "META"}:
        kind = ob.type.replace("_", " ").title()
        return (
            f"'{ob.name}' is a {kind}: only particles, volumes, metaballs and meshes become clouds"
        )
    if ob.type == "MESH" and not len(ob.particle_systems) and not len(ob.data.polygons):
        return f"Mesh '{ob.name}' has no faces to fill and no particle system"
    if ob.type == "VOLUME" and not ob.data.filepath:
        return f"Volume '{ob.name}' has no OpenVDB file"
    if ob.type == "META" and not len(ob.data.elements):
        return f"Metaball '{ob.name}' has no elements"
    return ""
