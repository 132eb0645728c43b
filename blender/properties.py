"""One PropertyGroup per ID type: ``Object.cloudmatrix`` and ``Scene.cloudmatrix``.

``Object.cloudmatrix`` serves both clouds (``is_cloud``) and lights (``use_light``: whether a Sun or
Point light counts for clouds). Values that a render needs (source, settings, the resolved budget and
matrix element size, the bake folder) live here so they are saved in the .blend; runtime statistics
(milliseconds, matrix size) live in ``handlers.STATS`` and are not saved.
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

#: Defaults of the split (physical) model: the constants fitted against a path tracer
#: (cloudmatrix.presets, docs/evaluation.md).
_FIT = cm.presets.PHYSICAL_PHASE
#: direct_g: the medium's Henyey-Greenstein g for the unscattered beam
SPLIT_DIRECT_G = _FIT.direct_g
#: diffuse_g / diffuse_gain: the broader lobe and its gain for light that has already scattered
SPLIT_DIFFUSE_G = _FIT.diffuse_g
SPLIT_DIFFUSE_GAIN = _FIT.diffuse_gain
#: where inside a metaball its light is taken for pass two (1 = after it, 0 = as it arrives)
SPLIT_SAMPLE_DEPTH = cm.presets.PHYSICAL_FIRST_PASS["sample_depth"]
#: first-pass constants of the fitted model (not exposed: they go with the fitted lobe)
SPLIT_FORWARD_FRACTION = cm.presets.PHYSICAL_FIRST_PASS["forward_fraction"]
SPLIT_RING_FACTOR = cm.presets.PHYSICAL_FIRST_PASS["ring_factor"]

PHASE_MODELS = (
    (
        "SPLIT",
        "Physical (split)",
        "Unscattered light gets the medium's forward Henyey-Greenstein lobe, scattered light a "
        "broader one (cloudmatrix.SplitPhase)",
    ),
    ("RAYLEIGH", "Rayleigh (paper)", "Rayleigh phase on all light (Eq. 4 of the paper)"),
)

SOURCE_KINDS = (
    ("AUTO", "Auto", "Particles if the object has a particle system, else by object type"),
    ("PARTICLES", "Particles", "Alive particles of a particle system; size is the radius"),
    ("VOLUME", "Volume", "Density grid of an OpenVDB volume (also animated sequences)"),
    ("FLUID", "Fluid Domain", "Baked OpenVDB cache of a gas (smoke, fire) fluid domain"),  # H5
    ("METABALL", "Metaball", "Blender metaball object: its elements' field, filled"),
    ("MESH", "Mesh", "Closed mesh, filled inside"),
)


def _changed(self, context):
    from . import handlers

    handlers.request_update()


def _grid_items(self, context):  # H5 (issue 9)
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
        description="This Sun or Point light lights CloudMatrix clouds",
        default=True,
        update=_changed,
    )

    # --- cloud objects ---
    is_cloud: BoolProperty(name="Is Cloud", default=False, options={"HIDDEN"})
    source: PointerProperty(
        name="Source",
        type=bpy.types.Object,
        description="Object the cloud is made from (never changed or deleted by CloudMatrix)",
        poll=_poll_source,
        update=_changed,
    )
    source_kind: EnumProperty(
        name="Source Kind", items=SOURCE_KINDS, default="AUTO", update=_changed
    )
    particle_system: StringProperty(
        name="Particle System",
        description="Name of the particle system (empty: the first one)",
        update=_changed,
    )
    density_grid: StringProperty(
        name="Density Grid",
        description="Name of the volume grid that holds density",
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
        description="Volume density that gives a metaball the full extinction ratio",
        default=1.0,
        min=1e-6,
        soft_max=100.0,
        update=_changed,
    )
    density_threshold: FloatProperty(
        name="Density Threshold",
        description="Volume blocks with a lower mean density get no metaball",
        default=0.01,
        min=0.0,
        update=_changed,
    )
    metaball_mode: EnumProperty(
        name="Metaball Mode",
        items=(
            ("FILL", "Fill", "Fill the metaball surface with small metaballs (budget spacing)"),
            ("ELEMENTS", "Elements", "One metaball per element"),
        ),
        default="FILL",
        update=_changed,
    )
    radius_scale: FloatProperty(
        name="Radius Scale",
        description="Multiplier on every metaball radius",
        default=1.0,
        min=0.0,
        soft_max=4.0,
        update=_changed,
    )

    albedo: FloatProperty(
        name="Albedo",
        description="Single-scattering albedo (alpha in the paper)",
        default=0.99,
        min=0.0,
        max=1.0,
        update=_changed,
    )
    extinction: FloatProperty(
        name="Extinction",
        description="Extinction ratio e of one metaball: the fraction of light removed through its centre",
        default=0.3,
        min=0.0,
        max=0.999,
        update=_changed,
    )
    phase_model: EnumProperty(
        name="Phase Model",
        description="How pass two scatters each metaball's light toward the camera",
        items=PHASE_MODELS,
        default="SPLIT",
        update=_changed,
    )
    direct_g: FloatProperty(
        name="Direct g",
        description="Henyey-Greenstein g of the medium, for the unscattered (direct) beam",
        default=SPLIT_DIRECT_G,
        min=-0.99,
        max=0.99,
        soft_min=0.0,
        soft_max=0.95,
        update=_changed,
    )
    diffuse_g: FloatProperty(
        name="Diffuse g",
        description="Henyey-Greenstein g for light that has already scattered (a broader lobe)",
        default=SPLIT_DIFFUSE_G,
        min=-0.99,
        max=0.99,
        soft_min=0.0,
        soft_max=0.95,
        update=_changed,
    )
    diffuse_gain: FloatProperty(
        name="Diffuse Gain",
        description="Multiplier on the already-scattered light (it makes up for the light Eq. 3 "
        "drops out of the beam; fitted against a path tracer)",
        default=SPLIT_DIFFUSE_GAIN,
        min=0.0,
        soft_max=100.0,
        update=_changed,
    )
    sample_depth: FloatProperty(
        name="Sample Depth",
        description="Where inside a metaball its light is taken for pass two: 1 = after it (the "
        "paper's I_p), 0 = as it arrives",
        default=SPLIT_SAMPLE_DEPTH,
        min=0.0,
        max=1.0,
        update=_changed,
    )
    phase_weight: FloatProperty(
        name="Rayleigh Phase",
        description="1: Rayleigh phase toward the camera (Eq. 4 of the paper); 0: isotropic",
        default=1.0,
        min=0.0,
        max=1.0,
        update=_changed,
    )
    scale: FloatProperty(
        name="Scale Factor",
        description="Scaling factor of the recording matrix (the paper uses 0.5); lower is faster",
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
                "One element per render pixel at the cloud's distance (at convert/refit)",
            ),
            ("CUSTOM", "Custom", "Elements across the cloud's largest extent"),
        ),
        default="AUTO",
        update=_changed,
    )
    matrix_resolution: IntProperty(name="Elements", default=256, min=8, max=4096, update=_changed)
    budget_mode: EnumProperty(
        name="Budget",
        items=(
            ("AUTO", "Auto", "No more metaballs than the camera can resolve (min pixel radius)"),
            ("FIXED", "Fixed", "Use the given number of metaballs"),
        ),
        default="AUTO",
        update=_changed,
    )
    budget: IntProperty(
        name="Metaballs",
        description="Metaball count for a fixed budget",
        default=5000,
        min=1,
        max=1_000_000,
        update=_changed,
    )
    min_pixels: FloatProperty(
        name="Min Radius (px)",
        description="Auto budget: smallest metaball radius worth drawing, in render pixels",
        default=4.0,
        min=0.5,
        soft_max=50.0,
        update=_changed,
    )
    max_metaballs: IntProperty(
        name="Max Metaballs",
        description="Upper limit of the auto budget",
        default=20000,
        min=1,
        max=1_000_000,
        update=_changed,
    )
    live: BoolProperty(
        name="Live",
        description="Relight in the viewport when lights, source or frame change (renders always relight)",
        default=True,
        update=_changed,
    )

    # --- measured at convert / refit (the source's size and the camera's view width there), and
    # resolved from that and the settings; saved so every process and machine renders the same ---
    measured_for: StringProperty(options={"HIDDEN"})
    measured_volume: FloatProperty(options={"HIDDEN"})
    measured_count: IntProperty(options={"HIDDEN"})
    measured_view: FloatProperty(options={"HIDDEN"})
    measured_extent: FloatProperty(default=1.0, options={"HIDDEN"})
    resolved_for: StringProperty(options={"HIDDEN"})
    resolved_spacing: FloatProperty(options={"HIDDEN"})
    resolved_stride: IntProperty(default=1, options={"HIDDEN"})
    resolved_pixel_size: FloatProperty(options={"HIDDEN"})

    # --- bake cache ---
    cache_dir: StringProperty(
        name="Cache Folder",
        subtype="DIR_PATH",
        default="//cloudmatrix_cache/",
        description="Folder of the OpenEXR cache, relative to the .blend (//)",
    )
    bake_start: IntProperty(name="Start", default=1)
    bake_end: IntProperty(name="End", default=250)
    baked_start: IntProperty(options={"HIDDEN"})
    baked_end: IntProperty(default=-1, options={"HIDDEN"})


class CloudMatrixSceneProperties(bpy.types.PropertyGroup):
    ambient_mode: EnumProperty(
        name="Ambient",
        items=(
            ("WORLD", "World", "Ambient colour from the world background colour"),
            ("CUSTOM", "Custom", "Ambient colour set here"),
            ("NONE", "None", "No ambient term"),
        ),
        default="WORLD",
        update=_changed,
    )
    ambient_color: FloatVectorProperty(
        name="Ambient Color",
        subtype="COLOR",
        size=3,
        min=0.0,
        default=(0.4, 0.5, 0.7),
        update=_changed,
    )
    ambient_strength: FloatProperty(
        name="Ambient Strength", default=1.0, min=0.0, soft_max=10.0, update=_changed
    )
    throttle_ms: IntProperty(
        name="Live Throttle (ms)",
        description="Least time between two live relights while a light is moved",
        default=100,
        min=0,
        max=5000,
    )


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
