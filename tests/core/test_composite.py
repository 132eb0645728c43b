"""The CPU compositor: its kernels against the loop it replaced, and the near fade."""

import numpy as np
import pytest

import cloudmatrix as cm
from cloudmatrix import shapes
from cloudmatrix.composite import TAU_CUTOFF, billboard_tiles, near_fade, visible_height
from cloudmatrix.light_gradient import light_factor, light_gradients
from cloudmatrix.optics import peak_optical_depth

try:
    import numba  # noqa: F401
    KERNELS = ["numpy", "numba"]
except ImportError:
    KERNELS = ["numpy"]


def slow_composite(mb, colours, cam, gradients=None):
    """The compositor before the kernels (one NumPy tile per billboard, back to front), kept
    here as the reference; no near fade, so only for cameras well away from the cloud. With
    ``gradients``: each pixel's colour times exp(clamp(G . offset)), the offset the pixel's
    world position on the billboard's plane (facing the camera) minus the centre, moved toward
    the camera by the visible height (where the eye sees the metaball)."""
    px, py, depth, scale = cam.project(mb.centers)
    sigma = mb.sigma * scale
    tau0 = peak_optical_depth(mb.density, mb.radii)
    reach = sigma * np.sqrt(2.0 * np.log(np.maximum(tau0, TAU_CUTOFF * 1.0001) / TAU_CUTOFF))
    img = np.zeros((cam.height, cam.width, 4))
    for i in np.argsort(-depth, kind="stable"):
        if depth[i] <= 0:
            continue
        x0, x1 = max(int(np.floor(px[i] - reach[i])), 0), min(int(np.ceil(px[i] + reach[i])),
                                                              cam.width)
        y0, y1 = max(int(np.floor(py[i] - reach[i])), 0), min(int(np.ceil(py[i] + reach[i])),
                                                              cam.height)
        if x0 >= x1 or y0 >= y1:
            continue
        b2 = ((np.arange(y0, y1) + 0.5 - py[i])[:, None] ** 2
              + (np.arange(x0, x1) + 0.5 - px[i])[None, :] ** 2)
        alpha = 1.0 - np.exp(-tau0[i] * np.exp(-b2 / (2.0 * sigma[i] ** 2)))
        tile = img[y0:y1, x0:x1]
        tile *= (1.0 - alpha)[..., None]
        colour = np.broadcast_to(colours[i], tile[..., :3].shape)
        if gradients is not None:
            right = (np.arange(x0, x1) + 0.5 - px[i]) / scale[i]
            down = (np.arange(y0, y1) + 0.5 - py[i]) / scale[i]
            offset = (right[None, :, None] * cam.right
                      - down[:, None, None] * cam.true_up)
            to_cam = (cam.position - mb.centers[i]) / np.linalg.norm(cam.position - mb.centers[i])
            ahead = visible_height((offset**2).sum(-1), mb.sigma[i], tau0[i])
            offset = offset + ahead[..., None] * to_cam
            colour = colour * light_factor(gradients[i], offset)[..., None]
        tile[..., :3] += alpha[..., None] * colour
        tile[..., 3] += alpha
    return img


@pytest.fixture(scope="module")
def lit():
    mb = shapes.cumulus(800, seed=3)
    return mb, cm.first_pass(mb, [cm.DirectionalLight((0.3, -0.2, -1.0))], ambient=cm.Ambient(0.3))


@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("size", [(64, 48), (40, 90)])
@pytest.mark.parametrize("smooth", [True, False])
def test_kernels_give_the_old_image(lit, kernel, size, smooth):
    """Catches a kernel that drops, reorders or misplaces billboards (partly off-screen ones
    included: the camera frames the cloud tightly), or that applies the light gradient with a
    wrong sign, axis or scale (smooth: the reference's own per-tile world offsets)."""
    mb, res = lit
    ext = float(np.ptp(mb.centers[:, 0]))
    cam = cm.Camera((0.2 * ext, -1.1 * ext, 0.3 * ext), (0, 0, 0.1 * ext), width=size[0],
                    height=size[1])
    colours = cm.shade(mb, res, cam.position)
    img = cm.composite(mb, res, cam, kernel=kernel, smooth_light=smooth)
    grads = light_gradients(mb.centers, mb.radii, res.intensity) if smooth else None
    ref = slow_composite(mb, colours.astype(np.float64), cam, grads)
    assert ref[..., 3].max() > 0.9 and (ref[..., 3] == 0).any()  # dense and empty pixels
    np.testing.assert_allclose(img, ref, atol=1e-6, rtol=0)
    if smooth:  # and the gradient changes the picture (else this test could not fail)
        flat = slow_composite(mb, colours.astype(np.float64), cam)
        assert np.abs(flat - ref).max() > 1e-3


