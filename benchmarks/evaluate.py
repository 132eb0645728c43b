"""Speed against accuracy: CloudMatrix and the alternatives against path-traced ground truth.

    .venv/bin/python -m benchmarks.evaluate [--out docs] [--fit-only]

Ground truth: Mitsuba 3 volpath images cached by benchmarks/refs (make them with
``.venv-bench/bin/python -m benchmarks.refs.mitsuba_ref``; see docs/references.md). The study
clouds are benchmarks/refs/clouds.py's cumulus_a/b/c (3000 metaballs, optical depth up to ~15),
orthographic view along +Y, a sun of irradiance 1 from five directions, no sky.

Error (scene.block_error): mean |test - truth| of 8x8 block means of the linear RGB over the
cloud's blocks (truth alpha >= 0.5), relative to the truth's mean. Exposure rule: none fitted per
image. CloudMatrix's images are in the same physical units (light x albedo x phase / 4 pi) times
ONE gain; the gain and every other free constant are fitted on cumulus_a (all five suns, minimising
the worst sun's error) and evaluated on cumulus_b and cumulus_c only.

Writes OUT/speed_accuracy.png, OUT/error_by_sun.png, OUT/evaluation.json and
OUT/evaluation_table.md, and prints the table.
"""

from __future__ import annotations

import argparse
import glob
import itertools
import json
import math
import os
import time

import numpy as np

import cloudmatrix as cm
from cloudmatrix import optics

from . import brute_force
from .refs import cache, scene
from .refs.clouds import CUMULUS, make_cloud

TRAIN, TEST = CUMULUS[0], CUMULUS[1:]
SUNS = tuple(scene.SUNS)
TO_EYE = np.array([0.0, -1.0, 0.0])  # the study camera looks along +Y


# ----------------------------------------------------------------------------- ground truth


#: further Mitsuba caches read beside CLOUDMATRIX_REFS_CACHE (os.pathsep-separated), e.g. the
#: test clouds' 512-spp truth (docs/references.md, "The cleaner truth"); empty: none
TRUTH_DIRS = tuple(d for d in os.environ.get("CLOUDMATRIX_REFS_TRUTH", "").split(os.pathsep) if d)


def load_truth(width: int | None = None, dirs: tuple | None = None) -> dict:
    """{(cloud, sun): (rgba, meta)}: per cloud and sun the cached Mitsuba image of the deepest
    bounce cap, then the most spp (of that image width when ``width`` is given: the study's
    256 px or issue 14's 128 px), over the refs cache and ``dirs`` (default ``TRUTH_DIRS``)."""
    out = {}
    dirs = (cache.CACHE_DIR, *(TRUTH_DIRS if dirs is None else dirs))
    files = [js for d in dirs for js in sorted(glob.glob(os.path.join(d, "mitsuba", "*.json")))]
    for js in files:
        with open(js) as f:
            meta = json.load(f)
        sp = meta["spec"]
        cam = sp["camera"]
        if cam["ortho_width"] is None or sp.get("sky") or sp["g"] != 0.85:
            continue
        if width is not None and cam["width"] != width:
            continue
        key = (sp["cloud"], sp["sun_name"])
        rank = (sp.get("max_depth", 64), meta["spp"])  # the deeper bounce cap first (dense)
        if key not in out or rank > (out[key][1]["spec"].get("max_depth", 64),
                                     out[key][1]["spp"]):
            with np.load(js[:-5] + ".npz") as z:
                meta["_halves"] = (z["half_a"], z["half_b"])
                out[key] = (z["rgba"], meta)
    return out


def cached_renders(kind: str) -> list[dict]:
    """Cycles / EEVEE renders of the same clouds, cached by benchmarks/refs/cycles_ref.py."""
    rows = []
    for js in sorted(glob.glob(os.path.join(cache.CACHE_DIR, kind, "*.json"))):
        with open(js) as f:
            meta = json.load(f)
        sp = meta["spec"]
        if sp.get("sky") or sp["camera"].get("ortho_width") is None:
            continue
        with np.load(js[:-5] + ".npz") as z:
            rows.append(dict(cloud=sp["cloud"], sun=sp["sun_name"], rgba=z["rgba"],
                             setting=f"{sp['spp']} spp" if kind == "cycles" else meta.get("preset", "?"),
                             time_s=meta["time_render_s"]))
    return rows


# ----------------------------------------------------------------------------- CloudMatrix


def metaballs(name: str) -> cm.Metaballs:
    c = make_cloud(name)
    return cm.Metaballs(c.centers, c.radii, density=c.density, albedo=0.99)


def camera(name: str, width: int = 256) -> cm.Camera:
    """The study camera (the truth's) as cm.Camera. The truth's ortho width spans the image's
    width, cm.Camera's its larger side (Blender's automatic fit): a portrait image (the tower,
    128 x 152) would otherwise be magnified height / width (docs/evaluation.md item 15, part 4)."""
    cam = scene.study_camera(make_cloud(name), width=width)
    return cm.Camera(cam.position, cam.look_at, cam.up, width=cam.width, height=cam.height,
                     ortho_width=cam.ortho_width * max(cam.width, cam.height) / cam.width)


