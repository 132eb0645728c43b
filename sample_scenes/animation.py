"""The demo: the sun sweeps across the sky over a cumulus that drifts and evolves (10 frames).

The cloud is a Blender metaball object of ten big elements (the bumps of
``cloudmatrix.shapes.cumulus``), filled with small metaballs by the add-on (FILL mode, a fixed
budget). Its object drifts along +X, one tower grows and rises, another shrinks (keyframed
element radius and position), and the sun goes from the left to the right over the top; each frame
the add-on's frame handler resamples and relights the cloud. Sized to render in about a minute
on 2 cores (EEVEE, 2 samples, no shadows, 480x270).

The source stays in the render (ray visibility off instead of "Disable in Renders"): an object
disabled in renders is not evaluated by the render's dependency graph, so its animation would
not reach the cloud in ``blender -a``.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

from . import _common as c

NAME = "animation"
TITLE = "Sun sweeping over a drifting, evolving cumulus (the demo)"
FRAMES = (1, 10)


def _cauliflower(bumps, rng, per_bump=3):
    """Big bumps plus smaller ones on their upper surfaces, so the top reads as a cumulus's
    cauliflower rather than a few smooth balls."""
    bc, br = bumps
    kids_c, kids_r = [bc], [br]
    for c0, r0 in zip(bc, br, strict=True):
        d = rng.normal(size=(per_bump, 3))
        d[:, 2] = np.abs(d[:, 2]) + 0.3
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        kids_c.append(c0 + d * r0 * 0.8)
        kids_r.append(r0 * rng.uniform(0.35, 0.5, per_bump))
    return np.concatenate(kids_c), np.concatenate(kids_r)


def build(out_dir, quick: bool = False) -> Path:
    import cloudmatrix as cm

    scene = c.empty_scene(NAME)
    f0, f1 = FRAMES
    scene.frame_start, scene.frame_end, scene.frame_current = f0, f1, f0
    rng = np.random.default_rng(21)
    bc, br = _cauliflower(cm.shapes._bumps(rng, 8, 20.0, 7.0), rng)
    src = c.metaball_object(scene, "Drifting Cumulus", bc, br / 0.6, resolution=1.5, hidden=False)
    c.invisible_in_render(src)
    grow, shrink = int(np.argmax(bc[:, 2])), int(np.argmin(br))
    els = src.data.elements
    for f, t in ((f0, 0.0), (f1, 1.0)):
        src.location = (-3.0 + 6.0 * t, 0.0, 0.0)
        src.keyframe_insert("location", frame=f)
        els[grow].radius = br[grow] / 0.6 * (0.8 + 0.45 * t)
        els[grow].co = (bc[grow, 0], bc[grow, 1], bc[grow, 2] + 2.5 * t)
        els[shrink].radius = br[shrink] / 0.6 * (1.0 - 0.5 * t)
        for i in (grow, shrink):
            els[i].keyframe_insert("radius", frame=f)
            els[i].keyframe_insert("co", frame=f)
    sun = c.add_sun(scene, -80, 20, energy=2.5, color=(1.0, 0.95, 0.88))
    for f in range(f0, f1 + 1):  # an arc over the top, one key a frame
        t = (f - f0) / (f1 - f0)
        sun.rotation_euler = c.sun_rotation(-80 + 160 * t, 18 + 35 * math.sin(math.pi * t))
        sun.keyframe_insert("rotation_euler", frame=f)
    c.linear_keys(src, sun)
    c.set_sky(scene, zenith=(0.08, 0.20, 0.60), horizon=(0.50, 0.62, 0.80),
              ambient=(0.45, 0.55, 0.75), ambient_strength=0.35)
    # not aligned with an axis: the FILL lattice then has no rows at exactly equal depth, whose
    # blending order EEVEE leaves undefined (see docs/rendering.md, "Identical frames")
    c.add_camera(scene, location=(-3.3, -34.7, 4.6), target=(0.5, 0.0, 3.2), lens=34)
    c.sample_render(scene, quick, animated=True)
    scene.frame_set(f0)
    c.convert(src, budget_mode="FIXED", budget=800 if quick else 8000, extinction=0.35,
              scale=0.5)
    return c.save(out_dir, NAME)


if __name__ == "__main__":
    c.main(sys.modules[__name__])
