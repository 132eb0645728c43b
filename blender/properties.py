"""One PropertyGroup per ID type: ``Object.cloudmatrix`` and ``Scene.cloudmatrix``.

``Object.cloudmatrix`` serves both clouds (``is_cloud``) and lights (``use_light``: whether a Sun or
Point light counts for clouds). Values that a render needs (source, settings, the resolved budget and
matrix element size, the bake folder) live here so they are saved in the .blend; runtime statistics
(milliseconds, matrix size) live in ``lighting.STATS`` and are not saved.
"""

from __future__ import annotations

import bpy
from bpy.props import (
    BoolProperty,
    EnumProperty,
    FloatProperty,
    FloatVectorProperty,
    IntProperty,
    PointerProperty,
    StringProperty,
)

from .. import cloudmatrix as cm
from ..cloudmatrix.multiple_scattering import MultipleScattering
from . import source_visibility

#: Defaults of the split model: the constants fitted against a path tracer (cloudmatrix.presets,
#: docs/evaluation.md); the Physical model with multiple scattering reads only direct_g (the
#: medium's g) and sample_depth of them.
_FIT = cm.presets.SPLIT_PHASE
#: direct_g: the medium's Henyey-Greenstein g for the unscattered beam
SPLIT_DIRECT_G = _FIT.direct_g
#: diffuse_g / diffuse_gain: the broader lobe and its gain for light that has already scattered
SPLIT_DIFFUSE_G = _FIT.diffuse_g
SPLIT_DIFFUSE_GAIN = _FIT.diffuse_gain
#: where inside a metaball its light is taken for pass two (1 = after it, 0 = as it arrives)
SPLIT_SAMPLE_DEPTH = cm.presets.SPLIT_FIRST_PASS["sample_depth"]
#: the lobe of the light delta-M keeps in the beam (multiple scattering, cm.MultipleScattering)
PEAK_G = MultipleScattering().peak_g

PHASE_MODELS = (
    (
        "SPLIT",
        "Physical",
        "Light that has not scattered yet keeps the strong forward scattering of cloud droplets, "
        "light that has scattered spreads more broadly",
    ),
    (
        "RAYLEIGH",
        "Rayleigh",
        "Rayleigh scattering for all light: a simpler, flatter look",
    ),
)

METABALL_MODES = (
    ("FILL", "Fill", "Fill the metaball's shape with small metaballs, as many as the budget"),
    ("ELEMENTS", "Elements", "One metaball for each element"),
)

#: (identifier, name, description, number): a .blend stores the number, so every kind keeps its
#: own for good and a new kind takes the next free one, wherever it is listed
SOURCE_KINDS = (
    ("AUTO", "Auto", "Particles if the object has a particle system, else its object type", 0),
    ("PARTICLES", "Particles", "The living particles of a particle system, sized by particle size",
     1),
    ("VOLUME", "Volume", "The density grid of an OpenVDB volume, also an animated sequence", 2),
    ("FLUID", "Fluid Domain", "The baked OpenVDB cache of a gas (smoke, fire) fluid domain", 5),
    ("METABALL", "Metaball", "The inside of a metaball object", 3),
    ("MESH", "Mesh", "The inside of a closed mesh", 4),
)


#: ``optics_version`` of clouds made now (Convert sets it; a file saved before it existed reads 0
#: and keeps Extinction per metaball and the grey Albedo, so it looks as it was saved)
OPTICS_VERSION = 1


def uses_density(props) -> bool:
    """Whether the cloud's optics are Density (per unit) and Color, not the older Extinction
    ratio and Albedo."""
    return props.optics_version >= 1


#: called (no arguments) when a setting the lighting reads changes; the handlers add their
#: throttled relight here at register, so the settings need not import what they trigger
ON_CHANGE: list = []


def _changed(self, context):
    for fn in ON_CHANGE:
        fn()


def _hide_source_changed(self, context):
    cloud = self.id_data
    scene = context.scene if context is not None and context.scene else bpy.context.scene
    source_visibility.apply(cloud, scene)


def _grid_items(self, context):
    from . import grid_choice

    return grid_choice.cloud_grid_items(self, context)


def _get_grid(self):
    from . import grid_choice

    return grid_choice.get_cloud_grid(self)


def _set_grid(self, value):
    from . import grid_choice

    grid_choice.set_cloud_grid(self, value)


def _poll_source(self, obj):
    return not obj.cloudmatrix.is_cloud and obj.type in {"MESH", "VOLUME", "META"}