def test_auto_kernel_and_environment_override(lit, monkeypatch):
    mb, res = lit
    cam = cm.Camera((0, -20, 3), (0, 0, 0), width=32, height=32)
    base = cm.composite(mb, res, cam, kernel="numpy")
    monkeypatch.setenv("CLOUDMATRIX_KERNEL", "numpy")
    np.testing.assert_array_equal(cm.composite(mb, res, cam), base)
    with pytest.raises(ValueError, match="kernel"):
        cm.composite(mb, res, cam, kernel="gpu")


def test_near_fade_rule():
    r = 0.5
    d = np.array([0.0, 0.5, 0.75, 1.0, 1.5])
    f = near_fade(d, r)
    assert f[0] == 0 and f[1] == 0 and f[2] == pytest.approx(0.5) and f[3] == f[4] == 1
    assert np.all(np.diff(near_fade(np.linspace(0, 2, 50), r)) >= 0)


def test_camera_at_a_metaball_does_not_see_it_as_a_wall():
    """A camera at a billboard's centre saw it filling the view with its full opacity."""
    mb = cm.Metaballs([[0.0, 0.0, 0.0]], [1.0], extinction=0.9)
    res = cm.first_pass(mb, [cm.DirectionalLight((0, 0, -1))])
    inside = cm.composite(mb, res, cm.Camera((0, -0.3, 0), (0, 1, 0), width=16, height=16))
    outside = cm.composite(mb, res, cm.Camera((0, -3.0, 0), (0, 1, 0), width=16, height=16))
    assert inside[..., 3].max() == 0.0 and outside[..., 3].max() > 0.5


def test_camera_flying_through_the_cloud_does_not_pop():
    """Ten frames of a camera flying through a cloud (straight through one metaball), each frame
    split in four: no quarter step carries half of its frame's change. Without the fade a
    billboard filled the view as the camera neared it and vanished in one step as it passed
    (a quarter step carried up to 88 % of a frame's change)."""
    mb = shapes.cumulus(1500, seed=2)
    res = cm.first_pass(mb, [cm.DirectionalLight((0.3, -0.2, -1.0))], ambient=cm.Ambient(0.3))
    i = np.argmin(np.linalg.norm(mb.centers - mb.centers.mean(0), axis=1))
    p, r = mb.centers[i], mb.radii[i]
    frames = []
    for y in np.linspace(-2.5 * r, 2.5 * r, 41):
        cam = cm.Camera(p + (0, y, 0), p + (0, y + 1, 0), width=64, height=48, fov_deg=60)
        img = cm.composite(mb, res, cam)
        frames.append(img[..., :3].sum(-1) + (1 - img[..., 3]) * 0.5)  # over a grey sky
    steps = np.abs(np.diff(np.array(frames), axis=0)).mean((1, 2)).reshape(10, 4)
    assert (steps.max(1) / steps.sum(1)).max() < 0.5


