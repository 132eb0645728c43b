"""``cloudmatrix.use_density``: clouds saved before Density get Density and Color."""

import bpy

from ._common import target_clouds


class CLOUDMATRIX_OT_use_density(bpy.types.Operator):
    bl_idname = "cloudmatrix.use_density"
    bl_label = "Use Density and Color"
    bl_description = (
        "Give the selected clouds saved before Density a Density and Color with the look they "
        "have at their current detail, the same at any other detail from then on"
    )
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        from ..blender import lighting, properties

        clouds = [c for c in target_clouds(context)
                  if not properties.uses_density(c.cloudmatrix)]
        if not clouds:
            self.report({"INFO"}, "Use Density and Color: no selected cloud saved before Density")
            return {"CANCELLED"}
        dg = context.evaluated_depsgraph_get()
        for cloud in clouds:
            try:
                lighting.switch_to_density(cloud)
                lighting.update_cloud(cloud, context.scene, dg, force=True)
            except (lighting.CloudError, ValueError) as e:
                self.report({"ERROR"}, str(e))
                return {"CANCELLED"}
        self.report({"INFO"}, f"{len(clouds)} cloud(s) now use Density and Color")
        return {"FINISHED"}
