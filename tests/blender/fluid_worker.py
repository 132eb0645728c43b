"""Fluid-domain cases run in their own process: ``python fluid_worker.py CASE EXT_ZIP OUT_DIR``.

Why a subprocess: Mantaflow in the PyPI bpy module needs the test-only workaround in
``mantaflow_workaround.py``, and a process that evaluated a fluid domain aborts at exit (code 134,
Mantaflow's grid cache). Each case prints one ``FLUID_RESULT <json>`` line and leaves with
``os._exit`` (0: done, 1: the case raised; its traceback is printed), so pytest's own exit code
stays right. Run from the test session, a case enables the extension the session installed (its
user folder inherited: the kernels numba compiled there are loaded, not compiled again); run by
hand, it installs the zip into a temporary user folder. The assertions are in
``test_fluid_sources.py``; a case only builds the scene with Blender's operators and measures.
"""

from __future__ import annotations

import importlib
import json
import os
import shutil
import sys
import tempfile
import time
import traceback
from pathlib import Path

HERE = Path(__file__).resolve().parent
EXT_MODULE = "bl_ext.user_default.cloudmatrix"


#: the user folder this process made (removed by main() before os._exit, which skips atexit: each
#: run left 256 MB in /tmp); empty where it runs in the test session's
_OWN_USER_DIR: list = []


def _session_user_dir() -> Path | None:
    """The test session's user folder (tests/blender/conftest.py, inherited) where the extension
    is installed there already: the workers enable that one, so they load the kernels numba
    compiled there (its cache keys on the installed files' paths and times: a fresh install
    compiled them again, ~40 s a worker)."""
    folder = os.environ.get("BLENDER_USER_RESOURCES")
    if folder and (Path(folder) / "extensions" / "user_default" / "cloudmatrix"
                   / "blender_manifest.toml").is_file():
        return Path(folder)
    return None


def _start(zip_path: str, workaround: bool = True):
    shared = _session_user_dir()
    if shared is None:
        _OWN_USER_DIR.append(tempfile.mkdtemp(prefix="cloudmatrix-fluid-user-"))
        os.environ["BLENDER_USER_RESOURCES"] = _OWN_USER_DIR[0]
    import bpy

    addon_utils = importlib.import_module("addon_utils")  # (importable once bpy is)

    sys.path.insert(0, str(HERE))
    import mantaflow_workaround

    bpy.ops.wm.read_homefile(app_template="")
    if workaround:
        mantaflow_workaround.apply()
    if shared is None:
        res = bpy.ops.extensions.package_install_files(
            filepath=zip_path, repo="user_default", enable_on_install=True
        )
        assert res == {"FINISHED"}, res
    else:
        addon_utils.enable(EXT_MODULE, default_set=True, handle_error=_raise)
    for sub in ("blender.fluid", "blender.grid_choice", "blender.material_optics", "panels.draw"):
        importlib.import_module(f"{EXT_MODULE}.{sub}")  # some are imported lazily by the add-on
    return sys.modules[EXT_MODULE]


def _raise(ex):
    raise ex


def _empty_scene():
    import bl_helpers as h
    import bpy

    bpy.ops.wm.read_homefile(app_template="")
    scene = bpy.context.scene
    for ob in list(bpy.data.objects):
        if ob.type != "CAMERA":
            bpy.data.objects.remove(ob)
    scene.render.resolution_x, scene.render.resolution_y = 64, 48
    h.add_sun(rotation=h.sun_from((1, -0.5, 1)))
    h.look_at(scene.camera, target=(0, 0, 1.0), location=(0, -9, 1.5))
    return scene


