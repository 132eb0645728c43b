"""CloudMatrix core: recording-matrix lighting of metaball clouds (Wu, Allgöwer, Nüesch).

NumPy (numba, where it imports, compiles the first pass: cloudmatrix.kernels); imports no bpy, so
it runs in tests, scripts and inside Blender alike.
"""

from . import budget, fill, kernels, presets, shapes
from .composite import Camera, MultipleScatteringPhase, SplitPhase, composite, shade, shade_terms
from .first_pass import (
    FirstPassResult,
    LightPart,
    PointAttributes,
    default_pixel_size,
    first_pass,
    point_attributes,
)
from .lights import Ambient, DirectionalLight, PointLight
from .metaballs import Metaballs

__all__ = [
    "Ambient",
    "Camera",
    "DirectionalLight",
    "FirstPassResult",
    "LightPart",
    "Metaballs",
    "MultipleScatteringPhase",
    "SplitPhase",
    "budget",
    "composite",
    "PointAttributes",
    "PointLight",
    "default_pixel_size",
    "fill",
    "first_pass",
    "kernels",
    "point_attributes",
    "presets",
    "shade",
    "shade_terms",
    "shapes",
]
