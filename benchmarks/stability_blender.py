"""The sun sweep of ``stability.py`` through the add-on: a fog VDB converted with the defaults,
``cloudmatrix.relight`` after each turn of the sun, EEVEE renders (160 x 120, 1 sample).

Run through ``benchmarks/stability.py --blender`` (or alone: ``.venv/bin/python
benchmarks/stability_blender.py``). Needs the PyPI ``bpy``; the add-on is enabled from this
working tree in a private user folder (sample_scenes._common).
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from sample_scenes import _common as c  # noqa: E402  (sets the user folder, imports bpy)

bpy = c.bpy

SIZE = (160, 120)
AZIMUTH, ELEVATION, DEGREES = -50.0, 40.0, 12


def write_fog(path: Path, radius_vox=14, voxel=0.1) -> Path:
    """A fog ball: density 1 at the centre, 0 at ``radius_vox`` voxels."""
    vdb = c.ensure_addon().blender.sources.import_openvdb()
    n = 2 * radius_vox + 3
    ijk = np.indices((n, n, n)).reshape(3, -1).T - (radius_vox + 1)
    dens = np.clip(1.0 - np.linalg.norm(ijk, axis=1) / radius_vox, 0.0, None)
    grid = vdb.FloatGrid()
    grid.copyFromArray(dens.reshape(n, n, n).astype(np.float32), ijk=(-(radius_vox + 1),) * 3)
    grid.name = "density"
    grid.transform = vdb.createLinearTransform(voxelSize=voxel)
    path.parent.mkdir(parents=True, exist_ok=True)
    vdb.write(str(path), grids=[grid])
    return path


def build(folder: Path):
    c.ensure_addon()
    scene = c.empty_scene("sweep")
    sun = c.add_sun(scene, AZIMUTH, ELEVATION, energy=1.6)
    c.set_sky(scene, zenith=(0.08, 0.2, 0.6), horizon=(0.5, 0.62, 0.8), ambient_strength=0.35)
    c.add_camera(scene, location=(1.2, -6.5, 1.3), target=(0.0, 0.0, 0.0), lens=35)
    c.render_settings(scene, size=SIZE, samples=1)
    scene.render.film_transparent = True
    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.render.image_settings.color_depth = "32"
    vol = bpy.data.volumes.new("Fog")
    vol.filepath = str(write_fog(folder / "fog.vdb"))
    ob = bpy.data.objects.new("Fog", vol)
    scene.collection.objects.link(ob)
    bpy.context.view_layer.update()
    assert bpy.ops.cloudmatrix.convert(source=ob.name, hide_source=True) == {"FINISHED"}
    return scene, sun, bpy.data.objects["Fog Cloud"]


def frames(scene, sun, cloud, step, folder: Path):
    import OpenEXR

    ext = c.ensure_addon()
    lights, images = [], []
    for f in range(int(round(DEGREES / step)) + 1):
        sun.rotation_euler = c.sun_rotation(AZIMUTH + step * f, ELEVATION)
        bpy.context.view_layer.update()
        assert bpy.ops.cloudmatrix.relight(all_clouds=True) == {"FINISHED"}
        lights.append(ext.blender.lighting.get_attr(cloud.data, "cm_light", 3).sum(1))
        scene.render.filepath = str(folder / f"sweep_{step}_{f:03d}.exr")
        bpy.ops.render.render(write_still=True)
        rgba = np.array(OpenEXR.File(scene.render.filepath).channels()["RGBA"].pixels)
        images.append(rgba)
    images = np.array(images)
    return np.array(lights), images[..., :3].sum(-1), images[-1, ..., 3] > 0.05


def blender_sun_sweep(report, step_halving, print_halving):
    with tempfile.TemporaryDirectory(prefix="cm-sweep-") as tmp:
        folder = Path(tmp)
        scene, sun, cloud = build(folder)
        lit_1, img_1, mask = frames(scene, sun, cloud, 1.0, folder)
        lit_h, img_h, _ = frames(scene, sun, cloud, 0.5, folder)
    n = len(cloud.data.vertices)
    print(f"\n# sun sweep, Blender: fog VDB converted to {n} metaballs (defaults), "
          f"{SIZE[0]}x{SIZE[1]} EEVEE, relight per frame")
    print(f"{'':<28} {'mean ratio':>10} {'p99 ratio':>10} {'worst half':>11} {'change/deg':>12}")
    out = {"metaballs_count": n, "metaballs": step_halving(lit_1, lit_h),
           "pixels": step_halving(img_1[:, mask], img_h[:, mask])}
    print_halving("Blender, cm_light per point", out["metaballs"])
    print_halving("Blender, EEVEE pixels", out["pixels"])
    report["sun_sweep_blender"] = out


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import stability

    blender_sun_sweep({}, stability.step_halving, stability.print_halving)