def quick_smoke(out: Path, style="SMOKE", res=24, frames=6, bake=True, name="cache"):
    """Quick Smoke (or Fire) on a small sphere, as an artist makes it; baked (Modular cache) for
    frames 1..``frames`` at resolution ``res`` into ``out/name``."""
    import bpy

    bpy.ops.mesh.primitive_uv_sphere_add(radius=0.4, location=(0.3, 0.0, 0.0))
    emitter = bpy.context.active_object
    bpy.ops.object.quick_smoke(style=style)
    domain = next(o for o in bpy.data.objects if o.modifiers.get("Fluid") and o is not emitter)
    ds = domain.modifiers["Fluid"].domain_settings
    ds.resolution_max = res
    ds.cache_directory = str(out / name)
    ds.cache_type = "MODULAR"
    ds.cache_frame_start, ds.cache_frame_end = 1, frames
    if bake:
        with bpy.context.temp_override(object=domain, active_object=domain):
            assert bpy.ops.fluid.bake_data() == {"FINISHED"}
    bpy.context.scene.frame_set(1)
    return emitter, domain


def _cloud_state(ext, cloud) -> dict:
    """Count, bounds, albedo, direct g and optical mass of the cloud's metaballs. Optical mass:
    the volume integral of each Gaussian's extinction, peak x (2 pi)^(3/2) sigma^3 = tau0 x 2 pi
    sigma^2 (tau0 = cm_tau, the peak optical depth), summed; world units^2."""
    import numpy as np

    get = ext.blender.lighting.get_attr
    n = len(cloud.data.vertices)
    co = np.zeros(n * 3, np.float32)
    cloud.data.vertices.foreach_get("co", co)
    m = np.array(cloud.matrix_world)
    p = co.reshape(n, 3) @ m[:3, :3].T + m[:3, 3]
    sigma = get(cloud.data, "cm_radius", 1).astype(float) / 2
    mass = get(cloud.data, "cm_tau", 1).astype(float) * 2 * np.pi * sigma**2
    return {
        "count": n,
        "centroid": ((p * mass[:, None]).sum(0) / max(mass.sum(), 1e-30)).tolist(),
        "mass": float(mass.sum()),
        "albedo": ext.blender.nodes.get_constants(cloud)["cm_albedo"],
        "g_direct": ext.blender.nodes.get_constants(cloud)["cm_g_direct"],
        "lo": p.min(0).tolist(),
        "hi": p.max(0).tolist(),
    }


def _domain_density(domain) -> dict:
    """Blender's own view of the smoke at this frame: the evaluated domain's density grid (what
    Mantaflow holds in memory, not the cache file), mapped over the domain's bounds; its
    centroid (world) and its integral (density x cell volume, world units)."""
    import bpy
    import numpy as np

    dg = bpy.context.evaluated_depsgraph_get()
    ds = domain.evaluated_get(dg).modifiers["Fluid"].domain_settings
    res = np.array(tuple(ds.domain_resolution))
    d = np.array(ds.density_grid, np.float64).reshape(res[::-1]).transpose(2, 1, 0)  # [x, y, z]
    co = np.array([v.co for v in domain.data.vertices])
    lo, hi = co.min(0), co.max(0)
    cell = (hi - lo) / res
    ijk = np.argwhere(d > 0)
    local = lo + (ijk + 0.5) * cell
    m = np.array(domain.matrix_world)
    w = local @ m[:3, :3].T + m[:3, 3]
    v = d[d > 0]
    vol = abs(np.linalg.det(m[:3, :3] @ np.diag(cell)))
    return {"centroid": ((w * v[:, None]).sum(0) / v.sum()).tolist(), "integral": float(v.sum() * vol)}


def _animation_render(ext, scene, cloud, out: Path, start: int, end: int) -> dict:
    """``render(animation=True)`` of frames start..end (the bpy equivalent of ``blender -b -a``),
    1 EEVEE sample; the cloud's state after each frame, from a ``render_post`` handler."""
    import bpy

    seen = {}

    def record(scene_, *_args):
        seen[str(scene_.frame_current)] = _cloud_state(ext, cloud)

    scene.frame_start, scene.frame_end = start, end
    scene.render.engine = "BLENDER_EEVEE"
    scene.eevee.taa_render_samples = 1
    scene.eevee.use_shadows = False
    scene.render.filepath = str(out / "anim_")
    scene.frame_set(start)
    bpy.app.handlers.render_post.append(record)
    try:
        bpy.ops.render.render(animation=True)
    finally:
        bpy.app.handlers.render_post.remove(record)
    return seen


