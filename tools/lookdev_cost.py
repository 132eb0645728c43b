"""Where CloudMatrix's seconds go in a look-dev frame (after ``tools.lookdev NAME``): EEVEE
renders of the run's scene as the look-dev renders it and with one thing changed, alternating in
one process, the fastest of ``--repeat`` each after a warm-up.

    .venv/bin/python -m tools.lookdev_cost NAME [--out out/lookdev] [--repeat 2]

Variants: ``as run`` (the look-dev's constant world at the probe it gave it), ``probe 1024`` /
``probe 128`` (the world's light probe, which lights nothing here: the billboards are emission),
``1 sample`` / ``2 samples`` (EEVEE's render samples), ``cloud hidden`` (the frame's fixed cost), ``flat
emission`` (the billboard material's output replaced by a constant emission with the same
opacity: what the per-fragment formula costs), ``half size`` (a quarter of the pixels), ``no
world`` (the scene without a world: no light probe to extract), ``realized`` (the billboards
realized into one mesh, sorted far to near: an experiment, not the add-on's). Each
image's NVIDIA FLIP against ``as run`` says what the change does to the picture, and against the
run's converged Cycles (``cycles_converged.png``) whether it costs accuracy.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
from PIL import Image

from sample_scenes import _common as common
from tools import lookdev as ld
from tools import lookdev_terms as terms

bpy = common.bpy


def _probe(res):
    def apply(scene):
        keep = scene.world.probe_resolution
        scene.world.probe_resolution = res
        return lambda: setattr(scene.world, "probe_resolution", keep)
    return apply


def _samples(count):
    def apply(scene):
        keep = scene.eevee.taa_render_samples
        scene.eevee.taa_render_samples = count
        return lambda: setattr(scene.eevee, "taa_render_samples", keep)
    return apply


def _hidden(scene):
    obs = ld.clouds(scene)
    for ob in obs:
        ob.hide_render = True
    return lambda: [setattr(ob, "hide_render", False) for ob in obs]


def _flat(scene):
    """The material's Emission colour unlinked (a constant): the formula is not evaluated."""
    mat = bpy.data.materials[sys.modules[common.EXT_MODULE].blender.nodes.MATERIAL_NAME]
    emit = next(nd for nd in mat.node_tree.nodes if nd.type == "EMISSION")
    link = emit.inputs["Color"].links[0]
    src = link.from_socket
    mat.node_tree.links.remove(link)
    emit.inputs["Color"].default_value = (0.8, 0.8, 0.8, 1.0)
    return lambda: mat.node_tree.links.new(src, emit.inputs["Color"])


def _realized(scene):
    """The billboards as one mesh (not shipped; docs/lookdev.md, "The billboard material's cost
    is its instancer attributes"): the group's points sorted far to near by their distance to
    the camera, the instances realized, the material's instancer attributes read as GEOMETRY
    (the realized mesh's point attributes). EEVEE then draws one object, in index order."""
    nodes = sys.modules[common.EXT_MODULE].blender.nodes
    ng = bpy.data.node_groups[nodes.GROUP_NAME]
    inst = next(nd for nd in ng.nodes if nd.bl_idname == "GeometryNodeInstanceOnPoints")
    gout = next(nd for nd in ng.nodes if nd.bl_idname == "NodeGroupOutput")
    attrs = [nd for nd in bpy.data.materials[nodes.MATERIAL_NAME].node_tree.nodes
             if nd.bl_idname == "ShaderNodeAttribute" and nd.attribute_type == "INSTANCER"]
    points = inst.inputs["Points"].links[0].from_socket
    made = []

    def new(kind, op=None):
        made.append(ng.nodes.new(kind))
        if op is not None:
            made[-1].operation = op
        return made[-1]

    cam, info = new("GeometryNodeInputActiveCamera"), new("GeometryNodeObjectInfo")
    info.transform_space = "RELATIVE"
    ng.links.new(cam.outputs[0], info.inputs["Object"])
    dist, far_first = new("ShaderNodeVectorMath", "DISTANCE"), new("ShaderNodeMath", "MULTIPLY")
    ng.links.new(new("GeometryNodeInputPosition").outputs[0], dist.inputs[0])
    ng.links.new(info.outputs["Location"], dist.inputs[1])
    far_first.inputs[1].default_value = -1.0
    ng.links.new(dist.outputs["Value"], far_first.inputs[0])
    sort = new("GeometryNodeSortElements")
    sort.domain = "POINT"
    ng.links.new(points, sort.inputs["Geometry"])
    ng.links.new(far_first.outputs[0], sort.inputs["Sort Weight"])
    ng.links.new(sort.outputs[0], inst.inputs["Points"])
    real = new("GeometryNodeRealizeInstances")
    ng.links.new(inst.outputs[0], real.inputs[0])
    ng.links.new(real.outputs[0], gout.inputs[0])
    for a in attrs:
        a.attribute_type = "GEOMETRY"

    def undo():
        for a in attrs:
            a.attribute_type = "INSTANCER"
        ng.links.new(points, inst.inputs["Points"])
        ng.links.new(inst.outputs[0], gout.inputs[0])
        for nd in made:
            ng.nodes.remove(nd)
    return undo


