"""Where a baked frame change goes: the frame handler against Blender evaluating the cloud's node
group.

    .venv/bin/python benchmarks/profile_baked_frame.py [--budget 24000] [--repeat 21] [--blend F]

The demo cloud (``sample_scenes/animation.py``) at a fixed budget, relit, frames 1-2 baked; then,
in one process: ``frame_set`` between the baked frames (handler on), ``frame_set`` with the
handler off, the handler's own time (``cache_ms``), and the evaluation alone (the baked arrays
written with ``lighting.write_cloud``, then ``view_layer.update()``) for the shipped group (the
baked packs kept), the same group built again (its modifier inputs at their defaults, so it
evaluates the packs) and a group that passes the mesh through. Fastest / median ms each (the
evaluation also as CPU time, ``time.process_time``); the groups interleaved, so a change of the
machine's load hits them all alike. (Until nodes 19 it also built variants with parts of the
group left out: tag ``exp/baked-frame-variants``.) ``--blend`` reuses a file an earlier run baked (printed; in /tmp).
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


def rebuilt_group(nodes):
    """The shipped group built again under another name: it evaluates the packs (its modifier
    has no baked view), where the shipped one keeps a baked frame's."""
    ng = bpy.data.node_groups.new("profile shipped", "GeometryNodeTree")
    nodes._build_group(ng, nodes.ensure_material(), nodes.ensure_material(realized=True))
    return ng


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
    groups = {"shipped, packs evaluated": rebuilt_group(nodes)}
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