def unit_phase_images(name, sun, *, scale, forward_fraction, ring_factor, sample_depth=1.0,
                      method="fast", intensity=None, pixel_size=None, width=256, **first_pass_kw):
    """CloudMatrix images with phase 1 and no gain: (all light, the unscattered beam only), in
    physical units (per steradian), plus the first-pass and composite times (s).
    ``intensity`` (N,) replaces the first pass (baselines; then both images are the same)."""
    mb = metaballs(name)
    light = cm.DirectionalLight(scene.sun_direction(sun))
    pixel = float(np.median(mb.radii)) / 10.0 if pixel_size is None else pixel_size
    t0 = time.perf_counter()
    res = cm.first_pass(mb, [light], pixel_size=pixel, scale=scale, method=method, direct=True,
                        forward_fraction=forward_fraction, ring_factor=ring_factor,
                        sample_depth=sample_depth, **first_pass_kw)
    t1 = time.perf_counter()
    part = res.parts[0]
    if intensity is not None:
        part.rgb = part.direct = np.repeat(intensity[:, None], 3, axis=1).astype(np.float32)
    cam = camera(name, width)
    total = cm.composite(mb, res, cam, colours=part.rgb * mb.albedo[:, None])
    t2 = time.perf_counter()
    beam = cm.composite(mb, res, cam, colours=part.direct * mb.albedo[:, None])
    for img in (total, beam):
        img[..., :3] /= 4 * math.pi  # phase normalised to mean 1 -> per steradian
    return total, beam, t1 - t0, t2 - t1


def view_cos(sun) -> float:
    return float(scene.sun_direction(sun) @ TO_EYE)


def hg(g: float, sun) -> float:
    return float(optics.henyey_greenstein(view_cos(sun), g))


def model_image(model: dict, sun, total, beam):
    """Apply a pass-two model to the unit-phase images."""
    if model["phase"] == "rayleigh":
        k = model["gain"] * float(optics.rayleigh(view_cos(sun)))
        return total[..., :3] * k
    if model["phase"] == "hg":
        return total[..., :3] * model["gain"] * hg(model["g"], sun)
    diffuse = total[..., :3] - beam[..., :3]
    return beam[..., :3] * hg(0.85, sun) + diffuse * model["gain"] * hg(model["g"], sun)


# ----------------------------------------------------------------------------- fitting


def block_vectors(total, beam, truth):
    m = scene.cloud_blocks(truth)
    return (scene.luminance_blocks(total)[m], scene.luminance_blocks(beam)[m],
            scene.luminance_blocks(truth)[m])


def sun_errors(bases: dict, phase: str, g: float, gain: float) -> dict:
    out = {}
    for sun, (t, b, r) in bases.items():
        if phase == "rayleigh":
            v = gain * float(optics.rayleigh(view_cos(sun))) * t
        elif phase == "hg":
            v = gain * hg(g, sun) * t
        else:
            v = hg(0.85, sun) * b + gain * hg(g, sun) * (t - b)
        out[sun] = float(np.abs(v - r).mean() / r.mean())
    return out


def fit_phase_gain(bases, phase, gs):
    """Best (worst-sun error, g, gain); gain on a log grid, refined once."""
    best = (np.inf, None, None)
    for g in gs:
        for gain in np.geomspace(0.02, 50, 141):
            worst = max(sun_errors(bases, phase, g, gain).values())
            if worst < best[0]:
                best = (worst, float(g), float(gain))
    _, g, gain = best
    for fine in np.geomspace(gain / 1.05, gain * 1.05, 25):
        worst = max(sun_errors(bases, phase, g, fine).values())
        if worst < best[0]:
            best = (worst, g, float(fine))
    return best


def train_bases(truth, r, ring, kappa=1.0):
    out = {}
    for s in SUNS:
        total, beam, _, _ = unit_phase_images(TRAIN, s, scale=0.5, forward_fraction=r,
                                              ring_factor=ring, sample_depth=kappa)
        out[s] = block_vectors(total, beam, truth[(TRAIN, s)][0])
    return out


