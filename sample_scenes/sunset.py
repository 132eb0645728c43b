"""A cloudscape of ~36 000 metaballs coloured by a sunset (the paper's Fig. 4).

Five cumulus clouds of 7 200 metaballs each (``cloudmatrix.shapes.cumulus``, different seeds and
sizes) in one metaball object, ELEMENTS mode. A low orange sun from the right and behind the
clouds, a sky from orange at the horizon to deep blue, a violet ambient.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from . import _common as c

NAME = "sunset"
TITLE = "Cloudscape at sunset, ~36 000 metaballs (Fig. 4)"

#: (x, y, z, size factor, seed) of each cloud
CLOUDS = ((-34, 30, 4, 1.0, 11), (-6, 58, 7, 1.25, 12), (22, 18, 3, 0.8, 13),
          (44, 70, 9, 1.3, 14), (4, 6, 1.5, 0.7, 15))


def build(out_dir, quick: bool = False) -> Path:
    import cloudmatrix as cm

    scene = c.empty_scene(NAME)
    centers, radii = [], []
    for x, y, z, s, seed in CLOUDS:
        per, r = c.sample_size(7_200, 0.45 * s, quick)
        cl = cm.shapes.cumulus(per, seed=seed, radius=r, width=22.0 * s, height=7.0 * s)
        centers.append(cl.centers + np.array([x, y, z]))
        radii.append(cl.radii)
    c.add_sun(scene, azimuth_deg=150, elevation_deg=6, energy=3.0, color=(1.0, 0.42, 0.16))
    c.set_sky(scene, zenith=(0.05, 0.07, 0.25), horizon=(0.95, 0.38, 0.12),
              ambient=(0.35, 0.25, 0.50), ambient_strength=0.4)
    c.add_camera(scene, location=(0.0, -45.0, 6.0), target=(4.0, 40.0, 9.0), lens=26,
                 clip_end=2000)
    c.sample_render(scene, quick, animated=False)
    scene.frame_start = scene.frame_end = scene.frame_current = 1
    c.elements_cloud(scene, "Cloudscape", np.concatenate(centers), np.concatenate(radii),
                     extinction=0.3, albedo=0.99, scale=0.5)
    return c.save(out_dir, NAME)


if __name__ == "__main__":
    c.main(sys.modules[__name__])
