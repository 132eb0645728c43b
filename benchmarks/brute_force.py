"""Brute-force references for Eq. 1: light reaching each metaball through the Gaussian field.

``direct`` integrates the density of every metaball analytically along the ray from each
metaball centre to each light (no recording matrix, no ordering). ``first_order`` adds light
scattered once by the other metaballs, marched through a voxelised density field. Both are
slow (O(N^2)) and meant for measuring the recording matrix (tests/core, benchmarks), so they live
here and not in the add-on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cloudmatrix.lights import Ambient, PointLight
from cloudmatrix.metaballs import Metaballs
from cloudmatrix.optics import henyey_greenstein

_SQRT2 = np.sqrt(2.0)


def erf(x) -> np.ndarray:
    """Error function (Abramowitz & Stegun 7.1.26, absolute error < 1.5e-7)."""
    x = np.asarray(x, dtype=np.float64)
    s = np.sign(x)
    a = np.abs(x)
    t = 1.0 / (1.0 + 0.3275911 * a)
    poly = t * (0.254829592 + t * (-0.284496736 + t * (1.421413741 + t * (-1.453152027
                                                                        + t * 1.061405429))))
    return s * (1.0 - poly * np.exp(-a * a))


def optical_depth(metaballs: Metaballs, origins, directions, lengths=None, chunk=256):
    """Optical depth of the whole field along rays origin + t * direction, t in [0, length].

    origins, directions: (P, 3) (directions unit length); lengths: (P,) or None for infinite.
    Exact for the sum of Gaussians (up to erf's 1.5e-7)."""
    origins = np.asarray(origins, dtype=np.float64)
    directions = np.asarray(directions, dtype=np.float64)
    p = len(origins)
    lengths = np.full(p, np.inf) if lengths is None else np.asarray(lengths, dtype=np.float64)
    c, s, d = metaballs.centers, metaballs.sigma, metaballs.density
    out = np.zeros(p)
    for a in range(0, p, chunk):
        o, w, ln = origins[a:a + chunk], directions[a:a + chunk], lengths[a:a + chunk]
        rel = c[None, :, :] - o[:, None, :]                       # (P, N, 3)
        t0 = np.einsum("pnk,pk->pn", rel, w)
        b2 = np.maximum(np.einsum("pnk,pnk->pn", rel, rel) - t0 * t0, 0.0)
        k = s * _SQRT2
        far = np.where(np.isinf(ln)[:, None], 1.0, erf((ln[:, None] - t0) / k))
        line = d * s * np.sqrt(np.pi / 2) * np.exp(-b2 / (2 * s * s)) * (far - erf(-t0 / k))
        out[a:a + chunk] = line.sum(axis=1)
    return out


def _rays_to(light, points):
    if isinstance(light, PointLight):
        v = light.position - points
        dist = np.linalg.norm(v, axis=1)
        return v / np.maximum(dist, 1e-12)[:, None], dist
    return np.broadcast_to(-light.direction, points.shape), None


def _falloff(light, metaballs, points):
    if isinstance(light, PointLight):
        d = np.linalg.norm(points - light.position, axis=1)
        return 1.0 / np.maximum(d, metaballs.radii) ** 2
    return np.ones(len(points))


@dataclass
class BruteForceResult:
    direct: np.ndarray         # (N, 3) light reaching each centre straight from the lights
    transmittance: list        # per light (N,) transmittance from the light to each centre
    scattered: np.ndarray | None  # (N, 3) first scattering order, or None


def direct(metaballs: Metaballs, lights, ambient: Ambient | None = None) -> BruteForceResult:
    """Transmitted light at every metaball centre (Eq. 1's first term, no approximation)."""
    pts = metaballs.centers
    rgb = np.zeros((len(pts), 3))
    trans = []
    for light in lights:
        dirs, dist = _rays_to(light, pts)
        t = np.exp(-optical_depth(metaballs, pts, dirs, dist))
        trans.append(t)
        rgb += (t * _falloff(light, metaballs, pts))[:, None] * light.rgb
    if ambient is not None:  # sky from the upper hemisphere, a few fixed directions
        sky = _sky_directions(16)
        t = np.mean([np.exp(-optical_depth(metaballs, pts, np.broadcast_to(w, pts.shape)))
                     for w in sky], axis=0)
        rgb += t[:, None] * ambient.rgb
    return BruteForceResult(rgb, trans, None)


def _sky_directions(n):
    """Roughly uniform directions over the upper hemisphere (Fibonacci spiral)."""
    i = np.arange(n) + 0.5
    z = 1.0 - i / n
    phi = i * np.pi * (3.0 - np.sqrt(5.0))
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def first_order(metaballs: Metaballs, lights, *, g=0.85, scatterers=512, steps=24,
                seed=0) -> BruteForceResult:
    """Direct light plus light scattered once by other metaballs onto each centre.

    Metaball x scatters albedo * E_x * m_x * p(theta) / (4 pi) per steradian, m_x its
    extinction cross-section (density * (2 pi)^1.5 sigma^3); a random subset of ``scatterers``
    stands for all (weighted), and the transmittance between x and p is the analytic line
    integral, so the cost is N * scatterers * N / chunk."""
    res = direct(metaballs, lights)
    n = len(metaballs)
    rng = np.random.default_rng(seed)
    pick = rng.choice(n, size=min(scatterers, n), replace=False)
    weight = n / len(pick)
    mass = metaballs.density * (2 * np.pi) ** 1.5 * metaballs.sigma ** 3
    scattered = np.zeros((n, 3))
    for light, t in zip(lights, res.transmittance, strict=True):
        e_x = t[pick] * _falloff(light, metaballs, metaballs.centers[pick])
        src = metaballs.centers[pick]
        for a in range(0, n, 64):
            p = metaballs.centers[a:a + 64]
            v = p[:, None, :] - src[None, :, :]                   # (P, K, 3) x -> p
            dist = np.linalg.norm(v, axis=2)
            w = v / np.maximum(dist, 1e-12)[..., None]
            od = optical_depth(metaballs, np.repeat(src[None], len(p), 0).reshape(-1, 3),
                               w.reshape(-1, 3), dist.ravel(), chunk=512).reshape(dist.shape)
            if isinstance(light, PointLight):
                inc = src - light.position
                inc /= np.maximum(np.linalg.norm(inc, axis=1, keepdims=True), 1e-12)
                cos = np.einsum("kj,pkj->pk", inc, w)
            else:
                cos = w @ light.direction
            near = np.maximum(dist, metaballs.sigma[pick][None] + metaballs.sigma[a:a + 64, None])
            contrib = (metaballs.albedo[pick] * e_x * mass[pick])[None] * \
                henyey_greenstein(cos, g) / (4 * np.pi) * np.exp(-od) / near ** 2
            contrib[dist < 1e-12] = 0.0
            scattered[a:a + 64] += weight * contrib.sum(axis=1)[:, None] * light.rgb
    res.scattered = scattered
    return res
