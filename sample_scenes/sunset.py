"""A cloudscape of ~36 000 metaballs coloured by a sunset (the paper's Fig. 4).

Five cumulus fields (``cloudmatrix.shapes.cloudscape_field``: different seeds and sizes) in one
VDB, converted from one Volume object. A low orange sun from the right and behind the clouds, a
sky from orange at the horizon to deep blue, a violet ambient.
"""

from __future__ import annotations

import sys
from pathlib import Path

from . import _common as c
from .cumulus import still_cloud

NAME = "sunset"
TITLE = "Cloudscape at sunset, ~36 000 metaballs (Fig. 4)"

#: (x, y, z, size factor, seed) of each cloud
CLOUDS = ((-34, 30, 4, 1.0, 11), (-6, 58, 7, 1.25, 12), (22, 18, 3, 0.8, 13),
          (44, 70, 9, 1.3, 14), (4, 6, 1.5, 0.7, 15))


def field():
    import cloudmatrix as cm

    return cm.shapes.cloudscape_field(CLOUDS, density=2.5)


def build(out_dir, quick: bool = False) -> Path:
    return still_cloud(
        out_dir, NAME, quick, field(), metaballs=36_000, voxel=0.25,
        sun=dict(azimuth_deg=150, elevation_deg=6, energy=37.7, color=(1.0, 0.42, 0.16)),
        sky=dict(zenith=(0.05, 0.07, 0.25), horizon=(0.95, 0.38, 0.12),
                 ambient=(0.35, 0.25, 0.50), ambient_strength=0.4),
        camera=dict(location=(0.0, -45.0, 6.0), target=(4.0, 40.0, 9.0), lens=26,
                    clip_end=2000),
        cloud=dict(name="Cloudscape", albedo=0.99),
    )


if __name__ == "__main__":
    c.main(sys.modules[__name__])
