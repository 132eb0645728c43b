"""Which billboards a camera cannot see: hidden whole behind the billboards in front of them.

A billboard every point of whose drawn disc lies behind a transmittance under ``HIDDEN`` (1/255)
adds less than ``HIDDEN`` times the brightest billboard's light to any pixel, and so does every
such billboard behind it together (all the light behind a transmittance T is at most T times the
brightest): a renderer may leave them out. :func:`hidden_billboards` finds them conservatively,
on a grid of square cells (``cell`` pixels each): the transmittance in front of a cell is bounded
from above by each billboard in front at its least opacity over the cell (0 where the cell is not
inside its drawn disc whole), and a billboard is hidden only where that bound is under ``HIDDEN``
on every cell its disc touches. So a coarse grid only ever keeps too many; no point of the image
plane (whatever the samples' jitter and the film's filter) sees a culled billboard through more
than ``HIDDEN``.

The billboards are the compositor's and the node group's (:mod:`cloudmatrix.composite`): planes
parallel to the image, drawn far to near, opacity 1 - exp(-tau0 exp(-b^2 / 2 sigma^2)), sigma =
radius / 2, nothing where the optical depth is under ``TAU_CUTOFF`` or outside the quad's
inscribed octagon. A billboard counts as in front of another only when it is nearer by more than
a float32 rounding of their depths (``TIE``), so two drawn in either order never hide each other.
"""

from __future__ import annotations

import numpy as np

from . import kernels
from .composite import _DIAGONAL, EDGE, TAU_CUTOFF, Camera, near_fade
from .metaballs import Metaballs
from .optics import peak_optical_depth

#: a billboard behind less transmittance than this everywhere is culled (one 8-bit step)
HIDDEN = 1.0 / 255.0
#: the optical depth in front of it then: more than ln(255)
LIMIT = float(-np.log(HIDDEN))
#: depths closer than this (relative to the camera distance plus the centre's distance from the
#: origin) are a tie: neither billboard hides the other (float32 rounding in the group's sort)
TIE = 1e-5
#: safety margins: each disc's reach and each cell's far corner grow by PAD sigma + PAD pixels
#: (a view within the glue's tolerance of the one computed for), each occluder's optical depth
#: shrinks by the factor 1 - PAD (the GPU's float32)
PAD = 1e-3
#: the default grid: the billboards' median sigma this many cells (a billboard's disc then
#: spans ~12 cells across, whatever the render's size: the work per billboard is about fixed) ...
SIGMA_CELLS = 1.5
#: ... and the grid's longer side at most this many cells
MAX_CELLS = 1024


def cell_size(width: int, height: int, sigma_px=None) -> float:
    """Pixels per cell side: the median of ``sigma_px`` (the billboards' sigma in pixels) over
    SIGMA_CELLS, at least the image's longer side over MAX_CELLS (without ``sigma_px``: 1)."""
    finest = max(width, height) / float(MAX_CELLS)
    if sigma_px is None or not len(sigma_px):
        return max(1.0, finest)
    return max(float(np.median(sigma_px)) / SIGMA_CELLS, finest)


def hidden_billboards(centers, radii, tau, camera: Camera, *, cell: float | None = None,
                      clip=(0.0, np.inf), border: float = 0.0,
                      kernel: str = "auto") -> np.ndarray:
    """(N,) bool: the billboards hidden whole (module docstring) for ``camera``.

    ``centers`` (N, 3) world space as drawn, ``radii`` (N,) world units (sigma = radius / 2),
    ``tau`` (N,) the peak optical depths as drawn (after any near fade). ``cell``: pixels per grid
    cell (default :func:`cell_size` of the drawn billboards). ``clip``: (start, end) of the camera's depth range; a
    billboard outside it is not drawn, so it hides nothing (and is not reported hidden).
    ``border``: pixels beyond the image's edges tested too (a pixel filter's samples there: a
    renderer's filter width). ``kernel``: "numba", "numpy" or "auto" (as
    :func:`cloudmatrix.composite.composite`); both give the same answer."""
    centers = np.asarray(centers, np.float64).reshape(-1, 3)
    radii = np.asarray(radii, np.float64).reshape(-1)
    tau = np.asarray(tau, np.float64).reshape(-1)
    if not (len(centers) == len(radii) == len(tau)):
        raise ValueError(f"hidden_billboards: {len(centers)} centres, {len(radii)} radii, "
                         f"{len(tau)} optical depths")
    if kernel not in kernels.NAMES:
        raise ValueError(f"kernel = {kernel!r}: expected one of {kernels.NAMES}")
    if (cell is not None and cell <= 0) or border < 0:
        raise ValueError(f"hidden_billboards: cell = {cell} must be > 0, border = {border} >= 0")
    hidden = np.zeros(len(tau), bool)
    px, py, depth, scale = camera.project(centers)
    drawn = ((depth > clip[0]) & (depth < clip[1]) & (tau > TAU_CUTOFF) & np.isfinite(px)
             & np.isfinite(py) & np.isfinite(scale))
    idx = np.flatnonzero(drawn)
    if not len(idx):
        return hidden
    order = idx[np.argsort(depth[idx], kind="stable")]  # front to back
    sigma = 0.5 * radii[order] * scale[order]  # pixels
    cell = cell_size(camera.width, camera.height, sigma) if cell is None else float(cell)
    sigma = sigma / cell  # in cells
    gx, gy = (px[order] + border) / cell, (py[order] + border) / cell
    tie = TIE * (np.linalg.norm(centers[order] - camera.position, axis=1)
                 + np.linalg.norm(centers[order], axis=1))
    args = (gx, gy, sigma, tau[order], depth[order], tie,
            int(np.ceil((camera.width + 2.0 * border) / cell)),
            int(np.ceil((camera.height + 2.0 * border) / cell)), 1.0 / cell)
    loop = _compiled_loop() if kernel in ("auto", "numba") else None
    if kernel == "numba" and loop is None:
        raise ValueError("kernel = 'numba': numba is not installed (use 'numpy' or 'auto')")
    hidden[order] = loop(*args) if loop is not None else _hidden_numpy(*args)
    return hidden


