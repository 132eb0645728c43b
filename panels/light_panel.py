"""Properties editor > Light (Object Data): whether the light lights clouds, and which."""

import bpy

from . import draw


class CLOUDMATRIX_PT_light(bpy.types.Panel):
    bl_label = "CloudMatrix"
    bl_idname = "CLOUDMATRIX_PT_light"
    bl_space_type = "PROPERTIES"
    bl_region_type = "WINDOW"
    bl_context = "data"

    @classmethod
    def poll(cls, context):
        ob = getattr(context, "object", None)
        return ob is not None and ob.type == "LIGHT"

    def draw(self, context):
        draw.draw_light(self.layout, context.object, context.scene)


CLASSES = (CLOUDMATRIX_PT_light,)
