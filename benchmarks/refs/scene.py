"""Shared study setup for the references: sun directions, cameras, image I/O and noise metrics.

Conventions (all references):
* World = Blender: +Z up, metres. Sun ``direction`` = the way the light travels (unit vector).
* Sun irradiance E = 1 on a surface perpendicular to the beam (Blender sun strength 1 W/m^2,
  Mitsuba ``directional`` irradiance 1). Images are linear radiance for that sun.
* Images are float32 (H, W, 4) RGBA, row 0 at the top; RGB is the light scattered by the cloud
  (the background is black, emitters hidden), A = 1 - transmittance along the pixel's rays.
  With a sky of radiance S the composited image is ``RGB + (1 - A) * S``.
"""

from __future__ import annotations

import dataclasses
import math
import os

import numpy as np

from .clouds import Cloud

_S2 = 1.0 / math.sqrt(2.0)

# The study's five sun directions (light travel). Camera looks along +Y from the -Y side.
SUNS: dict[str, tuple[float, float, float]] = {
    "above": (0.0, 0.0, -1.0),  # sun at the zenith
    "side": (1.0, 0.0, 0.0),  # sun on the image's left (-X), light travels +X
    "front": (0.0, 1.0, 0.0),  # sun behind the camera: light travels along the view direction
    "back": (0.0, -1.0, 0.0),  # sun behind the cloud, shining toward the camera
    "deg45": (0.5, 0.5, -_S2),  # 45 deg elevation, from the upper left and in front of the cloud
}




def _low_sun(elevation_deg: float, toward_camera: bool) -> tuple[float, float, float]:
    """Light travel of a sun ``elevation_deg`` above the horizon, in the view plane: behind the
    camera (front-lit, light travels +Y) or behind the cloud (back-lit, toward the camera)."""
    e = math.radians(elevation_deg)
    y = -math.cos(e) if toward_camera else math.cos(e)
    return (0.0, y, -math.sin(e))


# Low suns (issue 14): 5 and 15 degrees up, front- and back-lit. Kept out of SUNS so the original
# five-direction study (and its cached references) stays as it was.
LOW_SUNS: dict[str, tuple[float, float, float]] = {
    "low5_front": _low_sun(5, False),
    "low5_back": _low_sun(5, True),
    "low15_front": _low_sun(15, False),
    "low15_back": _low_sun(15, True),
}
ALL_SUNS = {**SUNS, **LOW_SUNS}


def sun_direction(sun) -> np.ndarray:
    v = np.asarray(ALL_SUNS[sun] if isinstance(sun, str) else sun, dtype=np.float64)
    return v / np.linalg.norm(v)


@dataclasses.dataclass(frozen=True)
class Camera:
    """Pinhole or orthographic camera. ``fov_deg`` is the HORIZONTAL field of view;
    ``ortho_width`` the horizontal extent of an orthographic view in world units."""

    position: tuple[float, float, float]
    look_at: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    width: int = 256
    height: int = 256
    ortho_width: float | None = None
    fov_deg: float = 40.0

    @property
    def is_ortho(self) -> bool:
        return self.ortho_width is not None

    def basis(self):
        """(forward, right, up) unit vectors; right = forward x up (image +x), up = image +y."""
        f = np.subtract(self.look_at, self.position).astype(np.float64)
        f /= np.linalg.norm(f)
        r = np.cross(f, self.up)
        r /= np.linalg.norm(r)
        u = np.cross(r, f)
        return f, r, u

    def key(self) -> dict:
        return dataclasses.asdict(self)

    def ortho_rays(self):
        """Pixel-centre ray origins (H*W, 3) and the direction of an orthographic camera."""
        assert self.is_ortho
        f, r, u = self.basis()
        pw = self.ortho_width / self.width
        xs = (np.arange(self.width) + 0.5 - self.width / 2) * pw
        ys = (self.height / 2 - np.arange(self.height) - 0.5) * pw  # row 0 at the top
        X, Y = np.meshgrid(xs, ys)
        o = np.asarray(self.position) + X[..., None] * r + Y[..., None] * u
        return o.reshape(-1, 3), f


def study_camera(cloud: Cloud, width: int = 256, kind: str = "ortho", margin: float = 0.08,
                 distance: float = 40.0, fov_deg: float = 20.0) -> Camera:
    """The study view: looking along +Y at the cloud's box centre, framing its X-Z extent.

    Height is rounded to a multiple of 8 (8x8 block metrics). ``kind='persp'`` places a pinhole
    camera ``distance`` away with the horizontal ``fov_deg`` chosen so the frame has the same
    width at the cloud's centre plane.
    """
    lo, hi = cloud.bounds(2.5)
    c = (lo + hi) / 2
    w_world = (hi[0] - lo[0]) * (1 + 2 * margin)
    h_world = (hi[2] - lo[2]) * (1 + 2 * margin)
    height = max(8, int(round(width * h_world / w_world / 8.0)) * 8)
    w_world = max(w_world, h_world * width / height)
    pos = (float(c[0]), float(c[1] - distance), float(c[2]))
    tgt = (float(c[0]), float(c[1]), float(c[2]))
    if kind == "ortho":
        return Camera(pos, tgt, width=width, height=height, ortho_width=float(w_world))
    if kind == "persp":
        fov = math.degrees(2 * math.atan(w_world / 2 / distance))
        return Camera(pos, tgt, width=width, height=height, fov_deg=float(fov))
    raise ValueError(kind)


