"""Where a baked frame change goes: the frame handler against Blender evaluating the cloud's node
group, and that evaluation with parts of the group left out.

    .venv/bin/python benchmarks/profile_baked_frame.py [--budget 24000] [--repeat 21] [--blend F]

The demo cloud (``sample_scenes/animation.py``) at a fixed budget, relit, frames 1-2 baked; then,
in one process: ``frame_set`` between the baked frames (handler on), ``frame_set`` with the
handler off, the handler's own time (``cache_ms``), and the evaluation alone (the baked arrays
written with ``lighting.write_cloud``, then ``view_layer.update()``) for the shipped group and for
variants of it built with one part left out (:func:`variants`), and a group that passes the mesh
through. Fastest / median ms each (the evaluation also as CPU time, ``time.process_time``); the variants interleaved, so a change of the machine's load
hits them all alike. ``--blend`` reuses a file an earlier run baked (printed; in /tmp).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if "BLENDER_USER_RESOURCES" not in os.environ:
    os.environ["BLENDER_USER_RESOURCES"] = tempfile.mkdtemp(prefix="cloudmatrix-profile-")
sys.path.insert(0, str(ROOT))

import bpy  # noqa: E402

from sample_scenes import _common as c  # noqa: E402
from sample_scenes import animation  # noqa: E402


def fm(values) -> str:
    return f"{min(values):7.2f} / {statistics.median(values):7.2f}"


def variants(nodes):
    """name -> (patched builders, post-edit) for a group with one part left out or changed."""
    return {
        "shipped": ({}, None),
        # the one store over the points (cm_pack_light: cm_light and the near-faded tau; the
        # shape sizes then read no tau: every shape the empty one)
        # nodes 14's two changes undone: the whole formula (every model's steps, blended by the
        # constants), and the instances carrying every point attribute
        "whole formula": ({"_model_formulas": lambda ng, gin, sources: nodes._formula_nodes(
            ng, nodes.shading.PHASE_STEPS + nodes.shading.FINISH_STEPS, sources,
            ("colour", "beam_colour"))}, None),
        "instances carry all": ({"_unread_removed": lambda ng, points: points}, None),
        "both (nodes 13's work)": ({"_model_formulas": lambda ng, gin, sources: nodes._formula_nodes(
            ng, nodes.shading.PHASE_STEPS + nodes.shading.FINISH_STEPS, sources,
            ("colour", "beam_colour")), "_unread_removed": lambda ng, points: points}, None),
        "no light pack": ({"_near_fade": lambda ng, gin, to_cam, radius: gin}, None),
        "no off-plane": ({"_off_plane": lambda ng, points, axis, radius: points}, None),
        # nodes 12's shading formula per point (cm_pack_colour; the material then reads zeros;
        # since nodes 17 the shape's size rides in its alpha, so the instances get scale 0 and
        # this variant also drops the shapes' work: an upper bound on the formula's share)
        "no per-point colour": ({"_point_colour": lambda ng, geometry, gin, to_cam: geometry},
                                None),
        # nodes 13 stores colour and beam colour from one Capture Attribute: the two stores fed
        # from the formula's nodes instead, and only the colour's store (nodes 12 of branch s4)
        "colour stores, no capture": ({}, "uncaptured"),
        "no beam colour store": ({}, "no beam"),
        "no shape sizes (all 1)": ({}, "unsized"),
        "no instancing": ({}, "points out"),
    }


def build_variant(nodes, name, patches, post, material):
    ng = bpy.data.node_groups.new(f"profile {name}", "GeometryNodeTree")
    saved = {k: getattr(nodes, k) for k in patches}
    try:
        for k, f in patches.items():
            setattr(nodes, k, f)
        nodes._build_group(ng, material)
    finally:
        for k, f in saved.items():
            setattr(nodes, k, f)
    inst = next(m for m in ng.nodes if m.bl_idname == "GeometryNodeInstanceOnPoints")
    if post == "unsized":  # the instance's scale one number, the quad's side
        size = inst.inputs["Scale"].links[0].from_node.inputs["Z"].links[0].from_socket
        ng.links.new(size, inst.inputs["Scale"])
    elif post in ("uncaptured", "no beam"):
        _uncapture(ng, nodes, post == "no beam")
    elif post == "points out":  # the stored points are the output
        out = next(m for m in ng.nodes if m.bl_idname == "NodeGroupOutput")
        ng.links.new(inst.inputs["Points"].links[0].from_socket, out.inputs[0])
    return ng


def _uncapture(ng, nodes, drop_beam: bool) -> None:
    """Feed _point_colour's stores from the formula's nodes (no Capture Attribute); with
    ``drop_beam`` leave BEAM_PACK's store out."""
    cap = next(m for m in ng.nodes if m.bl_idname == "GeometryNodeCaptureAttribute")
    stores = {m.inputs["Name"].default_value: m for m in ng.nodes
              if m.bl_idname == "GeometryNodeStoreNamedAttribute"}
    colour, beam = stores[nodes.COLOUR_PACK], stores[nodes.BEAM_PACK]
    ng.links.new(cap.inputs["Geometry"].links[0].from_socket, colour.inputs["Geometry"])
    for name in (nodes.COLOUR_PACK, nodes.BEAM_PACK):
        ng.links.new(cap.inputs[name].links[0].from_socket, stores[name].inputs["Value"])
    if drop_beam:
        for link in list(beam.outputs["Geometry"].links):
            ng.links.new(colour.outputs["Geometry"], link.to_socket)
        ng.nodes.remove(beam)
    ng.nodes.remove(cap)


