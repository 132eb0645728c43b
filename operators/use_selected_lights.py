"""``cloudmatrix.use_selected_lights``: only the selected Sun/Point lights light clouds."""

import bpy


class CLOUDMATRIX_OT_use_selected_lights(bpy.types.Operator):
    bl_idname = "cloudmatrix.use_selected_lights"
    bl_label = "Use Selected Lights"
    bl_description = "Let exactly the selected Sun and Point lights light the clouds"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        sel = {o.name for o in (getattr(context, "selected_objects", None) or [])}
        n = 0
        for ob in context.scene.objects:
            if ob.type == "LIGHT":
                ob.cloudmatrix.use_light = ob.name in sel and ob.data.type in {"SUN", "POINT"}
                n += ob.cloudmatrix.use_light
        if not n:
            self.report({"WARNING"}, "No Sun or Point light selected: clouds get ambient only")
        return {"FINISHED"}
