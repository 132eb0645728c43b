"""Rim against inside after ``tools.lookdev NAME``: CloudMatrix's radiance per unit opacity over
Cycles' in bands of Cycles' alpha (``tools.lookdev.radiance_by_alpha``), as rendered and again
with the cloud's Diffuse Gain at 0 and with the sky off (EEVEE only; Cycles from the run).

    .venv/bin/python -m tools.lookdev_rims NAME [--out out/lookdev]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from benchmarks.refs import scene as refscene
from sample_scenes import _common as common
from tools import lookdev as ld
from tools import render as trender

bpy = common.bpy


def variants(folder: Path, name: str):
    """(label, EEVEE rgba) as the look-dev renders it, without the gain, without the sky."""
    bpy.ops.wm.open_mainfile(filepath=str(folder / "scene" / f"{name}.blend"))
    scene = bpy.context.scene
    scene.frame_set(scene.frame_start)
    ld.constant_world(scene, ld.sky_radiance(scene))
    r = scene.render
    r.resolution_x, r.resolution_y = refscene.load_exr(str(folder / "cloudmatrix.exr")).shape[1::-1]
    r.resolution_percentage, r.film_transparent = 100, True
    trender.exr_settings(scene)
    cloud = ld.clouds(scene)[0]
    tmp = Path(tempfile.mkdtemp())
    ld.render_rgba(scene, tmp / "warm.exr")
    yield "as rendered", ld.render_rgba(scene, tmp / "a.exr")[0]
    gain = cloud.cloudmatrix.diffuse_gain
    common.relight(cloud, diffuse_gain=0.0)
    yield "diffuse gain 0", ld.render_rgba(scene, tmp / "b.exr")[0]
    common.relight(cloud, diffuse_gain=gain)
    scene.cloudmatrix.ambient_strength = 0.0
    common.relight(cloud)
    yield "no sky", ld.render_rgba(scene, tmp / "c.exr")[0]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("name")
    ap.add_argument("--out", type=Path, default=Path("out/lookdev"))
    args = ap.parse_args(argv)
    common.ensure_addon()
    folder = (args.out / args.name).resolve()
    ref = 0.5 * sum(refscene.load_exr(str(folder / f"cycles_half_{h}.exr")) for h in "ab")
    for label, rgba in variants(folder, args.name):
        cells = [f"alpha {b['alpha'][0]}-{b['alpha'][1]}: {b['radiance']:.3f} / "
                 f"{b['radiance_ref']:.3f} = {b['radiance'] / b['radiance_ref']:.2f}x"
                 for b in ld.radiance_by_alpha(rgba, ref)]
        print(f"{label:15s} " + " | ".join(cells), file=sys.stdout, flush=True)


if __name__ == "__main__":
    main()
