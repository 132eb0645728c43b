"""``cloudmatrix.clear_bake``: the old name of ``cloudmatrix.delete_bake``, kept for scripts and
keymaps that use it (hidden from the search menu)."""

import bpy

from .bake import DeleteBake


class CLOUDMATRIX_OT_clear_bake(DeleteBake, bpy.types.Operator):
    bl_idname = "cloudmatrix.clear_bake"
    bl_options = {"REGISTER", "UNDO", "INTERNAL"}
