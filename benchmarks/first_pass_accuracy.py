"""Where the recording matrix's shadows are right: the unscattered beam of the first pass against
the exact transmittance of the Gaussian field (Eq. 1 without scattering, brute_force.direct), per
metaball. Prints figures and writes OUT/first_pass_accuracy.png and .json (no pass/fail).

    .venv/bin/python -m benchmarks.first_pass_accuracy [--out docs]

Error: mean |D - T| / mean T over the metaballs, D the beam halfway through each metaball
(sample_depth 0.5), T the exact transmittance from the light to its centre.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

import cloudmatrix as cm

from . import brute_force
from .refs.clouds import make_cloud


def metaballs(name="cumulus_a", density_scale=1.0):
    c = make_cloud(name)
    return cm.Metaballs(c.centers, c.radii, density=c.density * density_scale, albedo=0.99)


def beam_error(mb, light, **kw):
    t0 = time.perf_counter()
    res = cm.first_pass(mb, [light], direct=True, sample_depth=0.5, forward_fraction=0.0, **kw)
    ms = (time.perf_counter() - t0) * 1e3
    d = res.parts[0].direct[:, 0].astype(np.float64)
    exact = brute_force.direct(mb, [light]).direct[:, 0] / light.intensity
    if isinstance(light, cm.PointLight):  # compare transmittance, not the 1/d^2 falloff
        dist = np.linalg.norm(mb.centers - light.position, axis=1)
        fall = 1.0 / np.maximum(dist, mb.radii) ** 2
        d, exact = d / fall, exact / fall
    return float(np.abs(d - exact).mean() / exact.mean()), ms


def run(out):
    rows = {"elevation": [], "scale": [], "density": [], "point": []}
    mb = metaballs()
    print("# error of the shadowing (unscattered beam) vs the exact transmittance, cumulus_a")
    for elev in (5, 15, 30, 45, 60, 75, 90):
        a = np.radians(elev)
        sun = cm.DirectionalLight((np.cos(a) * 0.8, np.cos(a) * 0.6, -np.sin(a)))
        e, ms = beam_error(mb, sun, scale=0.5)
        rows["elevation"].append((elev, e, ms))
        print(f"sun elevation {elev:>3} deg: error {e:.3f} ({ms:.0f} ms)")
    sun = cm.DirectionalLight((0.5, 0.3, -0.8))
    for scale in (2.0, 1.0, 0.5, 0.25, 0.125, 0.0625):
        e, ms = beam_error(mb, sun, scale=scale)
        rows["scale"].append((scale, e, ms))
        print(f"scale {scale:>6}: error {e:.3f} ({ms:.0f} ms)")
    for k in (0.1, 0.3, 1.0, 3.0, 10.0):
        e, ms = beam_error(metaballs(density_scale=k), sun, scale=0.5)
        rows["density"].append((k, e, ms))
        print(f"density x{k:>4}: error {e:.3f}")
    centre = mb.centers.mean(axis=0)
    for scale in (1.0, 0.5, 0.25):
        e, ms = beam_error(mb, cm.PointLight(centre, 1.0), scale=scale)
        rows["point"].append((scale, e, ms))
        print(f"point light inside, scale {scale}: error {e:.3f} ({ms:.0f} ms)")
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "first_pass_accuracy.json"), "w") as f:
        json.dump(rows, f, indent=1)
    chart(rows, os.path.join(out, "first_pass_accuracy.png"))


def chart(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(11, 3.4), dpi=110)
    for ax, key, label, log in ((axes[0], "elevation", "sun elevation (deg)", False),
                                (axes[1], "scale", "scale factor (log)", True),
                                (axes[2], "density", "density multiplier (log)", True)):
        x, e = [r[0] for r in rows[key]], [r[1] for r in rows[key]]
        ax.plot(x, e, "o-", label="sun")
        if key == "scale":
            ax.plot([r[0] for r in rows["point"]], [r[1] for r in rows["point"]], "s--",
                    label="point light inside")
            ax.legend(fontsize=7)
        if log:
            ax.set_xscale("log")
        ax.set_xlabel(label)
        ax.set_ylim(bottom=0)
    axes[0].set_ylabel("mean |beam - exact| / mean exact")
    fig.suptitle("Recording-matrix shadowing vs exact transmittance (cumulus_a, 3000 metaballs)",
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(path)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="docs")
    run(ap.parse_args(argv).out)


if __name__ == "__main__":
    main()
