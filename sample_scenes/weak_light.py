"""A cloud under weak light and heavy extinction (the paper's Fig. 5).

The Fig. 3 cumulus shape (24 000 metaballs) with a high extinction ratio per metaball (0.75), a
dim, low sun and a grey overcast sky: light barely gets past the first layers, so the cloud is a
dark mass with thin lit rims.
"""

from __future__ import annotations

import sys
from pathlib import Path

from . import _common as c

NAME = "weak_light"
TITLE = "Weak light, heavy extinction, ~24 000 metaballs (Fig. 5)"


def build(out_dir, quick: bool = False) -> Path:
    import cloudmatrix as cm

    n, radius = c.sample_size(24_000, 0.35, quick)
    scene = c.empty_scene(NAME)
    cloud = cm.shapes.cumulus(n, seed=5, radius=radius, width=24.0, height=9.0)
    c.add_sun(scene, azimuth_deg=70, elevation_deg=20, energy=0.9, color=(1.0, 0.92, 0.80))
    c.set_sky(scene, zenith=(0.16, 0.17, 0.20), horizon=(0.34, 0.35, 0.37),
              ambient=(0.30, 0.31, 0.34), ambient_strength=0.25)
    c.add_camera(scene, location=(3.0, -30.0, 3.0), target=(0.0, 0.0, 3.5), lens=32)
    c.sample_render(scene, quick, animated=False)
    scene.frame_start = scene.frame_end = scene.frame_current = 1
    c.elements_cloud(scene, "Storm Cloud", cloud.centers, cloud.radii, extinction=0.75,
                     albedo=0.9, scale=0.5)
    return c.save(out_dir, NAME)


if __name__ == "__main__":
    c.main(sys.modules[__name__])
