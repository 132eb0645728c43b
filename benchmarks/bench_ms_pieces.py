"""The multiple-scattering grid per separate cloud (issue 13): its cost on the sunset's cloudscape.

    nice -n 10 .venv/bin/python -m benchmarks.bench_ms_pieces [--repeats 7]

The sunset sample's five cumulus (``sample_scenes.sunset.field()``, ~36 000 metaballs by the
core's fill, its low sun), the shipped first pass (``presets.PHYSICAL_FIRST_PASS``, scale 0.5,
numba) timed in interleaved rounds (the machine's load drifts alike for every row): the plain
first pass (defaults), the split model's (the shipped one without its solve until issue 14's item 12),
the shipped one without its solve (the suns' beam alone), with the solve on one grid per cloud (shipped) and on one
grid over all (``max_pieces=1``: the model as before, 16 and 96 cells), each with the sun turned
on an unchanged cloud (the media kept) and cold (its grid dropped: ``bench_ms_cost.drop_grid``); the solve
alone (``solve_light``, turned). Prints JSON: ms (fastest, median), the ratio to the plain
first pass of the same run and, for the first passes with the solve, the solve's share of each
call's own total (``FirstPassResult.timings``: lowest, median).

    nice -n 10 .venv/bin/python -m benchmarks.bench_ms_pieces --profile compact [--repeats 9]

``--profile CLOUD``: instead, the solve's pieces on one cloud (``compact`` / ``cumulus``:
bench_first_pass's 24 000-metaball clouds, ``cumulus_b``: the study's, or a ``.npz`` of
metaballs with ``centers``, ``radii``, ``density``, ``albedo``, a trailing ``0`` allowed, as the
look-dev samples' dumps): the preset's first pass cold (the cloud's grid dropped) and with the
sun turned, one thread, CPU time (``time.process_time``), each compiled loop and the solve's
Python steps timed on their own (fastest / median ms per call, calls per frame), beside the
plain first pass and the preset without its solve.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time

import numpy as np

import cloudmatrix as cm
from benchmarks.bench_ms_cost import drop_grid
from cloudmatrix import multiple_scattering as ms
from sample_scenes import sunset


def sunset_sun(turn: float = 0.0) -> cm.DirectionalLight:
    """The sample's sun (from azimuth 150, 6 degrees up; ``turn`` degrees more azimuth)."""
    az, el = math.radians(150.0 + turn), math.radians(6.0)
    to_sun = np.array([math.sin(az) * math.cos(el), -math.cos(az) * math.cos(el), math.sin(el)])
    return cm.DirectionalLight(-to_sun)


def sunset_cloud():
    """The sample's five cumulus as the core's fill gives them (~36 000 metaballs)."""
    return sunset.field().metaballs(36_000, voxel=0.25)


def cases(mb) -> dict:
    first = {k: v for k, v in cm.presets.PHYSICAL_FIRST_PASS.items()
             if k != "multiple_scattering"}  # the shipped first pass without its solve
    split = cm.presets.SPLIT_FIRST_PASS
    shipped = ms.MultipleScattering()
    models = {"one grid per cloud (shipped)": shipped,
              "one grid, 16 cells (before)": dataclasses.replace(shipped, max_pieces=1),
              "one grid, 96 cells": dataclasses.replace(shipped, max_pieces=1, resolution=96)}
    suns = [sunset_sun(0.0), sunset_sun(1.0)]
    turn = iter(range(10**9))

    def run(kw, model=None, cold=False, solve_only=False):
        def go():
            if cold:
                drop_grid(ms, mb.centers, model)
            sun = suns[next(turn) % 2]
            if solve_only:
                return ms.solve_light(mb, sun, model)
            extra = {} if model is None else {"multiple_scattering": model}
            return cm.first_pass(mb, [sun], scale=0.5, **kw, **extra)
        return go

    out = {"plain first pass": run({}), "split model's first pass (no solve)": run(split),
           "the shipped first pass without its solve (the suns' beam alone)": run(first)}
    for name, model in models.items():
        out[f"{name}: first pass + solve, sun turned"] = run(first, model)
        out[f"{name}: first pass + solve, cold"] = run(first, model, cold=True)
        out[f"{name}: solve alone, sun turned"] = run(first, model, solve_only=True)
    return out


#: the solve's Python steps the profile times (besides every compiled loop)
PROFILED = ("solve_light", "_make_medium", "pieces", "make_grid", "splat", "_read_cells",
            "_step_transmittance", "march", "fit_lobe", "gather")