def bake_demo(budget: int, tmp: Path) -> None:
    """The demo at ``budget`` metaballs, relit, saved in ``tmp`` and frames 1-2 baked."""
    animation.build(tmp, quick=False)
    cloud = bpy.data.objects["Drifting Cumulus Cloud"]
    bpy.data.objects["Sun"].animation_data_clear()
    props = cloud.cloudmatrix
    props.budget_mode, props.budget = "FIXED", budget
    bpy.context.scene.frame_set(1)
    bpy.ops.cloudmatrix.relight(all_clouds=True)
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp / "profile.blend"))
    cloud = bpy.data.objects[cloud.name]
    for ob in bpy.context.view_layer.objects:
        ob.select_set(ob == cloud)
    bpy.context.view_layer.objects.active = cloud
    assert bpy.ops.cloudmatrix.bake(frame_start=1, frame_end=2) == {"FINISHED"}
    bpy.ops.wm.save_mainfile()
    print("baked", tmp / "profile.blend")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--budget", type=int, default=24000)
    ap.add_argument("--repeat", type=int, default=21)
    ap.add_argument("--blend", type=Path, help="a file this script saved and baked (kept in /tmp)")
    args = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="cloudmatrix-profile-"))
    ext = c.ensure_addon()
    lighting, nodes = ext.blender.lighting, ext.blender.nodes
    if args.blend:
        bpy.ops.wm.open_mainfile(filepath=str(args.blend))
    else:
        bake_demo(args.budget, tmp)
    scene = bpy.context.scene
    cloud = bpy.data.objects["Drifting Cumulus Cloud"]
    scene.frame_set(2)
    stats = lighting.STATS[cloud.name]
    print("metaballs", len(cloud.data.vertices), "load", os.getloadavg())

    frames, handler = [], []
    for _ in range(args.repeat):
        frame = 3 - scene.frame_current  # every frame change changes the frame
        t0 = time.perf_counter()
        scene.frame_set(frame)
        frames.append((time.perf_counter() - t0) * 1e3)
        assert stats["status"] == f"baked frame {frame}", stats["status"]
        handler.append(stats["cache_ms"])
    print(f"frame_set, handler on     {fm(frames)}  (handler's cache_ms {fm(handler)})")

    sig = {f: lighting.frame_signature(cloud, scene, bpy.context.evaluated_depsgraph_get())[2]
           for f in (1, 2)}
    arrays = {f: ext.blender.bake.read_frame(cloud, f, sig[f]) for f in (1, 2)}
    # the variants evaluate the packs (their frames without the baked ones); "shipped, packs kept"
    # is the baked frame as read, its packs for this view (nodes 16)
    evaluated = {f: {k: v for k, v in a.items() if k != "view"} for f, a in arrays.items()}
    mod = cloud.modifiers[nodes.MODIFIER_NAME]
    shipped = mod.node_group
    material = nodes.ensure_material()
    groups = {name: build_variant(nodes, name, p, post, material)
              for name, (p, post) in variants(nodes).items()}
    empty = bpy.data.node_groups.new("profile empty", "GeometryNodeTree")
    empty.is_modifier = True
    empty.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    empty.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    for label, socket_type in nodes.VIEW_INPUTS:  # what write_cloud sets (else the group goes)
        empty.interface.new_socket(label, in_out="INPUT", socket_type=socket_type)
    gi, go = empty.nodes.new("NodeGroupInput"), empty.nodes.new("NodeGroupOutput")
    empty.links.new(gi.outputs[0], go.inputs[0])
    groups["pass-through group"] = empty
    groups = {name: (ng, evaluated) for name, ng in groups.items()}
    groups = {"shipped, packs kept": (shipped, arrays), **groups}

    times = {name: ([], [], []) for name in groups}
    handlers_saved = list(bpy.app.handlers.frame_change_post), list(bpy.app.handlers.frame_change_pre)
    off = []
    set_constants = nodes.set_constants  # it would put the shipped group back on the modifier
    nodes.set_constants = lambda obj, values: False
    for i in range(args.repeat):
        for name, (ng, frames) in groups.items():
            mod.node_group = ng
            bpy.context.view_layer.update()
            frame = 1 + (i + 1) % 2
            t0 = time.perf_counter()
            lighting.write_cloud(cloud, frames[frame])
            assert mod.node_group == ng
            t1, c1 = time.perf_counter(), time.process_time()
            bpy.context.view_layer.update()
            t2, c2 = time.perf_counter(), time.process_time()
            times[name][0].append((t1 - t0) * 1e3)
            times[name][1].append((t2 - t1) * 1e3)
            times[name][2].append((c2 - c1) * 1e3)
    nodes.set_constants = set_constants
    mod.node_group = shipped
    bpy.app.handlers.frame_change_post.clear()
    bpy.app.handlers.frame_change_pre.clear()
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        scene.frame_set(3 - scene.frame_current)
        off.append((time.perf_counter() - t0) * 1e3)
    bpy.app.handlers.frame_change_post.extend(handlers_saved[0])
    bpy.app.handlers.frame_change_pre.extend(handlers_saved[1])
    print(f"frame_set, handler off    {fm(off)}")
    print("write_cloud + view_layer.update(), fastest / median ms (write | evaluation | its CPU "
          "time, all threads: steadier than the wall under load)")
    for name, (w, e, cpu) in times.items():
        print(f"  {name:<26} {fm(w)} | {fm(e)} | {fm(cpu)}")
    print("load", os.getloadavg())
    return 0


if __name__ == "__main__":
    sys.exit(main())
