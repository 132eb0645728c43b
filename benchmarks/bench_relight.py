"""The Blender path end to end: turn the sun, ``bpy.ops.cloudmatrix.relight``, against the core's
reference loop on the same metaballs in the same run.

    .venv/bin/python benchmarks/bench_relight.py [--repeat 7] [--budget 24000] [--quick]

With the PyPI ``bpy`` module and the extension zip built and installed into a temporary user folder
(as ``tests/blender`` does). The scene is the demo (``sample_scenes/animation.py``): its metaball
cumulus filled at a fixed budget of ``--budget`` metaballs (FILL mode, ~24 000), and at the demo's
own 8 000. Per case: the relight's wall time (the operator call) and its breakdown from the
add-on's stats (source read, first pass, attribute packing, attribute write), fastest and median of
``--repeat`` relights, each after turning the sun by one degree; the core's reference loop
(``cm.first_pass(method="reference", sky_axes="sun")``, the paper's plain loop at the paper's sky
cost: the sun's axis both ways, not the shipped model's eight fixed sky sweeps) on the same
metaballs and settings; and the ratio reference / relight (target >= 40x at 24k); a relight where
only the sun moved reuses the sampled source (``source_cached``) and the fixed sky
(``sky_cached``: hits of the core's sky cache). For the 24k cloud also a frame change without a
bake (the keyed metaballs are read again) and one that reads a baked frame, at the baked view
(the group keeps the packs the bake stored) and with the camera moved after the bake (the group
evaluates them), each also as the process's CPU time (all threads), which a shared machine's
load moves much less than the wall time; and the reference loop over the baked frame change at
the baked view, wall and CPU (issue 10's target: a tenth of a relight >= 40x the loop, so the
loop >= 400x the baked frame). Prints a table and writes ``docs/bench_relight.json``. Machine
speed wanders: compare ratios from one run.
"""

from __future__ import annotations

import argparse
import atexit
import importlib
import json
import math
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if "BLENDER_USER_RESOURCES" not in os.environ:  # a throwaway user folder, removed at exit
    os.environ["BLENDER_USER_RESOURCES"] = tempfile.mkdtemp(prefix="cloudmatrix-bench-")
    atexit.register(shutil.rmtree, os.environ["BLENDER_USER_RESOURCES"], ignore_errors=True)
sys.path.insert(0, str(ROOT))

import bpy  # noqa: E402

from sample_scenes import _common as c  # noqa: E402
from sample_scenes import animation  # noqa: E402

OUT_JSON = ROOT / "docs" / "bench_relight.json"


def install(tmp: Path):
    """Build the zip for this platform (wheels bundled, as the tests) and install it."""
    cmd = [sys.executable, str(ROOT / "tools" / "build_extension.py"), "--out", str(tmp / "dist")]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, check=True)
    return c.ensure_addon(r.stdout.strip().splitlines()[-1])


def fastest_median(values) -> dict:
    return {"fastest": min(values), "median": statistics.median(values)}


def turn_sun(sun, degrees: float) -> None:
    sun.rotation_euler.z += math.radians(degrees)
    bpy.context.view_layer.update()


PARTS = ("source_ms", "first_pass_ms", "pack_ms", "write_ms")


def time_relights(ext, cloud, sun, repeat: int) -> dict:
    """``repeat`` relights, each after a one-degree turn of the sun: wall ms and breakdown."""
    stats = ext.blender.lighting.STATS
    sky = sky_cache(ext)
    hits = sky["hits"]
    walls, cpus, parts, cached = [], [], {k: [] for k in (*PARTS, "update_ms")}, []
    for _ in range(repeat):
        turn_sun(sun, 1.0)
        t0, c0 = time.perf_counter(), time.process_time()
        if bpy.ops.cloudmatrix.relight(all_clouds=True) != {"FINISHED"}:
            raise RuntimeError(f"relight failed: {stats[cloud.name].get('status')}")
        walls.append((time.perf_counter() - t0) * 1e3)
        cpus.append((time.process_time() - c0) * 1e3)
        st = stats[cloud.name]
        for k in PARTS:
            parts[k].append(st[k])
        parts["update_ms"].append(st["total_ms"])
        cached.append(bool(st.get("source_cached")))
    out = {"relight_ms": fastest_median(walls), "relight_cpu_ms": fastest_median(cpus),
           "source_cached": f"{sum(cached)}/{len(cached)}",
           "sky_cached": f"{sky['hits'] - hits}/{len(cached)}"}
    out.update({k: fastest_median(v) for k, v in parts.items()})
    out["kernel"] = stats[cloud.name].get("kernel", "numpy")
    out["count"] = stats[cloud.name]["count"]
    out["matrix"] = stats[cloud.name]["matrix"]
    return out