def case_quick_smoke(ext, out: Path) -> dict:
    import bpy
    from mathutils import Vector

    scene = _empty_scene()
    _emitter, domain = quick_smoke(out)
    result = {"material_density": domain.active_material.node_tree.nodes[
        "Principled Volume"].inputs["Density"].default_value}
    scene.frame_set(3)
    assert bpy.ops.cloudmatrix.convert(source=domain.name) == {"FINISHED"}
    cloud = bpy.data.objects[f"{domain.name} Cloud"]
    p = cloud.cloudmatrix
    result["kind"] = p.source_kind
    result["grid"] = p.density_grid
    result["grid_items"] = [it[0] for it in ext.blender.grid_choice.cloud_grid_items(p, None)]
    result["optics"] = ext.blender.material_optics.cloud_optics(p)[1]
    for f in (3, 6):
        scene.frame_set(f)
        result[f"frame{f}"] = _cloud_state(ext, cloud) | {"domain": _domain_density(domain)}
    corners = [domain.matrix_world @ Vector(c) for c in domain.bound_box]
    result["domain_lo"] = [min(c[i] for c in corners) for i in range(3)]
    result["domain_hi"] = [max(c[i] for c in corners) for i in range(3)]
    # material density 5 -> 1: the same smoke, a fifth of the optical mass
    pv = domain.active_material.node_tree.nodes["Principled Volume"]
    pv.inputs["Density"].default_value = 1.0
    bpy.ops.cloudmatrix.relight()
    result["density1"] = _cloud_state(ext, cloud)
    pv.inputs["Density"].default_value = 5.0
    result["render"] = _animation_render(ext, scene, cloud, out, 3, 6)
    return result


def case_fire_grids(ext, out: Path) -> dict:
    import bpy

    scene = _empty_scene()
    _emitter, domain = quick_smoke(out, style="FIRE", frames=5)
    scene.frame_set(5)
    items = [it[0] for it in ext.blender.grid_choice.operator_grid_items(
        type("Op", (), {"source": domain.name})(), bpy.context)]
    result = {"operator_items": items}
    assert bpy.ops.cloudmatrix.convert(source=domain.name, grid="flame") == {"FINISHED"}
    cloud = bpy.data.objects[f"{domain.name} Cloud"]
    result["grid"] = cloud.cloudmatrix.density_grid
    result["flame"] = _cloud_state(ext, cloud)
    cloud.cloudmatrix.grid = "density"  # the panel's enum
    bpy.ops.cloudmatrix.relight()
    result["grid_after_enum"] = cloud.cloudmatrix.density_grid
    result["density"] = _cloud_state(ext, cloud)
    cloud.cloudmatrix.grid_multiplier = 2.0
    bpy.ops.cloudmatrix.relight()
    result["density_x2"] = _cloud_state(ext, cloud)
    return result


class _Layout:
    """Stands in for a UI layout: records the labels drawn."""

    def __init__(self):
        self.labels = []

    def label(self, text="", icon="NONE"):
        self.labels.append(text)


def _panel_cache_line(ext, domain) -> list:
    layout = _Layout()
    ext.panels.draw.draw_cache_status(layout, domain)
    return layout.labels


def _convert_report(name: str) -> str:
    import bpy

    try:
        return str(bpy.ops.cloudmatrix.convert(source=name))
    except RuntimeError as e:
        return str(e)


