"""Close-up of a cumulus of ~24 000 metaballs (the paper's Fig. 3).

The cloud is ``cloudmatrix.shapes.cumulus_field``: an implicit density field (a row of body blobs
with two generations of turrets, billow noise for the cauliflower, a flat base, wisps at the edge),
written as a VDB next to the .blend and converted from a Volume object (a fixed budget of
24 000 metaballs; the field's values are its extinction per metre). The sun is high on the left,
a little behind the camera, so the lit tops and the shaded base both show.
"""

from __future__ import annotations

import sys
from pathlib import Path

from . import _common as c

NAME = "cumulus"
TITLE = "Close-up cumulus, ~24 000 metaballs (Fig. 3)"
METABALLS = 24_000


def field():
    import cloudmatrix as cm

    return cm.shapes.cumulus_field(seed=3, width=24.0, height=9.0, density=4.0)


def build(out_dir, quick: bool = False) -> Path:
    return still_cloud(
        out_dir, NAME, quick, field(), metaballs=METABALLS,
        sun=dict(azimuth_deg=-100, elevation_deg=35, energy=31.4, color=(1.0, 0.97, 0.92)),
        sky=dict(zenith=(0.08, 0.20, 0.60), horizon=(0.50, 0.62, 0.80),
                 ambient=(0.45, 0.55, 0.75), ambient_strength=0.35),
        camera=dict(location=(-2.0, -34.0, 4.0), target=(0.0, 0.0, 4.0), lens=32),
        cloud=dict(name="Cumulus", albedo=0.99),
    )


def still_cloud(out_dir, name, quick, shape, *, metaballs, sun, sky, camera, cloud,
                voxel=0.15) -> Path:
    """A still of one field-built cloud (this scene, weak_light, stratocumulus, cumulonimbus):
    ``sun``, ``sky``, ``camera`` are the keywords of the ``_common`` builders, ``cloud`` the
    cloud's name and its properties; ``--quick`` a tenth of the metaballs on a 4x coarser VDB."""
    n = metaballs // c.QUICK_FEWER if quick else metaballs
    scene = c.empty_scene(name)
    c.add_sun(scene, **sun)
    c.set_sky(scene, **sky)
    c.add_camera(scene, **camera)
    c.sample_render(scene, quick, animated=False)
    scene.frame_start = scene.frame_end = scene.frame_current = 1
    settings = dict(cloud)
    c.field_cloud(scene, settings.pop("name"), shape, out_dir, voxel=voxel * (4 if quick else 1),
                  budget=n, scale=0.5, **settings)
    return c.save(out_dir, name)


if __name__ == "__main__":
    c.main(sys.modules[__name__])
