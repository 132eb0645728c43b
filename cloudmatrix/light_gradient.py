"""Light gradients: how the light changes across each metaball, so a billboard is not a disc.

The first pass gives one light value per metaball (at its centre). A billboard painted with that
one value is a flat disc; under heavy extinction neighbours differ by large factors and the cloud
looks pock-marked. Pass two therefore shades a billboard's fragment at world position p with

    light(p) = light(c) * exp(clamp(G . (p - c), -LOG_CLAMP, LOG_CLAMP))

where c is the metaball's centre and G the gradient of log luminance there, fitted by weighted
least squares to the neighbours within ``NEIGHBOUR_RADII`` radii:

    minimise  sum_j w_j (y_j - y_i - G . d_j)^2 + lam |G|^2,   y = log(luminance + eps),
    d_j = c_j - c_i,  w_j = (1 - |d_j|^2 / R_i^2)^2,  R_i = NEIGHBOUR_RADII * r_i,
    lam = REGULARISE * sum_j w_j * r_i^2  (keeps G finite where the neighbours lie in a plane).

Log space keeps the light positive and is exact for the exponential fall-off of Eq. 3 in a
uniform medium; neighbours come from a grid hash (cells ``NEIGHBOUR_RADII`` times the largest
radius). :func:`light_gradients` runs a numba loop where numba imports, else NumPy over all pairs
(the same sums, to rounding). The loop keeps each cloud's geometry: G_i = sum_j c_ij (y_j - y_i)
with c_ij = A_i w_ij d_ij, A_i the inverse of the regularised normal matrix, so a relight (only
the light changed) is one pass over the pairs. docs/algorithm.md, "Light across a billboard",
has the reasons.
"""

from __future__ import annotations

import numpy as np

from . import kernels
from ._value_cache import ValueCache
from .optics import luminance

#: Neighbours count within this many of the metaball's own radii.
NEIGHBOUR_RADII = 2.0
#: The log-light change across a billboard is clamped to +-this (a factor e^1.5 = 4.5 either way).
LOG_CLAMP = 1.5
#: Tikhonov weight of the fit, relative to the neighbours' weight times the radius squared.
REGULARISE = 1e-4
#: Luminance floor of the log, relative to the cloud's brightest metaball.
EPS_RELATIVE = 1e-6
#: Most neighbour pairs the NumPy path holds at once.
CHUNK_PAIRS = 1 << 21
#: Most neighbour pairs a cloud's cached fit geometry may hold (28 bytes each, ~20 per metaball).
MAX_CACHED_PAIRS = 1 << 22


def log_light(light) -> np.ndarray:
    """log(luminance + eps) of (N, 3) RGB or (N,) light values, eps relative to the maximum."""
    light = np.asarray(light, np.float64)
    lum = luminance(light) if light.ndim == 2 else light
    lum = np.maximum(lum, 0.0)
    peak = float(lum.max()) if len(lum) else 0.0
    return np.log(lum + max(peak * EPS_RELATIVE, 1e-30))


def _grid(centers, radii):
    """(cell size, integer cell coordinates (N, 3), grid dims (3,), order sorted by cell key,
    sorted keys): the hash that finds each metaball's neighbours in the cells around it. Cells
    are NEIGHBOUR_RADII smallest radii wide (at least a quarter of the largest reach), so a
    small metaball looks at 27 cells and a big one at more."""
    cell = NEIGHBOUR_RADII * max(float(radii.min()), 0.25 * float(radii.max())) / 3
    lo = centers.min(0)
    ijk = np.floor((centers - lo) / cell).astype(np.int64)
    reach = int(_reach(radii, cell).max())
    ijk += reach  # a free margin on each side: neighbour cells never wrap to another row
    dims = ijk.max(0) + reach + 1
    keys = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    order = np.argsort(keys, kind="stable")
    return cell, ijk, dims, order, keys[order]


def _first(sorted_keys, dims):
    """Per cell key, where its metaballs start in the sorted order (one past the last key: N);
    a count per cell and its running sum (a search per cell took 20 ms at 24 000)."""
    first = np.zeros(int(np.prod(dims)) + 1, np.int64)
    np.cumsum(np.bincount(sorted_keys, minlength=len(first) - 1), out=first[1:])
    return first


def _reach(radii, cell):
    """Cells to look at on each side of each metaball."""
    return np.ceil(NEIGHBOUR_RADII * radii / cell - 1e-9).astype(np.int64)


