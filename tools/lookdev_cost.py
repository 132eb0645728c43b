"""Where CloudMatrix's seconds go in a look-dev frame (after ``tools.lookdev NAME``): EEVEE
renders of the run's scene as the look-dev renders it and with one thing changed, alternating in
one process, the fastest of ``--repeat`` each after a warm-up.

    .venv/bin/python -m tools.lookdev_cost NAME [--out out/lookdev] [--repeat 2]

Variants: ``as run`` (the look-dev's constant world at the probe it gave it), ``probe 1024`` /
``probe 128`` (the world's light probe, which lights nothing here: the billboards are emission),
``1 sample`` / ``2 samples`` (EEVEE's render samples), ``cloud hidden`` (the frame's fixed cost), ``flat
emission`` (the billboard material's output replaced by a constant emission with the same
opacity: what the per-fragment formula costs), ``half size`` (a quarter of the pixels), ``no
world`` (the scene without a world: no light probe to extract), ``no cull`` (the renders'
cull of the billboards hidden behind the cloud off: ``blender.culling``, on in the file as run),
``cull hidden`` (instead of it, the billboards hidden whole behind a transmittance under 1/255 at
the pixel centres drawn empty: the exact test, in Python), ``instanced`` (the billboards
drawn as instances, Instanced in Renders on: the viewport's way and nodes 18's renders), ``quad
shape`` / ``triangle shape`` (every billboard shape of the group a quad or a triangle of the
octagon's inradius: what the triangles cost against the fragments), ``cycles
16`` (Cycles at 16 samples as the look-dev renders it, for the ratio in the same run);
``--budgets F...`` adds ``budget F`` (every cloud's fixed budget times F, refilled: its fill mode
and adaptive detail as the file has them) and ``--cutoffs T...`` adds ``cutoff T`` (the
billboards drawn out to optical depth T instead of ``TAU_CUTOFF``: the group's shape and the
materials' opacity cut). Each variant's CPU seconds plus its first pass's (timed after a warm
relight with the variant applied) over Cycles-16's is the ratio issue 13 asks for (20x). Each
image's NVIDIA FLIP against ``as run`` says what the change does to the picture, and against the
run's converged Cycles (``cycles_converged.png``, and each of its two halves: the reference's
grain) whether it costs accuracy. ``--combine "budget 0.7 + cull hidden"`` applies variants
together. ``cost/sheet.png``: the converged Cycles and every variant.

    .venv/bin/python -m tools.lookdev_cost NAME --only "as run" "cycles 16" --budgets 0.7 0.5
"""

from __future__ import annotations

import argparse
import json
import math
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


def _budget(fraction):
    """Every cloud's fixed budget times ``fraction``, refilled (the first relight after it reads
    the source again; the undo refills at the file's budget)."""
    def apply(scene):
        ext = sys.modules[common.EXT_MODULE]
        obs = ld.clouds(scene)
        kept = {ob.name: ob.cloudmatrix.budget for ob in obs}
        for ob in obs:
            if ob.cloudmatrix.budget_mode != "FIXED":
                raise SystemExit(f"budget {fraction}: cloud '{ob.name}' has an automatic budget")
            ob.cloudmatrix.budget = max(1, round(kept[ob.name] * fraction))
        ld.warm_first_pass(ext, scene, list(kept))

        def undo():
            for name, n in kept.items():
                bpy.data.objects[name].cloudmatrix.budget = n
            ld.warm_first_pass(ext, scene, list(kept))
        return undo
    return apply


def _cutoff_nodes():
    """(node, shipped value) of every node that compares the optical depth with TAU_CUTOFF: the
    group's shape size (a division) and the materials' opacity cut (greater than)."""
    tau = sys.modules[common.EXT_MODULE].blender.nodes.TAU_CUTOFF
    trees = [ng for ng in bpy.data.node_groups] + [
        m.node_tree for m in bpy.data.materials if m.node_tree is not None]
    out = []
    for nt in trees:
        for nd in nt.nodes:
            if nd.type == "MATH" and nd.operation in ("DIVIDE", "GREATER_THAN") and math.isclose(
                    nd.inputs[1].default_value, tau, rel_tol=1e-4):
                out.append((nd, nd.inputs[1].default_value))
    return out