def sky_cache(ext) -> dict:
    """The core's fixed-sky cache counters (``first_pass.SKY_CACHE_STATS``)."""
    core = ext.blender.lighting.cm.__name__
    return importlib.import_module(core + ".first_pass").SKY_CACHE_STATS


def time_reference(ext, cloud, repeat: int) -> dict:
    """The core's reference loop on the metaballs and settings the relight used, with the
    paper's sky cost (the sun's axis both ways, ``sky_axes="sun"``)."""
    lighting, sources = ext.blender.lighting, ext.blender.sources
    scene = bpy.context.scene
    dg = bpy.context.evaluated_depsgraph_get()
    props = cloud.cloudmatrix
    lights, ambient, _sig = lighting.frame_signature(cloud, scene, dg)
    smp = sources.sample(props, dg, scene.frame_current)
    mb, kwargs = lighting.first_pass_inputs(props, smp)
    times, cpus = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        lighting.cm.first_pass(mb, lights, ambient=ambient, method="reference",
                               **{**kwargs, "sky_axes": "sun"})
        times.append((time.perf_counter() - t0) * 1e3)
        cpus.append((time.process_time() - c0) * 1e3)
    return {"reference_ms": fastest_median(times), "reference_cpu_ms": fastest_median(cpus),
            "count": len(mb)}


def other_frame(scene) -> int:
    """Frame 2 from frame 1 and 1 from 2: every timed frame change changes the frame (the bake
    leaves the scene on the frame it started from; a frame_set to the same frame rewrites
    nothing, and was once the baked frame change's fastest, 2.4 ms)."""
    if scene.frame_current not in (1, 2):
        raise RuntimeError(f"frame {scene.frame_current}: expected 1 or 2")
    return 3 - scene.frame_current


def time_unbaked_frames(ext, cloud, repeat: int) -> dict:
    """Frame changes between frames 1 and 2 without a bake: the demo's metaballs are keyed, so
    each reads the source again (the fill) and relights (what a bake saves)."""
    scene = bpy.context.scene
    stats = ext.blender.lighting.STATS[cloud.name]
    times, source = [], []
    for _ in range(repeat):
        frame = other_frame(scene)
        t0 = time.perf_counter()
        scene.frame_set(frame)
        times.append((time.perf_counter() - t0) * 1e3)
        if stats.get("source_cached", True) or stats["frame"] != frame:
            raise RuntimeError(f"frame {frame} did not read the source: {stats}")
        source.append(stats["source_ms"])
    return {"unbaked_frame_ms": fastest_median(times), "unbaked_source_ms": fastest_median(source)}


def time_baked_frames(ext, cloud, repeat: int, tmp: Path) -> dict:
    """Bake frames 1-2 and time ``repeat`` frame changes that read them (the frame handler loads
    the cache; cheap, so at least 21: their median wandered with a few); their CPU time also of
    the main thread alone (the handler and the evaluation run there; another thread of the
    process, the add-on's kernel warm-up for one, counts in the process's CPU time)."""
    repeat = max(repeat, 21)
    scene = bpy.context.scene
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp / "bench_relight.blend"))
    cloud = bpy.data.objects[cloud.name]
    for ob in bpy.context.view_layer.objects:
        ob.select_set(ob == cloud)
    bpy.context.view_layer.objects.active = cloud
    if bpy.ops.cloudmatrix.bake(frame_start=1, frame_end=2) != {"FINISHED"}:
        raise RuntimeError("bake failed")
    out = _baked_frames(ext, cloud, repeat)
    # the camera moved after the bake (and then still): the group evaluates the packs the bake
    # brought for the baked view again (nodes 16), as every frame did before. Not interleaved
    # with the above: a frame change that also moves the camera evaluates the group twice (the
    # camera's update, then the handler's write), which no baked playback does
    scene.camera.delta_location.x += 0.01
    moved = _baked_frames(ext, cloud, repeat)
    scene.camera.delta_location.x -= 0.01
    out["baked_moved_frame_ms"] = moved["baked_frame_ms"]
    return out