class CloudMatrixObjectProperties(bpy.types.PropertyGroup):
    # --- light objects ---
    use_light: BoolProperty(
        name="Light Clouds",
        description="This Sun or Point light lights CloudMatrix clouds (Spot and Area lights "
        "never do)",
        default=True,
        update=_changed,
    )

    # --- cloud objects ---
    is_cloud: BoolProperty(
        name="Is Cloud",
        description="This object is a CloudMatrix cloud",
        default=False,
        options={"HIDDEN"},
    )
    source: PointerProperty(
        name="Source",
        type=bpy.types.Object,
        description="Object the cloud is made from; CloudMatrix never changes or deletes it",
        poll=_poll_source,
        update=_changed,
    )
    source_kind: EnumProperty(
        name="Source Kind",
        description="How the source object is read",
        items=SOURCE_KINDS,
        default="AUTO",
        update=_changed,
    )
    particle_system: StringProperty(
        name="Particle System",
        description="Particle system the cloud follows; empty for the first one",
        update=_changed,
    )
    density_grid: StringProperty(
        name="Density Grid",
        description="Grid of the volume that holds the density",
        default="density",
        update=_changed,
    )
    # --- H5 (issue 9): grid choice, multiplier, the source's material ---
    grid: EnumProperty(
        name="Grid",
        description="Float grid of the volume or fluid cache that holds the density",
        items=_grid_items,
        get=_get_grid,
        set=_set_grid,
        update=_changed,
    )
    grid_multiplier: FloatProperty(
        name="Multiplier",
        description="Multiplier on the grid's values",
        default=1.0,
        min=0.0,
        soft_max=10.0,
        update=_changed,
    )
    use_source_material: BoolProperty(
        name="Use Source Material",
        description="Take extinction, albedo and phase g from the source's volume material "
        "(Principled Volume, Volume Scatter or Absorption), as Cycles renders it; off: this "
        "cloud's own settings",
        default=True,
        update=_changed,
    )
    density_reference: FloatProperty(
        name="Density Reference",
        description="Grid value that gives a metaball the full Extinction (clouds saved before "
        "Density)",
        default=1.0,
        min=1e-6,
        soft_max=100.0,
        update=_changed,
    )
    density_threshold: FloatProperty(
        name="Density Threshold",
        description="Parts of the volume thinner than this stay empty",
        default=0.01,
        min=0.0,
        update=_changed,
    )
    metaball_mode: EnumProperty(
        name="Metaball Mode",
        items=METABALL_MODES,
        description="How a metaball source becomes cloud metaballs",
        default="FILL",
        update=_changed,
    )
    hide_source: BoolProperty(
        name="Hide Source",
        description="Hide the source in renders (every engine, particle instances too) and the "
        "viewport; it stays evaluated, so the cloud follows its animation. Off restores it",
        default=False,
        update=_hide_source_changed,
    )
    same_look_at_any_detail: BoolProperty(
        name="Same Look at Any Detail",
        description="For a cloud saved before Density: a metaball's optical depth grows with its "
        "size, so the cloud's total density does not change with the metaball budget "
        "(Extinction then holds for a fill of 5000 metaballs, or one metaball per particle)",
        default=False,
        update=_changed,
    )
    radius_scale: FloatProperty(
        name="Radius Scale",
        description="Multiplier on the size of every metaball",
        default=1.0,
        min=0.0,
        soft_max=4.0,
        update=_changed,
    )

    # --- optics: Density and Color (OPTICS_VERSION); Albedo and Extinction for older clouds ---
    optics_version: IntProperty(
        name="Optics Version",
        description="0: a cloud saved before Density and Color (Extinction per metaball, grey "
        "Albedo); 1: Density per unit length and Color, the same look at any detail",
        default=0,
        options={"HIDDEN"},
        update=_changed,
    )
    density: FloatProperty(
        name="Density",
        description="Extinction per unit length, as the Density of Cycles' volume shaders "
        "(times the grid's values for a volume); the same look at any detail",
        default=1.0,
        min=0.0,
        soft_max=100.0,
        precision=3,
        update=_changed,
    )
    color: FloatVectorProperty(
        name="Color",
        description="Share of the light of each colour that the cloud scatters rather than "
        "absorbs; white clouds scatter nearly all",
        subtype="COLOR",
        size=3,
        min=0.0,
        max=1.0,
        default=(0.99, 0.99, 0.99),
        update=_changed,
    )
    albedo: FloatProperty(
        name="Albedo",
        description="Share of the light a metaball scatters rather than absorbs (clouds saved "
        "before Color)",
        default=0.99,
        min=0.0,
        max=1.0,
        update=_changed,
    )
    extinction: FloatProperty(
        name="Extinction",
        description="Share of the light one metaball removes through its centre, whatever its "
        "size (clouds saved before Density)",
        default=0.3,
        min=0.0,
        max=0.999,
        update=_changed,
    )
    phase_model: EnumProperty(
        name="Phase Model",
        description="How the cloud scatters light toward the camera",
        items=PHASE_MODELS,
        default="SPLIT",
        update=_changed,
    )
    direct_g: FloatProperty(
        name="Direct Anisotropy",
        description="Forward scattering of light that has not scattered yet: 0 scatters evenly, "
        "toward 1 more light goes straight on",
        default=SPLIT_DIRECT_G,
        min=-0.99,
        max=0.99,
        soft_min=0.0,
        soft_max=0.95,
        update=_changed,
    )
    diffuse_g: FloatProperty(
        name="Diffuse Anisotropy",
        description="Forward scattering of light that has already scattered inside the cloud",
        default=SPLIT_DIFFUSE_G,
        min=-0.99,
        max=0.99,
        soft_min=0.0,
        soft_max=0.95,
        update=_changed,
    )
    diffuse_gain: FloatProperty(
        name="Diffuse Gain",
        description="Brightness of the light that has already scattered inside the cloud",
        default=SPLIT_DIFFUSE_GAIN,
        min=0.0,
        soft_max=100.0,
        update=_changed,
    )
    sample_depth: FloatProperty(
        name="Sample Depth",
        description="Where inside each metaball its light is read: 1 after passing through it, 0 as "
        "it arrives",
        default=SPLIT_SAMPLE_DEPTH,
        min=0.0,
        max=1.0,
        update=_changed,
    )
    phase_weight: FloatProperty(
        name="Rayleigh Amount",
        description="1 scatters as Rayleigh, 0 evenly in all directions",
        default=1.0,
        min=0.0,
        max=1.0,
        update=_changed,
    )
    scale: FloatProperty(
        name="Scale Factor",
        description="Size of the light matrix against the metaballs: lower is faster and coarser",
        default=0.5,
        min=0.05,
        max=1.0,
        update=_changed,
    )
    matrix_mode: EnumProperty(
        name="Matrix Resolution",
        items=(
            (
                "AUTO",
                "Auto",
                "One element per render pixel at the cloud's distance (finer for metaballs smaller "
                "than that), set at convert and refit",
            ),
            ("CUSTOM", "Custom", "A set number of elements across the cloud"),
        ),
        description="How fine the matrix that carries light through the cloud is",
        default="AUTO",
        update=_changed,
    )
    matrix_resolution: IntProperty(
        name="Elements",
        description="Matrix elements across the cloud's largest extent",
        default=256,
        min=8,
        max=4096,
        update=_changed,
    )
    budget_mode: EnumProperty(
        name="Budget",
        items=(
            ("AUTO", "Auto", "No more metaballs than the camera can tell apart"),
            ("FIXED", "Fixed", "A set number of metaballs"),
        ),
        description="How many metaballs the cloud has",
        default="AUTO",
        update=_changed,
    )
    budget: IntProperty(
        name="Metaballs",
        description="Number of metaballs",
        default=5000,
        min=1,
        max=1_000_000,
        update=_changed,
    )
    min_pixels: FloatProperty(
        name="Min Radius",
        description="Smallest metaball radius worth drawing, in render pixels",
        subtype="PIXEL",
        default=4.0,
        min=0.5,
        soft_max=50.0,
        update=_changed,
    )
    max_metaballs: IntProperty(
        name="Max Metaballs",
        description="Most metaballs the automatic budget gives",
        default=20000,
        min=1,
        max=1_000_000,
        update=_changed,
    )
    live: BoolProperty(
        name="Live",
        description="Relight in the viewport as lights, the source or the frame change; renders "
        "always relight",
        default=True,
        update=_changed,
    )

    # --- measured at convert / refit (the source's size and the camera's view width there), and
    # resolved from that and the settings; saved so every process and machine renders the same ---
    measured_for: StringProperty(options={"HIDDEN"})
    measured_volume: FloatProperty(options={"HIDDEN"})
    measured_count: IntProperty(options={"HIDDEN"})
    measured_radius: FloatProperty(options={"HIDDEN"})
    measured_view: FloatProperty(options={"HIDDEN"})
    measured_extent: FloatProperty(default=1.0, options={"HIDDEN"})
    resolved_for: StringProperty(options={"HIDDEN"})
    resolved_spacing: FloatProperty(options={"HIDDEN"})
    resolved_cap: IntProperty(default=0, options={"HIDDEN"})  # 0: not resolved yet
    resolved_ref_radius: FloatProperty(options={"HIDDEN"})
    resolved_pixel_size: FloatProperty(options={"HIDDEN"})

    # --- bake cache ---
    cache_dir: StringProperty(
        name="Cache Folder",
        subtype="DIR_PATH",
        default="//cloudmatrix_cache/",
        description="Folder of the baked frames; // is the folder of the saved .blend file",
    )
    bake_start: IntProperty(name="Start", description="First frame to bake", default=1)
    bake_end: IntProperty(name="End", description="Last frame to bake", default=250)
    # Off in files from before it existed (they keep their range); Convert turns it on.
    use_scene_range: BoolProperty(
        name="Scene Frame Range",
        description="Bake the scene's frame range instead of the range set here",
        default=False,
    )
    baked_start: IntProperty(options={"HIDDEN"})
    baked_end: IntProperty(default=-1, options={"HIDDEN"})
    # what the bake was made from (bake.settings_digest, bake.source_fingerprint) and whether
    # the source changed since
    baked_settings: StringProperty(options={"HIDDEN"})
    baked_source: StringProperty(options={"HIDDEN"})
    bake_stale: BoolProperty(default=False, options={"HIDDEN"})


