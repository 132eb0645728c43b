"""Operators, one a file; registered in this order and unregistered in reverse."""

import bpy

from .bake import CLOUDMATRIX_OT_bake, CLOUDMATRIX_OT_delete_bake
from .clear_bake import CLOUDMATRIX_OT_clear_bake
from .convert import CLOUDMATRIX_OT_convert
from .relight import CLOUDMATRIX_OT_relight
from .use_density import CLOUDMATRIX_OT_use_density
from .use_selected_lights import CLOUDMATRIX_OT_use_selected_lights

classes = (
    CLOUDMATRIX_OT_convert,
    CLOUDMATRIX_OT_relight,
    CLOUDMATRIX_OT_use_selected_lights,
    CLOUDMATRIX_OT_bake,
    CLOUDMATRIX_OT_delete_bake,
    CLOUDMATRIX_OT_clear_bake,
    CLOUDMATRIX_OT_use_density,
)

# Blender's own helper: registers in this order, unregisters in reverse.
register, unregister = bpy.utils.register_classes_factory(classes)