def _baked_frames(ext, cloud, repeat: int) -> dict:
    scene = bpy.context.scene
    scene.frame_set(other_frame(scene))  # a camera moved before: its double evaluation untimed
    times, cpus, mains, handler = [], [], [], []
    for _ in range(repeat):
        frame = other_frame(scene)
        t0, c0, m0 = time.perf_counter(), time.process_time(), time.thread_time()
        scene.frame_set(frame)
        times.append((time.perf_counter() - t0) * 1e3)
        cpus.append((time.process_time() - c0) * 1e3)
        mains.append((time.thread_time() - m0) * 1e3)
        st = ext.blender.lighting.STATS[cloud.name]
        if st["status"] != f"baked frame {frame}":
            raise RuntimeError(f"frame {frame} did not read the bake: {st['status']}")
        handler.append(st["cache_ms"])
    return {"baked_frame_ms": fastest_median(times), "baked_frame_cpu_ms": fastest_median(cpus),
            "baked_frame_main_cpu_ms": fastest_median(mains), "baked_update_ms": fastest_median(handler)}


def run_case(ext, label, cloud, sun, budget, args, tmp, baked=False) -> dict:
    props = cloud.cloudmatrix
    props.budget_mode, props.budget = "FIXED", budget
    bpy.context.scene.frame_set(1)
    bpy.ops.cloudmatrix.relight(all_clouds=True)  # resolve the budget, compile, warm caches
    row = {"case": label, "budget": budget}
    row.update(time_relights(ext, cloud, sun, args.repeat))
    row.update(time_reference(ext, cloud, args.ref_repeat))
    for k in ("fastest", "median"):
        row[f"ratio_{k}"] = row["reference_ms"][k] / row["relight_ms"][k]
    if baked:
        row.update(time_unbaked_frames(ext, cloud, args.repeat))
        row.update(time_baked_frames(ext, cloud, args.repeat, tmp))
        row["baked_over_relight"] = row["baked_frame_ms"]["median"] / row["relight_ms"]["median"]
        # the same in CPU time (every thread of the process): the wall time of a 5 ms frame
        # change on a shared machine is mostly waiting for a core
        row["baked_over_relight_cpu"] = {k: row["baked_frame_cpu_ms"][k] / row["relight_cpu_ms"][k]
                                         for k in ("fastest", "median")}
        row["baked_moved_over_relight"] = (
            row["baked_moved_frame_ms"]["median"] / row["relight_ms"]["median"])
        row["baked_over_moved"] = {k: row["baked_frame_ms"][k] / row["baked_moved_frame_ms"][k]
                                   for k in ("fastest", "median")}
        row["baked_over_unbaked"] = (
            row["baked_frame_ms"]["median"] / row["unbaked_frame_ms"]["median"]
        )
        # issue 10's reading: a baked frame under a tenth of a relight that is >= 40x the
        # reference loop, i.e. the loop >= 400x the baked frame (fastest to fastest, median to
        # median, the loop timed in this run on these metaballs)
        row["reference_over_baked"] = {k: row["reference_ms"][k] / row["baked_frame_ms"][k]
                                       for k in ("fastest", "median")}
        row["reference_over_baked_cpu"] = {  # the same in CPU time, which the load moves less
            k: row["reference_cpu_ms"][k] / row["baked_frame_cpu_ms"][k]
            for k in ("fastest", "median")}
    return row