def hidden_metaballs(metaballs: Metaballs, camera: Camera, **kw) -> np.ndarray:
    """:func:`hidden_billboards` of the compositor's billboards of ``metaballs`` (their peak
    optical depth, near-faded as :func:`cloudmatrix.composite.composite` draws them)."""
    dist = np.linalg.norm(metaballs.centers - camera.position, axis=1)
    tau = peak_optical_depth(metaballs.density, metaballs.radii) * near_fade(dist, metaballs.radii)
    return hidden_billboards(metaballs.centers, metaballs.radii, tau, camera, **kw)


def _reach(sigma, tau):
    """How far (same units as ``sigma``) a billboard's drawn disc reaches along x or y: its
    optical depth's cutoff radius, at most the octagon's EDGE sigma."""
    return sigma * min(np.sqrt(2.0 * max(np.log(tau) - np.log(TAU_CUTOFF), 0.0)), EDGE)


def _hidden_loop(gx, gy, sigma, tau, depth, tie, w, h, pixel):
    """The pass as one plain loop over the billboards front to back (compiled by numba): (N,)
    bool in that order. ``gx``, ``gy``, ``sigma`` in cells; ``pixel``: a pixel in cells (the
    margins' PAD pixels). A billboard adds to the optical depth bound ``ahead`` (h, w), once the
    next one tested is behind it by more than that one's ``tie``, its least optical depth over
    each cell it covers whole (at the cell's far corner: the Gaussian is separable, a column
    factor times a row factor); a cell already past LIMIT is left as it is (it stays past), and
    a hidden billboard adds nothing (every cell it reaches into is past LIMIT)."""
    n = len(gx)
    ahead = np.zeros((h, w))
    hidden = np.zeros(n, np.bool_)
    column = np.zeros(w)
    done = 0
    cutoff = np.log(TAU_CUTOFF)
    for k in range(n):
        while done < k and depth[done] < depth[k] - tie[k]:
            if hidden[done]:  # every cell it reaches is past LIMIT already: nothing to add
                done += 1
                continue
            s, cx, cy = sigma[done], gx[done], gy[done]  # occlude with the billboard `done`
            reach = s * min(np.sqrt(2.0 * max(np.log(tau[done]) - cutoff, 0.0)), EDGE)
            grow, inv = PAD * (s + pixel), 1.0 / (2.0 * s * s)
            x0, x1 = max(int(np.floor(cx - reach)), 0), min(int(np.ceil(cx + reach)), w)
            y0, y1 = max(int(np.floor(cy - reach)), 0), min(int(np.ceil(cy + reach)), h)
            for x in range(x0, x1):
                dx = max(abs(x - cx), abs(x + 1.0 - cx)) + grow  # the cell's far side
                column[x] = np.exp(-dx * dx * inv)
            for y in range(y0, y1):
                dy = max(abs(y - cy), abs(y + 1.0 - cy)) + grow
                row = tau[done] * (1.0 - PAD) * np.exp(-dy * dy * inv)
                for x in range(x0, x1):
                    if ahead[y, x] > LIMIT:
                        continue
                    dx = max(abs(x - cx), abs(x + 1.0 - cx)) + grow
                    if max(dx, dy) > EDGE * s or dx + dy > _DIAGONAL * s:
                        continue  # the octagon does not cover the cell
                    b = row * column[x]
                    if b > TAU_CUTOFF:
                        ahead[y, x] += b
            done += 1
        s, cx, cy = sigma[k], gx[k], gy[k]
        grow = PAD * (s + pixel)
        disc = s * np.sqrt(2.0 * max(np.log(tau[k]) - cutoff, 0.0)) + grow
        reach = min(disc, EDGE * s + grow)
        x0, x1 = max(int(np.floor(cx - reach)), 0), min(int(np.ceil(cx + reach)), w)
        y0, y1 = max(int(np.floor(cy - reach)), 0), min(int(np.ceil(cy + reach)), h)
        seen = x0 >= x1 or y0 >= y1  # off the image: nothing to cull
        for y in range(y0, y1):
            dy = max(y - cy, cy - (y + 1.0), 0.0)  # the cell's near side
            for x in range(x0, x1):
                dx = max(x - cx, cx - (x + 1.0), 0.0)
                if (dx * dx + dy * dy > disc * disc or max(dx, dy) > EDGE * s + grow
                        or dx + dy > _DIAGONAL * s + 2.0 * grow):
                    continue  # the drawn disc does not reach into the cell
                if ahead[y, x] <= LIMIT:
                    seen = True
                    break
            if seen:
                break
        hidden[k] = not seen
    return hidden