def fit(truth, log) -> dict:
    """Fit each model's free constants on the training cloud, minimising the worst sun."""
    fits = {}
    bases = train_bases(truth, None, None)
    worst, _, gain = fit_phase_gain(bases, "rayleigh", [0.0])
    fits["paper"] = dict(forward_fraction=None, ring_factor=None, sample_depth=1.0,
                         phase="rayleigh", g=0.0, gain=gain, train_worst=worst,
                         train_per_sun=sun_errors(bases, "rayleigh", 0.0, gain))
    log(f"paper literal (Rayleigh, one gain): gain {gain:.3f}, worst train error {worst:.3f}")
    grid = list(itertools.product((0.1, 0.2, 0.3, 0.51, 0.7), (0.27, 0.6), (1.0, 0.0)))
    best = {"hg": None, "split": None}
    for r, ring, kappa in grid:
        bases = train_bases(truth, r, ring, kappa)
        for phase in best:
            worst, g, gain = fit_phase_gain(bases, phase, np.arange(0.0, 0.91, 0.05))
            log(f"  {phase}: r={r:.2f} ring={ring:.2f} depth={kappa:.0f}: g={g:.2f} "
                f"gain={gain:.3f} worst={worst:.3f}")
            if best[phase] is None or worst < best[phase]["train_worst"]:
                best[phase] = dict(forward_fraction=r, ring_factor=ring, sample_depth=kappa,
                                   phase=phase, g=g, gain=gain, train_worst=worst,
                                   train_per_sun=sun_errors(bases, phase, g, gain))
    fits.update(best)
    # The shipped model (cloudmatrix.presets): the paper's first pass, only the lobe fitted. The
    # grid's best first pass (tiny forward fraction, huge gain) scores a little better but
    # speckles the lit rims in renders (docs/evaluation.md).
    bases = train_bases(truth, None, None, 1.0)
    worst, g, gain = fit_phase_gain(bases, "split", np.arange(0.0, 0.91, 0.05))
    fits["preset"] = dict(forward_fraction=None, ring_factor=None, sample_depth=1.0,
                          phase="split", g=g, gain=gain, train_worst=worst,
                          train_per_sun=sun_errors(bases, "split", g, gain))
    fits["flat"] = fit_flat(truth)
    for phase in (*best, "preset", "flat"):
        log(f"{phase} fitted: {fits[phase]}")
    return fits


# ----------------------------------------------------------------------------- evaluation


def _score(truth, clouds, render) -> dict:
    """Errors over clouds x suns of ``render(name, sun)`` -> (linear RGBA image in physical
    units, first-pass seconds, composite seconds), with the median times."""
    errs, fp, comp, per = [], [], [], {}
    for name, sun in itertools.product(clouds, SUNS):
        if (name, sun) not in truth:
            continue
        img, t_fp, t_c = render(name, sun)
        e = scene.block_error(img, truth[(name, sun)][0])["mae_rel"]
        errs.append(e)
        per[f"{name}/{sun}"] = e
        fp.append(t_fp)
        comp.append(t_c)
    return dict(mean_err=float(np.mean(errs)), max_err=float(np.max(errs)), per_image=per,
                first_pass_s=float(np.median(fp)), frame_s=float(np.median(fp) + np.median(comp)))


def evaluate_model(truth, model, scale, method="fast", clouds=TEST, intensity_fn=None,
                   auto=False):
    """Errors of one model over clouds x suns; ``auto``: pixel size and scale from the camera
    (cloudmatrix.budget), ``scale`` ignored."""
    def render(name, sun):
        intensity = intensity_fn(name, sun) if intensity_fn else None
        pixel, s = None, scale
        if auto:
            mb = metaballs(name)
            pixel = cm.budget.pixel_size_at(mb.centers, camera(name))
            s = cm.budget.choose_scale(mb.radii, pixel)
        total, beam, t_fp, t_c = unit_phase_images(
            name, sun, scale=s, method=method, forward_fraction=model["forward_fraction"],
            ring_factor=model["ring_factor"], sample_depth=model.get("sample_depth", 1.0),
            intensity=intensity, pixel_size=pixel)
        img = total.copy()
        img[..., :3] = model_image(model, sun, total, beam)
        return img, t_fp, t_c

    return _score(truth, clouds, render)


def harris_lastra(truth, clouds=TEST):
    from .refs import harris_lastra as hl

    errs, fp = [], []
    for name, sun in itertools.product(clouds, SUNS):
        c = make_cloud(name)
        d = scene.sun_direction(sun)
        t0 = time.perf_counter()
        r = hl.first_pass(c.centers, c.radii, c.density, d)
        t1 = time.perf_counter()
        img = hl.render_ortho(c.centers, c.radii, c.density, r.intensity, d,
                              scene.study_camera(c))
        t2 = time.perf_counter()
        errs.append(scene.block_error(img, truth[(name, sun)][0])["mae_rel"])
        fp.append((t1 - t0, t2 - t1))
    fp = np.median(np.array(fp), axis=0)
    return dict(mean_err=float(np.mean(errs)), max_err=float(np.max(errs)), per_image={},
                first_pass_s=float(fp[0]), frame_s=float(fp.sum()))


def flat_light(name, sun):
    return np.ones(len(metaballs(name)))


def fit_flat(truth) -> dict:
    """The no-self-shadowing baseline gets its own HG lobe and gain, fitted like the others."""
    bases = {}
    for s in SUNS:
        total, beam, _, _ = unit_phase_images(TRAIN, s, scale=0.5, forward_fraction=None,
                                              ring_factor=None, intensity=flat_light(TRAIN, s))
        bases[s] = block_vectors(total, beam, truth[(TRAIN, s)][0])
    worst, g, gain = fit_phase_gain(bases, "hg", np.arange(0.0, 0.91, 0.05))
    return dict(forward_fraction=None, ring_factor=None, sample_depth=1.0, phase="hg", g=g,
                gain=gain, train_worst=worst, train_per_sun=sun_errors(bases, "hg", g, gain))


