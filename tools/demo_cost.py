"""What a render setting saves on the demo's frames: old and new in one process, same frames.

    .venv/bin/python -m tools.demo_cost BLEND --frames 1 5 10 [--repeat 2] [--out DIR]

Renders each frame with the world's light probe at the file's resolution (old) and at
``NEW_PROBE`` (new), alternating, ``--repeat`` times each after one warm-up render (which compiles
the shaders), and prints per frame the fastest wall and CPU seconds (the process's, all threads)
of each, and NVIDIA FLIP between the two PNGs (through the file's view transform). The billboard
material is emission and transparency only, so the world's probe (EEVEE's reflection and
irradiance of the sky, extracted again at every render) lights nothing in these files; the sky
behind the cloud is drawn from the world's shader, not the probe (docs/lookdev.md, "make demo").
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from sample_scenes import _common as common  # noqa: E402
from tools import render as trender  # noqa: E402

bpy = common.bpy
#: the smallest world probe EEVEE offers
NEW_PROBE = "128"


def timed_render(scene, path: Path) -> tuple[float, float]:
    """(wall, CPU) seconds of one still render written to ``path`` (.exr)."""
    scene.render.filepath = str(path.with_suffix(""))
    t0, c0 = time.perf_counter(), time.process_time()
    bpy.ops.render.render(write_still=True)
    return time.perf_counter() - t0, time.process_time() - c0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("blend", type=Path)
    ap.add_argument("--frames", type=int, nargs="+", default=[1, 5, 10])
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("out/demo_cost"))
    args = ap.parse_args(argv)
    import numpy as np
    from PIL import Image

    from tools.lookdev import flip_module

    flip = flip_module()
    common.ensure_addon()
    bpy.ops.wm.open_mainfile(filepath=str(args.blend.resolve()))
    scene = bpy.context.scene
    trender.exr_settings(scene)
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    variants = {"old": scene.world.probe_resolution, "new": NEW_PROBE}
    scene.frame_set(args.frames[0])
    timed_render(scene, out / "warm.exr")
    rows = []
    for f in args.frames:
        scene.frame_set(f)
        runs = {k: [] for k in variants}
        for _ in range(args.repeat):
            for name, probe in variants.items():
                scene.world.probe_resolution = probe
                runs[name].append(timed_render(scene, out / f"{name}_{f:04d}.exr"))
        pngs = {}
        for name in variants:
            exr = out / f"{name}_{f:04d}.exr"
            trender.exr_to_png(scene, exr, exr.with_suffix(".png"))
            rgb = Image.open(exr.with_suffix(".png")).convert("RGB")
            pngs[name] = np.asarray(rgb, np.float32) / 255.0
        _, flip_mean, _ = flip.evaluate(pngs["old"], pngs["new"], "LDR")
        row = {"frame": f, "flip_old_new": float(flip_mean), "load": os.getloadavg()[0],
               **{f"{k}_wall_s": min(w for w, _c in v) for k, v in runs.items()},
               **{f"{k}_cpu_s": min(c for _w, c in v) for k, v in runs.items()},
               "runs": runs}
        rows.append(row)
        print(f"frame {f}: old (probe {variants['old']}) {row['old_wall_s']:.2f} s wall "
              f"{row['old_cpu_s']:.2f} s CPU | new (probe {NEW_PROBE}) {row['new_wall_s']:.2f} s "
              f"wall {row['new_cpu_s']:.2f} s CPU | FLIP old-new {flip_mean:.2e} | load "
              f"{row['load']:.1f}", flush=True)
    (out / "demo_cost.json").write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