# ---------------------------------------------------------------------------------------------
# Image I/O


def save_exr(path: str, rgba: np.ndarray) -> None:
    import OpenEXR

    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    OpenEXR.File(header, {"RGBA": np.ascontiguousarray(rgba, dtype=np.float32)}).write(path)


def load_exr(path: str) -> np.ndarray:
    import OpenEXR

    with OpenEXR.File(path) as f:
        ch = f.channels()
        if "RGBA" in ch:
            return np.array(ch["RGBA"].pixels, dtype=np.float32)
        return np.stack([np.array(ch[k].pixels, dtype=np.float32) for k in "RGBA"], -1)


def tonemap(rgba: np.ndarray, exposure: float | None = None, sky=(0.0, 0.0, 0.0),
            backdrop=(0.10, 0.22, 0.55)) -> np.ndarray:
    """8-bit preview: composite over ``sky`` (linear radiance), scale so the 99th percentile of the
    cloud is 0.9, then put a display-space ``backdrop`` (a blue sky, only for looks) behind what is
    left transparent; mild shoulder, sRGB gamma. Returns (H, W, 3) uint8 and the exposure used."""
    a = rgba[..., 3:4]
    rgb = rgba[..., :3] + (1 - a) * np.asarray(sky, dtype=np.float32)
    if exposure is None:
        m = rgba[..., 3] > 0.3
        ref = np.percentile(rgb[m].mean(-1), 99) if m.any() else rgb.max()
        exposure = 0.9 / max(float(ref), 1e-8)
    x = np.clip(rgb * exposure, 0, None) + (1 - a) * np.asarray(backdrop, dtype=np.float32)
    x = x / (1 + 0.15 * x)
    srgb = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(np.clip(x, 1e-8, None), 1 / 2.4) - 0.055)
    return (np.clip(srgb, 0, 1) * 255 + 0.5).astype(np.uint8), exposure


def save_png(path: str, rgba: np.ndarray, exposure: float | None = None, sky=(0.0, 0.0, 0.0)) -> float:
    from PIL import Image

    img, exposure = tonemap(rgba, exposure, sky)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    Image.fromarray(img).save(path)
    return exposure


# ---------------------------------------------------------------------------------------------
# Metrics


def block_means(img: np.ndarray, b: int = 8) -> np.ndarray:
    h, w = img.shape[:2]
    h2, w2 = h // b * b, w // b * b
    x = img[:h2, :w2]
    return x.reshape(h2 // b, b, w2 // b, b, *img.shape[2:]).mean(axis=(1, 3))


def cloud_blocks(rgba: np.ndarray, b: int = 8, alpha_min: float = 0.5) -> np.ndarray:
    """Boolean mask of the 8x8 blocks 'over the cloud': block-mean alpha >= alpha_min."""
    return block_means(rgba[..., 3], b) >= alpha_min


def luminance_blocks(rgba: np.ndarray, b: int = 8) -> np.ndarray:
    return block_means(rgba[..., :3].mean(-1), b)


def block_error(test: np.ndarray, ref: np.ndarray, b: int = 8, alpha_min: float = 0.5) -> dict:
    """The study's image error: 8x8 block means of the RGB mean over the cloud blocks of ``ref``.

    mae_rel = mean |test - ref| / mean(ref); rms_rel likewise with the RMS; bias_rel =
    (mean test - mean ref) / mean ref. All linear light, no exposure fitting.
    """
    m = cloud_blocks(ref, b, alpha_min)
    t, r = luminance_blocks(test, b)[m], luminance_blocks(ref, b)[m]
    mean = float(r.mean())
    return {
        "mae_rel": float(np.abs(t - r).mean() / mean),
        "rms_rel": float(np.sqrt(((t - r) ** 2).mean()) / mean),
        "bias_rel": float((t.mean() - mean) / mean),
        "alpha_mae": float(np.abs(block_means(test[..., 3], b)[m] - block_means(ref[..., 3], b)[m]).mean()),
        "n_blocks": int(m.sum()),
    }


def two_seed_noise(a: np.ndarray, b_img: np.ndarray, b: int = 8, alpha_min: float = 0.5) -> dict:
    """Noise of 8x8 block means from two independent renders A and B of equal spp.

    single_rms_rel: RMS relative noise of ONE render's block means = rms(A - B) / sqrt 2 / mean;
    combined_rms_rel: the same for the average (A + B) / 2, = rms(A - B) / 2 / mean.
    Also the per-pixel figure for comparison with BLENDER_FACTS.
    """
    ref = 0.5 * (a + b_img)
    m = cloud_blocks(ref, b, alpha_min)
    la, lb = luminance_blocks(a, b)[m], luminance_blocks(b_img, b)[m]
    mean = float(0.5 * (la + lb).mean())
    d = la - lb
    pm = ref[..., 3] >= alpha_min
    pa, pb = a[..., :3].mean(-1)[pm], b_img[..., :3].mean(-1)[pm]
    return {
        "single_rms_rel": float(np.sqrt((d**2).mean() / 2) / mean),
        "combined_rms_rel": float(np.sqrt((d**2).mean()) / 2 / mean),
        "single_max_rel": float(np.abs(d).max() / math.sqrt(2) / mean),
        "pixel_single_rms_rel": float(np.sqrt(((pa - pb) ** 2).mean() / 2) / pa.mean()),
        "n_blocks": int(m.sum()),
    }