def beer_lambert(name, sun):
    mb = metaballs(name)
    return brute_force.direct(mb, [cm.DirectionalLight(scene.sun_direction(sun))]).transmittance[0]


def run(out_dir: str, fit_only: bool = False, suns=None):
    global SUNS
    if suns:
        SUNS = tuple(suns)
    truth = load_truth()
    need = [TRAIN] if fit_only else CUMULUS
    missing = [(c, s) for c in need for s in SUNS if (c, s) not in truth]
    if missing:
        raise SystemExit(f"missing Mitsuba references for {missing}: run benchmarks.refs first")
    log = print
    fits = fit(truth, log)
    if fit_only:
        return fits
    rows = []

    def add(method, setting, res):
        rows.append(dict(method=method, setting=setting, **res))
        log(f"{method:<22} {setting:<26} mean {res['mean_err']:.3f} max {res['max_err']:.3f} "
            f"frame {res['frame_s'] * 1e3:8.1f} ms (first pass {res['first_pass_s'] * 1e3:.1f} ms)")

    best, paper = fits["preset"], fits["paper"]
    for scale in (1.0, 0.5, 0.25, 0.125):
        add("cloudmatrix split", f"fast, scale {scale}", evaluate_model(truth, best, scale))
    add("cloudmatrix split", "reference loop, scale 0.5",
        evaluate_model(truth, best, 0.5, method="reference"))
    add("cloudmatrix split, first pass refit", "fast, scale 0.5 (speckled renders)",
        evaluate_model(truth, fits["split"], 0.5))
    add("cloudmatrix hg", "fast, scale 0.5, one HG lobe", evaluate_model(truth, fits["hg"], 0.5))
    add("cloudmatrix paper", "fast, scale 0.5, Rayleigh", evaluate_model(truth, paper, 0.5))
    add("no self-shadowing", "light 1 everywhere, HG and gain fitted",
        evaluate_model(truth, fits["flat"], 0.5, intensity_fn=flat_light))
    add("cloudmatrix split", "auto pixel size and scale from the camera",
        evaluate_model(truth, best, 0.5, auto=True))
    add("harris & lastra 2001", "CPU, HG 0.85 forward + HG to the eye", harris_lastra(truth))
    bl = dict(forward_fraction=None, ring_factor=None, phase="hg", g=0.85, gain=1.0)
    add("beer-lambert single", "exact transmittance, HG 0.85",
        evaluate_model(truth, bl, 0.5, intensity_fn=beer_lambert))
    for kind in ("cycles", "eevee"):  # no constants fitted: every cloud counts
        by_setting = {}
        for r in cached_renders(kind):
            if (r["cloud"], r["sun"]) in truth:
                e = scene.block_error(r["rgba"], truth[(r["cloud"], r["sun"])][0])["mae_rel"]
                by_setting.setdefault(r["setting"], []).append((e, r["time_s"]))
        for setting, vals in sorted(by_setting.items()):
            e = [v[0] for v in vals]
            add(kind, f"{setting} ({len(vals)} images)",
                dict(mean_err=float(np.mean(e)), max_err=float(np.max(e)), per_image={},
                     first_pass_s=float("nan"), frame_s=float(np.median([v[1] for v in vals]))))
    e, t = [], []
    for name, sun in itertools.product(TEST, SUNS):
        _, meta = truth[(name, sun)]
        a, b = meta["_halves"]
        e.append(scene.block_error(a, b)["mae_rel"])
        t.append(meta["time_render_s"] / 2)
    add("mitsuba", "one half vs the other",
        dict(mean_err=float(np.mean(e)), max_err=float(np.max(e)), per_image={},
             first_pass_s=float("nan"), frame_s=float(np.median(t))))
    extra = [c for c in ("thin", "dense") if all((c, sn) in truth for sn in SUNS)]
    for name in extra:
        add(f"cloudmatrix split on {name}", "fast, scale 0.5",
            evaluate_model(truth, best, 0.5, clouds=(name,)))
    report = dict(fits=fits, rows=rows, suns=list(SUNS),
                  truth_noise={f"{c}/{s}": m["noise"]["combined_rms_rel"]
                               for (c, s), (_, m) in truth.items()})
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, "evaluation.json"), "w") as f:
        json.dump(report, f, indent=1)
    chart(rows, os.path.join(out_dir, "speed_accuracy.png"))
    sun_chart(rows, os.path.join(out_dir, "error_by_sun.png"))
    with open(os.path.join(out_dir, "evaluation_table.md"), "w") as f:
        f.write(markdown(report))
    print(markdown(report))
    return report