def _solve(m, b, weight, radii):
    """G from the per-metaball normal equations m (N, 3, 3) G = b (N, 3), regularised, by
    Cramer's rule on the symmetric matrix (elementwise: a batched LAPACK solve took longer than
    the sums). A metaball without neighbours (weight 0) gets 0."""
    lam = REGULARISE * weight * radii**2
    a00, a11, a22 = m[:, 0, 0] + lam, m[:, 1, 1] + lam, m[:, 2, 2] + lam
    a01, a02, a12 = m[:, 0, 1], m[:, 0, 2], m[:, 1, 2]
    c00 = a11 * a22 - a12 * a12  # cofactors (the adjugate is symmetric too)
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    det = a00 * c00 + a01 * c01 + a02 * c02
    inv = np.divide(1.0, det, out=np.zeros_like(det), where=(weight > 0) & (det > 0))
    b0, b1, b2 = b[:, 0], b[:, 1], b[:, 2]
    return np.stack([c00 * b0 + c01 * b1 + c02 * b2,
                     c01 * b0 + c11 * b1 + c12 * b2,
                     c02 * b0 + c12 * b1 + c22 * b2], 1) * inv[:, None]


def _sums_numpy(centers, radii, y, cell, ijk, dims, order, sorted_keys):
    """The fit's sums over every (metaball, neighbour) pair, chunk by chunk: for each cell
    offset within the largest reach, the metaballs of that cell (a superset of the loop's)."""
    n = len(centers)
    keys = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    m = np.zeros((n, 3, 3))
    b = np.zeros((n, 3))
    weight = np.zeros(n)
    reach = int(_reach(radii, cell).max())
    span = np.arange(-reach, reach + 1)
    ox, oy, oz = np.meshgrid(span, span, span, indexing="ij")
    for off in ((ox * dims[1] + oy) * dims[2] + oz).ravel():
        start = np.searchsorted(sorted_keys, keys + off, side="left")
        count = np.searchsorted(sorted_keys, keys + off, side="right") - start
        ends = np.cumsum(count)
        cuts = np.searchsorted(ends, np.arange(CHUNK_PAIRS, ends[-1], CHUNK_PAIRS))
        for ii in np.split(np.arange(n), cuts):
            cnt = count[ii]
            i = np.repeat(ii, cnt)
            local = np.arange(len(i)) - np.repeat(np.cumsum(cnt) - cnt, cnt)
            j = order[np.repeat(start[ii], cnt) + local]
            d = centers[j] - centers[i]
            q = np.einsum("ij,ij->i", d, d) / (NEIGHBOUR_RADII * radii[i]) ** 2
            keep = (q < 1.0) & (i != j)
            i, j, d, q = i[keep], j[keep], d[keep], q[keep]
            w = (1.0 - q) ** 2
            dy = y[j] - y[i]
            weight += np.bincount(i, w, n)
            for a in range(3):
                b[:, a] += np.bincount(i, w * dy * d[:, a], n)
                for c in range(a, 3):
                    m[:, a, c] += np.bincount(i, w * d[:, a] * d[:, c], n)
    for a in range(3):
        for c in range(a):
            m[:, a, c] = m[:, c, a]
    return m, b, weight


def _pairs_loop(centers, radii, ijk, dims, reach, first, start, nbr, coef):
    """The fit's geometry as a plain loop (compiled by numba), over arrays sorted by cell (metaball
    s of the sorted order is s here, so neighbours are read close together; a run of cells
    along z is one range of the sorted keys): per metaball i
    (``start[i]:start[i + 1]``) its neighbours ``nbr`` and ``coef`` = A_i w_ij d_ij, A_i the
    inverse of the regularised normal matrix (Cramer's rule, as :func:`_solve`; 0 where it
    has no neighbour), so that G_i = sum_j coef_ij (y_j - y_i). Returns the pair count, or -1
    when ``nbr`` is too short."""
    n = centers.shape[0]
    p = 0
    for i in range(n):
        start[i] = p
        r2 = (NEIGHBOUR_RADII * radii[i]) ** 2
        k = reach[i]
        cx, cy, cz = centers[i, 0], centers[i, 1], centers[i, 2]
        sw = m00 = m01 = m02 = m11 = m12 = m22 = 0.0
        for gx in range(ijk[i, 0] - k, ijk[i, 0] + k + 1):
            for gy in range(ijk[i, 1] - k, ijk[i, 1] + k + 1):
                row = (gx * dims[1] + gy) * dims[2]
                for j in range(first[row + ijk[i, 2] - k], first[row + ijk[i, 2] + k + 1]):
                    d0 = centers[j, 0] - cx
                    d1 = centers[j, 1] - cy
                    d2 = centers[j, 2] - cz
                    q = (d0 * d0 + d1 * d1 + d2 * d2) / r2
                    if q >= 1.0 or j == i:
                        continue
                    if p == nbr.shape[0]:
                        return -1
                    w = (1.0 - q) ** 2
                    sw += w
                    m00 += w * d0 * d0
                    m01 += w * d0 * d1
                    m02 += w * d0 * d2
                    m11 += w * d1 * d1
                    m12 += w * d1 * d2
                    m22 += w * d2 * d2
                    nbr[p] = j
                    coef[p, 0], coef[p, 1], coef[p, 2] = w * d0, w * d1, w * d2
                    p += 1
        lam = REGULARISE * sw * radii[i] ** 2
        a00, a11, a22 = m00 + lam, m11 + lam, m22 + lam
        c00 = a11 * a22 - m12 * m12
        c01 = m02 * m12 - m01 * a22
        c02 = m01 * m12 - m02 * a11
        c11 = a00 * a22 - m02 * m02
        c12 = m01 * m02 - a00 * m12
        c22 = a00 * a11 - m01 * m01
        det = a00 * c00 + m01 * c01 + m02 * c02
        inv = 1.0 / det if sw > 0 and det > 0 else 0.0
        for t in range(start[i], p):
            b0, b1, b2 = coef[t, 0], coef[t, 1], coef[t, 2]
            coef[t, 0] = (c00 * b0 + c01 * b1 + c02 * b2) * inv
            coef[t, 1] = (c01 * b0 + c11 * b1 + c12 * b2) * inv
            coef[t, 2] = (c02 * b0 + c12 * b1 + c22 * b2) * inv
    start[n] = p
    return p


