"""Issue 14's cost target: the shipped first pass against the plain one of the same cloud.

    nice -n 10 .venv/bin/python -m benchmarks.bench_ms_cost [--repeats 15] [--base TREE]

The target: the shipped path (``first_pass(**presets.PHYSICAL_FIRST_PASS)``, its
multiple-scattering solve included) costs at most 2x the plain first pass (``first_pass``'s
defaults: Eq. 3's first pass without the solve), both compiled (numba). As docs/evaluation.md
items 9-10 measured it (``benchmarks.ms_transport --time``): no sky, scale 0.5, the sun
alternating between two directions a degree apart; "sun turned" keeps the cloud's solve grid,
"cold" drops it before each call (this cloud's entry of ``multiple_scattering._MEDIA``); the 24 000-metaball cumulus
of bench_first_pass (default pixel size) and the study's cumulus_b (3000 metaballs, pixel size
its median radius / 10); ``--sunset``: also bench_ms_pieces's cloudscape under its own low sun.
Also the preset without its solve and the split model's first pass.

``--sample cumulonimbus weak_light``: also the look-dev samples' metaballs as the add-on lights
them (``benchmarks.sample_metaballs``: the sample scene built with Blender's ``bpy``, its
cloud's sample and ``blender.lighting.first_pass_inputs``; kept under build/samples, made where
missing, again with ``--rebuild``): their count (24 118 and 22 194), their pixel size, albedo
and the solve's g as the relight passes them, the sample's sun and that sun turned a degree
about z; their solve grids are refined (``multiple_scattering.depth_factor``: 18 x 14 x 12 ->
27 x 20 x 17 and 18 x 12 x 11 -> 26 x 16 x 14). ``--only-samples``: without the two clouds
above.

``--frames``: instead, bench_first_pass's rows on both of its 24 000-metaball clouds (cumulus and
compact): the shipped preset with its sun and sky, numba, "sun turned" (the sun 0.1 degree
further each run, the cloud's caches kept) and "cloud changed" (moved by a hair each run:
nothing cached, the fixed sky swept beside the sun on a second thread). Its reference, the
paper's loop, is the same in both trees, so the ratio of two trees' times here is the ratio of
their bench_first_pass ratios.

``--cpu``: the CPU time of the process (``time.process_time``) instead of the wall clock, with
``kernels.select_threads(1)`` in every tree, so each solve runs on the timed thread (the
steadier figure on a loaded machine: a wall-clock fastest rests on one lucky plain pass).

``--base TREE``: the same cases on another checkout's ``cloudmatrix`` (imported under another
name) in the same process, its rounds interleaved with this tree's, so the load drifts alike for
both; ratios are to each tree's own plain first pass. Prints JSON: per tree and cloud, ms
(fastest, median) and x plain (fastest / fastest, median / median), and the load average.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import cloudmatrix as cm
from cloudmatrix import shapes

ROOT = Path(__file__).resolve().parents[1]


def load_tree(path: str, name: str = "cloudmatrix_base"):
    """Another checkout's ``cloudmatrix`` package, imported as ``name``. Kernels compiled from
    here on cache in a folder of their own: cached beside that checkout's sources under
    ``name``, a later plain ``import cloudmatrix`` there loaded them and failed ("No module
    named 'cloudmatrix_base'"). This tree's kernels, decorated at its import, keep theirs."""
    _own_kernel_cache()
    init = Path(path) / "cloudmatrix" / "__init__.py"
    spec = importlib.util.spec_from_file_location(
        name, init, submodule_search_locations=[str(init.parent)])
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def _own_kernel_cache() -> None:
    try:
        import numba
    except ImportError:
        return  # the NumPy path: nothing is cached
    numba.config.CACHE_DIR = tempfile.mkdtemp(prefix="cloudmatrix-base-kernels-")


def drop_grid(ms, centers, model=None) -> None:
    """Forget the solve grid of one cloud (of one model's settings, if given) only: a plain
    ``_MEDIA.clear()`` dropped every cloud's, so each "sun turned" row after another cloud's
    "cold" row rebuilt its grid too (the two rows read alike until issue 14's eighth session).
    The model's key is the solve's own (``medium_scalars``): a copy here missed ``cell_depth``
    once it was added, and bench_ms_pieces' cold rows then dropped nothing."""
    cache = ms._MEDIA
    scalars = None if model is None else ms.medium_scalars(model)
    with cache._lock:
        cache._entries[:] = [e for e in cache._entries if not (
            np.array_equal(e[0][0], centers) and scalars in (None, e[1]))]


def study_cloud():
    from benchmarks import evaluate
    return evaluate.metaballs("cumulus_b")


def cases(pkg, centers, radii, density, pixel_size, sun_dirs=None, albedo=0.99,
          g=None) -> dict:
    """The timed calls of one tree on one cloud (rebuilt in that tree's own types); ``g``: the
    solve's anisotropy where the cloud's own differs from the preset's (a sample's, as the
    add-on sets it)."""
    ms = importlib.import_module(pkg.__name__ + ".multiple_scattering")
    mb = pkg.Metaballs(centers, radii, density=density, albedo=albedo)
    sun_dirs = sun_dirs or [(0.35 + 0.01 * k, 0.25, -1.0) for k in range(2)]
    suns = [pkg.DirectionalLight(d) for d in sun_dirs]
    preset = dict(pkg.presets.PHYSICAL_FIRST_PASS)
    if g is not None:
        preset["multiple_scattering"] = dataclasses.replace(preset["multiple_scattering"], g=g)
    split = {k: v for k, v in pkg.presets.SPLIT_FIRST_PASS.items()}
    turn = iter(range(10**9))

    def run(kw, cold=False):
        def go():
            if cold:
                drop_grid(ms, mb.centers)
            return pkg.first_pass(mb, [suns[next(turn) % 2]], scale=0.5, pixel_size=pixel_size,
                                  **kw)
        return go

    return {
        "plain first pass": run({}),
        "split model's first pass (no solve)": run(split),
        "shipped without its solve": run({**preset, "multiple_scattering": None}),
        "shipped, sun turned (grid kept)": run(preset),
        "shipped, cold (grid splatted)": run(preset, cold=True),
    }


#: where ``--sample`` keeps the look-dev samples' metaballs (``benchmarks.sample_metaballs``)
SAMPLES = ROOT / "build" / "samples"


def sample_cloud(name: str, rebuild: bool = False) -> dict:
    """A look-dev sample's metaballs and first-pass inputs as the add-on lights them (its .npz
    under SAMPLES, made by ``benchmarks.sample_metaballs`` with Blender's ``bpy`` where missing
    or ``rebuild``): ``mb``, ``pixel_size``, ``suns`` (its sun and the sun turned a degree about
    z), ``albedo``, ``g``, ``scale``."""
    path = SAMPLES / f"{name}.npz"
    if rebuild or not path.is_file():
        subprocess.run([sys.executable, "-m", "benchmarks.sample_metaballs", name, "--out",
                        str(SAMPLES)], cwd=ROOT, check=True)
    z = np.load(path)
    sun = z["sun"][0]
    a = np.radians(1.0)
    turned = (sun[0] * np.cos(a) - sun[1] * np.sin(a), sun[0] * np.sin(a) + sun[1] * np.cos(a),
              sun[2])
    return {"mb": cm.Metaballs(z["centers"], z["radii"], density=z["density"],
                               albedo=float(z["albedo"])),
            "pixel_size": float(z["pixel_size"]), "suns": [tuple(sun), turned],
            "albedo": float(z["albedo"]), "g": float(z["g"]), "scale": float(z["scale"])}


def measure(trees: dict, repeats: int, sunset: bool = False, clock=time.perf_counter,
            compact: bool = False, samples=(), rebuild: bool = False,
            studied: bool = True) -> dict:
    clouds = {}
    if studied:
        clouds["cumulus 24000 (bench_first_pass)"] = (shapes.cumulus(24_000, seed=1), None, None)
    if compact:  # its densest cells are deep: the solve's grid refined (docs/evaluation.md 12c)
        from benchmarks.bench_first_pass import clouds as bench_clouds
        clouds["compact 24000 (bench_first_pass)"] = (bench_clouds(24_000)["compact"], None, None)
    if studied:
        study = study_cloud()
        clouds["cumulus_b 3000 (study)"] = (study, float(np.median(study.radii)) / 10.0, None)
    if sunset:  # bench_ms_pieces's cloudscape (five grids) under its low sun, turned a degree
        from benchmarks.bench_ms_pieces import sunset_cloud, sunset_sun
        mb = sunset_cloud()
        clouds[f"sunset {len(mb)} (bench_ms_pieces)"] = (
            mb, None, [tuple(sunset_sun(t).direction) for t in (0.0, 1.0)])
    extra = {}
    for name in samples:  # the add-on's own inputs: its pixel size, sun, albedo and g
        smp = sample_cloud(name, rebuild)
        cloud = f"{name} sample {len(smp['mb'])} (sample_metaballs)"
        clouds[cloud] = (smp["mb"], smp["pixel_size"], smp["suns"])
        extra[cloud] = {"albedo": smp["albedo"], "g": smp["g"]}
    for pkg in trees.values():
        pkg.kernels.select("numba")
    times, out = cloud_by_cloud(trees, clouds, extra, repeats, clock)
    for (tree, cloud, case), ts in times.items():
        plain = times[(tree, cloud, "plain first pass")]
        out.setdefault(tree, {}).setdefault(cloud, {})[case] = {
            "ms": [round(min(ts), 2), round(float(np.median(ts)), 2)],
            "x_plain": [round(min(ts) / min(plain), 2),
                        round(float(np.median(ts) / np.median(plain)), 2)]}
    return out


def cloud_by_cloud(trees: dict, clouds: dict, extra: dict, repeats: int,
                   clock=time.perf_counter) -> tuple:
    """:func:`cases`' times per (tree, cloud, case) and the report's head: one cloud at a time,
    both trees' rounds interleaved. (All clouds interleaved, five clouds' grids cycled through
    the solve's four kept media, and every "sun turned" row found its grid dropped.) ``clouds``:
    name -> (metaballs, pixel size, sun directions); ``extra``: name -> more of cases' keywords."""
    times, loads, head = {}, [], {}
    for cloud, (mb, px, suns) in clouds.items():
        calls = {(tree, cloud, case): fn for tree, pkg in trees.items()
                 for case, fn in cases(pkg, mb.centers, mb.radii, mb.density, px, suns,
                                       **extra.get(cloud, {})).items()}
        got, head = _interleaved(calls, repeats, clock)
        times.update(got)
        loads += head["load_1min"]
    return times, {**head, "load_1min": [min(loads, default=0.0), max(loads, default=0.0)]}


def _interleaved(calls: dict, repeats: int, clock=time.perf_counter):
    """Each call's times (ms) over ``repeats`` interleaved rounds (every row meets the same drift
    of the load) after one warm-up call each, and the report's head (repeats, 1-min load range)."""
    for fn in calls.values():
        fn()  # compile, warm
    times = {key: [] for key in calls}
    load = [os.getloadavg()[0]]
    for _ in range(repeats):
        for key, fn in calls.items():
            t0 = clock()
            fn()
            times[key].append(1e3 * (clock() - t0))
        load.append(os.getloadavg()[0])
    return times, {"repeats": repeats, "load_1min": [round(min(load), 2), round(max(load), 2)],
                   "clock": clock.__name__}


def frame_cases(pkg, centers, radii, extinction) -> dict:
    """bench_first_pass's rows of one tree on one cloud."""
    mb = pkg.Metaballs(centers, radii, extinction=extinction, albedo=0.99)
    sky = pkg.Ambient(0.3, (0.6, 0.75, 1.0))
    x, y, z = 0.35, 0.25, -1.0
    count = iter(range(1, 10**9))

    def turned():
        a = np.radians(0.1 * next(count))
        sun = pkg.DirectionalLight((x * np.cos(a) - y * np.sin(a), x * np.sin(a) + y * np.cos(a),
                                    z), 1.0, (1.0, 0.96, 0.9))
        return pkg.first_pass(mb, [sun], ambient=sky, scale=0.5,
                              **pkg.presets.PHYSICAL_FIRST_PASS)

    def changed():
        moved = pkg.Metaballs(centers + 1e-6 * next(count), radii, extinction=extinction,
                              albedo=0.99)
        return pkg.first_pass(moved, [pkg.DirectionalLight((x, y, z), 1.0, (1.0, 0.96, 0.9))],
                              ambient=sky, scale=0.5, **pkg.presets.PHYSICAL_FIRST_PASS)

    return {"sun turned": turned, "cloud changed": changed}


def frames(trees: dict, repeats: int, clock=time.perf_counter) -> dict:
    width = 24.0
    clouds = {"cumulus": shapes.cumulus(24_000, seed=1),
              "compact": shapes.cumulus(24_000, seed=1, width=0.5 * width)}
    calls = {}
    for tree, pkg in trees.items():
        pkg.kernels.select("numba")
        for cloud, mb in clouds.items():
            for case, fn in frame_cases(pkg, mb.centers, mb.radii, mb.extinction).items():
                calls[(tree, cloud, case)] = fn
    times, out = _interleaved(calls, repeats, clock)
    for (tree, cloud, case), ts in times.items():
        out.setdefault(tree, {}).setdefault(cloud, {})[case] = [
            round(min(ts), 1), round(float(np.median(ts)), 1)]
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--base", help="another checkout to measure beside this one")
    ap.add_argument("--frames", action="store_true",
                    help="bench_first_pass's sun-turned and cloud-changed rows instead")
    ap.add_argument("--sunset", action="store_true",
                    help="also the sunset sample's cloudscape (~36 000 metaballs, five grids)")
    ap.add_argument("--compact", action="store_true",
                    help="also bench_first_pass's compact cloud (24 000 metaballs, a refined grid)")
    ap.add_argument("--sample", nargs="+", default=[], metavar="NAME",
                    help="also these look-dev samples' metaballs as the add-on lights them "
                    "(cumulonimbus, weak_light, ...: benchmarks.sample_metaballs, kept in "
                    "build/samples)")
    ap.add_argument("--rebuild", action="store_true",
                    help="build the samples' metaballs again (Blender) even where kept")
    ap.add_argument("--only-samples", action="store_true",
                    help="the samples alone, without cumulus 24 000 and cumulus_b")
    ap.add_argument("--cpu", action="store_true",
                    help="process CPU time, every solve on the timed thread (select_threads(1))")
    args = ap.parse_args(argv)
    if args.only_samples and not args.sample:
        ap.error("--only-samples needs --sample NAME ...")
    trees = {"this tree": cm}
    if args.base:
        trees = {"base": load_tree(args.base), **trees}
    clock = time.perf_counter
    if args.cpu:
        clock = time.process_time
        for pkg in trees.values():
            pkg.kernels.select_threads(1)
    out = frames(trees, args.repeats, clock) if args.frames else measure(
        trees, args.repeats, args.sunset, clock, args.compact, args.sample, args.rebuild,
        not args.only_samples)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
