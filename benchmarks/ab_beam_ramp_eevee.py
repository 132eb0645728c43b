"""What the material's second light ramp (the beam colour's, nodes 13) costs EEVEE: the demo's
frame (``sample_scenes/animation.py``, frame 1, relit; 200 x 150, 1 sample) rendered with the
shipped material and with the beam's ramp unlinked (the emission from the colour's ramp alone),
in blocks of three after a render that compiles the shader, the blocks alternating.

    .venv/bin/python benchmarks/ab_beam_ramp_eevee.py [--blocks 2]

Prints fastest / median wall and CPU seconds each and the load. The unlinked variant drops the
beam's light, so only its time means anything.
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
    os.environ["BLENDER_USER_RESOURCES"] = tempfile.mkdtemp(prefix="cloudmatrix-ab-")
sys.path.insert(0, str(ROOT))

import bpy  # noqa: E402

from sample_scenes import _common as c  # noqa: E402
from sample_scenes import animation  # noqa: E402


def render(scene, path: Path) -> tuple[float, float]:
    scene.render.filepath = str(path)
    c0, t0 = time.process_time(), time.perf_counter()
    bpy.ops.render.render(write_still=True)
    return time.perf_counter() - t0, time.process_time() - c0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--blocks", type=int, default=2)
    args = ap.parse_args(argv)
    ext = c.ensure_addon()
    tmp = Path(tempfile.mkdtemp(prefix="cloudmatrix-ab-"))
    animation.build(tmp, quick=False)
    scene = bpy.context.scene
    scene.frame_set(1)
    bpy.ops.cloudmatrix.relight(all_clouds=True)
    r = scene.render
    r.resolution_x, r.resolution_y, r.resolution_percentage = 200, 150, 100
    scene.eevee.taa_render_samples = 1
    nt = ext.blender.nodes.ensure_material().node_tree
    emit = next(nd for nd in nt.nodes if nd.type == "EMISSION")
    shipped = emit.inputs["Color"].links[0].from_socket  # the two ramps' sum
    colour_only = shipped.node.inputs[0].links[0].from_socket
    times = {"two ramps (shipped)": [], "colour's ramp only": []}
    for _ in range(args.blocks):
        for runs, socket in zip(times.values(), (shipped, colour_only), strict=True):
            nt.links.new(socket, emit.inputs["Color"])
            render(scene, tmp / "compile.png")
            runs.extend(render(scene, tmp / f"{i}.png") for i in range(3))
    nt.links.new(shipped, emit.inputs["Color"])
    print("load", os.getloadavg())
    for name, runs in times.items():
        wall, cpu = ([x[k] for x in runs] for k in (0, 1))
        print(f"{name:22s} wall {min(wall):.2f} / {statistics.median(wall):.2f} s  "
              f"CPU {min(cpu):.2f} / {statistics.median(cpu):.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