def _cutoff(value):
    """The billboards drawn out to where their optical depth falls to ``value`` (their octagon
    and their opacity's cut), instead of TAU_CUTOFF."""
    def apply(scene):
        found = _cutoff_nodes()
        if len(found) < 2:
            raise SystemExit(f"cutoff {value}: found {len(found)} TAU_CUTOFF nodes, not the "
                             "shape's and the materials'")
        for nd, _ in found:
            nd.inputs[1].default_value = value
        for ob in ld.clouds(scene):
            ob.update_tag()

        def undo():
            for nd, v in found:
                nd.inputs[1].default_value = v
            for ob in ld.clouds(scene):
                ob.update_tag()
        return undo
    return apply


def _cull_hidden(scene):
    """The shipped cull off (:func:`_no_cull`); :func:`_culled` acts after the first pass."""
    return _no_cull(scene)


def _no_cull(scene):
    """Renders draw every billboard: the scene's Cull Hidden Billboards off (``blender.culling``:
    the billboards hidden whole behind the cloud, found per rendered frame, on by default)."""
    sp = scene.cloudmatrix
    keep = sp.cull_hidden
    sp.cull_hidden = False
    return lambda: setattr(sp, "cull_hidden", keep)


def _culled(scene):
    """After the first pass: every billboard whose fragments all lie behind a transmittance
    under 1/255 (the core's billboards composited front to back, ``tools.lookdev_overdraw``)
    gets optical depth 0, so the group draws it empty (no fragments), as a renderer that culled
    them would; the light they add is under 1/255 of the brightest billboard's."""
    from tools import lookdev_overdraw as over

    obs = ld.clouds(scene)
    mbs = [ld.cloud_metaballs(ob) for ob in obs]
    frags, hidden, _ = over.hidden_billboards(ld.merged_metaballs(mbs), terms.core_camera(scene))
    gone = (frags > 0) & (hidden == frags)
    kept = []
    start = 0
    for ob, mb in zip(obs, mbs, strict=True):
        att = ob.data.attributes["cm_tau"]
        tau = np.zeros(len(att.data), np.float32)
        att.data.foreach_get("value", tau)
        kept.append((ob.name, tau.copy()))
        tau[gone[start:start + len(mb)]] = 0.0
        start += len(mb)
        att.data.foreach_set("value", tau)
        ob.data.update()
        ob.update_tag()
    print(f"cull hidden: {int(gone.sum())} of {len(gone)} billboards, "
          f"{int(frags[gone].sum())} of {int(frags.sum())} fragments", flush=True)

    def undo():
        for name, tau in kept:
            me = bpy.data.objects[name].data
            me.attributes["cm_tau"].data.foreach_set("value", tau)
            me.update()
            bpy.data.objects[name].update_tag()
    return undo


_cull_hidden.after_first_pass = _culled


def _combined(parts):
    """Several variants applied in order (undone in reverse); their after-first-pass steps too."""
    def apply(scene):
        undos = [p(scene) for p in parts]
        return lambda: [u() for u in reversed(undos)]

    afters = [a for a in (getattr(p, "after_first_pass", None) for p in parts) if a]
    if afters:
        def after(scene):
            undos = [a(scene) for a in afters]
            return lambda: [u() for u in reversed(undos)]
        apply.after_first_pass = after
    return apply


