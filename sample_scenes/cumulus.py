"""Close-up of a cumulus of ~24 000 metaballs (the paper's Fig. 3).

The cloud is ``cloudmatrix.shapes.cumulus(24000)``: metaballs inside a union of nine spheres with
a flat base, as a Blender metaball object with one element per metaball, converted in the add-on's
ELEMENTS mode (one billboard per element). The sun is high on the left, a little behind the
camera, so the lit tops and the shaded base both show.
"""

from __future__ import annotations

import sys
from pathlib import Path

from . import _common as c

NAME = "cumulus"
TITLE = "Close-up cumulus, ~24 000 metaballs (Fig. 3)"


def build(out_dir, quick: bool = False) -> Path:
    import cloudmatrix as cm

    n, radius = c.sample_size(24_000, 0.35, quick)
    scene = c.empty_scene(NAME)
    cloud = cm.shapes.cumulus(n, seed=3, radius=radius, width=24.0, height=8.4)
    c.add_sun(scene, azimuth_deg=-60, elevation_deg=40, energy=2.5, color=(1.0, 0.97, 0.92))
    c.set_sky(scene, zenith=(0.08, 0.20, 0.60), horizon=(0.50, 0.62, 0.80),
              ambient=(0.45, 0.55, 0.75), ambient_strength=0.35)
    c.add_camera(scene, location=(-2.0, -30.0, 4.0), target=(0.0, 0.0, 3.5), lens=32)
    c.sample_render(scene, quick, animated=False)
    scene.frame_start = scene.frame_end = scene.frame_current = 1
    c.elements_cloud(scene, "Cumulus", cloud.centers, cloud.radii, extinction=0.35, albedo=0.99,
                     scale=0.5)
    return c.save(out_dir, NAME)


if __name__ == "__main__":
    c.main(sys.modules[__name__])
