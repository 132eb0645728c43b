"""Test-only workaround: make Mantaflow (smoke and fire baking) work in the PyPI ``bpy`` 5.0.1 module.

The problem (docs/sources.md, /work/shared/BLENDER_FACTS.md): the bpy module creates Mantaflow's
Python module ``manta`` while ``import bpy`` runs, before Mantaflow's class registry has linked
each class to its base class (``WrapperRegistry::construct`` is never reached in the module build).
Every fluid step then fails (``'LevelsetGrid' object has no attribute 'setConst'``), nothing is
simulated, and the process aborts at exit (code 134). A real Blender does not have the problem.

The workaround: call the registry's three set-up steps that ``construct`` would have run
(``registerBaseclasses``, ``registerMeta``, ``registerDummyTypes``, methods without arguments
other than the registry), then the module's init again, and put the new ``manta`` module into
``sys.modules``. The functions are local symbols of the bpy library, found with ``nm`` from the
library's symbol table (their offset from the exported ``PyInit_manta_main``). This touches
Blender internals: it lives only here, for the tests and the Cycles comparison; the add-on never
does this. A process that ran a fluid domain still aborts at exit (Mantaflow's grid cache), so
such work runs in a subprocess that leaves with ``os._exit`` (see ``fluid_worker.py``).
"""

from __future__ import annotations

import ctypes
import os
import shutil
import subprocess
import sys

STEPS = ("registerBaseclasses", "registerMeta", "registerDummyTypes")


def _library() -> str:
    import bpy

    return os.path.join(os.path.dirname(bpy.utils.resource_path("LOCAL")), "__init__.so")


def _symbols(lib: str) -> dict[str, int]:
    wanted = {"PyInit_manta_main", "Pb::WrapperRegistry::instance()"}
    wanted |= {f"Pb::WrapperRegistry::{s}()" for s in STEPS}
    out = subprocess.run(["nm", "-C", lib], capture_output=True, text=True, check=True).stdout
    found = {}
    for line in out.splitlines():
        parts = line.split(" ", 2)
        if len(parts) == 3 and parts[2] in wanted:
            found[parts[2]] = int(parts[0], 16)
    missing = wanted - set(found)
    if missing:
        raise RuntimeError(f"Mantaflow workaround: symbols not found in {lib}: {sorted(missing)}")
    return found


def available() -> bool:
    """Whether the workaround can run here (the bpy module's library and ``nm`` exist)."""
    return shutil.which("nm") is not None and os.path.isfile(_library())


def apply() -> None:
    """Rebuild the ``manta`` module with its class hierarchy; call before the first fluid step."""
    lib = _library()
    addr = _symbols(lib)
    dll = ctypes.PyDLL(lib)
    init = dll.PyInit_manta_main
    init.restype = ctypes.py_object
    base = ctypes.cast(init, ctypes.c_void_p).value - addr["PyInit_manta_main"]
    instance = ctypes.PYFUNCTYPE(ctypes.c_void_p)(base + addr["Pb::WrapperRegistry::instance()"])
    registry = instance()
    for step in STEPS:
        fn = ctypes.PYFUNCTYPE(None, ctypes.c_void_p)(base + addr[f"Pb::WrapperRegistry::{step}()"])
        fn(registry)
    sys.modules["manta"] = init()
