"""CloudMatrix: recording-matrix lighting for animated metaball clouds (Blender extension).

Layout: ``cloudmatrix/`` is the pure-NumPy core (no bpy; numba its optional accelerator);
``blender/`` is the glue (properties, node builders, sources, lighting, handlers, bake cache, the
compiled kernel's setup); ``operators/`` and ``panels/`` are the UI.
"""

from .blender import kernel_setup

kernel_setup.use_user_cache()  # before anything imports numba

from . import operators, panels  # noqa: E402
from .blender import handlers, properties  # noqa: E402


def register() -> None:
    kernel_setup.register()
    properties.register()
    operators.register()
    panels.register()
    handlers.register()


def unregister() -> None:
    handlers.unregister()
    panels.unregister()
    operators.unregister()
    properties.unregister()
    kernel_setup.unregister()