def _compiled_loop():
    """:func:`_hidden_loop` compiled by numba, or None."""
    return kernels.compiled(_hidden_loop)


def _hidden_numpy(gx, gy, sigma, tau, depth, tie, w, h, pixel):
    """:func:`_hidden_loop` with each billboard's cells as one NumPy tile."""
    n = len(gx)
    ahead = np.zeros((h, w))
    hidden = np.zeros(n, bool)
    done = 0
    for k in range(n):
        while done < k and depth[done] < depth[k] - tie[k]:
            if not hidden[done]:
                _occlude_tile(ahead, gx[done], gy[done], sigma[done], tau[done], w, h, pixel)
            done += 1
        hidden[k] = _hidden_tile(ahead, gx[k], gy[k], sigma[k], tau[k], w, h, pixel)
    return hidden


def _hidden_tile(ahead, cx, cy, sigma, tau, w, h, pixel) -> bool:
    """One test of :func:`_hidden_loop` on a NumPy tile of ``ahead``: every cell the drawn disc
    reaches into (its near side inside the disc and the octagon) past LIMIT."""
    grow = PAD * (sigma + pixel)
    disc = sigma * np.sqrt(2.0 * max(np.log(tau) - np.log(TAU_CUTOFF), 0.0)) + grow
    reach = min(disc, EDGE * sigma + grow)
    x0, x1 = max(int(np.floor(cx - reach)), 0), min(int(np.ceil(cx + reach)), w)
    y0, y1 = max(int(np.floor(cy - reach)), 0), min(int(np.ceil(cy + reach)), h)
    if x0 >= x1 or y0 >= y1:
        return False
    xs = np.arange(x0, x1, dtype=np.float64)
    ys = np.arange(y0, y1, dtype=np.float64)
    dx = np.maximum(np.maximum(xs - cx, cx - (xs + 1.0)), 0.0)
    dy = np.maximum(np.maximum(ys - cy, cy - (ys + 1.0)), 0.0)[:, None]
    reached = ((dx * dx + dy * dy <= disc * disc) & (np.maximum(dx, dy) <= EDGE * sigma + grow)
               & (dx + dy <= _DIAGONAL * sigma + 2.0 * grow))
    return not (reached & (ahead[y0:y1, x0:x1] <= LIMIT)).any()


def _occlude_tile(ahead, cx, cy, sigma, tau, w, h, pixel):
    """One occluder of :func:`_hidden_loop` on a NumPy tile of ``ahead``."""
    reach = _reach(sigma, tau)
    grow, inv = PAD * (sigma + pixel), 1.0 / (2.0 * sigma * sigma)
    x0, x1 = max(int(np.floor(cx - reach)), 0), min(int(np.ceil(cx + reach)), w)
    y0, y1 = max(int(np.floor(cy - reach)), 0), min(int(np.ceil(cy + reach)), h)
    if x0 >= x1 or y0 >= y1:
        return
    xs = np.arange(x0, x1, dtype=np.float64)
    ys = np.arange(y0, y1, dtype=np.float64)
    dx = np.maximum(np.abs(xs - cx), np.abs(xs + 1.0 - cx)) + grow
    dy = (np.maximum(np.abs(ys - cy), np.abs(ys + 1.0 - cy)) + grow)[:, None]
    covered = (np.maximum(dx, dy) <= EDGE * sigma) & (dx + dy <= _DIAGONAL * sigma)
    b = (tau * (1.0 - PAD) * np.exp(-dy * dy * inv)) * np.exp(-dx * dx * inv)
    tile = ahead[y0:y1, x0:x1]
    hit = covered & (b > TAU_CUTOFF) & (tile <= LIMIT)
    tile[hit] += b[hit]