def _apply_loop(y, start, nbr, coef, out):
    """G_i = sum_j coef_ij (y_j - y_i) (:func:`_pairs_loop`), in the sorted order."""
    for i in range(y.shape[0]):
        g0 = g1 = g2 = 0.0
        for t in range(start[i], start[i + 1]):
            dy = y[nbr[t]] - y[i]
            g0 += coef[t, 0] * dy
            g1 += coef[t, 1] * dy
            g2 += coef[t, 2] * dy
        out[i, 0], out[i, 1], out[i, 2] = g0, g1, g2


#: The fit geometry of the last clouds (:func:`_geometry`): a relight of the same metaballs
#: only changes the light, so only the last, cheap loop runs again.
_GEOMETRY = ValueCache(kept=4)  # as the fixed sky and the own layer's pairs keep


def _geometry(centers, radii):
    """(order, start, nbr, coef) of :func:`_pairs_loop` for this cloud, from the cache when the
    same centres and radii (compared by value, so an array changed in place is a new cloud)
    were fitted before."""
    geometry = _GEOMETRY.get((centers, radii))
    if geometry is not None:
        return geometry
    cell, ijk, dims, order, sorted_keys = _grid(centers, radii)
    first = _first(sorted_keys, dims)
    reach = _reach(radii[order], cell)
    n = len(centers)
    start = np.zeros(n + 1, np.int64)
    loop = kernels.compiled(_pairs_loop)
    sorted_centers, sorted_radii, sorted_ijk = centers[order], radii[order], ijk[order]
    capacity = 32 * n
    while True:
        nbr, coef = np.empty(capacity, np.int64), np.empty((capacity, 3))
        pairs = loop(sorted_centers, sorted_radii, sorted_ijk, dims, reach, first, start, nbr,
                     coef)
        if pairs >= 0:
            break
        capacity *= 2
    geometry = (order, start, nbr[:pairs].copy(), coef[:pairs].copy())
    if pairs <= MAX_CACHED_PAIRS:
        _GEOMETRY.put((centers, radii), (), geometry)
    return geometry


def light_gradients(centers, radii, light, kernel: str = "auto") -> np.ndarray:
    """Gradient of log luminance at every metaball, (N, 3) float32 in 1 / world units.

    centers (N, 3), radii (N,), light (N, 3) RGB or (N,) values (what the billboard shows before
    phase: light plus ambient). kernel: "auto" (numba where it imports), "numba" or "numpy"; both
    give the same sums to rounding. A metaball with no neighbour gets 0 (a flat billboard)."""
    choice = kernels._check_name(kernel, "kernel")
    centers = np.ascontiguousarray(centers, np.float64).reshape(-1, 3)
    radii = np.ascontiguousarray(radii, np.float64).ravel()
    n = len(centers)
    if len(radii) != n or len(light) != n:
        raise ValueError(f"light_gradients: {n} centres, {len(radii)} radii, {len(light)} lights")
    if n == 0:
        return np.zeros((0, 3), np.float32)
    if not np.all(radii > 0):
        raise ValueError("light_gradients: every radius must be positive")
    y = log_light(light)
    if choice == "numba":
        kernels._require_numba("light_gradients(kernel='numba')")
    if choice in ("auto", "numba") and kernels.compiled(_apply_loop) is not None:
        order, start, nbr, coef = _geometry(centers, radii)
        grad = np.empty((n, 3))
        kernels.compiled(_apply_loop)(y[order], start, nbr, coef, grad)
        out = np.empty((n, 3), np.float32)
        out[order] = grad
        return out
    cell, ijk, dims, order, sorted_keys = _grid(centers, radii)
    m, b, weight = _sums_numpy(centers, radii, y, cell, ijk, dims, order, sorted_keys)
    return _solve(m, b, weight, radii).astype(np.float32)


def light_factor(gradient, offset) -> np.ndarray:
    """exp(clamp(G . offset, +-LOG_CLAMP)): the light at ``offset`` from a metaball's centre
    relative to its centre (what the shader and :func:`cloudmatrix.composite` apply)."""
    g = np.einsum("...i,...i->...", np.asarray(gradient, np.float64), np.asarray(offset))
    return np.exp(np.clip(g, -LOG_CLAMP, LOG_CLAMP))
