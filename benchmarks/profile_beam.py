"""Experiment (not shipped): an unscattered beam that keeps each metaball's Gaussian profile.

    OMP_NUM_THREADS=1 .venv/bin/python -m benchmarks.profile_beam

The shipped beam (``first_pass(direct=True)``) follows Eq. 3's write-back: one value over the
whole footprint, so light behind a metaball's thin rim and behind its dense centre are averaged.
Here each footprint element is instead multiplied by exp(-tau(b)), tau(b) the metaball's own
optical depth at that element's distance b from its centre (scaled so that the footprint carries
the metaball's whole column mass), and a metaball's beam is the light on its centre element times
exp(-tau(0) / 2) (halfway through it). A plain loop, for measuring only.

Prints (no pass/fail): 1. per-metaball error against the exact transmittance of the Gaussian
field (brute_force.direct) on cumulus_a at 0.3x, 1x and 3x density, two suns; 2. the image error
of two-lobe pass-two models built on it (benchmarks.fit_shading's harness: per-image upper bound
and constants fitted on cumulus_a, tested on cumulus_b/c), beside the shipped beam.
"""

from __future__ import annotations

import time

import numpy as np

import cloudmatrix as cm
from cloudmatrix.first_pass import _element_size
from cloudmatrix.layout import make_layout
from cloudmatrix.optics import peak_optical_depth
from cloudmatrix.sweep import _stencil_window

from . import fit_shading as fs
from .first_pass_accuracy import metaballs as study_cloud


def profile_beam(mb: cm.Metaballs, light, *, pixel_size=None, scale=0.5) -> np.ndarray:
    """(N,) unscattered beam halfway through each metaball, per-element profile write-back."""
    pixel_size = cm.default_pixel_size(mb) if pixel_size is None else pixel_size
    elem = _element_size(light, mb, pixel_size, scale)
    lay = make_layout(mb.centers, mb.radii, light, elem, float(np.tan(np.radians(15))))
    grid = np.ones(lay.shape)
    tau0 = peak_optical_depth(mb.density, mb.radii)
    sigma = np.maximum(0.5 * mb.radii / elem, 1e-6)  # in elements
    out = np.zeros(len(mb))
    for p in lay.order:
        box, dist, w, _ = _stencil_window(lay, p)
        win = grid[box]
        tau = np.exp(-(dist**2) / (2 * sigma[p] ** 2)) * (w > 0)
        tau *= tau0[p] * 2 * np.pi * sigma[p] ** 2 / (w * tau).sum()  # whole column mass
        centre = dist.shape[0] // 2
        out[p] = win[centre, centre] * np.exp(-tau[centre, centre] / 2)
        win *= 1.0 - w * (1.0 - np.exp(-tau))
    return out


def shadow_errors():
    print("1. beam vs exact transmittance per metaball (mean |D - T| / mean T), cumulus_a")
    for dens in (0.3, 1.0, 3.0):
        mb = study_cloud(density_scale=dens)
        for sun in ((0.35, 0.25, -1.0), (1.0, 0.0, -0.2)):
            light = cm.DirectionalLight(sun)
            exact = cm.brute_force.direct(mb, [light]).direct[:, 0]
            res = cm.first_pass(mb, [light], direct=True, sample_depth=0.5, forward_fraction=0.0,
                                scale=0.5)
            t0 = time.perf_counter()
            new = profile_beam(mb, light)
            loop_s = time.perf_counter() - t0

            def err(x, exact=exact):
                return float(np.abs(x - exact).mean() / exact.mean())

            print(f"  density {dens:>3}x sun {sun}: shipped beam {err(res.parts[0].direct[:, 0]):.3f}"
                  f"  profile beam {err(new):.3f}  (loop {loop_s:.1f} s)")


def image_errors():
    print("2. image error with the profile beam as D (I: the paper's Eq. 3 light, unchanged)")
    def with_profile(mb, direction):
        total, _ = fs.first_pass_beam(mb, direction)
        return total, profile_beam(mb, cm.DirectionalLight(direction), scale=fs.SCALE)

    for label, beam in (("shipped beam", fs.first_pass_beam), ("profile beam", with_profile)):
        data = fs.gather(beam=beam)
        print(f"  -- {label}")
        fs.upper_bounds(data)
        cols = fs._columns(data, False)
        for free in (False, True):
            g, a0, a1 = fs.fit_two_lobes(cols, free, 4)
            print(fs.table(fs._errors(cols, a0, a1, g),
                           f"split{' + beam gain' if free else ''}, L4: g={g:.2f} a0={a0:.2f} a1={a1:.2f}"))


if __name__ == "__main__":
    shadow_errors()
    image_errors()
