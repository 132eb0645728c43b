"""The compiled first-pass kernel inside Blender: numba's cache folder, the preference, the warm-up.

- :func:`use_user_cache` (called by the add-on's ``__init__`` before anything imports numba):
  ``NUMBA_CACHE_DIR`` = the extension's user folder ``numba_cache`` (``bpy.utils.extension_path_user``),
  because the installed extension folder may be read-only and cache files must never end up in a
  zip. A ``NUMBA_CACHE_DIR`` the user set already is kept.
- :class:`CloudMatrixPreferences`: *Compiled Kernel* = Automatic (numba when it imports, else the
  NumPy path) or NumPy Only, mapped to ``cloudmatrix.kernels.select``. The environment variable
  ``CLOUDMATRIX_KERNEL`` (read by the core) is kept while the preference is Automatic.
- :func:`start_warm_up` (a timer after register, in the UI only): compiles the kernels, or loads
  them from the cache, on a worker thread so the UI does not wait, and prints the time once.
"""

from __future__ import annotations

import os
import sys
import threading

import bpy
from bpy.props import EnumProperty

#: the extension's package (``bl_ext.<repo>.cloudmatrix``): this module is ``<package>.blender.*``
PACKAGE = __package__.rpartition(".")[0]
CACHE_ENV = "NUMBA_CACHE_DIR"
KERNEL_CHOICES = (
    ("AUTO", "Automatic", "numba's compiled loop when numba imports, else the NumPy path"),
    ("NUMPY", "NumPy Only", "Always the pure NumPy path (same result, slower)"),
)
#: seconds after register before the warm-up starts (the UI is up by then)
WARM_UP_DELAY = 1.0
_warm = {"thread": None, "seconds": None, "error": None, "reported": False}


def cache_folder() -> str:
    """The user-writable folder for numba's JIT cache (created)."""
    return bpy.utils.extension_path_user(PACKAGE, path="numba_cache", create=True)


def use_user_cache() -> str:
    """Point numba's cache at :func:`cache_folder` unless the user chose one; returns the folder."""
    if not os.environ.get(CACHE_ENV):
        os.environ[CACHE_ENV] = cache_folder()
        numba = sys.modules.get("numba")
        if numba is not None:  # imported before us (another add-on, a test run): re-read the env
            numba.core.config.reload_config()
    return os.environ[CACHE_ENV]


def _kernels():
    from ..cloudmatrix import kernels

    return kernels


def apply_preference(choice: str) -> str:
    """Select the core's kernel for a preference value; returns the kernel that runs."""
    kernels = _kernels()
    wanted = "numpy" if choice == "NUMPY" else os.environ.get(kernels.ENV_VAR) or "auto"
    try:
        return kernels.select(wanted)
    except (ImportError, ValueError) as e:  # CLOUDMATRIX_KERNEL=numba without numba, or a typo
        print(f"CloudMatrix: {e}; using the automatic choice")
        return kernels.select("auto")


def _kernel_changed(self, _context):
    apply_preference(self.kernel)


class CloudMatrixPreferences(bpy.types.AddonPreferences):
    bl_idname = PACKAGE

    kernel: EnumProperty(
        name="Compiled Kernel",
        description="Which code sweeps the first pass (both give the same lighting)",
        items=KERNEL_CHOICES,
        default="AUTO",
        update=_kernel_changed,
    )

    def draw(self, _context):
        col = self.layout.column()
        col.prop(self, "kernel")
        kernels = _kernels()
        if kernels.available():
            col.label(
                text=f"Running: {kernels.active()} (numba cache: {os.environ.get(CACHE_ENV)})"
            )
        else:
            col.label(text="numba cannot be imported here: the NumPy path runs", icon="INFO")


def preferences():
    addon = bpy.context.preferences.addons.get(PACKAGE)
    return addon.preferences if addon is not None else None


def _warm_up_worker() -> None:
    try:
        _warm["seconds"] = _kernels().warm_up()
    except Exception as e:  # noqa: BLE001 - a failed compile must not take Blender down
        _warm["error"] = f"{type(e).__name__}: {e}"


def warm_up_message() -> str | None:
    """What the warm-up reports (None while it runs or when it did not start)."""
    if _warm["error"] is not None:
        return f"CloudMatrix: compiling the numba kernel failed ({_warm['error']})"
    if _warm["seconds"] is None:
        return None
    if _warm["seconds"] == 0.0:
        return "CloudMatrix: first pass on the NumPy path (numba not in use)"
    where = os.environ.get(CACHE_ENV, "numba's default cache")
    return f"CloudMatrix: numba kernel ready in {_warm['seconds']:.2f} s (cache: {where})"


def start_warm_up() -> threading.Thread:
    """Compile (or load) the kernels on a daemon thread; returns it (tests join it)."""
    t = _warm["thread"]
    if t is None:
        t = threading.Thread(target=_warm_up_worker, name="cloudmatrix-warm-up", daemon=True)
        _warm["thread"] = t
        t.start()
    return t


def _report_when_warm():
    """Print the warm-up's result once, when the thread is done; the timer's next interval."""
    t = _warm["thread"]
    if t is not None and t.is_alive():
        return 0.5
    msg = warm_up_message()
    if msg and not _warm["reported"]:
        _warm["reported"] = True
        print(msg)
    return None


def _warm_up_timer():
    """Timer: start the warm-up, then poll every half second until it has reported."""
    start_warm_up()
    return _report_when_warm()


def register() -> None:
    bpy.utils.register_class(CloudMatrixPreferences)
    prefs = preferences()
    apply_preference(prefs.kernel if prefs is not None else "AUTO")
    if not bpy.app.background:  # timers need the UI's event loop; a batch render compiles on use
        bpy.app.timers.register(_warm_up_timer, first_interval=WARM_UP_DELAY)


def unregister() -> None:
    if bpy.app.timers.is_registered(_warm_up_timer):
        bpy.app.timers.unregister(_warm_up_timer)
    bpy.utils.unregister_class(CloudMatrixPreferences)