def print_table(rows) -> None:
    def fm(d):
        return f"{d['fastest']:8.1f} {d['median']:8.1f}"

    head = ["relight", "source", "1st pass", "pack", "write", "reference"]
    print(f"{'case':<14}{'N':>7}  " + "".join(f"{h:>18}" for h in head) + f"{'ratio':>14}")
    print(f"{'':<21}  " + "      fastest   median" * len(head) + "  fast/median")
    for r in rows:
        cols = [r["relight_ms"], r["source_ms"], r["first_pass_ms"], r["pack_ms"], r["write_ms"]]
        line = f"{r['case']:<14}{r['count']:>7}  " + " ".join(fm(x) for x in cols)
        line += " " + fm(r["reference_ms"])
        line += f"  {r['ratio_fastest']:5.1f}x/{r['ratio_median']:5.1f}x"
        print(line + f"  (sun turned: source cached {r['source_cached']}, sky cached "
                     f"{r['sky_cached']})")
        if "baked_frame_ms" in r:
            b = r["baked_frame_ms"]
            u = r["baked_update_ms"]
            ub, us = r["unbaked_frame_ms"], r["unbaked_source_ms"]
            print(f"{'':<14}unbaked frame change (keyed metaballs: source read + relight): "
                  f"fastest {ub['fastest']:.1f} ms, median {ub['median']:.1f} ms (source read "
                  f"{us['fastest']:.1f} / {us['median']:.1f} ms)")
            print(f"{'':<14}baked frame change (frame_set): fastest {b['fastest']:.1f} ms, median "
                  f"{b['median']:.1f} ms = {r['baked_over_relight']:.3f} of the relight (median); "
                  f"its cache read + write {u['fastest']:.1f} / {u['median']:.1f} ms; "
                  f"{r['baked_over_unbaked']:.3f} of an unbaked frame change")
            rb = r["reference_over_baked"]
            rbc = r["reference_over_baked_cpu"]
            print(f"{'':<14}reference loop / baked frame change: {rb['fastest']:.0f}x / "
                  f"{rb['median']:.0f}x wall, {rbc['fastest']:.0f}x / {rbc['median']:.0f}x CPU "
                  f"(fastest / median; target >= 400x: a tenth of a 40x relight)")
            bc, rc, q = r["baked_frame_cpu_ms"], r["relight_cpu_ms"], r["baked_over_relight_cpu"]
            bm = r["baked_frame_main_cpu_ms"]
            print(f"{'':<14}CPU time (all threads): baked frame change {bc['fastest']:.1f} / "
                  f"{bc['median']:.1f} ms (the main thread's {bm['fastest']:.1f} / "
                  f"{bm['median']:.1f}), relight {rc['fastest']:.1f} / {rc['median']:.1f} ms: "
                  f"{q['fastest']:.3f} / {q['median']:.3f} of the relight (fastest / median)")
            m = r["baked_moved_frame_ms"]
            k = r["baked_over_moved"]
            print(f"{'':<14}baked frame change, camera moved after the bake (packs evaluated): "
                  f"fastest {m['fastest']:.1f} ms, median "
                  f"{m['median']:.1f} ms = {r['baked_moved_over_relight']:.3f} of the relight "
                  f"(median); at the baked view {k['fastest']:.2f}x / {k['median']:.2f}x of it")
    print("ms, wall clock; kernel:", rows[0]["kernel"], "; reference: the loop, sky_axes='sun';",
          "load " + " ".join(f"{x:.1f}" for x in os.getloadavg()))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=7, help="relights per case (default 7)")
    ap.add_argument("--ref-repeat", type=int, default=1, help="reference loops per case")
    ap.add_argument("--budget", type=int, default=24000, help="metaballs of the big case")
    ap.add_argument("--quick", action="store_true", help="small budgets, 3 repeats (a smoke run)")
    ap.add_argument("--json", type=Path, default=OUT_JSON)
    args = ap.parse_args(argv)
    if args.quick:
        args.repeat, args.budget = 3, 2000
    tmp = Path(tempfile.mkdtemp(prefix="cloudmatrix-bench-relight-"))
    atexit.register(shutil.rmtree, tmp, ignore_errors=True)
    ext = install(tmp)
    animation.build(tmp, quick=False)
    cloud = bpy.data.objects["Drifting Cumulus Cloud"]
    sun = bpy.data.objects["Sun"]
    sun.animation_data_clear()  # the demo keys the sun per frame; here the benchmark turns it
    demo_budget = 800 if args.quick else cloud.cloudmatrix.budget
    rows = [
        run_case(ext, "demo", cloud, sun, demo_budget, args, tmp),
        run_case(ext, f"demo@{args.budget}", cloud, sun, args.budget, args, tmp, baked=True),
    ]
    print_table(rows)
    if not args.quick:
        doc = {
            "command": "python benchmarks/bench_relight.py " + " ".join(argv or sys.argv[1:]),
            "CLOUDMATRIX_KERNEL": os.environ.get("CLOUDMATRIX_KERNEL", ""),
            "machine": f"{platform.machine()}, {os.cpu_count()} cores",
            "bpy": bpy.app.version_string,
            "load": os.getloadavg(),
            "rows": rows,
        }
        args.json.write_text(json.dumps(doc, indent=1) + "\n")
        print("wrote", args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
