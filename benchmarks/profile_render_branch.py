"""What the group's render branch costs a render's depsgraph: the clouds' evaluation with the
branch a render takes (sorted far to near, the shapes instanced, realized, the fragment terms
stored), parts of it left out, against the viewport's instanced branch, interleaved in one
process (CPU s of ``view_layer.update()`` after every cloud is tagged, fastest / median).

    .venv/bin/python benchmarks/profile_render_branch.py BLEND [--repeat 11]

BLEND: a .blend with CloudMatrix clouds (e.g. a look-dev run's scene/sunset.blend). The branch
is evaluated in the viewport through copies of the group whose Is Viewport is unlinked (the
switch picks the render's branch), so the figures are the group's and the depsgraph's copy of
the realized mesh, not EEVEE's sync of it or the draw (``tools.lookdev_cost``).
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


def render_branch(ng):
    """A copy of the group that takes the render's branch in the viewport too."""
    copy = ng.copy()
    viewport = next(nd for nd in copy.nodes if nd.bl_idname == "GeometryNodeIsViewport")
    for link in list(viewport.outputs[0].links):
        link.to_socket.default_value = False
        copy.links.remove(link)
    return copy


def without_fragment_terms(ng):
    """The render branch with the realized mesh's material set straight after the realize (no
    FRAGMENT_PACKS stored: the image is wrong, the cost of the stores is the difference)."""
    copy = render_branch(ng)
    realize = next(nd for nd in copy.nodes if nd.bl_idname == "GeometryNodeRealizeInstances")
    setmat = next(nd for nd in copy.nodes if nd.bl_idname == "GeometryNodeSetMaterial"
                  and nd.inputs["Geometry"].is_linked
                  and nd.inputs["Geometry"].links[0].from_node.bl_idname
                  == "GeometryNodeStoreNamedAttribute"
                  and any(link.to_node.bl_idname == "GeometryNodeSwitch"
                          for link in nd.outputs[0].links))
    copy.links.new(realize.outputs[0], setmat.inputs["Geometry"])
    return copy


def unsorted(ng):
    """The render branch without the far-to-near sort (the points in their order)."""
    copy = render_branch(ng)
    order = next(nd for nd in copy.nodes if nd.bl_idname == "GeometryNodeSortElements")
    source = order.inputs["Geometry"].links[0].from_socket
    for link in list(order.outputs[0].links):
        copy.links.new(source, link.to_socket)
    copy.nodes.remove(order)
    return copy


def unrealized(ng):
    """The render branch up to the instances (sorted, shapes picked), not realized: its output
    the Instance on Points the realize reads."""
    copy = render_branch(ng)
    realize = next(nd for nd in copy.nodes if nd.bl_idname == "GeometryNodeRealizeInstances")
    inst = realize.inputs[0].links[0].from_socket
    out = next(nd for nd in copy.nodes if nd.bl_idname == "NodeGroupOutput")
    copy.links.new(inst, out.inputs[0])
    return copy


VARIANTS = {"instanced (viewport)": lambda ng: ng, "render branch": render_branch,
            "render, no fragment terms": without_fragment_terms, "render, unsorted": unsorted,
            "render, not realized": unrealized}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("blend", type=Path)
    ap.add_argument("--repeat", type=int, default=11)
    args = ap.parse_args(argv)
    common.ensure_addon()
    bpy.ops.wm.open_mainfile(filepath=str(args.blend))
    nodes = sys.modules[common.EXT_MODULE].blender.nodes
    scene = bpy.context.scene
    clouds = [ob for ob in scene.objects if nodes.MODIFIER_NAME in ob.modifiers]
    mods = [ob.modifiers[nodes.MODIFIER_NAME] for ob in clouds]
    shipped = mods[0].node_group
    groups = {name: make(shipped) for name, make in VARIANTS.items()}
    n = sum(len(ob.data.vertices) for ob in clouds)
    runs = {name: [] for name in groups}
    for i in range(args.repeat + 1):
        for name, group in groups.items():
            for mod in mods:
                mod.node_group = group
            bpy.context.view_layer.update()
            for ob in clouds:
                ob.update_tag()
            c0 = time.process_time()
            bpy.context.view_layer.update()
            if i:  # the first round warms every variant
                runs[name].append(time.process_time() - c0)
    print(f"{args.blend.name}: {len(clouds)} clouds, {n} metaballs, --repeat {args.repeat}, "
          f"load {os.getloadavg()[0]:.2f}")
    for name, cpu in runs.items():
        print(f"{name:28s} {1e3 * min(cpu):8.2f} / {1e3 * statistics.median(cpu):8.2f} ms CPU")


if __name__ == "__main__":
    main()
