"""The look-dev check's units, measured in Cycles on a sample, tiny (64 x 48).

    .venv/bin/python -m tools.lookdev_units SCENE.blend [--out out/lookdev_units] [--spp 8]

1. Brightness: a white Lambertian plane facing the sun (the file's sun, the look-dev's world off)
   against ``tools.lookdev.white_radiance`` (E / pi); the medium's mean radiance with the lights
   as the file has them and with their shadows on (what ``tools.lookdev`` renders), and
   CloudMatrix's (EEVEE).
2. Optical depth: Cycles' alpha (no lights, no bounces) against the core's, the exact line
   integrals of the clouds' Gaussians along each pixel's ray (:func:`ray_optical_depth`), in the
   pixels where the core's alpha is in (0.05, 0.9), for the medium splatted at the look-dev's
   voxel (median radius / 3) and at half of it; EEVEE's alpha beside them.

Prints one JSON object (docs/lookdev.md, "The units").
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

import cloudmatrix as cm
from sample_scenes import _common as common
from tools import lookdev as ld
from tools import render as trender

bpy = common.bpy
SIZE = (64, 48)


def ray_optical_depth(centers, sigmas, densities, origin, dirs) -> np.ndarray:
    """Optical depth along rays from ``origin`` (3,) in unit directions ``dirs`` (..., 3) through
    Gaussians of peak extinction ``densities`` and widths ``sigmas``: each adds
    density * sigma * sqrt(2 pi) * exp(-b^2 / (2 sigma^2)), b the ray's distance from its centre
    (the whole line; the camera is outside the cloud)."""
    tau = np.zeros(dirs.shape[:-1])
    for c, s, d in zip(np.asarray(centers, float), sigmas, densities, strict=True):
        v = c - origin
        along = dirs @ v
        b2 = np.maximum(v @ v - along**2, 0.0)
        tau += d * s * math.sqrt(2 * math.pi) * np.exp(-b2 / (2 * s * s))
    return tau


def pixel_rays(scene):
    """(origin, unit directions (H, W, 3)) of the scene camera's pixel centres (perspective)."""
    cam = scene.camera
    mw = np.array(cam.matrix_world)
    frame = [np.array(v) for v in cam.data.view_frame(scene=scene)]
    xs, ys, z = [v[0] for v in frame], [v[1] for v in frame], frame[0][2]
    w, h = scene.render.resolution_x, scene.render.resolution_y
    px = min(xs) + (np.arange(w) + 0.5) / w * (max(xs) - min(xs))
    py = max(ys) - (np.arange(h) + 0.5) / h * (max(ys) - min(ys))
    d = np.stack(np.broadcast_arrays(px[None, :], py[:, None], np.full((h, w), z)), -1)
    d = d @ mw[:3, :3].T
    return mw[:3, 3], d / np.linalg.norm(d, axis=-1, keepdims=True)


def white_plane(scene, location, to_sun):
    from mathutils import Vector

    bpy.ops.mesh.primitive_plane_add(size=6.0, location=tuple(location))
    plane = bpy.context.active_object
    plane.rotation_euler = Vector(tuple(to_sun)).to_track_quat("Z", "Y").to_euler()
    mat = bpy.data.materials.new("Lookdev White")
    nt = mat.node_tree
    for node in list(nt.nodes):
        if node.type != "OUTPUT_MATERIAL":
            nt.nodes.remove(node)
    diffuse = nt.nodes.new("ShaderNodeBsdfDiffuse")
    diffuse.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
    nt.links.new(diffuse.outputs[0], nt.nodes["Material Output"].inputs["Surface"])
    plane.data.materials.append(mat)
    return plane


def measure(blend: Path, out: Path, spp: int) -> dict:
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    scene = bpy.context.scene
    scene.frame_set(scene.frame_start)
    out.mkdir(parents=True, exist_ok=True)
    ld.constant_world(scene, ld.sky_radiance(scene))
    r = scene.render
    (r.resolution_x, r.resolution_y), r.resolution_percentage, r.film_transparent = SIZE, 100, True
    trender.exr_settings(scene)
    res = {"white_radiance": ld.white_radiance(scene)}
    eevee, _ = ld.render_rgba(scene, out / "cloudmatrix.exr")
    res["radiance_cloudmatrix"] = ld.mean_radiance(eevee)
    clouds = ld.clouds(scene)
    color, g = ld.cycles_optics(clouds[0])
    mbs = [ld.cloud_metaballs(c) for c in clouds]
    vdb, voxel = ld.medium_from_clouds(scene, out)
    medium = ld.add_medium(scene, vdb, color, g)
    for c in clouds:
        common.invisible_in_render(c)
    lights = [ob for ob in scene.objects if ob.type == "LIGHT"]
    res["file_shadows"] = [bool(ob.data.use_shadow) for ob in lights]
    ld.configure_cycles(scene, spp, 1)
    img, _ = ld.render_rgba(scene, out / "cycles_as_filed.exr")
    res["radiance_cycles_as_filed"] = ld.mean_radiance(img)
    ld.shadowing_lights(scene)
    img, _ = ld.render_rgba(scene, out / "cycles_shadowed.exr")
    res["radiance_cycles_shadowed"] = ld.mean_radiance(img)

    medium.hide_render = True  # the white plane at the clouds' centre, facing the first sun
    sun = next(ob for ob in lights if ob.data.type == "SUN")
    centre = np.concatenate([m.centers for m in mbs]).mean(0)
    white_plane(scene, centre, np.array(sun.matrix_world)[:3, 2])
    ld.constant_world(scene, (0.0, 0.0, 0.0))
    img, _ = ld.render_rgba(scene, out / "white_plane.exr")
    res["radiance_white_plane"] = float(ld.luminance(img[..., :3])[img[..., 3] > 0.99].mean())
    bpy.data.objects.remove(bpy.context.active_object)

    for ob in lights:  # optical depth: alpha only
        ob.hide_render = True
    origin, dirs = pixel_rays(scene)
    mb = ld.merged_metaballs(mbs)
    tau = ray_optical_depth(mb.centers, mb.sigma, mb.density, origin, dirs)
    alpha_core = 1.0 - np.exp(-tau)
    edge = (alpha_core > 0.05) & (alpha_core < 0.9)
    res["alpha_edge"] = {"pixels": int(edge.sum()), "core": float(alpha_core[edge].mean()),
                         "eevee": float(eevee[..., 3][edge].mean())}
    for div in (1, 2):
        v = voxel / div
        values, grid_origin = cm.shapes.splat(mb, v)
        ob = ld.add_medium(scene, common.write_vdb(out / f"medium_{div}.vdb", values, grid_origin, v),
                           color, g)
        ld.configure_cycles(scene, 64, 1)
        scene.cycles.max_bounces = scene.cycles.volume_bounces = 0
        img, _ = ld.render_rgba(scene, out / f"alpha_{div}.exr")
        res["alpha_edge"][f"cycles_voxel_{v:.3g}"] = float(img[..., 3][edge].mean())
        bpy.data.objects.remove(ob)
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("blend", type=Path)
    ap.add_argument("--out", type=Path, default=Path("out/lookdev_units"))
    ap.add_argument("--spp", type=int, default=8)
    args = ap.parse_args(argv)
    common.ensure_addon()
    print(json.dumps(measure(args.blend.resolve(), args.out, args.spp), indent=1))


if __name__ == "__main__":
    main()
