"""The camera visibility pass: the billboards hidden whole behind the cloud (renders cull them)."""

import numpy as np
import pytest

import cloudmatrix as cm
from cloudmatrix import visibility as vis
from cloudmatrix.composite import billboard_tiles

try:
    import numba  # noqa: F401
    KERNELS = ["numpy", "numba"]
except ImportError:
    KERNELS = ["numpy"]


@pytest.fixture(scope="module")
def dense():
    """A dense cumulus (peak optical depths ~4) and a camera on its side, 160 x 120."""
    mb = cm.shapes.cumulus(6000, seed=3)
    mb = cm.Metaballs(mb.centers, mb.radii, density=mb.density * 4.0)
    c = mb.centers.mean(0)
    return mb, lambda w, h: cm.Camera(c + np.array([4.0, -40.0, 3.0]), c, fov_deg=40.0,
                                      width=w, height=h)


def coverage(mb, camera, keep=None):
    """(H, W) the compositor's image of white billboards (sum of transmittance x opacity at each
    pixel centre), only those in ``keep`` where given."""
    img = np.zeros((camera.height, camera.width))
    for i, (rows, cols), alpha in billboard_tiles(mb, camera):  # back to front
        if keep is None or keep[i]:
            img[rows, cols] = img[rows, cols] * (1.0 - alpha) + alpha
    return img


@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("cell", [1.0, 2.5])
def test_culled_billboards_change_no_pixel_by_an_8_bit_step(dense, kernel, cell):
    """The image without the billboards the pass culls is the image with them to under 1/255 of
    the brightest (white) billboard, at the pass's resolution and at 2x it (points between its
    pixel centres: the samples' jitter); and it culls a good share (a coarse grid, 2.5 px cells
    at 400 x 300, less). Catches a pass that culls a
    billboard seen through more than 1/255 (a wrong order, a footprint or an occluder's opacity
    too generous, a cell's bound taken at its near corner)."""
    mb, camera = dense
    w, h = int(160 * cell), int(120 * cell)
    hidden = vis.hidden_metaballs(mb, camera(w, h), cell=cell, kernel=kernel)
    assert hidden.mean() > (0.3 if cell == 1.0 else 0.2)
    for scale in (1, 2):
        view = camera(scale * w, scale * h)
        full, culled = coverage(mb, view), coverage(mb, view, ~hidden)
        assert np.abs(full - culled).max() < vis.HIDDEN


def test_the_kernels_agree(dense):
    """numba's loop and the NumPy tiles cull the same billboards (two grids, two views)."""
    if len(KERNELS) < 2:
        pytest.skip("numba is not installed")
    mb, camera = dense
    for cell, cam in ((1.0, camera(160, 120)), (3.0, camera(300, 200))):
        a = vis.hidden_metaballs(mb, cam, cell=cell, kernel="numba")
        b = vis.hidden_metaballs(mb, cam, cell=cell, kernel="numpy")
        assert a.sum() > 100
        np.testing.assert_array_equal(a, b)


def _pair(depth_behind):
    """A big dense billboard facing the camera and a small one ``depth_behind`` behind it."""
    centers = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, depth_behind]])
    camera = cm.Camera((0.0, 0.0, -20.0), (0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), fov_deg=30.0,
                       width=64, height=64)
    return centers, np.array([4.0, 0.5]), np.array([50.0, 2.0]), camera


@pytest.mark.parametrize("kernel", KERNELS)
def test_behind_a_dense_billboard_hidden_beside_it_not(kernel):
    """A small billboard a little behind a dense one's core is hidden; at the same depth, within
    float32 rounding of it (a tie: the group may draw either first) or nearer, it is not.
    Catches ties taken as an order."""
    for behind, expect in ((0.01, True), (5e-5, False), (0.0, False), (-0.01, False)):
        centers, radii, tau, camera = _pair(behind)
        hidden = vis.hidden_billboards(centers, radii, tau, camera, kernel=kernel)
        assert list(hidden) == [False, expect], behind


@pytest.mark.parametrize("kernel", KERNELS)
def test_a_billboard_outside_the_clip_range_hides_nothing(kernel):
    """An occluder nearer than the camera's clip start is not drawn: nothing behind it is
    culled (and a clipped billboard is never reported hidden)."""
    centers, radii, tau, camera = _pair(0.01)
    assert vis.hidden_billboards(centers, radii, tau, camera, kernel=kernel)[1]
    clipped = vis.hidden_billboards(centers, radii, tau, camera, clip=(20.005, 1e9),
                                    kernel=kernel)
    assert not clipped.any()


@pytest.mark.parametrize("kernel", KERNELS)
def test_a_border_keeps_what_a_filter_sees_past_the_edge(kernel):
    """A billboard hidden behind a dense one whose disc reaches past the image's edge is kept
    when the border takes in where the occluder no longer covers it (its edge outside the
    image, the small one's disc reaching it): a pixel filter's samples beyond the edge."""
    _centers, radii, tau, camera = _pair(0.01)
    # the dense one's core ends 1-2 px past the image's left edge, the small one 3 px from it
    centers = np.array([[1.5, 0.0, 0.0], [4.9, 0.0, 0.01]])
    assert vis.hidden_billboards(centers, radii, tau, camera, kernel=kernel)[1]
    assert not vis.hidden_billboards(centers, radii, tau, camera, border=3.0, kernel=kernel)[1]


def test_cell_size_and_errors():
    assert vis.cell_size(200, 150) == 1.0
    assert vis.cell_size(200, 150, [0.5, 0.6, 3.0]) == pytest.approx(0.6 / vis.SIGMA_CELLS)
    assert vis.cell_size(200, 150, [0.01]) == pytest.approx(200 / vis.MAX_CELLS)
    centers, radii, tau, camera = _pair(0.01)
    with pytest.raises(ValueError, match="optical depths"):
        vis.hidden_billboards(centers, radii, tau[:1], camera)
    with pytest.raises(ValueError, match="kernel"):
        vis.hidden_billboards(centers, radii, tau, camera, kernel="gpu")
    with pytest.raises(ValueError, match="cell"):
        vis.hidden_billboards(centers, radii, tau, camera, cell=0.0)
    with pytest.raises(ValueError, match="border"):
        vis.hidden_billboards(centers, radii, tau, camera, border=-1.0)
