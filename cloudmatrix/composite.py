"""Pass two on the CPU (Eq. 4): Gaussian billboards blended back to front.

For previews, tests and accuracy studies without Blender. Each billboard's opacity at distance
b from its centre is 1 - exp(-tau0 * exp(-b^2 / (2 sigma^2))) (the metaball's own optical depth
profile); it scatters its light times albedo times the phase toward the eye, weighted by that
opacity: E = E_behind * (1 - alpha) + colour * alpha. The light varies across the billboard:
at offset p - c from its centre the colour is scaled by exp(clamp(G . (p - c))), G the metaball's
log-light gradient (:mod:`cloudmatrix.light_gradient`), as the billboard shader does.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from . import kernels, light_gradient, shading
from .first_pass import FirstPassResult, point_attributes
from .lights import PointLight
from .metaballs import Metaballs
from .optics import peak_optical_depth

#: Billboards stop where their optical depth drops below this.
TAU_CUTOFF = 1e-3
#: A billboard's quad spans EDGE sigma each way from its centre; one whose disc of depth above
#: TAU_CUTOFF reaches past that (tau0 > TAU_CUTOFF e^(EDGE^2 / 2), about 3) is cut at the quad's
#: inscribed octagon (|x|, |y| <= EDGE sigma, |x| + |y| <= EDGE sqrt(2) sigma), as the node group's
#: largest shape: there its optical depth is tau0 e^-8 or less (3e-3 at tau0 10).
EDGE = 4.0
_DIAGONAL = EDGE * np.sqrt(2.0)
_CIRCUMRADIUS = EDGE / np.cos(np.pi / 8.0)
#: Near fade: a billboard closer to the camera than NEAR_FADE[0] radii is gone, beyond
#: NEAR_FADE[1] radii whole (a smoothstep between), so a camera inside the cloud sees no wall.
NEAR_FADE = (1.0, 2.0)
#: Compositing kernels of :func:`composite`.
KERNELS = ("auto", "numba", "numpy")


@dataclass
class Camera:
    """A pinhole (or orthographic, with ``ortho_width``) camera. ``fov_deg`` and ``ortho_width``
    span the larger image side, as Blender's automatic sensor fit does."""

    position: np.ndarray
    look_at: np.ndarray
    up: np.ndarray
    fov_deg: float
    width: int
    height: int
    ortho_width: float | None

    def __init__(self, position, look_at, up=(0.0, 0.0, 1.0), fov_deg=40.0, width=256,
                 height=256, ortho_width=None):
        self.position = np.asarray(position, dtype=np.float64)
        self.look_at = np.asarray(look_at, dtype=np.float64)
        self.up = np.asarray(up, dtype=np.float64)
        self.fov_deg, self.width, self.height = float(fov_deg), int(width), int(height)
        self.ortho_width = None if ortho_width is None else float(ortho_width)
        if self.width < 1 or self.height < 1:
            raise ValueError(f"Camera: size {self.width} x {self.height} must be at least 1 x 1")
        forward = self.look_at - self.position
        if np.linalg.norm(forward) < 1e-12:
            raise ValueError("Camera: position and look_at coincide")
        self.forward = forward / np.linalg.norm(forward)
        right = np.cross(self.forward, self.up)
        if np.linalg.norm(right) < 1e-9:
            raise ValueError("Camera: up is parallel to the view direction")
        self.right = right / np.linalg.norm(right)
        self.true_up = np.cross(self.right, self.forward)

    def project(self, points: np.ndarray):
        """(N, 3) world -> pixel x, pixel y (row 0 at the top), depth, pixels per world unit."""
        rel = np.asarray(points, dtype=np.float64) - self.position
        depth = rel @ self.forward
        x, y = rel @ self.right, rel @ self.true_up
        half = 0.5 * max(self.width, self.height)
        if self.ortho_width is not None:
            scale = np.full(len(rel), 2.0 * half / self.ortho_width)
        else:
            focal = half / np.tan(np.radians(self.fov_deg) / 2)
            scale = focal / np.where(depth > 1e-9, depth, np.inf)
        return 0.5 * self.width + x * scale, 0.5 * self.height - y * scale, depth, scale


