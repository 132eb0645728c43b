"""The demo: the sun sweeps across the sky over a cumulus that drifts and builds turrets
(10 frames).

The cloud is ``cloudmatrix.shapes.cumulus_field`` with a time parameter: its youngest turrets are
born one after another and grow and rise as they do, the noise boils upward through the cloud,
and the wind carries it along +X. Each frame of the field is a VDB file next to the .blend (a
Volume sequence, as a smoke simulation's cache would be), converted once with a fixed budget;
each frame the add-on's frame handler refills and relights the cloud, and the sun goes from the
left to the right over the top. Sized to render in under two minutes on 2 idle cores (EEVEE,
1 sample, no shadows, 480x270).

The source stays in the render (ray visibility off instead of "Disable in Renders"): an object
disabled in renders is not evaluated by the render's dependency graph, so its animation would
not reach the cloud in ``blender -a``.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

from . import _common as c

NAME = "animation"
TITLE = "Sun sweeping over a drifting cumulus that builds turrets (the demo)"
FRAMES = (1, 10)


def field():
    """The evolving cumulus; t is frames since the first."""
    import cloudmatrix as cm

    span = FRAMES[1] - FRAMES[0]
    return cm.shapes.cumulus_field(seed=21, width=20.0, height=9.0, density=4.0,
                                   growth=span * 1.2, wind=(0.6, 0.0, 0.0))


def build(out_dir, quick: bool = False) -> Path:
    scene = c.empty_scene(NAME)
    f0, f1 = FRAMES
    scene.frame_start, scene.frame_end, scene.frame_current = f0, f1, f0
    sun = c.add_sun(scene, -80, 20, energy=31.4, color=(1.0, 0.95, 0.88))
    for f in range(f0, f1 + 1):  # an arc over the top, one key a frame
        t = (f - f0) / (f1 - f0)
        sun.rotation_euler = c.sun_rotation(-80 + 160 * t, 18 + 35 * math.sin(math.pi * t))
        sun.keyframe_insert("rotation_euler", frame=f)
    c.linear_keys(sun)
    c.set_sky(scene, zenith=(0.08, 0.20, 0.60), horizon=(0.50, 0.62, 0.80),
              ambient=(0.45, 0.55, 0.75), ambient_strength=0.35)
    # not aligned with an axis: the lattice then has no rows at exactly equal depth, whose
    # blending order EEVEE leaves undefined (see docs/rendering.md, "Identical frames")
    c.add_camera(scene, location=(1.2, -29.5, 4.4), target=(3.5, 0.0, 4.0), lens=34)
    c.sample_render(scene, quick, animated=True)
    # one sample: the billboards are soft Gaussians with no edge for a second (jittered) sample to
    # smooth, so 2 samples gave the same frame within 1/255 at 1.5x the time (docs/rendering.md)
    scene.eevee.taa_render_samples = 1
    c.field_cloud(scene, "Drifting Cumulus", field(), out_dir, voxel=0.6 if quick else 0.18,
                  budget=800 if quick else 8000, frames=FRAMES, convert_frame=f1,
                  extinction=0.35, scale=0.5)
    return c.save(out_dir, NAME)


if __name__ == "__main__":
    c.main(sys.modules[__name__])