def _polygon(sides):
    """Every billboard shape of the group (the octagon; in renders also the triangle and the
    quad) a regular ``sides``-gon of the octagon's inradius (1/2 of the unit quad, edges facing
    +-x and +-y where ``sides`` is 4): vertices and triangles a billboard against fragments
    (those outside the disc are drawn empty; only a billboard cut at the quad's octagon, tau >
    TAU_CUTOFF e^8, changes the picture: its Gaussian's tails past the octagon drawn or cut)."""
    def apply(scene):
        ng = bpy.data.node_groups[sys.modules[common.EXT_MODULE].blender.nodes.GROUP_NAME]
        kept = []
        for circle in (nd for nd in ng.nodes if nd.bl_idname == "GeometryNodeMeshCircle"):
            turn = circle.outputs["Mesh"].links[0].to_node
            kept.append((circle, turn, circle.inputs["Vertices"].default_value,
                         circle.inputs["Radius"].default_value,
                         tuple(turn.inputs["Rotation"].default_value)))
            circle.inputs["Vertices"].default_value = sides
            circle.inputs["Radius"].default_value = 0.5 / math.cos(math.pi / sides)
            turn.inputs["Rotation"].default_value = (0.0, 0.0, math.pi / sides)
        for ob in ld.clouds(scene):
            ob.update_tag()

        def undo():
            for circle, turn, count, radius, rotation in kept:
                circle.inputs["Vertices"].default_value = count
                circle.inputs["Radius"].default_value = radius
                turn.inputs["Rotation"].default_value = rotation
            for ob in ld.clouds(scene):
                ob.update_tag()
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
            "instanced": _instanced, "cull hidden": _cull_hidden, "no cull": _no_cull,
            "quad shape": _polygon(4), "triangle shape": _polygon(3), "cycles 16": None}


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
    ap.add_argument("--budgets", nargs="+", type=float, default=[], metavar="F",
                    help="variants 'budget F': every cloud's fixed budget times F")
    ap.add_argument("--cutoffs", nargs="+", type=float, default=[], metavar="T",
                    help="variants 'cutoff T': the billboards cut at optical depth T")
    ap.add_argument("--combine", nargs="+", default=[], metavar="'A + B'",
                    help="variants made of others applied together, e.g. 'budget 0.7 + cull hidden'")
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
    variants = {**VARIANTS, "cycles 16": _cycles_16(folder)}
    for f in args.budgets:
        variants[f"budget {f:g}"] = _budget(f)
    for t in args.cutoffs:
        variants[f"cutoff {t:g}"] = _cutoff(t)
    names = ["as run"] + [n for n in names if n != "as run"] + [
        f"budget {f:g}" for f in args.budgets] + [f"cutoff {t:g}" for t in args.cutoffs]
    for combo in args.combine:
        parts = [p.strip() for p in combo.split("+")]
        unknown = [p for p in parts if p not in variants or variants[p] is None]
        if unknown:
            ap.error(f"--combine {combo!r}: no variant {unknown} (give --budgets / --cutoffs)")
        variants[combo] = _combined([variants[p] for p in parts])
        names.append(combo)
    ext = sys.modules[common.EXT_MODULE]
    clouds = [ob.name for ob in ld.clouds(scene)]
    ld.render_rgba(scene, tmp / "warm.exr")
    ld.warm_first_pass(ext, scene, clouds)  # a process's first relight compiles the kernels
    runs = {n: [] for n in names}
    firsts = {n: [] for n in names}  # each variant's first pass, CPU s (warm, after it applies)
    counts = {}
    culled = {}  # the billboards each cloud's render culled (blender.culling; None: none)
    images = {}
    for _ in range(args.repeat):
        for n in names:
            undo = variants[n](scene)
            c0 = time.process_time()
            ld.warm_first_pass(ext, scene, clouds)
            firsts[n].append(round(time.process_time() - c0, 3))
            counts[n] = sum(len(bpy.data.objects[c].data.vertices) for c in clouds)
            after = getattr(variants[n], "after_first_pass", None)
            undo_after = after(scene) if after else None
            wall, cpu, img = timed(scene, tmp / "v.exr")
            culled[n] = [ext.blender.lighting.STATS.get(c, {}).get("culled") for c in clouds]
            if undo_after:
                undo_after()
            undo()
            runs[n].append([round(wall, 3), round(cpu, 3), round(os.getloadavg()[0], 2)])
            images[n] = img
    first_cpu = firsts["as run"]
    first = min(first_cpu)
    print(f"first pass CPU {first:.3f} s  runs {first_cpu}", flush=True)
    base = ld.to_png(scene, images["as run"], sky, tmp / "as_run.png")
    converged = folder / "cycles_converged.png"  # the run's reference, where it wrote one
    truth = _png(converged)
    halves = [_png(folder / f"cycles_half_{h}.png") for h in "ab"]
    rows = {}
    sheet = [] if truth is None else [(truth, f"Cycles {run.get('spp', '')} spp")]
    for n in names:
        own_first = min(firsts[n]) if n != "cycles 16" else 0.0
        row = {"wall_s": min(r[0] for r in runs[n]), "cpu_s": min(r[1] for r in runs[n]),
               "runs": runs[n], "first_pass_cpu_s": own_first, "first_pass_runs": firsts[n],
               "metaballs": counts[n], "culled": culled[n],
               "edge_width_px": ld.edge_width(images[n])}
        same = images[n].shape == images["as run"].shape
        png = base if n == "as run" else (
            ld.to_png(scene, images[n], sky, tmp / f"{n.replace(' ', '_')}.png") if same else None)
        if same and n != "as run":
            row["flip_vs_as_run"] = float(flip.evaluate(base, png, "LDR")[1])
        if same and truth is not None and truth.shape == png.shape:
            row["flip_vs_converged"] = float(flip.evaluate(truth, png, "LDR")[1])
            row["flip_vs_halves"] = [float(flip.evaluate(h, png, "LDR")[1]) for h in halves
                                     if h is not None and h.shape == png.shape]
            sheet.append((png, f"{n} {counts[n]}: {row['flip_vs_converged']:.4f}"))
        if "cycles 16" in runs and n != "cycles 16":  # Cycles-16's CPU over the frame's
            row["x_cycles_16"] = min(r[1] for r in runs["cycles 16"]) / (row["cpu_s"] + own_first)
            row["x_cycles_16_median"] = float(np.median([r[1] for r in runs["cycles 16"]]) / (
                np.median([r[1] for r in runs[n]]) + np.median(firsts[n])))
        rows[n] = row
        ratio = (f"  x Cycles-16 {row['x_cycles_16']:.1f} (median {row['x_cycles_16_median']:.1f})"
                 if "x_cycles_16" in row else "")
        print(f"{n:14s} {counts[n]:6d} mb  culled {culled[n]}  first {own_first:.3f} s  wall {row['wall_s']:6.2f} s"
              f"  CPU {row['cpu_s']:6.2f} s  FLIP vs as run "
              f"{row.get('flip_vs_as_run', 0.0):.4f}  vs converged "
              f"{row.get('flip_vs_converged', float('nan')):.4f}{ratio}  runs {runs[n]}",
              flush=True)
    rows["first pass"] = {"cpu_s": first, "runs": first_cpu}
    halves_exr = [folder / f"cycles_half_{h}.exr" for h in "ab"]
    if all(p.is_file() for p in halves_exr):  # the converged reference's silhouette
        ref = sum(terms.refscene.load_exr(str(p)) for p in halves_exr) / 2.0
        rows["converged"] = {"edge_width_px": ld.edge_width(ref)}
    print("edge width px: " + ", ".join(f"{n} {r['edge_width_px']:.2f}" for n, r in rows.items()
                                        if "edge_width_px" in r), flush=True)
    (folder / "cost.json").write_text(json.dumps(rows, indent=1))
    if len(sheet) > 1:
        ld.side_by_side([im for im, _ in sheet], [label for _, label in sheet], tmp / "sheet.png")


def _png(path: Path):
    """An RGB PNG in [0, 1] for FLIP, or None where the run did not write it."""
    return np.asarray(Image.open(path).convert("RGB"), np.float32) / 255.0 if path.is_file() \
        else None


if __name__ == "__main__":
    main()