def profile_cloud(name: str):
    """(metaballs, pixel size) of ``--profile``'s cloud."""
    if name.endswith(".npz"):
        z = np.load(name)
        get = lambda k: z[k] if k in z else z[k + "0"]  # noqa: E731
        px = float(z["pixel_size"]) if "pixel_size" in z else 0.25  # a sample_metaballs dump
        return cm.Metaballs(get("centers"), get("radii"), density=get("density"),
                            albedo=get("albedo")), px
    if name == "cumulus_b":
        from benchmarks.bench_ms_cost import study_cloud
        mb = study_cloud()
        return mb, float(np.median(mb.radii)) / 10.0
    from benchmarks.bench_first_pass import clouds
    return clouds(24_000)[name], None


def profile(name: str, repeats: int) -> dict:
    """The solve's pieces (``--profile``): CPU ms fastest / median per call and calls per frame."""
    mb, px = profile_cloud(name)
    cm.kernels.select("numba")
    cm.kernels.select_threads(1)
    spent: dict = {}
    loop, wrapped = ms._loop, {}

    def timed(fn, key):
        def call(*a, **k):
            t0 = time.process_time()
            out = fn(*a, **k)
            spent.setdefault(key, []).append(1e3 * (time.process_time() - t0))
            return out
        return call

    def timed_loop(fn):
        return timed(loop(fn), fn.__name__)

    for step in PROFILED:
        wrapped[step] = getattr(ms, step)
        setattr(ms, step, timed(wrapped[step], step))
    ms._loop = timed_loop
    preset = cm.presets.PHYSICAL_FIRST_PASS
    runs = {"plain first pass": {}, "preset without its solve": {**preset,
                                                                 "multiple_scattering": None},
            "shipped, cold": preset, "shipped, sun turned": preset}
    suns = [cm.DirectionalLight((0.35 + 0.01 * k, 0.25, -1.0)) for k in range(2)]
    out = {"cloud": name, "metaballs": len(mb), "repeats": repeats}
    try:
        for case, kw in runs.items():
            totals = []
            for r in range(repeats + 1):  # the first: compile, warm
                if r == 1:
                    spent.clear()
                if case == "shipped, cold":
                    drop_grid(ms, mb.centers)
                t0 = time.process_time()
                cm.first_pass(mb, [suns[r % 2]], scale=0.5, pixel_size=px, **kw)
                if r:
                    totals.append(1e3 * (time.process_time() - t0))
            row = {"ms": [round(min(totals), 2), round(float(np.median(totals)), 2)]}
            if "shipped" in case:
                row["pieces"] = {k: {"ms": [round(min(v), 3), round(float(np.median(v)), 3)],
                                     "calls": len(v) // repeats}
                                 for k, v in sorted(spent.items(),
                                                    key=lambda kv: -float(np.median(kv[1]))
                                                    * len(kv[1]))}
            out[case] = row
    finally:
        ms._loop = loop
        for step, fn in wrapped.items():
            setattr(ms, step, fn)
    out["grids"] = [list(m.grid.shape) for m in ms._medium(mb, preset["multiple_scattering"])]
    with open("/proc/loadavg") as f:
        out["loadavg"] = f.read().split()[:3]
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--profile", metavar="CLOUD",
                    help="the solve's pieces on one cloud: compact, cumulus, cumulus_b or a .npz")
    args = ap.parse_args(argv)
    if args.profile:
        print(json.dumps(profile(args.profile, args.repeats), indent=1))
        return
    mb = sunset_cloud()
    fns = cases(mb)
    for fn in fns.values():
        fn()  # compile / warm
    times = {k: [] for k in fns}
    shares = {k: [] for k in fns}  # the solve's ms inside each first pass (its own timings)
    for _ in range(args.repeats):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            res = fn()
            times[k].append(1e3 * (time.perf_counter() - t0))
            solve_ms = getattr(res, "timings", {}).get("multiple_scattering")
            if solve_ms is not None:
                shares[k].append(solve_ms / res.timings["total"])
    base = min(times["plain first pass"]), float(np.median(times["plain first pass"]))
    grids = {name: [list(m.grid.shape) for m in ms._medium(mb, model)]
             for name, model in (("shipped", ms.MultipleScattering()),)}
    out = {"metaballs": len(mb), "grids": grids, "repeats": args.repeats}
    for k, ts in times.items():
        t = (round(min(ts), 1), round(float(np.median(ts)), 1))
        out[k] = dict(ms=t, x_plain=(round(t[0] / base[0], 3), round(t[1] / base[1], 3)))
        if shares[k]:  # the solve's share of the first pass's total: lowest, median
            out[k]["solve_share"] = (round(min(shares[k]), 3), round(float(np.median(shares[k])), 3))
    with open("/proc/loadavg") as f:
        out["loadavg"] = f.read().split()[:3]
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
