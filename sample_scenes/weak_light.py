"""A cloud under weak light and heavy extinction (the paper's Fig. 5).

A cumulus field (``cloudmatrix.shapes.cumulus_field``, 24 000 metaballs) three times as dense as
the Fig. 3 cloud, albedo 0.9, a dim, low sun and a grey overcast sky: light barely gets past the
first layers, so the cloud is a dark mass with thin lit rims.
"""

from __future__ import annotations

import sys
from pathlib import Path

from . import _common as c
from .cumulus import METABALLS, still_cloud

NAME = "weak_light"
TITLE = "Weak light, heavy extinction, ~24 000 metaballs (Fig. 5)"


def field():
    import cloudmatrix as cm

    return cm.shapes.cumulus_field(seed=5, width=24.0, height=10.0, density=9.0, wisp=0.3)


def build(out_dir, quick: bool = False) -> Path:
    return still_cloud(
        out_dir, NAME, quick, field(), metaballs=METABALLS,
        sun=dict(azimuth_deg=70, elevation_deg=20, energy=11.3, color=(1.0, 0.92, 0.80)),
        sky=dict(zenith=(0.16, 0.17, 0.20), horizon=(0.34, 0.35, 0.37),
                 ambient=(0.30, 0.31, 0.34), ambient_strength=0.25),
        camera=dict(location=(3.0, -34.0, 3.0), target=(0.0, 0.0, 4.5), lens=32),
        cloud=dict(name="Storm Cloud", albedo=0.9),
    )


if __name__ == "__main__":
    c.main(sys.modules[__name__])
