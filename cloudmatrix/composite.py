"""Pass two on the CPU (Eq. 4): Gaussian billboards blended back to front.

For previews, tests and accuracy studies without Blender. Each billboard's opacity at distance
b from its centre is 1 - exp(-tau0 * exp(-b^2 / (2 sigma^2))) (the metaball's own optical depth
profile); it scatters its light times albedo times the phase toward the eye, weighted by that
opacity: E = E_behind * (1 - alpha) + colour * alpha.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .first_pass import FirstPassResult
from .lights import PointLight
from .metaballs import Metaballs
from .optics import henyey_greenstein, peak_optical_depth, rayleigh

#: Billboards stop where their optical depth drops below this.
TAU_CUTOFF = 1e-3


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


def _split_colour(result, centers, to_eye, model: SplitPhase):
    colour = np.zeros((len(centers), 3))
    for part in result.parts:
        if part.direct is None:
            raise ValueError("SplitPhase needs first_pass(..., direct=True)")
        cos = np.einsum("ij,ij->i", _light_travel(part.light, centers), to_eye)
        direct = part.direct.astype(np.float64)
        colour += direct * henyey_greenstein(cos, model.direct_g)[:, None]
        colour += (part.rgb - direct) * (model.diffuse_gain
                                          * henyey_greenstein(cos, model.diffuse_g))[:, None]
    return colour


def shade(metaballs: Metaballs, result: FirstPassResult, eye, *, phase="rayleigh", g=0.0):
    """Colour each metaball scatters toward ``eye`` (3,): albedo * (sum of parts * phase +
    ambient). phase: "rayleigh" (Eq. 4), "hg" (Henyey-Greenstein with ``g``), a callable of
    cos(theta), or a :class:`SplitPhase`. Returns (N, 3) float32."""
    centers = metaballs.centers
    to_eye = np.asarray(eye, dtype=np.float64) - centers
    to_eye /= np.maximum(np.linalg.norm(to_eye, axis=1, keepdims=True), 1e-12)
    if isinstance(phase, SplitPhase):
        colour = _split_colour(result, centers, to_eye, phase)
        if result.ambient is not None:
            colour += result.ambient
        return (colour * metaballs.albedo[:, None]).astype(np.float32)
    if phase == "rayleigh":
        fn = rayleigh
    elif phase == "hg":
        def fn(c):
            return henyey_greenstein(c, g)
    elif callable(phase):
        fn = phase
    else:
        raise ValueError(f"phase = {phase!r}: expected 'rayleigh', 'hg' or a callable")
    colour = np.zeros((len(metaballs), 3))
    for part in result.parts:
        cos = np.einsum("ij,ij->i", _light_travel(part.light, centers), to_eye)
        colour += part.rgb * fn(cos)[:, None]
    if result.ambient is not None:
        colour += result.ambient
    return (colour * metaballs.albedo[:, None]).astype(np.float32)


def billboard_tiles(metaballs: Metaballs, camera: Camera, front_to_back: bool = False):
    """Each visible billboard's pixels, back to front (or front to back): yields (metaball index,
    (row slice, column slice), opacity tile), opacity 1 - exp(-tau0 exp(-b^2 / 2 sigma^2))."""
    px, py, depth, scale = camera.project(metaballs.centers)
    sigma_px = metaballs.sigma * scale
    tau0 = peak_optical_depth(metaballs.density, metaballs.radii)
    reach = sigma_px * np.sqrt(2.0 * np.log(np.maximum(tau0, TAU_CUTOFF * 1.0001) / TAU_CUTOFF))
    visible = (depth > 0) & (tau0 > 0) & np.isfinite(px) & np.isfinite(py)
    order = np.flatnonzero(visible)[np.argsort(-depth[visible], kind="stable")]
    for i in order[::-1] if front_to_back else order:
        x0, x1 = int(max(np.floor(px[i] - reach[i]), 0)), int(min(np.ceil(px[i] + reach[i]), camera.width))
        y0, y1 = int(max(np.floor(py[i] - reach[i]), 0)), int(min(np.ceil(py[i] + reach[i]), camera.height))
        if x0 >= x1 or y0 >= y1:
            continue
        xs = np.arange(x0, x1) + 0.5 - px[i]
        ys = np.arange(y0, y1) + 0.5 - py[i]
        b2 = ys[:, None] ** 2 + xs[None, :] ** 2
        yield i, (slice(y0, y1), slice(x0, x1)), 1.0 - np.exp(-tau0[i] * np.exp(-b2 / (2.0 * sigma_px[i] ** 2)))


def composite(metaballs: Metaballs, result: FirstPassResult, camera: Camera, *,
              phase="rayleigh", g=0.0, colours=None) -> np.ndarray:
    """Render the lit metaballs as Gaussian billboards. Returns (H, W, 4) float32 premultiplied
    linear RGBA, row 0 at the top; composite over a background B as RGB + (1 - A) * B."""
    if len(result.intensity) != len(metaballs):
        raise ValueError(
            f"composite: result has {len(result.intensity)} metaballs, the cloud {len(metaballs)}"
        )
    if colours is None:
        colours = shade(metaballs, result, camera.position, phase=phase, g=g)
    img = np.zeros((camera.height, camera.width, 4))
    for i, (ys, xs), alpha in billboard_tiles(metaballs, camera):
        tile = img[ys, xs]
        tile *= (1.0 - alpha)[..., None]
        tile[..., :3] += alpha[..., None] * colours[i]
        tile[..., 3] += alpha
    return img.astype(np.float32)