def _no_world(scene):
    """No world at all: nothing for EEVEE to extract a light probe from (the look-dev's film is
    transparent, so the world shows nowhere in its CloudMatrix image)."""
    keep = scene.world
    scene.world = None
    return lambda: setattr(scene, "world", keep)


def _half(scene):
    r = scene.render
    r.resolution_percentage = 50
    return lambda: setattr(r, "resolution_percentage", 100)


VARIANTS = {"as run": lambda scene: (lambda: None), "probe 1024": _probe("1024"),
            "probe 128": _probe("128"), "1 sample": _samples(1), "2 samples": _samples(2), "cloud hidden": _hidden,
            "flat emission": _flat, "half size": _half, "no world": _no_world,
            "realized": _realized}


def timed(scene, path: Path) -> tuple[float, float, np.ndarray]:
    c0 = time.process_time()
    img, wall = ld.render_rgba(scene, path)
    return wall, time.process_time() - c0, img


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("name")
    ap.add_argument("--out", type=Path, default=Path("out/lookdev"))
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--only", nargs="+", choices=list(VARIANTS), help="these variants only")
    args = ap.parse_args(argv)
    flip = ld.flip_module()
    common.ensure_addon()
    folder = (args.out / args.name).resolve()
    run = json.loads((folder / "lookdev.json").read_text())
    scene, sky = terms.open_run(folder, args.name, run["frame"])
    if "world_probe" in run:  # the probe the run gave its world
        scene.world.probe_resolution = run["world_probe"]
    tmp = folder / "cost"
    tmp.mkdir(exist_ok=True)
    names = args.only or list(VARIANTS)
    names = ["as run"] + [n for n in names if n != "as run"]
    ld.render_rgba(scene, tmp / "warm.exr")
    runs = {n: [] for n in names}
    images = {}
    for _ in range(args.repeat):
        for n in names:
            undo = VARIANTS[n](scene)
            wall, cpu, img = timed(scene, tmp / "v.exr")
            undo()
            runs[n].append([round(wall, 3), round(cpu, 3), round(os.getloadavg()[0], 2)])
            images[n] = img
    base = ld.to_png(scene, images["as run"], sky, tmp / "as_run.png")
    converged = folder / "cycles_converged.png"  # the run's reference, where it wrote one
    truth = np.asarray(Image.open(converged).convert("RGB"), np.float32) / 255.0 \
        if converged.is_file() else None
    rows = {}
    for n in names:
        row = {"wall_s": min(r[0] for r in runs[n]), "cpu_s": min(r[1] for r in runs[n]),
               "runs": runs[n]}
        same = images[n].shape == images["as run"].shape
        png = base if n == "as run" else (
            ld.to_png(scene, images[n], sky, tmp / f"{n.replace(' ', '_')}.png") if same else None)
        if same and n != "as run":
            row["flip_vs_as_run"] = float(flip.evaluate(base, png, "LDR")[1])
        if same and truth is not None and truth.shape == png.shape:
            row["flip_vs_converged"] = float(flip.evaluate(truth, png, "LDR")[1])
        rows[n] = row
        print(f"{n:14s} wall {row['wall_s']:6.2f} s  CPU {row['cpu_s']:6.2f} s  FLIP vs as run "
              f"{row.get('flip_vs_as_run', 0.0):.4f}  vs converged "
              f"{row.get('flip_vs_converged', float('nan')):.4f}  runs {runs[n]}", flush=True)
    (folder / "cost.json").write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