def per_sun(row) -> dict:
    out = {}
    for key, e in row["per_image"].items():
        out.setdefault(key.split("/")[1], []).append(e)
    return {k: float(np.mean(v)) for k, v in out.items()}


def markdown(report) -> str:
    suns = report["suns"]
    lines = ["| method | setting | frame ms | first pass ms | mean err | worst | "
             + " | ".join(suns) + " |",
             "|---|---|---:|---:|---:|---:|" + "---:|" * len(suns)]
    for r in report["rows"]:
        ps = per_sun(r)
        cells = " | ".join(f"{ps[s]:.2f}" if s in ps else "" for s in suns)
        fp = "" if not np.isfinite(r["first_pass_s"]) else f"{r['first_pass_s'] * 1e3:.0f}"
        lines.append(f"| {r['method']} | {r['setting']} | {r['frame_s'] * 1e3:.0f} | {fp} | "
                     f"{r['mean_err']:.3f} | {r['max_err']:.3f} | {cells} |")
    fits = ["", "Fitted on cumulus_a (worst sun minimised):", ""]
    for k, f in report["fits"].items():
        fits.append(f"- {k}: " + ", ".join(f"{a}={b:.3g}" if isinstance(b, float) else f"{a}={b}"
                                           for a, b in f.items() if a != "train_per_sun"))
    return "\n".join(lines + fits) + "\n"


def sun_chart(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pick = [r for r in rows if r["per_image"] and ("scale 0.5" in r["setting"]
                                                   or r["method"] in ("no self-shadowing",
                                                                      "beer-lambert single"))]
    suns = list(SUNS)
    fig, ax = plt.subplots(figsize=(12, 4.5), dpi=110)
    width = 0.8 / max(len(pick), 1)
    for i, r in enumerate(pick):
        ps = per_sun(r)
        ax.bar(np.arange(len(suns)) + i * width, [ps.get(s, np.nan) for s in suns], width,
               color=plt.cm.tab20(i % 20), label=f"{r['method']}: {r['setting']}")
    ax.set_xticks(np.arange(len(suns)) + 0.4 - width / 2, suns)
    ax.axhline(0.15, color="grey", lw=0.8, ls="--")
    ax.set_ylabel("block error vs Mitsuba (test clouds)")
    ax.legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.01, 1.0))  # beside the bars
    fig.tight_layout()
    fig.savefig(path)


_FAMILY = {"cloudmatrix split": "tab:blue", "cloudmatrix hg": "tab:cyan",
           "cloudmatrix split, 128-px set": "tab:blue",
           "cloudmatrix multiple scattering": "tab:pink",
           "cloudmatrix multiple scattering, one light ramp (before item 11)": "tab:red",
           "cloudmatrix multiple scattering, beam only": "tab:purple",
           "cloudmatrix multiple scattering as first shipped": "magenta",
           "cloudmatrix multiple scattering, before the lobe fit": "tab:olive",
           "mitsuba, 128-px set": "dimgray", "cycles, 128-px set": "tab:green",
           "cloudmatrix multiple scattering, against the 128-256-spp truth": "lightpink",
           "mitsuba, 128-px set, against the 128-256-spp truth": "silver",
           "eevee, 128-px set": "tab:purple",
           "cloudmatrix split, first pass refit": "tab:olive",
           "cloudmatrix paper": "tab:red", "no self-shadowing": "tab:gray",
           "harris & lastra 2001": "tab:orange", "beer-lambert single": "tab:brown",
           "cycles": "tab:green", "eevee": "tab:purple", "mitsuba": "black"}
_MARKERS = "os^vD<>p*h"


def chart(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(11, 5.5), dpi=110)
    seen = {}
    for r in rows:
        x = r["frame_s"]
        if not np.isfinite(x):
            continue
        k = seen.setdefault(r["method"], 0)
        seen[r["method"]] += 1
        ax.errorbar([x], [r["mean_err"]], yerr=[[0], [r["max_err"] - r["mean_err"]]],
                    fmt=_MARKERS[k % len(_MARKERS)], color=_FAMILY.get(r["method"], "k"),
                    capsize=3, label=f"{r['method']}: {r['setting']}")
    ax.set_xscale("log")
    ax.set_xlabel("time per frame, s (log): first pass + CPU composite; renderers: render time")
    ax.set_ylabel("block error vs Mitsuba, test clouds (mean; bar to worst sun)")
    ax.axhline(0.15, color="grey", lw=0.8, ls="--")
    ax.text(ax.get_xlim()[0] * 1.1, 0.16, "goal: 15 %", fontsize=7, color="grey")
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.set_title("Speed against accuracy\n(3000-metaball cumulus clouds, 5 sun directions; "
                 "the 128-px set's rows: 9 suns)", fontsize=9)
    fig.savefig(path, bbox_inches="tight")


# ----------------------------------------------------------------------------- issue 14's set

#: The 128-px set's training clouds (docs/references.md, "Issue 14 set"); TEST stays the test.
REFIT_TRAIN = ("cumulus_a", "thin")
#: The first passes the refit compares: the shipped one before the detail fix, and after it.
FIRST_PASSES = {"before the detail fix": dict(exact_mass=False, own_layer=False),
                "after the detail fix": dict(exact_mass=True, own_layer=True)}


