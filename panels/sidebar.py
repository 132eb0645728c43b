"""3D View sidebar > CloudMatrix tab: a compact summary of the cloud and the main buttons.

With a cloud active it shows that cloud; with a light active (what an artist selects to light a
cloud) the light's toggle, the clouds it lights and the cloud last shown here; otherwise Convert.
The full settings stay in Properties > Object.
"""

import bpy

from . import draw

#: the cloud last shown, per scene name (not saved): shown again while a light is selected
_remembered: dict[str, str] = {}


def remembered_cloud(scene):
    """The cloud last shown in the sidebar, else the scene's only cloud (None if neither)."""
    from ..blender import lighting

    clouds = lighting.clouds(scene)
    name = _remembered.get(scene.name)
    for cloud in clouds:
        if cloud.name == name:
            return cloud
    return clouds[0] if len(clouds) == 1 else None


def draw_cloud_card(layout, cloud, scene) -> None:
    box = layout.box()
    box.label(text=cloud.name, icon="OUTLINER_OB_VOLUME")
    draw.draw_summary(box, cloud, scene)
    col = draw.split_layout(box)
    col.prop(cloud.cloudmatrix, "live")


class CLOUDMATRIX_PT_sidebar(bpy.types.Panel):
    bl_label = "CloudMatrix"
    bl_idname = "CLOUDMATRIX_PT_sidebar"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "CloudMatrix"

    def draw(self, context):
        layout = self.layout
        scene = context.scene
        ob = context.active_object
        cloud = draw.active_cloud(context) if ob is not None else None
        if cloud is not None:
            _remembered[scene.name] = cloud.name
            draw_cloud_card(layout, cloud, scene)
            draw.draw_main_buttons(layout, cloud)
            layout.operator("cloudmatrix.relight", text="Refit to Camera").refit = True
            return
        if ob is not None and ob.type == "LIGHT":
            draw.draw_light(layout.box(), ob, scene)
            cloud = remembered_cloud(scene)
            if cloud is not None:
                draw_cloud_card(layout, cloud, scene)
            row = layout.row(align=True)
            row.operator(
                "cloudmatrix.relight", text="Relight All", icon="LIGHT_SUN"
            ).all_clouds = True
            row.operator("cloudmatrix.bake", text="Bake All").all_clouds = True
            return
        layout.operator("cloudmatrix.convert", icon="OUTLINER_OB_VOLUME")
        if ob is None:
            layout.label(text="Select particles, a volume, a metaball or a mesh")


class CLOUDMATRIX_PT_sidebar_lights(bpy.types.Panel):
    bl_label = "Lights and Sky"
    bl_idname = "CLOUDMATRIX_PT_sidebar_lights"
    bl_parent_id = "CLOUDMATRIX_PT_sidebar"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "CloudMatrix"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        draw.draw_light_list(self.layout, context.scene)
        draw.draw_sky(self.layout, context.scene)
        col = draw.split_layout(self.layout)
        col.prop(context.scene.cloudmatrix, "live_throttle")


CLASSES = (CLOUDMATRIX_PT_sidebar, CLOUDMATRIX_PT_sidebar_lights)
