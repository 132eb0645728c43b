"""``cloudmatrix.convert``: turn a scene object into a lit billboard cloud."""

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, StringProperty

from ..blender.properties import SOURCE_KINDS


def _grid_items(self, context):  # H5 (issue 9)
    from ..blender import grid_choice

    return grid_choice.operator_grid_items(self, context)


class CLOUDMATRIX_OT_convert(bpy.types.Operator):
    """Make a CloudMatrix cloud from the active object (particles, volume, metaball or mesh).
    The source object is linked, never changed"""

    bl_idname = "cloudmatrix.convert"
    bl_label = "Convert to Cloud"
    bl_options = {"REGISTER", "UNDO"}

    source: StringProperty(name="Source", description="Object name (empty: the active object)")
    kind: EnumProperty(name="Kind", items=SOURCE_KINDS, default="AUTO")
    particle_system: StringProperty(name="Particle System", description="Empty: the first one")
    metaball_mode: EnumProperty(
        name="Metaball Mode",
        items=(
            ("AUTO", "Auto", "Fill up to 500 elements, one metaball per element above"),
            ("FILL", "Fill", "Fill the metaball surface with small metaballs (budget spacing)"),
            ("ELEMENTS", "Elements", "One metaball per element"),
        ),
        default="AUTO",
    )
    # H5 (issue 9): volumes and fluid domains: which grid, a multiplier, the source's material
    grid: EnumProperty(
        name="Grid",
        description="Float grid of the volume or fluid cache that holds the density",
        items=_grid_items,
    )
    multiplier: FloatProperty(name="Multiplier", description="Multiplier on the grid's values",
                              default=1.0, min=0.0, soft_max=10.0)
    use_source_material: BoolProperty(
        name="Use Source Material",
        description="Extinction, albedo and phase from the source's volume material",
        default=True,
    )
    hide_source: BoolProperty(
        name="Hide Source",
        description="Hide the source from the render with ray visibility (it stays evaluated, "
        "so animation renders follow it; 'Disable in Renders' would not)",
        default=False,
    )

    @classmethod
    def poll(cls, context):
        return context.scene is not None

    def execute(self, context):
        from ..blender import lighting, sources

        src = bpy.data.objects.get(self.source) if self.source else context.active_object
        if src is None:
            name = f"'{self.source}'" if self.source else "(no active object)"
            self.report({"ERROR"}, f"Convert to Cloud: source object {name} not found")
            return {"CANCELLED"}
        if src.cloudmatrix.is_cloud:
            self.report({"ERROR"}, f"'{src.name}' is already a cloud")
            return {"CANCELLED"}
        try:
            cloud = lighting.make_cloud(
                context,
                src,
                self.kind,
                self.particle_system,
                metaball_mode=self.metaball_mode,
                hide_source=self.hide_source,
                settings=self._grid_settings(src),  # H5 (issue 9)
            )
        except (lighting.CloudError, sources.SourceError) as e:
            detail = str(e.__cause__ or e)
            self.report({"ERROR"}, f"Cannot convert '{src.name}': {detail}")
            return {"CANCELLED"}
        for ob in context.view_layer.objects:
            if ob.select_get():
                ob.select_set(False)
        if cloud.name in context.view_layer.objects:
            cloud.select_set(True)
            context.view_layer.objects.active = cloud
        if src.hide_render and sources.is_animated(src):
            self.report({"WARNING"}, f"'{src.name}' {sources.HIDDEN_IN_RENDER}")
        st = lighting.STATS.get(cloud.name, {})
        self.report(
            {"INFO"},
            f"Cloud '{cloud.name}': {st.get('count', 0)} metaballs, "
            f"first pass {st.get('ms', 0.0):.1f} ms",
        )
        return {"FINISHED"}

    def _grid_settings(self, src) -> dict:
        """H5 (issue 9): the grid (Auto: the material's Density Attribute, else density) and
        the optics settings a volume or fluid cloud starts with."""
        from ..blender import grid_choice

        grid = grid_choice.default_grid(src) if self.grid == grid_choice.AUTO else self.grid
        return {
            "density_grid": grid,
            "grid_multiplier": self.multiplier,
            "use_source_material": self.use_source_material,
        }
