"""The compiled kernel inside Blender: the preference picks the path, numba caches in the user folder."""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import bl_helpers as h
import bpy
import pytest

CORE = "bl_ext.user_default.cloudmatrix.cloudmatrix"


def _relit_kernel(ext, cloud) -> str:
    """Relight ``cloud`` and return which kernel swept its first pass."""
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    return ext.blender.lighting.STATS[cloud.name]["kernel"]


@pytest.fixture
def ball(ext, fresh_scene):
    h.add_sun(rotation=h.sun_from((1, 0, 1)))
    src = h.add_mesh_sphere(radius=2.0)
    assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    return h.cloud_of(src.name)


def test_preference_switches_the_kernel(ext, ball):
    """Catches a preference that is drawn but never reaches cloudmatrix.kernels.select."""
    kernels = sys.modules[CORE + ".kernels"]
    prefs = ext.blender.kernel_setup.preferences()
    assert prefs is not None and prefs.kernel == "AUTO"
    try:
        prefs.kernel = "NUMPY"
        assert kernels.active() == "numpy"
        assert _relit_kernel(ext, ball) == "numpy"
        prefs.kernel = "AUTO"
        expect = "numba" if kernels.available() else "numpy"
        assert kernels.active() == expect
        assert _relit_kernel(ext, ball) == expect
    finally:
        prefs.kernel = "AUTO"


def test_numba_cache_is_in_the_user_folder(ext, ball):
    """numba's JIT cache goes to the extension's user folder, never into the installed
    extension (which may be read-only, and whose files a rebuilt zip must not pick up)."""
    kernels = sys.modules[CORE + ".kernels"]
    if not kernels.available():
        pytest.skip("numba is not importable here")
    setup = ext.blender.kernel_setup
    folder = Path(os.environ[setup.CACHE_ENV])
    assert folder == Path(bpy.utils.extension_path_user(setup.PACKAGE, path="numba_cache"))
    assert Path(os.environ["BLENDER_USER_RESOURCES"]) in folder.parents
    import numba

    assert Path(numba.config.CACHE_DIR) == folder
    assert _relit_kernel(ext, ball) == "numba"
    assert any(folder.rglob("*.nbi")), "numba wrote no cache index into the user folder"
    installed = Path(ext.__file__).parent
    assert not list(installed.rglob("*.nbi")) and not list(installed.rglob("*.nbc"))


def test_warm_up_runs_off_the_main_thread_and_reports(ext):
    """The warm-up compiles on a worker thread (the UI keeps running) and reports its time once."""
    setup = ext.blender.kernel_setup
    t = setup.start_warm_up()
    assert t.daemon and t is not __import__("threading").main_thread()
    t.join(120)
    msg = setup.warm_up_message()
    assert msg is not None and "failed" not in msg
    kernels = sys.modules[CORE + ".kernels"]
    assert ("numba kernel ready in" in msg) == (kernels.active() == "numba")


def test_bundled_numba_wheels_install_and_import(ext, ext_zip):
    """Blender installs the zip's numba and llvmlite wheels into the extensions' site-packages,
    and that numba imports and compiles (catches a wheel of another platform or Python, or a
    llvmlite without its library)."""
    with zipfile.ZipFile(ext_zip) as z:
        wheels = [n for n in z.namelist() if n.startswith("wheels/")]
    if not any(Path(w).name.startswith("numba-") for w in wheels):
        pytest.skip("the zip was built without wheels (offline build)")
    local = Path(bpy.utils.user_resource("EXTENSIONS", path=".local"))
    site = (
        local / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" / "site-packages"
    )
    assert (site / "numba" / "__init__.py").is_file() and (
        site / "llvmlite" / "__init__.py"
    ).is_file()
    code = (
        "import sys; sys.path.insert(0, sys.argv[1]); import numba; "
        "f = numba.njit(lambda x: x + 1); assert f(1) == 2; print(numba.__file__)"
    )
    r = subprocess.run([sys.executable, "-c", code, str(site)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert Path(r.stdout.strip()).is_relative_to(site)