def split_bases(truth, clouds, width, first_pass_kw) -> dict:
    """{(cloud, sun): (total, beam, truth) block vectors} of the shipped first pass
    (``PHYSICAL_FIRST_PASS`` without a sky, scale 0.5, the study's pixel size) for every cached
    image of those clouds."""
    out = {}
    for name, sun in sorted(k for k in truth if k[0] in clouds):
        total, beam, _, _ = unit_phase_images(name, sun, scale=0.5, forward_fraction=None,
                                              ring_factor=None, width=width, **first_pass_kw)
        out[(name, sun)] = block_vectors(total, beam, truth[(name, sun)][0])
    return out


def split_errors(bases, g, gain) -> dict:
    """Block error per image of the split model (direct lobe 0.85, diffuse lobe g and gain)."""
    return {k: float(np.abs(hg(0.85, k[1]) * b + gain * hg(g, k[1]) * (t - b) - r).mean()
                     / r.mean()) for k, (t, b, r) in bases.items()}


def fit_split(bases, objective) -> tuple[float, float]:
    """(diffuse g, diffuse gain) minimising ``objective`` (errors -> float): g on a 0.05 grid,
    the gain on a log grid, refined once (fit_phase_gain's grids)."""
    best = (np.inf, 0.0, 1.0)
    for g in np.arange(0.0, 0.91, 0.05):
        for gain in np.geomspace(0.02, 50, 141):
            best = min(best, (objective(split_errors(bases, g, gain)), float(g), float(gain)))
    _, g, gain = best
    for fine in np.geomspace(gain / 1.05, gain * 1.05, 25):
        best = min(best, (objective(split_errors(bases, g, fine)), g, float(fine)))
    return best[1], best[2]


#: How the refit weighs the training images: the shipped preset's rule (the worst of
#: cumulus_a's suns) and issue 14's (the worst training image + 0.1 x the mean, both clouds).
OBJECTIVES = {
    "worst cumulus_a sun": lambda e: max(v for k, v in e.items() if k[0] == "cumulus_a"),
    "worst training image + 0.1 mean": lambda e: max(e.values()) + 0.1 * float(np.mean(
        list(e.values()))),
}


def summary(errors) -> dict:
    """Mean and worst over the images, and the mean per sun over the clouds."""
    per = {}
    for (_, sun), e in errors.items():
        per.setdefault(sun, []).append(e)
    return dict(mean=float(np.mean(list(errors.values()))), worst=float(max(errors.values())),
                images=len(errors), per_sun={s: float(np.mean(v)) for s, v in per.items()})


def refit(width: int = 128, out: str | None = None, log=print) -> dict:
    """Issue 14's set: the split model's diffuse g and gain refitted on the training clouds for
    the first pass before and after the detail fix, each scored on the test clouds (cumulus_b,
    cumulus_c: every cached sun), with the shipped constants beside them."""
    truth = load_truth(width)
    log(f"{len(truth)} cached {width}-px images: "
        + ", ".join(f"{c} {sum(k[0] == c for k in truth)}" for c in (*REFIT_TRAIN, *TEST)))
    shipped = cm.presets.PHYSICAL_PHASE
    report = {}
    for label, kw in FIRST_PASSES.items():
        train = split_bases(truth, REFIT_TRAIN, width, kw)
        test = split_bases(truth, TEST, width, kw)
        rows = {"shipped": (shipped.diffuse_g, shipped.diffuse_gain)}
        for name, objective in OBJECTIVES.items():
            rows[f"refit: {name}"] = fit_split(train, objective)
        for name, (g, gain) in rows.items():
            res = dict(diffuse_g=g, diffuse_gain=gain, train=summary(split_errors(train, g, gain)),
                       test=summary(split_errors(test, g, gain)))
            report[f"{label}, {name}"] = res
            log(f"{label:<22} {name:<36} g={g:.2f} gain={gain:5.2f}  train mean "
                f"{res['train']['mean']:.3f} worst {res['train']['worst']:.3f}  test mean "
                f"{res['test']['mean']:.3f} worst {res['test']['worst']:.3f} "
                f"({res['test']['images']} images)")
    if out:
        with open(out, "w") as f:
            json.dump(report, f, indent=1)
    return report