class CloudMatrixSceneProperties(bpy.types.PropertyGroup):
    ambient_mode: EnumProperty(
        name="Sky",
        description="Where the light from the sky that clouds get comes from",
        items=(
            ("WORLD", "World", "The world's background colour and strength"),
            ("CUSTOM", "Custom", "A colour set here"),
            ("NONE", "None", "No sky light, only Sun and Point lights"),
        ),
        default="WORLD",
        update=_changed,
    )
    ambient_color: FloatVectorProperty(
        name="Sky Color",
        description="Colour of the sky light",
        subtype="COLOR",
        size=3,
        min=0.0,
        default=(0.4, 0.5, 0.7),
        update=_changed,
    )
    ambient_strength: FloatProperty(
        name="Sky Strength",
        description="Multiplier on the sky light",
        default=1.0,
        min=0.0,
        soft_max=10.0,
        update=_changed,
    )
    live_throttle: FloatProperty(
        name="Live Throttle",
        description="Live relights slower than this wait this long after the previous one "
        "while a light moves; faster ones run at every move",
        subtype="TIME_ABSOLUTE",
        unit="TIME_ABSOLUTE",
        default=0.1,
        min=0.0,
        max=5.0,
        step=1,
        precision=3,
    )
    cull_hidden: BoolProperty(
        name="Cull Hidden Billboards",
        description="Renders leave out the billboards hidden whole behind the cloud from the "
        "scene camera (they add under 1/255 of the light to any pixel); found again for each "
        "rendered frame, never in the viewport",
        default=True,
    )
    # the throttle in milliseconds as files saved before Live Throttle had a unit stored it;
    # read once on load (upgrade_throttle), never drawn
    throttle_ms: IntProperty(default=100, min=0, max=5000, options={"HIDDEN"})


def upgrade_throttle(scene) -> bool:
    """Move a file's old ``throttle_ms`` (saved before Live Throttle had a time unit) into
    ``live_throttle`` (seconds) and unset it; True when there was one. Run on load."""
    sp = scene.cloudmatrix
    if scene.library is not None or not sp.is_property_set("throttle_ms"):
        return False
    if not sp.is_property_set("live_throttle"):
        sp.live_throttle = sp.throttle_ms / 1000.0
    sp.property_unset("throttle_ms")
    return True


CLASSES = (CloudMatrixObjectProperties, CloudMatrixSceneProperties)


def register() -> None:
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Object.cloudmatrix = PointerProperty(type=CloudMatrixObjectProperties)
    bpy.types.Scene.cloudmatrix = PointerProperty(type=CloudMatrixSceneProperties)


def unregister() -> None:
    del bpy.types.Scene.cloudmatrix
    del bpy.types.Object.cloudmatrix
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
