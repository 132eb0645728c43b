"""Where CloudMatrix's seconds go in a look-dev frame (after ``tools.lookdev NAME``): EEVEE
renders of the run's scene as the look-dev renders it and with one thing changed, alternating in
one process, the fastest of ``--repeat`` each after a warm-up.

    .venv/bin/python -m tools.lookdev_cost NAME [--out out/lookdev] [--repeat 2]

Variants: ``as run`` (the look-dev's constant world at the probe it gave it), ``probe 1024`` /
``probe 128`` (the world's light probe, which lights nothing here: the billboards are emission),
``1 sample`` / ``2 samples`` (EEVEE's render samples), ``cloud hidden`` (the frame's fixed cost), ``flat
emission`` (the billboard material's output replaced by a constant emission with the same
opacity: what the per-fragment formula costs), ``half size`` (a quarter of the pixels), ``no
world`` (the scene without a world: no light probe to extract), ``instanced`` (the billboards
drawn as instances, Instanced in Renders on: the viewport's way and nodes 18's renders), ``cycles
16`` (Cycles at 16 samples as the look-dev renders it, for the ratio in the same run). Each
variant's CPU seconds plus the first pass's (timed once a repetition after a warm relight) over
Cycles-16's is the ratio issue 13 asks for (20x). Each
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
    """Both billboard materials' Emission colour unlinked (a constant): the formula is not
    evaluated (renders draw the realized material, the instanced one with ``instanced``)."""
    nodes = sys.modules[common.EXT_MODULE].blender.nodes
    undo = []
    for mat in (nodes.ensure_material(), nodes.ensure_material(realized=True)):
        emit = next(nd for nd in mat.node_tree.nodes if nd.type == "EMISSION")
        link = emit.inputs["Color"].links[0]
        undo.append((mat, link.from_socket, emit))
        mat.node_tree.links.remove(link)
        emit.inputs["Color"].default_value = (0.8, 0.8, 0.8, 1.0)
    return lambda: [mat.node_tree.links.new(src, emit.inputs["Color"]) for mat, src, emit in undo]


def _instanced(scene):
    """Every cloud's Instanced in Renders on: the billboards drawn as instances, as the viewport
    draws them (nodes 18's renders; docs/lookdev.md, "Realized billboards in renders")."""
    nodes = sys.modules[common.EXT_MODULE].blender.nodes
    mods = [ob.modifiers[nodes.MODIFIER_NAME] for ob in ld.clouds(scene)]
    key = mods[0].node_group.interface.items_tree[nodes.INSTANCED_INPUT].identifier
    for mod in mods:
        mod[key] = True
    for ob in ld.clouds(scene):
        ob.update_tag()

    def undo():
        for mod in mods:
            mod[key] = False
        for ob in ld.clouds(scene):
            ob.update_tag()
    return undo


def _cycles_16(folder):
    """Cycles at 16 samples as ``tools.lookdev`` renders it (the run's medium.vdb, the clouds
    invisible to rays, the lights' shadows on, seed 3), timed beside the EEVEE variants."""
    def apply(scene):
        color, g = ld.cycles_optics(ld.clouds(scene)[0])
        medium = ld.add_medium(scene, str(folder / "medium.vdb"), color, g)
        rays = ("visible_camera", "visible_shadow", "visible_diffuse", "visible_glossy",
                "visible_transmission", "visible_volume_scatter")
        kept = {ob.name: [getattr(ob, r) for r in rays] for ob in ld.clouds(scene)}
        for ob in ld.clouds(scene):
            common.invisible_in_render(ob)
        shadows = {ob.name: ob.data.use_shadow for ob in scene.objects if ob.type == "LIGHT"}
        ld.shadowing_lights(scene)
        engine = scene.render.engine
        ld.configure_cycles(scene, 16, 3)

        def undo():
            scene.render.engine = engine
            for name, values in kept.items():
                for r, v in zip(rays, values, strict=True):
                    setattr(bpy.data.objects[name], r, v)
            for name, v in shadows.items():
                bpy.data.objects[name].data.use_shadow = v
            bpy.data.objects.remove(medium)
        return undo
    return apply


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
            "instanced": _instanced, "cycles 16": None}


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
    variants = {**VARIANTS, "cycles 16": _cycles_16(folder)}
    ext = sys.modules[common.EXT_MODULE]
    clouds = [ob.name for ob in ld.clouds(scene)]
    ld.render_rgba(scene, tmp / "warm.exr")
    ld.warm_first_pass(ext, scene, clouds)  # a process's first relight compiles the kernels
    runs = {n: [] for n in names}
    first_cpu = []
    images = {}
    for _ in range(args.repeat):
        c0 = time.process_time()
        ld.warm_first_pass(ext, scene, clouds)
        first_cpu.append(round(time.process_time() - c0, 3))
        for n in names:
            undo = variants[n](scene)
            wall, cpu, img = timed(scene, tmp / "v.exr")
            undo()
            runs[n].append([round(wall, 3), round(cpu, 3), round(os.getloadavg()[0], 2)])
            images[n] = img
    first = min(first_cpu)
    print(f"first pass CPU {first:.3f} s  runs {first_cpu}", flush=True)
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
        if "cycles 16" in runs and n != "cycles 16":  # Cycles-16's CPU over the frame's
            row["x_cycles_16"] = min(r[1] for r in runs["cycles 16"]) / (row["cpu_s"] + first)
            row["x_cycles_16_median"] = float(np.median([r[1] for r in runs["cycles 16"]]) / (
                np.median([r[1] for r in runs[n]]) + np.median(first_cpu)))
        rows[n] = row
        ratio = (f"  x Cycles-16 {row['x_cycles_16']:.1f} (median {row['x_cycles_16_median']:.1f})"
                 if "x_cycles_16" in row else "")
        print(f"{n:14s} wall {row['wall_s']:6.2f} s  CPU {row['cpu_s']:6.2f} s  FLIP vs as run "
              f"{row.get('flip_vs_as_run', 0.0):.4f}  vs converged "
              f"{row.get('flip_vs_converged', float('nan')):.4f}{ratio}  runs {runs[n]}",
              flush=True)
    rows["first pass"] = {"cpu_s": first, "runs": first_cpu}
    (folder / "cost.json").write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
