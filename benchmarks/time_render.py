"""CPU seconds of a .blend's still render in this tree (EEVEE as the file sets it, at a size
given), after a warm-up render: for A/B runs of two trees in alternating processes on one file.

    .venv/bin/python benchmarks/time_render.py BLEND [--size 640x360] [--repeat 3] [--save OUT.exr]

Prints the fastest and the median CPU seconds of the process (llvmpipe's threads included) and
the load. A file whose CloudMatrix group is older than this tree's is rebuilt on open (a
downgraded copy rebuilds in both trees alike).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sample_scenes import _common as common  # noqa: E402

bpy = common.bpy


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("blend", type=Path)
    ap.add_argument("--size", help="WxH pixels (default: the file's)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--save", type=Path, help="the last render's EXR")
    args = ap.parse_args(argv)
    common.ensure_addon()
    bpy.ops.wm.open_mainfile(filepath=str(args.blend))
    scene = bpy.context.scene
    r = scene.render
    if args.size:
        r.resolution_x, r.resolution_y = (int(v) for v in args.size.lower().split("x"))
        r.resolution_percentage = 100
    r.image_settings.file_format = "OPEN_EXR"
    out = args.save or Path(tempfile.mkdtemp(prefix="time-render-")) / "frame.exr"
    r.filepath = str(out)
    bpy.ops.render.render(write_still=True)  # the warm-up: EEVEE compiles its shaders
    cpu = []
    for _ in range(args.repeat):
        c0 = time.process_time()
        bpy.ops.render.render(write_still=True)
        cpu.append(time.process_time() - c0)
    print(f"{args.blend.name} {r.resolution_x}x{r.resolution_y} {scene.eevee.taa_render_samples} "
          f"samples: CPU {min(cpu):.3f} / {statistics.median(cpu):.3f} s (fastest / median of "
          f"{len(cpu)}), load {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
