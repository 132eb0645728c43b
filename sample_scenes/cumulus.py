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
    return still_cumulus(
        out_dir, NAME, quick, seed=3, height=8.4,
        sun=dict(azimuth_deg=-60, elevation_deg=40, energy=2.5, color=(1.0, 0.97, 0.92)),
        sky=dict(zenith=(0.08, 0.20, 0.60), horizon=(0.50, 0.62, 0.80),
                 ambient=(0.45, 0.55, 0.75), ambient_strength=0.35),
        camera=dict(location=(-2.0, -30.0, 4.0), target=(0.0, 0.0, 3.5), lens=32),
        cloud=dict(name="Cumulus", extinction=0.35, albedo=0.99),
    )


def still_cumulus(out_dir, name, quick, *, seed, height, sun, sky, camera, cloud) -> Path:
    """A still of one ~24 000-metaball cumulus 24 units wide (this scene and weak_light): ``sun``,
    ``sky``, ``camera`` are the keywords of the ``_common`` builders, ``cloud`` the cloud's name
    and its properties."""
    import cloudmatrix as cm

    n, radius = c.sample_size(24_000, 0.35, quick)
    scene = c.empty_scene(name)
    shape = cm.shapes.cumulus(n, seed=seed, radius=radius, width=24.0, height=height)
    c.add_sun(scene, **sun)
    c.set_sky(scene, **sky)
    c.add_camera(scene, **camera)
    c.sample_render(scene, quick, animated=False)
    scene.frame_start = scene.frame_end = scene.frame_current = 1
    settings = dict(cloud)
    c.elements_cloud(scene, settings.pop("name"), shape.centers, shape.radii, **settings,
                     scale=0.5)
    return c.save(out_dir, name)


if __name__ == "__main__":
    c.main(sys.modules[__name__])