def _light_travel(light, centers) -> np.ndarray:
    if isinstance(light, PointLight):
        d = centers - light.position
        return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    return np.broadcast_to(light.direction, centers.shape)


@dataclass
class SplitPhase:
    """Pass two with the light split by scattering order: the unscattered beam (``LightPart.
    direct``, from ``first_pass(direct=True)``) scatters toward the eye with the medium's own
    Henyey-Greenstein lobe; light that has already scattered is far less forward-peaked, so it
    gets a broader lobe ``diffuse_g`` scaled by ``diffuse_gain`` (both fitted against a path
    tracer, see docs/evaluation.md)."""

    direct_g: float = 0.85
    diffuse_g: float = 0.5
    diffuse_gain: float = 1.0


@dataclass(frozen=True)
class MultipleScatteringPhase:
    """Pass two of the multiple-scattering model (:mod:`cloudmatrix.multiple_scattering`; the
    first pass ran with ``multiple_scattering=MultipleScattering()``), from the per-point terms
    of :func:`cloudmatrix.point_attributes` as the billboard shader has them: the matrix's beam
    with the medium's lobe ``g``, delta-M's forward peak with ``peak_g``, the solved scattered
    light as a lobe of its fluence and mean direction (cloudmatrix.shading's MULTIPLE). ``g`` and
    ``peak_g`` are the solve's (:class:`~cloudmatrix.multiple_scattering.MultipleScattering`)."""

    g: float = 0.85
    peak_g: float = 0.7


#: the formula's inputs of the per-point terms, for the models that do not read them
_NO_SCATTERING = {"multiple": 0.0, "peak_g": 0.0, "flux_e": 0.0, "flux_mu": 0.0,
                  "beam_extra": np.zeros(3), "scattered": np.zeros(3)}


def _part_values(phase, g):
    """The shading formula's phase inputs for a ``shade`` phase model (cloudmatrix.shading)."""
    if isinstance(phase, SplitPhase):
        return {"split": 1.0, "rayleigh_weight": 0.0, "g_direct": phase.direct_g,
                "g_diffuse": phase.diffuse_g, "diffuse_gain": phase.diffuse_gain,
                **_NO_SCATTERING}
    if isinstance(phase, MultipleScatteringPhase):
        return {"split": 0.0, "rayleigh_weight": 0.0, "g_direct": phase.g, "g_diffuse": 0.0,
                "diffuse_gain": 0.0, "multiple": 1.0, "peak_g": phase.peak_g}
    if phase == "rayleigh":
        return {"split": 0.0, "rayleigh_weight": 1.0, "g_direct": 0.0, "g_diffuse": 0.0,
                "diffuse_gain": 0.0, **_NO_SCATTERING}
    if phase == "hg":  # the split model with all light in its direct lobe
        return {"split": 1.0, "rayleigh_weight": 0.0, "g_direct": g, "g_diffuse": 0.0,
                "diffuse_gain": 0.0, **_NO_SCATTERING}
    raise ValueError(f"phase = {phase!r}: expected 'rayleigh', 'hg', a callable, a SplitPhase "
                     "or a MultipleScatteringPhase")


def _scattering_lit(phase, metaballs, result, to_eye, attributes=None):
    """(``lit``, ``beam_lit``, ``peak_lit``) of the multiple-scattering model from the per-point
    terms (``attributes``, else
    :func:`point_attributes`), one light direction per metaball (the dominant part's), as the
    billboard shader computes it."""
    if getattr(result, "scattering", None) is None:  # ([] without lights: the sky alone)
        raise ValueError("MultipleScatteringPhase needs first_pass(..., multiple_scattering="
                         "MultipleScattering()): this result has no solved scattered light")
    pa = point_attributes(result, metaballs) if attributes is None else attributes
    flux = pa.scattered_flux.astype(np.float64)
    values = {**_part_values(phase, 0.0),
              "cos": np.einsum("ij,ij->i", pa.light_dir.astype(np.float64), to_eye),
              "light": pa.light, "direct": pa.direct, "beam_extra": pa.beam_extra,
              "scattered": pa.scattered, "flux_e": np.einsum("ij,ij->i", flux, to_eye),
              "flux_mu": np.linalg.norm(flux, axis=1)}
    return shading.phase_terms(values)