#: issue 14's rows: (method, setting, first_pass keywords without sky, pass two's phase), and a
#: model composited with one light ramp (the beam's part ramped with light_grad, as before
#: docs/evaluation.md item 11) as a 6th element True
def _transport_models():
    from cloudmatrix.multiple_scattering import MultipleScattering

    split = dict(forward_fraction=None, ring_factor=None, sample_depth=1.0, direct=True,
                 exact_mass=True, own_layer=True)
    beam = dict(forward_fraction=0.0, ring_factor=None, sample_depth=1.0, exact_mass=True,
                own_layer=True)
    ms = dict(cm.presets.PHYSICAL_FIRST_PASS)  # the shipped first pass (no sky here)
    return [("cloudmatrix split, 128-px set", "fast, scale 0.5 (shipped before issue 14)", 0.5,
             split, cm.SplitPhase(direct_g=0.85, diffuse_g=0.5, diffuse_gain=4.9))] + [
        ("cloudmatrix multiple scattering", f"fast, scale {s}, 128-px set", s, ms,
         cm.MultipleScatteringPhase()) for s in (1.0, 0.5, 0.25)] + [
        ("cloudmatrix multiple scattering, one light ramp (before item 11)",
         "fast, scale 0.5, 128-px set", 0.5, ms, cm.MultipleScatteringPhase(), True),
        ("cloudmatrix multiple scattering, beam only", "forward fraction 0, scale 0.5, 128-px set",
         0.5, dict(beam, multiple_scattering=MultipleScattering()), cm.MultipleScatteringPhase()),
        ("cloudmatrix multiple scattering, before the lobe fit",
         "moments' lobe (lobe_fit None), scale 0.5, 128-px set", 0.5,
         dict(split, multiple_scattering=MultipleScattering(lobe_fit=None)),
         cm.MultipleScatteringPhase()),
        ("cloudmatrix multiple scattering as first shipped",
         "peak weight D' - D, moments' lobe, scale 0.5, 128-px set", 0.5,
         dict(split, multiple_scattering=MultipleScattering(forward_weight=False,
                                                            lobe_fit=None)),
         cm.MultipleScatteringPhase())]


def transport_rows(width=128, repeats=3, log=print, clouds=TEST, truth=None, models=None,
                   renderers=True) -> list:
    """Issue 14's models on the 128-px set's ``clouds`` (the test clouds; every cached sun),
    through the shipped path (first_pass, then composite with the model's phase; image / 4 pi
    is radiance, no gain): rows for the speed-accuracy chart, each image's error and bias.
    Frame time: the median first pass plus the composite at the 256-px study camera (the other
    rows' size), timed here, not scored. ``truth``: default :func:`load_truth`'s; ``models``:
    default :func:`_transport_models`; ``renderers``: the Cycles / EEVEE rows too."""
    truth = load_truth(width) if truth is None else truth
    rows = []
    for method, setting, scale, kw, phase, *one_ramp in models or _transport_models():
        errs, per, bias, fp, comp = [], {}, {}, [], []
        for name in clouds:
            mb = metaballs(name)
            pixel = float(np.median(mb.radii)) / 10.0
            for sun in [s for c, s in sorted(truth) if c == name]:
                light = cm.DirectionalLight(scene.sun_direction(sun))
                for _ in range(repeats):
                    t0 = time.perf_counter()
                    res = cm.first_pass(mb, [light], pixel_size=pixel, scale=scale, **kw)
                    fp.append(time.perf_counter() - t0)
                ramp = {}
                if one_ramp:  # the beam's and the peak's parts ramped with the whole light's
                    ramp["beam_gradients"] = ramp["peak_gradients"] = cm.point_attributes(
                        res, mb).light_grad
                img = cm.composite(mb, res, camera(name, width), phase=phase, **ramp)
                img[..., :3] /= 4 * math.pi
                t0 = time.perf_counter()
                cm.composite(mb, res, camera(name, 256), phase=phase)
                comp.append(time.perf_counter() - t0)
                e = scene.block_error(img, truth[(name, sun)][0])
                errs.append(e["mae_rel"])
                per[f"{name}/{sun}"] = e["mae_rel"]
                bias[f"{name}/{sun}"] = e["bias_rel"]
        row = dict(method=method, setting=setting, mean_err=float(np.mean(errs)),
                   max_err=float(np.max(errs)), per_image=per, bias=bias,
                   first_pass_s=float(np.median(fp)),
                   frame_s=float(np.median(fp) + np.median(comp)))
        log(f"{method:<34} {setting:<44} mean {row['mean_err']:.3f} max {row['max_err']:.3f} "
            f"first pass {row['first_pass_s'] * 1e3:.1f} ms, frame {row['frame_s'] * 1e3:.1f} ms")
        rows.append(row)
    rows.append(truth_halves_row(truth, clouds))
    return rows + (renderer_rows(truth, clouds, width) if renderers else [])


def renderer_rows(truth, clouds=TEST, width=128) -> list:
    """Cycles and EEVEE renders of the 128-px set's camera (benchmarks.refs.cycles_ref
    --width 128) against its Mitsuba truth, one row per renderer and setting (no constants:
    whichever test images are cached)."""
    rows = []
    for kind in ("cycles", "eevee"):
        by_setting = {}
        for r in cached_renders(kind):
            key = (r["cloud"], r["sun"])
            if r["cloud"] in clouds and key in truth and r["rgba"].shape[1] == width:
                by_setting.setdefault(r["setting"], {})[f"{key[0]}/{key[1]}"] = (
                    scene.block_error(r["rgba"], truth[key][0])["mae_rel"], r["time_s"])
        for setting, per in sorted(by_setting.items()):
            e = {k: v[0] for k, v in per.items()}
            rows.append(dict(method=f"{kind}, 128-px set", setting=f"{setting} ({len(e)} images)",
                             mean_err=float(np.mean(list(e.values()))),
                             max_err=float(max(e.values())), per_image=e,
                             first_pass_s=float("nan"),
                             frame_s=float(np.median([v[1] for v in per.values()]))))
    return rows


