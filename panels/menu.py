"""Object > CloudMatrix in the 3D View's Object menu: Convert to Cloud and the scene-wide actions."""

import bpy


class CLOUDMATRIX_MT_object(bpy.types.Menu):
    bl_label = "CloudMatrix"
    bl_idname = "CLOUDMATRIX_MT_object"

    def draw(self, context):
        layout = self.layout
        layout.operator("cloudmatrix.convert", icon="OUTLINER_OB_VOLUME")
        layout.separator()
        layout.operator("cloudmatrix.relight", text="Relight All Clouds").all_clouds = True
        layout.operator("cloudmatrix.bake", text="Bake All").all_clouds = True
        layout.operator("cloudmatrix.delete_bake", text="Delete All Bakes").all_clouds = True


def draw_object_menu(self, context):
    """Appended to VIEW3D_MT_object."""
    self.layout.separator()
    self.layout.menu(CLOUDMATRIX_MT_object.bl_idname)


CLASSES = (CLOUDMATRIX_MT_object,)