def _part_lit(phase, values, part, cos):
    """One light part's light toward the eye: a callable phase times the light, else the
    shading formula."""
    if callable(phase):
        return part.rgb * phase(cos)[:, None]
    if isinstance(phase, SplitPhase):
        if part.direct is None:
            raise ValueError("SplitPhase needs first_pass(..., direct=True)")
        direct = part.direct.astype(np.float64)
    else:
        direct = part.rgb
    return shading.phase_lit({**values, "cos": cos, "light": part.rgb, "direct": direct})


def shade(metaballs: Metaballs, result: FirstPassResult, eye, *, phase="rayleigh", g=0.0,
          orthographic: bool = False, attributes=None):
    """Colour each metaball scatters toward ``eye`` (3,): albedo * (sum of parts * phase +
    ambient). phase: "rayleigh" (Eq. 4), "hg" (Henyey-Greenstein with ``g``), a callable of
    cos(theta), a :class:`SplitPhase` or a :class:`MultipleScatteringPhase` (from the per-point
    terms, the lights' sum with the dominant one's direction, as the billboard shader).
    ``orthographic``: ``eye`` is the direction toward the eye (an orthographic camera's), not a
    point. ``attributes``: :func:`point_attributes` of ``result``, where the caller has them
    (the multiple-scattering phase reads them; computed here otherwise). Returns (N, 3) float32,
    the whole colour (a flat billboard's: :func:`shade_terms`' three parts summed).
    The formula is cloudmatrix.shading's (the node group's too)."""
    colour, beam, peak = shade_terms(metaballs, result, eye, phase=phase, g=g,
                                     orthographic=orthographic, attributes=attributes)
    return colour + beam + peak


def shade_terms(metaballs: Metaballs, result: FirstPassResult, eye, *, phase="rayleigh", g=0.0,
                orthographic: bool = False, attributes=None) -> tuple:
    """:func:`shade`'s colour in its three parts (each (N, 3) float32): the rest (ramped with
    ``light_grad``), the beam's (the multiple-scattering model's beam, which a billboard ramps
    with ``PointAttributes.beam_grad``) and its forward peak's (ramped with
    ``PointAttributes.peak_grad``), the last two zeros in the other models; returned as
    (rest, beam, peak)."""
    centers = metaballs.centers
    if orthographic:  # one direction toward the eye for all, as a shader sees it
        to_eye = np.broadcast_to(np.asarray(eye, dtype=np.float64), centers.shape).copy()
    else:
        to_eye = np.asarray(eye, dtype=np.float64) - centers
    to_eye /= np.maximum(np.linalg.norm(to_eye, axis=1, keepdims=True), 1e-12)
    if isinstance(phase, MultipleScatteringPhase):
        lit, beam_lit, peak_lit = _scattering_lit(phase, metaballs, result, to_eye, attributes)
    else:
        values = None if callable(phase) else _part_values(phase, g)
        lit, beam_lit, peak_lit = np.zeros((len(metaballs), 3)), np.zeros(3), np.zeros(3)
        for part in result.parts:
            cos = np.einsum("ij,ij->i", _light_travel(part.light, centers), to_eye)
            lit += _part_lit(phase, values, part, cos)
    terms = shading.finish_terms(lit, beam_lit, peak_lit, result.ambient, metaballs.albedo)
    n = len(metaballs)
    return tuple(np.broadcast_to(t, (n, 3)).astype(np.float32) for t in terms)


