"""Properties editor > Object: the active cloud in sub-panels, Blender-style (label | value split).

CloudMatrix (summary, warnings, Relight / Bake) > Source, Shading (> Advanced, closed), Detail,
Lighting, Bake. Settings a bake holds are greyed out while the cloud is baked.
"""

import bpy

from . import draw


class CloudPanel:
    bl_space_type = "PROPERTIES"
    bl_region_type = "WINDOW"
    bl_context = "object"

    @classmethod
    def poll(cls, context):
        return draw.active_cloud(context) is not None


class CLOUDMATRIX_PT_object(CloudPanel, bpy.types.Panel):
    bl_label = "CloudMatrix"
    bl_idname = "CLOUDMATRIX_PT_object"

    def draw(self, context):
        cloud = draw.active_cloud(context)
        draw.draw_summary(self.layout, cloud, context.scene)
        draw.draw_main_buttons(self.layout, cloud)


class CloudSubPanel(CloudPanel):
    bl_parent_id = "CLOUDMATRIX_PT_object"


def settings_panel_draw(draw_settings):
    """The ``draw`` method of a sub-panel of settings a bake holds: ``draw_settings(layout,
    cloud)`` (a ``draw`` function), greyed out until the bake is deleted."""

    def draw_panel(self, context):
        cloud = draw.active_cloud(context)
        self.layout.enabled = draw.settings_enabled(cloud)
        draw_settings(self.layout, cloud)

    return draw_panel


class CLOUDMATRIX_PT_source(CloudSubPanel, bpy.types.Panel):
    bl_label = "Source"
    bl_idname = "CLOUDMATRIX_PT_source"
    draw = settings_panel_draw(draw.draw_source)


class CLOUDMATRIX_PT_shading(CloudSubPanel, bpy.types.Panel):
    bl_label = "Shading"
    bl_idname = "CLOUDMATRIX_PT_shading"
    draw = settings_panel_draw(draw.draw_shading)


class CLOUDMATRIX_PT_advanced(CloudSubPanel, bpy.types.Panel):
    bl_label = "Advanced"
    bl_idname = "CLOUDMATRIX_PT_advanced"
    bl_parent_id = "CLOUDMATRIX_PT_shading"
    bl_options = {"DEFAULT_CLOSED"}
    draw = settings_panel_draw(draw.draw_advanced)


class CLOUDMATRIX_PT_detail(CloudSubPanel, bpy.types.Panel):
    bl_label = "Detail"
    bl_idname = "CLOUDMATRIX_PT_detail"
    draw = settings_panel_draw(draw.draw_detail)


class CLOUDMATRIX_PT_lighting(CloudSubPanel, bpy.types.Panel):
    """Not greyed out when baked: lights and sky are the scene's; a change shows as a stale bake."""

    bl_label = "Lighting"
    bl_idname = "CLOUDMATRIX_PT_lighting"

    def draw(self, context):
        draw.draw_lighting(self.layout, draw.active_cloud(context), context.scene)


class CLOUDMATRIX_PT_object_bake(CloudSubPanel, bpy.types.Panel):
    """draw_bake greys out its own settings, not its buttons."""

    bl_label = "Bake"
    bl_idname = "CLOUDMATRIX_PT_object_bake"

    def draw(self, context):
        draw.draw_bake(self.layout, draw.active_cloud(context), context.scene)


CLASSES = (
    CLOUDMATRIX_PT_object,
    CLOUDMATRIX_PT_source,
    CLOUDMATRIX_PT_shading,
    CLOUDMATRIX_PT_advanced,
    CLOUDMATRIX_PT_detail,
    CLOUDMATRIX_PT_lighting,
    CLOUDMATRIX_PT_object_bake,
)
