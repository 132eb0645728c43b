"""A look-dev sample's metaballs and first-pass inputs as the add-on lights them, saved as .npz.

    .venv/bin/python -m benchmarks.sample_metaballs cumulonimbus weak_light [--out build/samples]

With the PyPI ``bpy`` module: each sample scene is built as ``python -m sample_scenes.NAME``
builds it (its field written as a VDB, converted at the sample's budget), into a throwaway
folder; then the cloud's sample and ``blender.lighting.first_pass_inputs`` (the metaballs and
keyword arguments of ``cm.first_pass`` the relight uses) and the scene's lights
(``lighting.frame_signature``) are written to ``OUT/NAME.npz``: ``centers`` (N, 3), ``radii``
(N,), ``density`` (N,, extinction per unit), ``albedo``, ``pixel_size``, ``scale``,
``sample_depth``, ``g`` (the solve's anisotropy), ``sun`` (L, 3: each directional light's
direction), ``drawn`` (how many points the cloud's mesh holds: what it renders). The core needs
no Blender to read them (``benchmarks.bench_ms_cost --sample``). The files stay out of git
(build/ is ignored); a sample's scene or the fill changed: run this again.
"""

from __future__ import annotations

import argparse
import importlib
import shutil
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "build" / "samples"


def dump(name: str, out: Path) -> Path:
    import bpy
    import numpy as np

    from sample_scenes import _common as c

    ext = c.ensure_addon()
    module = importlib.import_module(f"sample_scenes.{name}")
    tmp = Path(tempfile.mkdtemp(prefix=f"cloudmatrix-{name}-"))
    try:
        module.build(tmp)
        scene = bpy.context.scene
        dg = bpy.context.evaluated_depsgraph_get()
        lighting, sources = ext.blender.lighting, ext.blender.sources
        (cloud,) = lighting.clouds(scene)
        props = cloud.cloudmatrix
        lights, _ambient, _sig = lighting.frame_signature(cloud, scene, dg)
        mb, kwargs = lighting.first_pass_inputs(props, sources.sample(props, dg, scene.frame_current))
        model = kwargs.get("multiple_scattering")
        suns = [np.asarray(lt.direction, float) for lt in lights if hasattr(lt, "direction")]
        out.mkdir(parents=True, exist_ok=True)
        path = out / f"{name}.npz"
        np.savez(path, centers=mb.centers, radii=mb.radii, density=mb.density,
                 albedo=float(np.mean(mb.albedo)), pixel_size=float(kwargs["pixel_size"]),
                 scale=float(kwargs["scale"]), sample_depth=float(kwargs["sample_depth"]),
                 g=float(model.g) if model is not None else np.nan, sun=np.array(suns),
                 drawn=len(cloud.data.vertices))
        return path
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("names", nargs="+", help="sample scenes (sample_scenes.NAME)")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    for name in args.names:
        print(f"saved {dump(name, args.out)}")


if __name__ == "__main__":
    main()
