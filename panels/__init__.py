"""Panels and menus: the cloud's Object properties sub-panels, a light's CloudMatrix panel, the
"CloudMatrix" tab in the 3D View sidebar and Object > CloudMatrix."""

import bpy

from . import light_panel, menu, object_panel, sidebar

classes = object_panel.CLASSES + light_panel.CLASSES + sidebar.CLASSES + menu.CLASSES

_register_classes, _unregister_classes = bpy.utils.register_classes_factory(classes)


def register() -> None:
    _register_classes()  # in this order (parents before their sub-panels)
    bpy.types.VIEW3D_MT_object.append(menu.draw_object_menu)


def unregister() -> None:
    bpy.types.VIEW3D_MT_object.remove(menu.draw_object_menu)
    _unregister_classes()  # in reverse