@pytest.mark.parametrize("kernel", KERNELS + ["tiles"])
@pytest.mark.parametrize("tau", [1.0, 2.9, 10.0, 300.0])
def test_a_dense_billboard_is_cut_at_the_quads_inscribed_octagon(kernel, tau):
    """A billboard whose disc of depth above TAU_CUTOFF reaches past its quad (tau0 > TAU_CUTOFF
    e^8, about 3) is drawn only inside the quad's inscribed octagon (|x|, |y| <= 4 sigma, |x| +
    |y| <= 4 sqrt(2) sigma), the node group's largest shape; a thinner one keeps its square of
    reach. Catches a compositor drawing past the octagon (the old square to 5.3 sigma at tau0
    300: the node group's images no longer matched it), a cut at the wrong place or on every
    billboard (the test clouds' composites would change), and a kernel that misses the cut."""
    radius = 1.0
    unit = float(peak_optical_depth(np.ones(1), np.full(1, radius))[0])
    mb = cm.Metaballs(np.zeros((1, 3)), np.full(1, radius), density=np.full(1, tau / unit))
    res = cm.first_pass(mb, [cm.DirectionalLight((0.3, -0.2, -1.0))])
    cam = cm.Camera((0, -30, 0), (0, 0, 0), width=96, height=96, fov_deg=10)
    px, py, _depth, scale = cam.project(mb.centers)
    sigma = float(mb.sigma[0] * scale[0])
    if kernel == "tiles":
        alpha = np.zeros((cam.height, cam.width))
        for _i, tile, a in billboard_tiles(mb, cam):
            alpha[tile] = a
    else:
        alpha = cm.composite(mb, res, cam, kernel=kernel, smooth_light=False)[..., 3]
    dx = (np.arange(cam.width) + 0.5 - px[0])[None, :] / sigma
    dy = (np.arange(cam.height) + 0.5 - py[0])[:, None] / sigma
    gauss = 1.0 - np.exp(-tau * np.exp(-(dx**2 + dy**2) / 2.0))
    reach = np.sqrt(2.0 * np.log(tau / TAU_CUTOFF))
    assert 4.0 * sigma > 10  # (pixels well inside the octagon's corners)
    octagon = (np.maximum(abs(dx), abs(dy)) <= 4.0) & (abs(dx) + abs(dy) <= 4.0 * np.sqrt(2.0))
    square = np.maximum(abs(dx), abs(dy)) <= reach - 1.0 / sigma  # surely inside the bounds
    drawn = octagon & square if reach > 4.0 else square
    np.testing.assert_allclose(alpha[drawn], gauss[drawn], rtol=1e-5, atol=1e-7)
    if reach > 4.0:
        assert np.all(alpha[~octagon] == 0.0)
        assert gauss[~octagon & square].max() > tau * np.exp(-8.5)  # cut where it is not 0


@pytest.mark.parametrize("kernel", KERNELS)
def test_the_beams_ramp_has_a_clamp_of_its_own(kernel):
    """The beam's and the forward peak's parts of a billboard ramp within
    +-shading.BEAM_LOG_CLAMP, the rest within +-LOG_CLAMP (docs/evaluation.md item 13; the material's second ramp reads the same
    constant). One billboard under a steep gradient: each pixel's light factor (its colour over
    alpha x the centre colour) spans exactly exp(+-clamp). Catches the beam's clamp lost in
    either kernel, or applied to the other part."""
    from cloudmatrix import light_gradient, shading

    mb = cm.Metaballs(np.zeros((1, 3)), np.ones(1), density=np.full(1, 3.0), albedo=1.0)
    res = cm.first_pass(mb, [cm.DirectionalLight((0.0, 0.0, -1.0))])
    cam = cm.Camera((0.0, -10.0, 0.0), (0.0, 0.0, 0.0), width=40, height=40, ortho_width=4.0)
    steep = np.array([[20.0, 0.0, 0.0]])  # log-light change 20 per unit across the image
    one, zero = np.ones((1, 3)), np.zeros((1, 3))
    for colours, beam, peak, clamp in ((one, zero, zero, light_gradient.LOG_CLAMP),
                                       (zero, one, zero, shading.BEAM_LOG_CLAMP),
                                       (zero, zero, one, shading.BEAM_LOG_CLAMP)):
        img = cm.composite(mb, res, cam, colours=colours, beam_colours=beam, peak_colours=peak,
                           gradients=steep, beam_gradients=steep, peak_gradients=steep,
                           kernel=kernel).astype(np.float64)
        seen = img[..., 3] > 1e-3
        factor = img[..., 0][seen] / img[..., 3][seen]
        np.testing.assert_allclose([factor.min(), factor.max()], np.exp([-clamp, clamp]),
                                   rtol=1e-5)