def case_unbaked(ext, out: Path) -> dict:
    """Domains that cannot be read: not baked, baked then freed, a Uni cache, a liquid."""
    import bpy

    _empty_scene()
    _emitter, domain = quick_smoke(out, bake=False)
    result = {"unbaked": _convert_report(domain.name)}
    result["cloud_made"] = f"{domain.name} Cloud" in bpy.data.objects
    result["panel_unbaked"] = _panel_cache_line(ext, domain)
    with bpy.context.temp_override(object=domain, active_object=domain):
        bpy.ops.fluid.bake_data()
    result["panel_baked"] = _panel_cache_line(ext, domain)
    with bpy.context.temp_override(object=domain, active_object=domain):
        bpy.ops.fluid.free_data()
    for _ in range(100):  # Free Data runs as a job in its own thread: wait for it
        if not ext.blender.fluid.baked_files(domain):
            break
        time.sleep(0.05)
    result["freed_files"] = len(ext.blender.fluid.baked_files(domain))
    result["freed"] = _convert_report(domain.name)
    domain.modifiers["Fluid"].domain_settings.cache_data_format = "UNI"
    result["uni"] = _convert_report(domain.name)
    _empty_scene()
    bpy.ops.mesh.primitive_uv_sphere_add(radius=0.4)
    bpy.ops.object.quick_liquid()
    liquid = next(o for o in bpy.data.objects if o.modifiers.get("Fluid")
                  and o.modifiers["Fluid"].fluid_type == "DOMAIN")
    result["liquid"] = _convert_report(liquid.name)
    return result


def case_bake_and_save(ext, out: Path) -> dict:
    """Quick Smoke baked and saved with a converted cloud (cache next to the .blend, relative)."""
    import bpy

    scene = _empty_scene()
    _emitter, domain = quick_smoke(out)  # baked into out/cache
    bpy.ops.wm.save_as_mainfile(filepath=str(out / "smoke.blend"))
    domain.modifiers["Fluid"].domain_settings.cache_directory = "//cache"  # the same folder
    scene.frame_set(4)
    assert bpy.ops.cloudmatrix.convert(source=domain.name) == {"FINISHED"}
    cloud = bpy.data.objects[f"{domain.name} Cloud"]
    state = _cloud_state(ext, cloud)
    bpy.ops.wm.save_as_mainfile(filepath=str(out / "smoke.blend"))
    return {"frame4": state}


def case_reopen_unpatched(ext, out: Path) -> dict:
    """The saved file in a plain bpy process (no Mantaflow workaround, as a farm node running the
    PyPI module would be): a fresh cloud converted from the domain at frame 4."""
    import bpy

    bpy.ops.wm.open_mainfile(filepath=str(out / "smoke.blend"))
    scene = bpy.context.scene
    old = bpy.data.objects["Smoke Domain Cloud"]
    bpy.data.objects.remove(old)
    scene.frame_set(4)
    assert bpy.ops.cloudmatrix.convert(source="Smoke Domain") == {"FINISHED"}
    return {"frame4": _cloud_state(ext, bpy.data.objects["Smoke Domain Cloud"])}


CASES = {"quick_smoke": case_quick_smoke, "fire_grids": case_fire_grids, "unbaked": case_unbaked,
         "bake_and_save": case_bake_and_save, "reopen_unpatched": case_reopen_unpatched}
#: cases that run without the Mantaflow workaround
UNPATCHED = {"reopen_unpatched"}


def main() -> None:
    case, zip_path, out = sys.argv[1], sys.argv[2], Path(sys.argv[3])
    code = 1
    try:
        ext = _start(zip_path, workaround=case not in UNPATCHED)
        result = CASES[case](ext, out)
        print("FLUID_RESULT " + json.dumps(result), flush=True)
        code = 0
    except BaseException:
        traceback.print_exc()
    sys.stdout.flush()
    sys.stderr.flush()
    for folder in _OWN_USER_DIR:
        shutil.rmtree(folder, ignore_errors=True)
    os._exit(code)


if __name__ == "__main__":
    main()
