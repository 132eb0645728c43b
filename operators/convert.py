"""``cloudmatrix.convert``: turn a scene object into a lit billboard cloud."""

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, StringProperty

from ..blender.properties import METABALL_MODES, SOURCE_KINDS
from ._common import convert_problem, in_ui


def _grid_items(self, context):  # H5 (issue 9)
    from ..blender import grid_choice

    return grid_choice.operator_grid_items(self, context)


class CLOUDMATRIX_OT_convert(bpy.types.Operator):
    bl_idname = "cloudmatrix.convert"
    bl_label = "Convert to Cloud"
    bl_description = (
        "Make a lit cloud from the active particles, volume, metaball or mesh; the source is "
        "linked, never changed"
    )
    bl_options = {"REGISTER", "UNDO"}

    source: StringProperty(
        name="Source", description="Name of the object to convert; empty for the active object"
    )
    kind: EnumProperty(
        name="Kind", description="How the source is read", items=SOURCE_KINDS, default="AUTO"
    )
    particle_system: StringProperty(
        name="Particle System",
        description="Particle system the cloud follows; empty for the first one",
    )
    metaball_mode: EnumProperty(
        name="Metaball Mode",
        items=(
            ("AUTO", "Auto", "Fill up to 500 elements, one metaball for each element above"),
            *METABALL_MODES,
        ),
        description="How a metaball source becomes cloud metaballs",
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
        description="Hide the source in every render engine (particle instances too) and the "
        "viewport; it stays evaluated, so animation renders follow it; turning the cloud's Hide "
        "Source off restores it",
        default=False,
    )

    if_exists: EnumProperty(
        name="If a Cloud Exists",
        description="What to do when the source already has a cloud",
        items=(
            ("SELECT", "Select It", "Select the source's existing cloud, make no new one"),
            ("NEW", "Make Another", "Make one more cloud of the same source"),
        ),
        default="SELECT",
    )

    @classmethod
    def poll(cls, context):
        if context.scene is None:
            return False
        if not in_ui(context):  # a script may name its source with source=
            return True
        problem = convert_problem(context.active_object)
        if problem:
            cls.poll_message_set(problem)
        return not problem

    def execute(self, context):
        from ..blender import lighting, render_checks, sources

        src = bpy.data.objects.get(self.source) if self.source else context.active_object
        if src is None:
            name = f"'{self.source}'" if self.source else "(no active object)"
            self.report({"ERROR"}, f"Convert to Cloud: source object {name} not found")
            return {"CANCELLED"}
        if src.cloudmatrix.is_cloud:
            self.report({"ERROR"}, f"'{src.name}' is already a cloud")
            return {"CANCELLED"}
        existing = [c for c in lighting.clouds(context.scene) if c.cloudmatrix.source == src]
        if existing and self.if_exists == "SELECT":
            _select(context, existing[0])
            self.report(
                {"INFO"},
                f"'{src.name}' already has the cloud '{existing[0].name}': selected it "
                "(Convert with 'Make Another' for a second one)",
            )
            return {"FINISHED"}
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
        cloud.cloudmatrix.use_scene_range = True  # new clouds bake the scene's frame range
        _select(context, cloud)
        if src.hide_render and sources.is_animated(src):
            self.report({"WARNING"}, f"'{src.name}' {sources.HIDDEN_IN_RENDER}")
        no_light = render_checks.no_light_warning(context.scene)
        if no_light:
            self.report({"WARNING"}, f"Cloud '{cloud.name}': {no_light}")
            print(f"CloudMatrix WARNING: Cloud '{cloud.name}': {no_light}")
        st = lighting.STATS.get(cloud.name, {})
        props = cloud.cloudmatrix
        grows = (
            f" (one per alive particle, up to {props.resolved_cap})"
            if props.source_kind == "PARTICLES"
            else ""
        )
        self.report(
            {"INFO"},
            f"Cloud '{cloud.name}': {st.get('count', 0)} metaballs{grows}, "
            f"first pass {st.get('ms', 0.0):.1f} ms",
        )
        return {"FINISHED"}

    def _grid_settings(self, src) -> dict:
        """The grid (Auto: the material's Density Attribute, else density) and the optics
        settings a volume or fluid cloud starts with."""
        from ..blender import grid_choice

        grid = grid_choice.default_grid(src) if self.grid == grid_choice.AUTO else self.grid
        return {
            "density_grid": grid,
            "grid_multiplier": self.multiplier,
            "use_source_material": self.use_source_material,
        }


def _select(context, cloud) -> None:
    """Make ``cloud`` the only selected and the active object."""
    for ob in context.view_layer.objects:
        if ob.select_get():
            ob.select_set(False)
    if cloud.name in context.view_layer.objects:
        cloud.select_set(True)
        context.view_layer.objects.active = cloud
