"""The compiled directional layout (layout._directional_compiled) against the NumPy steps it
replaces where numba is installed: every field the same to the bit."""

import importlib

import numpy as np
import pytest

import cloudmatrix as cm
from cloudmatrix import kernels, layout, shapes

fp = importlib.import_module("cloudmatrix.first_pass")  # the name is also the function's
needs_numba = pytest.mark.skipif(not kernels.available(), reason="numba cannot be imported")

FIELDS = ("row", "col", "phase", "fp_key", "order", "distance", "radius_elements")


def _numpy_layout(monkeypatch, *args):
    monkeypatch.setattr(kernels, "_choice", "numpy")
    try:
        return layout.directional_layout(*args)
    finally:
        monkeypatch.setattr(kernels, "_choice", "numba")


@needs_numba
@pytest.mark.parametrize("cloud", ["cumulus", "compact", "dense"])
def test_the_compiled_layout_is_numpys_to_the_bit(monkeypatch, cloud):
    """Suns from above, the side, the benchmark's and the fixed sky's axes, the sun's element
    and the sky's three times coarser, with and without a ring, a cloud moved far off the
    origin (large coordinates, other roundings), and footprints at the cap (a tiny element).
    Catches a step in another order or type (a product summed the other way, a rounding of
    the radius key, the reach's float), a snap off by a phase, or the extent off by one."""
    monkeypatch.setattr(kernels, "_choice", "numba")
    mb = {"cumulus": lambda: shapes.cumulus(3000, seed=1),
          "compact": lambda: shapes.cumulus(3000, seed=1, width=6.0),
          "dense": lambda: shapes.cumulus(2000, seed=3, extinction=0.9)}[cloud]()
    pix = float(np.median(mb.radii)) / 10.0
    suns = [(0.35, 0.25, -1.0), (0.0, 0.0, -1.0), (1.0, 0.0, 0.0), (-0.3, 0.8, -0.2),
            *(-fp.SKY_AXES)]
    cases = [(mb.centers, pix / 0.5, 0.27, 0.1), (mb.centers, 3 * pix / 0.5, 0.0, 0.0),
             (mb.centers + [1e4, -3e3, 77.7], pix / 0.5, 1.0, 0.1),
             (mb.centers, float(mb.radii.max()) / (layout.MAX_FOOTPRINT + 2.0), 0.27, 0.1)]
    for direction in suns:
        sun = cm.DirectionalLight(direction)
        for centers, elem, ring, soft in cases:
            args = (centers, mb.radii, sun, elem, ring, soft)
            got, ref = layout.directional_layout(*args), _numpy_layout(monkeypatch, *args)
            assert got.shape == ref.shape
            assert got.element_size == ref.element_size and got.soft_depth == ref.soft_depth
            for name in FIELDS:
                np.testing.assert_array_equal(getattr(got, name), getattr(ref, name),
                                              err_msg=name)
    assert layout._layout_loops() is not None  # the compiled loops ran
