"""A stratocumulus deck seen from below, looking up at it: rounded cells in a layer with gaps of
blue sky between some of them (``cloudmatrix.shapes.stratocumulus_field``, ~24 000 metaballs).
A sun at mid elevation behind the deck lights the cell edges; the bases are grey.
"""

from __future__ import annotations

import sys
from pathlib import Path

from . import _common as c
from .cumulus import still_cloud

NAME = "stratocumulus"
TITLE = "Stratocumulus deck, ~24 000 metaballs"


def field():
    import cloudmatrix as cm

    return cm.shapes.stratocumulus_field(seed=1, size=(70.0, 50.0), thickness=3.5, base=6.0,
                                         cell=7.0, cover=0.8, density=2.0)


def build(out_dir, quick: bool = False) -> Path:
    return still_cloud(
        out_dir, NAME, quick, field(), metaballs=24_000, voxel=0.2,
        sun=dict(azimuth_deg=160, elevation_deg=35, energy=31.4, color=(1.0, 0.95, 0.88)),
        sky=dict(zenith=(0.06, 0.16, 0.52), horizon=(0.45, 0.58, 0.78),
                 ambient=(0.40, 0.50, 0.72), ambient_strength=0.35),
        camera=dict(location=(0.0, -24.0, 0.5), target=(0.0, 0.0, 11.0), lens=20),
        cloud=dict(name="Deck", albedo=0.99),
    )


if __name__ == "__main__":
    c.main(sys.modules[__name__])