@pytest.mark.parametrize("kernel", KERNELS)
def test_the_forward_peak_ramps_with_its_own_gradient(kernel):
    """The forward peak's part of a billboard (``peak_colours``) ramps with ``peak_gradients``
    (``cm_peak_grad``), the beam's with ``beam_gradients``: two overlapping billboards under opposite gradients for the beam and
    the peak give, in either kernel, the sum of the two parts composited alone, and the peak
    alone brightens along its own gradient. Catches the peak ramped with the beam's gradient
    (or with the rest's), or its part dropped."""
    mb = cm.Metaballs(np.array([[0.0, 0.0, 0.0], [0.6, 0.5, 0.2]]), np.ones(2),
                      density=np.full(2, 3.0), albedo=1.0)
    res = cm.first_pass(mb, [cm.DirectionalLight((0.0, 0.0, -1.0))])
    cam = cm.Camera((0.0, -10.0, 0.0), (0.0, 0.0, 0.0), width=40, height=40, ortho_width=5.0)
    rng = np.random.default_rng(2)
    rest, beam, peak = rng.uniform(0.2, 1.0, (3, 2, 3))
    g_beam = np.array([[-1.5, 0.0, 0.3], [-1.0, 0.4, 0.0]])
    g_peak = np.array([[1.5, 0.2, 0.0], [2.0, -0.4, 0.5]])
    g_rest = np.array([[0.0, 0.8, 0.0], [0.1, -0.2, 0.0]])
    zero = np.zeros((2, 3))

    def comp(c, b, p, gb=g_beam, gp=g_peak):
        return cm.composite(mb, res, cam, colours=c, beam_colours=b, peak_colours=p,
                            gradients=g_rest, beam_gradients=gb, peak_gradients=gp,
                            kernel=kernel).astype(np.float64)

    whole = comp(rest, beam, peak)
    # the peak alone, drawn as the beam's part with the peak's gradient
    peak_alone = comp(zero, peak, zero, gb=g_peak)
    parts = comp(rest, beam, zero)[..., :3] + peak_alone[..., :3]
    np.testing.assert_allclose(whole[..., :3], parts, rtol=1e-6, atol=1e-9)
    wrong = comp(rest, beam, peak, gp=g_beam)  # the peak on the beam's ramp
    assert np.abs(wrong[..., :3] - whole[..., :3]).max() > 0.05 * whole[..., :3].max()
    np.testing.assert_array_equal(whole[..., 3], wrong[..., 3])  # ramps move no opacity
    only = comp(zero, zero, peak)
    np.testing.assert_allclose(only, peak_alone, rtol=1e-6, atol=1e-9)
    row = only[20, :, 0] / np.maximum(only[20, :, 3], 1e-12)
    seen = only[20, :, 3] > 1e-2
    # brighter along +x, the peak's gradient (flat where the clamp holds it)
    assert np.all(np.diff(row[seen]) > -1e-6) and row[seen][-1] > 2.0 * row[seen][0]


def test_the_forward_peak_takes_point_attributes_peak_grad_by_default(monkeypatch):
    """composite(phase=MultipleScatteringPhase) ramps the forward peak with
    PointAttributes.peak_grad unless told otherwise: with a peak_grad made unlike beam_grad the
    default image is the explicit one with that peak_grad, not the one with beam_grad. Catches
    the default peak ramp read from beam_grad."""
    import importlib

    comp_mod = importlib.import_module("cloudmatrix.composite")  # (the package's name: a function)
    cloud = shapes.cumulus(300, seed=4)
    res = cm.first_pass(cloud, [cm.DirectionalLight((0.1, -0.9, -0.4))], scale=0.5,
                        **{k: v for k, v in cm.presets.PHYSICAL_FIRST_PASS.items()
                           if k != "sky"})
    pa = cm.point_attributes(res, cloud)
    pa.peak_grad = (-2.0 * pa.beam_grad + np.array([0.3, 0.0, 0.2])).astype(np.float32)
    monkeypatch.setattr(comp_mod, "point_attributes", lambda result, metaballs: pa)
    c = cloud.centers.mean(0)
    cam = cm.Camera(c + np.array([0.0, -40.0, 0.0]), c, width=64, height=48, ortho_width=1.3
                    * float(np.ptp(cloud.centers[:, 0]) + 4 * cloud.radii.max()))
    phase = cm.presets.PHYSICAL_PHASE
    shipped = cm.composite(cloud, res, cam, phase=phase).astype(np.float64)
    rest, beam, peak = cm.shade_terms(cloud, res, -cam.forward, phase=phase, orthographic=True,
                                      attributes=pa)
    assert np.abs(peak).max() > 0
    kw = dict(colours=rest, beam_colours=beam, peak_colours=peak, gradients=pa.light_grad,
              beam_gradients=pa.beam_grad)
    explicit = cm.composite(cloud, res, cam, peak_gradients=pa.peak_grad, **kw)
    np.testing.assert_allclose(shipped, explicit, rtol=1e-5, atol=1e-7)
    on_beam = cm.composite(cloud, res, cam, peak_gradients=pa.beam_grad, **kw)
    assert np.abs(on_beam - shipped)[..., :3].max() > 1e-3 * shipped[..., :3].max()
