"""A towering cumulonimbus seen from far away: a turreted tower 40 units tall with an anvil
spreading downwind at the top (``cloudmatrix.shapes.cumulonimbus_field``, ~24 000 metaballs).
An afternoon sun from the left; the dense tower shades its own right side and base.
"""

from __future__ import annotations

import sys
from pathlib import Path

from . import _common as c
from .cumulus import still_cloud

NAME = "cumulonimbus"
TITLE = "Towering cumulonimbus with an anvil, ~24 000 metaballs"


def field():
    import cloudmatrix as cm

    return cm.shapes.cumulonimbus_field(seed=2, height=40.0, base_width=22.0, anvil_width=50.0,
                                        density=4.0)


def build(out_dir, quick: bool = False) -> Path:
    return still_cloud(
        out_dir, NAME, quick, field(), metaballs=24_000, voxel=0.3,
        sun=dict(azimuth_deg=-75, elevation_deg=30, energy=31.4, color=(1.0, 0.93, 0.82)),
        sky=dict(zenith=(0.07, 0.18, 0.56), horizon=(0.50, 0.62, 0.80),
                 ambient=(0.45, 0.55, 0.75), ambient_strength=0.35),
        camera=dict(location=(10.0, -115.0, 8.0), target=(12.0, 0.0, 20.0), lens=35,
                    clip_end=2000),
        cloud=dict(name="Cumulonimbus", albedo=0.99),
    )


if __name__ == "__main__":
    c.main(sys.modules[__name__])
