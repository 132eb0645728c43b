"""What the renders' realize branch (nodes 19) costs the viewport: the group's evaluation after a
camera move (the packs and the formula evaluated, as a camera moved after a bake) and after a
mesh update with the packs kept (as a baked frame at its view: the packs the group evaluated
written back onto the points, the modifier told their view), the shipped group against a copy
whose output is the instanced branch alone (no Is Viewport switch, no realize branch),
interleaved in one process.

    .venv/bin/python benchmarks/ab_realize_switch.py BLEND [--repeat 21]

BLEND: a .blend with one CloudMatrix cloud (e.g. a look-dev run's scene/animation.blend).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sample_scenes import _common as common  # noqa: E402

bpy = common.bpy


def without_switch(ng):
    """A copy of the group whose output is the instanced branch (the Switch's False input)."""
    copy = ng.copy()
    out = next(nd for nd in copy.nodes if nd.bl_idname == "NodeGroupOutput")
    pick = out.inputs[0].links[0].from_node
    copy.links.new(pick.inputs["False"].links[0].from_socket, out.inputs[0])
    copy.nodes.remove(pick)
    return copy


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("blend", type=Path)
    ap.add_argument("--repeat", type=int, default=21)
    args = ap.parse_args(argv)
    common.ensure_addon()
    bpy.ops.wm.open_mainfile(filepath=str(args.blend))
    nodes = sys.modules[common.EXT_MODULE].blender.nodes
    scene = bpy.context.scene
    cloud = next(ob for ob in scene.objects if nodes.MODIFIER_NAME in ob.modifiers)
    mod = cloud.modifiers[nodes.MODIFIER_NAME]
    groups = {"shipped": mod.node_group, "no switch": without_switch(mod.node_group)}
    n = len(cloud.data.vertices)
    for case in ("camera moved", "packs kept"):
        if case == "packs kept":
            keep_packs(sys.modules[common.EXT_MODULE], cloud, scene)
        runs = {k: ([], []) for k in groups}
        step = 1e-3
        for i in range(args.repeat + 1):
            for name, group in groups.items():
                mod.node_group = group
                bpy.context.view_layer.update()
                step = -step
                if case == "camera moved":
                    scene.camera.location.x += step
                else:
                    cloud.data.update()
                t0, c0 = time.perf_counter(), time.process_time()
                bpy.context.view_layer.update()
                if i:  # the first round warms up
                    runs[name][0].append((time.perf_counter() - t0) * 1e3)
                    runs[name][1].append((time.process_time() - c0) * 1e3)
        for name, (wall, cpu) in runs.items():
            print(f"{name:10s} {n} points, {case}: wall {min(wall):6.2f} / "
                  f"{statistics.median(wall):6.2f} ms, CPU {min(cpu):6.2f} / "
                  f"{statistics.median(cpu):6.2f} ms (fastest / median)")
    print(f"load {os.getloadavg()[0]:.2f}")


def keep_packs(ext, cloud, scene):
    """The packs the group evaluates for this view written onto the points with the view, as a
    baked frame at its view brings them (``bake.view_packs``, ``nodes.set_baked_view``)."""
    packs = ext.blender.bake.view_packs(cloud, bpy.context.evaluated_depsgraph_get(), scene)
    mesh = cloud.data
    for name in ext.blender.nodes.PACKS:
        attr = mesh.attributes.get(name) or mesh.attributes.new(name, "FLOAT_COLOR", "POINT")
        attr.data.foreach_set("color", packs[name].ravel())
    ext.blender.nodes.set_baked_view(cloud, (packs["view"][:3], packs["view"][3:]))
    mesh.update()


if __name__ == "__main__":
    main()