def truth_halves_row(truth, clouds=TEST) -> dict:
    """The truth's own noise as an error: one half of each image's samples against the other."""
    per = {}
    for (name, sun), (_, meta) in sorted(truth.items()):
        if name in clouds:
            per[f"{name}/{sun}"] = scene.block_error(*meta["_halves"])["mae_rel"]
    t = [truth[tuple(k.split("/"))][1]["time_render_s"] / 2 for k in per]
    return dict(method="mitsuba, 128-px set", setting="one half vs the other", per_image=per,
                mean_err=float(np.mean(list(per.values()))), max_err=float(max(per.values())),
                first_pass_s=float("nan"), frame_s=float(np.median(t)))


def transport_markdown(rows, title) -> str:
    """A table of issue 14's rows over every sun of the 128-px set (means over the clouds)."""
    suns = [s for s in (*scene.SUNS, *scene.LOW_SUNS)
            if any(k.endswith("/" + s) for r in rows for k in r["per_image"])]
    lines = [f"{title}", "", "| method | setting | mean err | worst | " + " | ".join(suns) + " |",
             "|---|---|---:|---:|" + "---:|" * len(suns)]
    for r in rows:
        ps = per_sun(r)
        cells = " | ".join(f"{ps[s]:.2f}" if s in ps else "" for s in suns)
        lines.append(f"| {r['method']} | {r['setting']} | {r['mean_err']:.3f} | "
                     f"{r['max_err']:.3f} | {cells} |")
    return "\n".join(lines) + "\n"


def add_transport_rows(out_dir, log=print, dense=True):
    """Issue 14's rows added to OUT/evaluation.json (replacing earlier ones of the same method),
    its chart, sun chart and table rewritten; the other rows are kept as they were measured (their
    256-px truth and the Cycles / EEVEE renders are not in this cache). ``dense``: the same
    models on the dense cloud's cached images too (``dense_rows``; nothing is fitted on it, not
    charted)."""
    path = os.path.join(out_dir, "evaluation.json")
    with open(path) as f:
        report = json.load(f)
    new = transport_rows(log=log)
    if TRUTH_DIRS:  # the cleaner truth read too: the shipped model and the halves against the set's own
        base = load_truth(128, dirs=())
        for r in transport_rows(log=log, truth=base, models=_transport_models()[2:3],
                                renderers=False):
            r["method"] += ", against the 128-256-spp truth"
            new.append(r)
    methods = {r["method"] for r in new}
    report["rows"] = [r for r in report["rows"] if r["method"] not in methods] + new
    truth = load_truth(128)
    report["truth_noise_128"] = {f"{c}/{s}": m["noise"]["combined_rms_rel"]
                                 for (c, s), (_, m) in sorted(truth.items())}
    if dense and any(c == "dense" for c, _ in truth):
        report["dense_rows"] = transport_rows(log=log, clouds=("dense",))
    with open(path, "w") as f:
        json.dump(report, f, indent=1)
    chart(report["rows"], os.path.join(out_dir, "speed_accuracy.png"))
    sun_chart(report["rows"], os.path.join(out_dir, "error_by_sun.png"))
    with open(os.path.join(out_dir, "evaluation_table.md"), "w") as f:
        f.write(markdown(report))
        f.write("\n" + transport_markdown(
            [r for r in report["rows"] if "128-px" in r["method"] + r["setting"]],
            "The 128-px set's rows, test clouds, every sun (means over cumulus_b and c):"))
        if report.get("dense_rows"):
            f.write("\n" + transport_markdown(report["dense_rows"],
                                              "The same models on the dense cloud:"))
    return report


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="docs")
    ap.add_argument("--fit-only", action="store_true")
    ap.add_argument("--suns", nargs="*", help="a subset of the sun directions")
    ap.add_argument("--refit", type=int, metavar="WIDTH",
                    help="only the split model's refit on issue 14's set of this width (128), "
                         "before and after the detail fix; writes OUT/refit.json")
    ap.add_argument("--transport", action="store_true",
                    help="only issue 14's rows (the split and multiple-scattering models on the "
                         "128-px set's test clouds, the shipped path), added to OUT's table and "
                         "charts")
    args = ap.parse_args(argv)
    if args.transport:
        add_transport_rows(args.out)
        return
    if args.refit:
        refit(args.refit, os.path.join(args.out, "refit.json"))
        return
    run(args.out, args.fit_only, args.suns)


if __name__ == "__main__":
    main()
