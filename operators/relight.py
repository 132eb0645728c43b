"""``cloudmatrix.relight``: run the first pass now."""

import bpy
from bpy.props import BoolProperty

from ._common import target_clouds


class CLOUDMATRIX_OT_relight(bpy.types.Operator):
    bl_idname = "cloudmatrix.relight"
    bl_label = "Relight"
    bl_description = (
        "Relight the selected clouds now; Refit also sets their metaball count and matrix size "
        "for the current camera"
    )
    bl_options = {"REGISTER", "UNDO"}

    refit: BoolProperty(
        name="Refit to Camera",
        description="Set the metaball count and matrix size for the current camera",
        default=False,
    )
    all_clouds: BoolProperty(
        name="All Clouds", description="Relight every cloud in the scene", default=False
    )

    @classmethod
    def poll(cls, context):
        return context.scene is not None

    def execute(self, context):
        from ..blender import lighting

        clouds = target_clouds(context, self.all_clouds)
        if not clouds:
            self.report({"ERROR"}, "Relight: no cloud selected")
            return {"CANCELLED"}
        dg = context.evaluated_depsgraph_get()
        errors = []
        for cloud in clouds:
            try:
                lighting.update_cloud(cloud, context.scene, dg, force=True, refit=self.refit)
            except lighting.CloudError as e:
                errors.append(str(e))
        if errors:
            self.report({"ERROR"}, "; ".join(errors))
            return {"CANCELLED"} if len(errors) == len(clouds) else {"FINISHED"}
        return {"FINISHED"}