def near_fade(distance, radius):
    """Opacity scale of a billboard ``distance`` from the camera: 0 closer than NEAR_FADE[0]
    radii, 1 beyond NEAR_FADE[1] radii, a smoothstep between (docs/algorithm.md, "Camera in the
    cloud"). The node group applies the same rule."""
    lo, hi = NEAR_FADE
    t = np.clip((np.asarray(distance) / np.asarray(radius) - lo) / (hi - lo), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _billboards(metaballs: Metaballs, camera: Camera):
    """Visible billboards back to front: (indices, pixel x, pixel y, sigma px, peak optical depth
    after the near fade, reach px). A reach over EDGE sigma marks a billboard cut at the octagon
    (:func:`_cut`); it is then at most the octagon's circumradius."""
    px, py, depth, scale = camera.project(metaballs.centers)
    sigma_px = metaballs.sigma * scale
    dist = np.linalg.norm(metaballs.centers - camera.position, axis=1)
    tau0 = peak_optical_depth(metaballs.density, metaballs.radii) * near_fade(dist, metaballs.radii)
    reach = sigma_px * np.minimum(
        np.sqrt(2.0 * np.log(np.maximum(tau0, TAU_CUTOFF * 1.0001) / TAU_CUTOFF)), _CIRCUMRADIUS)
    visible = (depth > 0) & (tau0 > 0) & np.isfinite(px) & np.isfinite(py)
    order = np.flatnonzero(visible)[np.argsort(-depth[visible], kind="stable")]
    return order, px[order], py[order], sigma_px[order], tau0[order], reach[order]


def _screen_gradients(metaballs: Metaballs, camera: Camera, order, gradients):
    """Per visible billboard (``order``), the log-light change per pixel along image x and y
    (row y runs down) and toward the camera (per pixel of world length at the billboard)."""
    centers = metaballs.centers[order]
    g = np.asarray(gradients, np.float64).reshape(len(metaballs), 3)[order]
    scale = camera.project(centers)[3]
    to_cam = camera.position - centers
    to_cam /= np.maximum(np.linalg.norm(to_cam, axis=1, keepdims=True), 1e-12)
    along = np.einsum("ij,ij->i", g, to_cam)
    return g @ camera.right / scale, -(g @ camera.true_up) / scale, along / scale


def visible_height(b2, sigma, tau0):
    """How far in front of a billboard's plane the eye sees the metaball at impact parameter b
    (b2 = b^2, same units as sigma): where the optical depth from the front reaches about 1,
    tau_b Phi(-h / sigma) = 1 for a Gaussian of line depth tau_b = tau0 exp(-b^2 / 2 sigma^2),
    which for tau_b >> 1 is h ~ sigma sqrt(2 ln tau_b) = sqrt(2 ln(tau0) sigma^2 - b^2): the
    metaball is seen on a sphere of radius sigma sqrt(2 ln tau0) (none where tau0 <= 1)."""
    return np.sqrt(np.maximum(2.0 * np.log(np.maximum(tau0, 1.0)) * sigma**2 - b2, 0.0))


def _cut(dx, dy, sigma, reach):
    """Where a pixel at offset (dx, dy) from a billboard's centre is outside the quad's inscribed
    octagon of a billboard cut there (reach over EDGE sigma; EDGE); False for every other one."""
    ax, ay = np.abs(dx), np.abs(dy)
    outside = (np.maximum(ax, ay) > EDGE * sigma) | (ax + ay > _DIAGONAL * sigma)
    return outside & (reach > EDGE * sigma)


def _bounds(p, reach, size):
    """Pixel range [lo, hi) a billboard touches along one image axis."""
    lo = np.maximum(np.floor(p - reach), 0).astype(np.int64)
    hi = np.minimum(np.ceil(p + reach), size).astype(np.int64)
    return lo, hi


def billboard_tiles(metaballs: Metaballs, camera: Camera, front_to_back: bool = False):
    """Each visible billboard's pixels, back to front (or front to back): yields (metaball index,
    (row slice, column slice), opacity tile), opacity 1 - exp(-tau0 exp(-b^2 / 2 sigma^2))."""
    order, px, py, sigma, tau0, reach = _billboards(metaballs, camera)
    x0, x1 = _bounds(px, reach, camera.width)
    y0, y1 = _bounds(py, reach, camera.height)
    ks = range(len(order) - 1, -1, -1) if front_to_back else range(len(order))
    for k in ks:
        if x0[k] >= x1[k] or y0[k] >= y1[k]:
            continue
        xs = np.arange(x0[k], x1[k]) + 0.5 - px[k]
        ys = np.arange(y0[k], y1[k]) + 0.5 - py[k]
        b2 = ys[:, None] ** 2 + xs[None, :] ** 2
        alpha = 1.0 - np.exp(-tau0[k] * np.exp(-b2 / (2.0 * sigma[k] ** 2)))
        alpha[_cut(xs[None, :], ys[:, None], sigma[k], reach[k])] = 0.0
        yield order[k], (slice(y0[k], y1[k]), slice(x0[k], x1[k])), alpha


#: Most (billboard, pixel) entries the NumPy kernel handles at once.
CHUNK_ENTRIES = 1 << 21


def _splat_numpy(img, bb, colours, grads, beam_colours, beam_grads, peak_colours, peak_grads):
    """Back-to-front "over" of every billboard without a Python loop per billboard: runs of
    billboards (about CHUNK_ENTRIES pixels each), back to front, each composited as one layer."""
    order, px, py, sigma, tau0, reach = bb
    h, w = img.shape[:2]
    x0, x1 = _bounds(px, reach, w)
    y0, y1 = _bounds(py, reach, h)
    bw, bh = np.maximum(x1 - x0, 0), np.maximum(y1 - y0, 0)
    count = bw * bh
    ends = np.cumsum(count)
    cuts = np.searchsorted(ends, np.arange(CHUNK_ENTRIES, ends[-1] if len(ends) else 0,
                                           CHUNK_ENTRIES), side="right")
    flat = img.reshape(h * w, 4)
    for ks in np.split(np.arange(len(order)), cuts):
        if not count[ks].sum():
            continue
        ramps = ((colours[order], grads, light_gradient.LOG_CLAMP),
                 (beam_colours[order], beam_grads, shading.BEAM_LOG_CLAMP),
                 (peak_colours[order], peak_grads, shading.BEAM_LOG_CLAMP))
        rgb, depth = _layer(ks, count, x0, y0, bw, bb, h * w, w, ramps)
        behind = np.exp(-depth)
        flat[:, :3] = flat[:, :3] * behind[:, None] + rgb
        flat[:, 3] = 1.0 - (1.0 - flat[:, 3]) * behind


def _layer(ks, count, x0, y0, bw, bb, n_pixels, w, ramps):
    """Billboards ``ks`` (back to front) as one layer: (premultiplied RGB, optical depth) per
    pixel. Per pixel, each billboard adds the sum over ``ramps`` ((colours, screen gradients,
    clamp): the rest, the beam, the forward peak) of colour x its light factor, times opacity x
    the transmittance of the billboards in front of it (their optical depths summed front to
    back after one sort)."""
    _order, px, py, sigma, tau0, reach = bb
    ks = ks[::-1]  # front first: a stable sort by pixel keeps that order inside each pixel
    cnt = count[ks]
    k = np.repeat(ks, cnt)  # the billboard of each (billboard, pixel) entry
    local = np.arange(len(k)) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    wk = np.maximum(bw[k], 1)
    y, x = y0[k] + local // wk, x0[k] + local % wk
    pixel = y * w + x
    key = pixel.astype(np.int16 if n_pixels < 32768 else np.int32)  # int16: a radix sort
    by_pixel = np.argsort(key, kind="stable")
    k, pixel, x, y = k[by_pixel], pixel[by_pixel], x[by_pixel], y[by_pixel]
    dx, dy = x + 0.5 - px[k], y + 0.5 - py[k]
    depth = tau0[k] * np.exp(-(dx**2 + dy**2) / (2.0 * sigma[k] ** 2))  # -log(1 - opacity)
    depth[_cut(dx, dy, sigma[k], reach[k])] = 0.0
    run = np.cumsum(depth)
    first = np.flatnonzero(np.r_[True, pixel[1:] != pixel[:-1]])
    before = run - depth - np.repeat(run[first] - depth[first], np.diff(np.r_[first, len(k)]))
    h = visible_height(dx**2 + dy**2, sigma[k], tau0[k])
    opacity = -np.expm1(-depth) * np.exp(-before)
    rgb = np.zeros((n_pixels, 3))
    for cols, g, clamp in ramps:
        if not cols.any():
            continue
        t = g[0][k] * dx + g[1][k] * dy + g[2][k] * h
        weight = opacity * np.exp(np.clip(t, -clamp, clamp))
        rgb += np.stack([np.bincount(pixel, weight * cols[k, c], n_pixels) for c in range(3)], 1)
    return rgb, np.bincount(pixel, depth, n_pixels)


def _splat_loop(img, bb, colours, grads, beam_colours, beam_grads, peak_colours, peak_grads,
                clamp, beam_clamp):
    """The same as a plain loop (compiled with numba when it is installed). The Gaussian is
    separable: exp(-(dx^2 + dy^2) / 2 sigma^2) is a column factor times a row factor; the light
    factors exp(clamp(gx dx + gy dy + gz h)) are not (the clamp; ``beam_clamp`` the beam's and
    the forward peak's), so they are taken per pixel."""
    order, px, py, sigma, tau0, reach = bb
    gx, gy, gz = grads
    bx, by, bz = beam_grads
    qx, qy, qz = peak_grads
    h, w = img.shape[:2]
    column = np.empty(w)
    for k in range(len(order)):
        x0, x1 = max(int(np.floor(px[k] - reach[k])), 0), min(int(np.ceil(px[k] + reach[k])), w)
        y0, y1 = max(int(np.floor(py[k] - reach[k])), 0), min(int(np.ceil(py[k] + reach[k])), h)
        inv = 1.0 / (2.0 * sigma[k] ** 2)
        c = colours[order[k]]
        cb = beam_colours[order[k]]
        cp = peak_colours[order[k]]
        beam = cb[0] != 0.0 or cb[1] != 0.0 or cb[2] != 0.0
        peak = cp[0] != 0.0 or cp[1] != 0.0 or cp[2] != 0.0
        for x in range(x0, x1):
            column[x] = np.exp(-((x + 0.5 - px[k]) ** 2) * inv)
        flat = gx[k] == 0.0 and gy[k] == 0.0 and gz[k] == 0.0
        cut = reach[k] > EDGE * sigma[k]  # then only the octagon is drawn (_cut)
        front2 = 2.0 * np.log(max(tau0[k], 1.0)) * sigma[k] ** 2  # visible_height's sphere
        for y in range(y0, y1):
            row = tau0[k] * np.exp(-((y + 0.5 - py[k]) ** 2) * inv)
            for x in range(x0, x1):
                dx, dy = x + 0.5 - px[k], y + 0.5 - py[k]
                if cut and (max(abs(dx), abs(dy)) > EDGE * sigma[k]
                            or abs(dx) + abs(dy) > _DIAGONAL * sigma[k]):
                    continue
                a = 1.0 - np.exp(-row * column[x])
                f, fb, fp = 1.0, 0.0, 0.0
                ahead = 0.0
                if not flat or beam or peak:
                    ahead = np.sqrt(max(front2 - dx * dx - dy * dy, 0.0))
                if not flat:
                    t = gx[k] * dx + gy[k] * dy + gz[k] * ahead
                    f = np.exp(min(max(t, -clamp), clamp))
                if beam:
                    t = bx[k] * dx + by[k] * dy + bz[k] * ahead
                    fb = np.exp(min(max(t, -beam_clamp), beam_clamp))
                if peak:
                    t = qx[k] * dx + qy[k] * dy + qz[k] * ahead
                    fp = np.exp(min(max(t, -beam_clamp), beam_clamp))
                for ch in range(3):
                    img[y, x, ch] = img[y, x, ch] * (1.0 - a) + a * (f * c[ch] + fb * cb[ch]
                                                                     + fp * cp[ch])
                img[y, x, 3] = img[y, x, 3] * (1.0 - a) + a


def _compiled_loop():
    """:func:`_splat_loop` compiled by numba (cached in the user's numba cache), or None."""
    return kernels.compiled(_splat_loop)


def composite(metaballs: Metaballs, result: FirstPassResult, camera: Camera, *,
              phase="rayleigh", g=0.0, colours=None, kernel: str = "auto",
              gradients=None, smooth_light: bool = True, beam_colours=None,
              beam_gradients=None, peak_colours=None, peak_gradients=None) -> np.ndarray:
    """Render the lit metaballs as Gaussian billboards. Returns (H, W, 4) float32 premultiplied
    linear RGBA, row 0 at the top; composite over a background B as RGB + (1 - A) * B.

    Billboards closer to the camera than about their radius fade out (:func:`near_fade`).
    kernel: "numba" (compiled loop; an error without numba), "numpy" (sorted, all billboards
    at once) or "auto" (numba where it imports, else numpy; ``CLOUDMATRIX_KERNEL`` =
    numba/numpy in the environment overrides it). All agree to ~1e-9.

    The light varies across each billboard (module docstring): ``gradients`` (N, 3) is each
    metaball's log-light gradient (the cloud's ``cm_light_grad``); by default
    :func:`point_attributes`' (the gradient of the light pass two shows, with the
    multiple-scattering phase that of its scattered light and sky); the multiple-scattering
    phase's beam ramps with ``beam_gradients`` (``cm_beam_grad``; by default
    ``PointAttributes.beam_grad``) and its forward peak with ``peak_gradients``
    (``cm_peak_grad``; by default ``PointAttributes.peak_grad``), as the shader does
    (:func:`shade_terms`; given ``colours``, ``beam_colours`` and ``peak_colours`` (N, 3) are
    the parts ramped with ``beam_gradients`` and ``peak_gradients``, none by default; each
    ramp clamped at ``shading.BEAM_LOG_CLAMP``); ``smooth_light=False`` paints each billboard
    with its centre's colour (a flat disc)."""
    if len(result.intensity) != len(metaballs):
        raise ValueError(
            f"composite: result has {len(result.intensity)} metaballs, the cloud {len(metaballs)}"
        )
    if kernel not in KERNELS:
        raise ValueError(f"kernel = {kernel!r}: expected one of {KERNELS}")
    # the per-point attributes, once: the multiple-scattering colours and the gradients read them
    attributes = point_attributes(result, metaballs) if isinstance(result, FirstPassResult) and (
        (colours is None and isinstance(phase, MultipleScatteringPhase))
        or (smooth_light and gradients is None)) else None
    beam, peak = beam_colours, peak_colours
    if colours is None:
        ortho = camera.ortho_width is not None  # then the eye is a direction, -forward
        colours, beam, peak = shade_terms(metaballs, result,
                                          -camera.forward if ortho else camera.position,
                                          phase=phase, g=g, orthographic=ortho,
                                          attributes=attributes)
    colours = np.ascontiguousarray(colours, dtype=np.float64)
    n = len(metaballs)
    beam, peak = (np.zeros((n, 3)) if c is None else np.ascontiguousarray(c, dtype=np.float64)
                  for c in (beam, peak))
    img = np.zeros((camera.height, camera.width, 4))
    bb = _billboards(metaballs, camera)
    if not smooth_light:
        gradients = np.zeros((len(metaballs), 3))
    elif gradients is None and attributes is not None:
        gradients = attributes.light_grad  # the shader's cm_light_grad
    elif gradients is None:
        gradients = light_gradient.light_gradients(metaballs.centers, metaballs.radii,
                                                   result.intensity)
    if not smooth_light:
        beam_gradients = peak_gradients = gradients
    if beam_gradients is None:
        beam_gradients = attributes.beam_grad if attributes is not None else gradients
    if peak_gradients is None:
        peak_gradients = attributes.peak_grad if attributes is not None else gradients
    grads, beam_grads, peak_grads = (_screen_gradients(metaballs, camera, bb[0], g)
                                     for g in (gradients, beam_gradients, peak_gradients))
    if kernel == "auto":
        kernel = os.environ.get("CLOUDMATRIX_KERNEL", "auto")
    loop = _compiled_loop() if kernel in ("auto", "numba") else None
    if kernel == "numba" and loop is None:
        raise ValueError("kernel = 'numba': numba is not installed (use 'numpy' or 'auto')")
    if loop is not None:
        loop(img, bb, colours, grads, beam, beam_grads, peak, peak_grads,
             light_gradient.LOG_CLAMP, shading.BEAM_LOG_CLAMP)
    else:
        _splat_numpy(img, bb, colours, grads, beam, beam_grads, peak, peak_grads)
    return img.astype(np.float32)
