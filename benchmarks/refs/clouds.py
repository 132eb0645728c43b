"""Deterministic test clouds and the exact metaball density field.

The cloud model (shared by every reference and by CloudMatrix):

* N metaballs with centres ``c_i`` (N, 3), radii ``r_i`` (N,) and peak extinction coefficient
  ``d_i`` (N,) in 1/world unit.
* Extinction field  ``sigma_t(x) = sum_i d_i * exp(-|x - c_i|^2 / (2 s_i^2))``, ``s_i = r_i / 2``.
* Single-scattering albedo 0.99, Henyey-Greenstein phase with g = 0.85 (both parameters of the
  renderers, not of the cloud).

World axes follow Blender: metres, +Z up. The study camera looks along +Y (it stands on the -Y side),
so +X is image right and +Z image up.

Clouds (all seeded, no files):

==============  ====  =========================================================================
name            N     description
==============  ====  =========================================================================
cumulus_a       3000  main dome + 5 bumps, flat base; max axis optical depth 15
cumulus_b       3000  wider, two towers; max axis optical depth 15
cumulus_c       3000  tall, lumpy tower; max axis optical depth 15
thin            3000  cumulus_a's shape, max axis optical depth 1.5
dense           3000  cumulus_b's shape, max axis optical depth 60
ridge           3000  long low ridge along X, random heights; max axis optical depth 15
tower           3000  narrow leaning column of random spheres; max axis optical depth 15
==============  ====  =========================================================================

"Max axis optical depth" is the largest line integral of ``sigma_t`` along any ray parallel to the
X, Y or Z axis (evaluated in closed form, see :func:`column_optical_depth`); the densities are
scaled so that it equals the stated value exactly.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math

import numpy as np

SQRT_2PI = math.sqrt(2.0 * math.pi)
CLOUD_VERSION = 1  # bump when the generator changes (invalidates the cache)


@dataclasses.dataclass(frozen=True)
class Cloud:
    name: str
    centers: np.ndarray  # (N, 3) float64
    radii: np.ndarray  # (N,) float64
    density: np.ndarray  # (N,) float64, peak extinction coefficient, 1/world unit
    description: str = ""

    def __post_init__(self):
        for arr in (self.centers, self.radii, self.density):
            arr.setflags(write=False)

    @property
    def sigma(self) -> np.ndarray:
        return self.radii * 0.5

    def __len__(self) -> int:
        return len(self.radii)

    def bounds(self, pad_sigmas: float = 4.0) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned box containing the field down to exp(-pad^2/2) of each metaball's peak."""
        pad = (pad_sigmas * self.sigma)[:, None]
        return (self.centers - pad).min(0), (self.centers + pad).max(0)

    def digest(self) -> str:
        h = hashlib.sha1()
        for arr in (self.centers, self.radii, self.density):
            h.update(np.ascontiguousarray(arr, dtype=np.float64).tobytes())
        return h.hexdigest()[:12]

    def as_dict(self) -> dict:
        return {"centers": self.centers, "radii": self.radii, "density": self.density}


# ---------------------------------------------------------------------------------------------
# The field, exact


def density_at(cloud: Cloud, points: np.ndarray, chunk: int = 4096) -> np.ndarray:
    """Exact extinction coefficient at ``points`` (M, 3)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    inv2s2 = 1.0 / (2.0 * cloud.sigma**2)
    out = np.empty(len(pts))
    for a in range(0, len(pts), chunk):
        p = pts[a : a + chunk]
        d2 = ((p[:, None, :] - cloud.centers[None, :, :]) ** 2).sum(-1)
        out[a : a + chunk] = (cloud.density[None, :] * np.exp(-d2 * inv2s2[None, :])).sum(1)
    return out


def column_optical_depth(cloud: Cloud, origins: np.ndarray, direction, chunk: int = 2048):
    """Exact optical depth along the full lines ``origins + t * direction``, t in (-inf, inf).

    A Gaussian's line integral is ``d * sqrt(2 pi) * s * exp(-rho^2 / (2 s^2))`` with ``rho`` the
    distance from its centre to the line, so the sum is closed form. Used to check the voxelised
    media (alpha = 1 - exp(-tau) for an orthographic camera) and to scale the clouds' densities.
    """
    o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
    w = np.asarray(direction, dtype=np.float64)
    w = w / np.linalg.norm(w)
    s = cloud.sigma
    amp = cloud.density * SQRT_2PI * s
    inv2s2 = 1.0 / (2.0 * s**2)
    out = np.empty(len(o))
    for a in range(0, len(o), chunk):
        rel = cloud.centers[None, :, :] - o[a : a + chunk, None, :]
        along = rel @ w
        rho2 = (rel**2).sum(-1) - along**2
        out[a : a + chunk] = (amp[None, :] * np.exp(-np.maximum(rho2, 0.0) * inv2s2[None, :])).sum(1)
    return out


def halfline_optical_depth(cloud: Cloud, points: np.ndarray, toward, chunk: int = 2048):
    """Exact optical depth from each point to infinity along ``toward`` (e.g. toward the sun).

    ``integral_0^inf d exp(-(rho^2 + (t - t0)^2) / (2 s^2)) dt
      = d s sqrt(pi/2) exp(-rho^2/(2 s^2)) (1 + erf(t0 / (s sqrt 2)))``, ``t0`` the centre's
    coordinate along the half-line. Direct-sun transmittance at a point is ``exp(-this)``.
    """
    from math import erf

    verf = np.vectorize(erf, otypes=[float])
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    w = np.asarray(toward, dtype=np.float64)
    w = w / np.linalg.norm(w)
    s = cloud.sigma
    amp = cloud.density * s * math.sqrt(math.pi / 2.0)
    inv2s2 = 1.0 / (2.0 * s**2)
    out = np.empty(len(p))
    for a in range(0, len(p), chunk):
        rel = cloud.centers[None, :, :] - p[a : a + chunk, None, :]
        t0 = rel @ w
        rho2 = np.maximum((rel**2).sum(-1) - t0**2, 0.0)
        g = amp[None, :] * np.exp(-rho2 * inv2s2[None, :])
        mask = g > 1e-12 * amp.max()
        val = np.zeros_like(g)
        val[mask] = g[mask] * (1.0 + verf(t0[mask] / (s[None, :].repeat(len(t0), 0)[mask] * math.sqrt(2))))
        out[a : a + chunk] = val.sum(1)
    return out


def max_axis_optical_depth(cloud: Cloud, n: int = 64) -> tuple[float, str]:
    """Largest optical depth along rays parallel to X, Y or Z (n x n rays per axis)."""
    lo, hi = cloud.bounds(3.0)
    best, best_axis = 0.0, "z"
    for axis, name in enumerate("xyz"):
        u, v = [k for k in range(3) if k != axis]
        gu = np.linspace(lo[u], hi[u], n)
        gv = np.linspace(lo[v], hi[v], n)
        U, V = np.meshgrid(gu, gv, indexing="ij")
        o = np.zeros((U.size, 3))
        o[:, u], o[:, v] = U.ravel(), V.ravel()
        w = np.zeros(3)
        w[axis] = 1.0
        tau = column_optical_depth(cloud, o, w)
        # refine around the maximum (the field is smooth; a local 2x finer patch is enough)
        k = int(np.argmax(tau))
        du, dv = gu[1] - gu[0], gv[1] - gv[0]
        fu = np.linspace(o[k, u] - du, o[k, u] + du, 9)
        fv = np.linspace(o[k, v] - dv, o[k, v] + dv, 9)
        FU, FV = np.meshgrid(fu, fv, indexing="ij")
        o2 = np.zeros((FU.size, 3))
        o2[:, u], o2[:, v] = FU.ravel(), FV.ravel()
        m = max(tau.max(), column_optical_depth(cloud, o2, w).max())
        if m > best:
            best, best_axis = float(m), name
    return best, best_axis


# ---------------------------------------------------------------------------------------------
# Voxelisation (cell-centred, as Mitsuba's gridvolume and OpenVDB's index space expect)


@dataclasses.dataclass
class Grid:
    values: np.ndarray  # (nz, ny, nx) float32, indexed [z, y, x]
    origin: np.ndarray  # (3,) world position of the grid's corner (not a voxel centre)
    voxel: float  # cubic voxel edge, world units

    @property
    def shape_xyz(self) -> tuple[int, int, int]:
        nz, ny, nx = self.values.shape
        return nx, ny, nz

    @property
    def size(self) -> np.ndarray:
        return np.array(self.shape_xyz, dtype=np.float64) * self.voxel

    def centers_1d(self, axis: int) -> np.ndarray:
        n = self.shape_xyz[axis]
        return self.origin[axis] + (np.arange(n) + 0.5) * self.voxel


def voxelize(cloud: Cloud, voxel: float | None = None, voxels_per_sigma: float = 2.5,
             cutoff_sigmas: float = 4.0, pad_sigmas: float = 4.0) -> Grid:
    """Sample the exact field at voxel centres.

    Default voxel = (smallest sigma) / 2.5, i.e. every Gaussian is resolved with at least 2.5
    samples per standard deviation (trilinear interpolation error at a lone Gaussian's peak
    ~ h^2 / (8 s^2) < 2 %; on the summed field, much less). Each metaball is evaluated inside
    +-``cutoff_sigmas`` (exp(-8) = 3e-4 of its peak at 4 sigma); the box is padded by
    ``pad_sigmas`` so the field is ~0 on the boundary.
    """
    s = cloud.sigma
    if voxel is None:
        voxel = float(s.min()) / voxels_per_sigma
    lo, hi = cloud.bounds(pad_sigmas)
    n = np.maximum(np.ceil((hi - lo) / voxel).astype(int), 1)
    origin = (lo + hi) / 2 - n * voxel / 2
    vals = np.zeros((n[2], n[1], n[0]), dtype=np.float64)
    cx = origin[0] + (np.arange(n[0]) + 0.5) * voxel
    cy = origin[1] + (np.arange(n[1]) + 0.5) * voxel
    cz = origin[2] + (np.arange(n[2]) + 0.5) * voxel
    for c, si, di in zip(cloud.centers, s, cloud.density, strict=True):
        rad = cutoff_sigmas * si
        sl = []
        ws = []
        for axis, coords in enumerate((cx, cy, cz)):
            a = max(int(np.floor((c[axis] - rad - origin[axis]) / voxel)), 0)
            b = min(int(np.ceil((c[axis] + rad - origin[axis]) / voxel)) + 1, n[axis])
            sl.append(slice(a, b))
            ws.append(np.exp(-((coords[a:b] - c[axis]) ** 2) / (2 * si * si)))
        vals[sl[2], sl[1], sl[0]] += di * ws[2][:, None, None] * ws[1][None, :, None] * ws[0][None, None, :]
    return Grid(values=vals.astype(np.float32), origin=origin, voxel=float(voxel))


# ---------------------------------------------------------------------------------------------
# Cloud generators


def _cumulus_shape(rng: np.random.Generator, kind: str):
    """A union of spheres with a flat base at z = 0. Returns a list of (centre, radius)."""
    spheres = []
    if kind == "a":  # main dome with cauliflower bumps on its upper half
        main_c, main_r = np.array([0.0, 0.0, 0.4]), 2.8
        spheres.append((main_c, main_r))
        for k in range(6):
            az = 2 * np.pi * k / 6 + rng.uniform(-0.4, 0.4)
            el = rng.uniform(np.radians(15), np.radians(65))
            u = np.array([np.cos(el) * np.cos(az) * 1.25, np.cos(el) * np.sin(az) * 0.8, np.sin(el)])
            spheres.append((main_c + 0.85 * main_r * u, rng.uniform(1.0, 1.6)))
    elif kind == "b":  # wide, two towers
        spheres.append((np.array([-2.2, 0.0, 0.3]), 2.6))
        spheres.append((np.array([2.0, 0.3, 0.5]), 2.8))
        spheres.append((np.array([0.0, -0.2, 0.0]), 2.4))
        for _ in range(4):
            spheres.append((np.array([rng.uniform(-3.5, 3.5), rng.uniform(-1.0, 1.0),
                                      rng.uniform(1.5, 2.8)]), rng.uniform(1.0, 1.6)))
    elif kind == "c":  # tall tower, lumpy
        spheres.append((np.array([0.0, 0.0, 1.0]), 2.4))
        spheres.append((np.array([0.3, 0.2, 3.0]), 1.9))
        spheres.append((np.array([-0.2, -0.1, 4.6]), 1.4))
        for _ in range(6):
            spheres.append((np.array([rng.uniform(-2.2, 2.2), rng.uniform(-1.2, 1.2),
                                      rng.uniform(0.8, 4.2)]), rng.uniform(0.9, 1.5)))
    elif kind == "d":  # a long low ridge along X, its spheres at random heights (training)
        for x in np.linspace(-3.6, 3.6, 4) + rng.uniform(-0.4, 0.4, 4):
            spheres.append((np.array([x, rng.uniform(-0.4, 0.4), rng.uniform(0.2, 0.9)]),
                            rng.uniform(1.6, 2.2)))
        for _ in range(5):
            spheres.append((np.array([rng.uniform(-4.0, 4.0), rng.uniform(-0.8, 0.8),
                                      rng.uniform(1.4, 2.4)]), rng.uniform(0.9, 1.4)))
    elif kind == "e":  # a narrow leaning column of random spheres (training)
        lean = rng.uniform(-0.5, 0.5, 2)
        for k, z in enumerate(np.linspace(0.9, 5.2, 4)):
            xy = lean * z / 5.2 + rng.uniform(-0.3, 0.3, 2)
            spheres.append((np.array([xy[0], xy[1], z]), 2.0 - 0.25 * k + rng.uniform(-0.2, 0.2)))
        for _ in range(5):
            spheres.append((np.array([rng.uniform(-1.8, 1.8), rng.uniform(-1.0, 1.0),
                                      rng.uniform(1.0, 4.8)]), rng.uniform(0.8, 1.3)))
    else:
        raise ValueError(kind)
    return spheres


def _sample_inside(rng, spheres, n, base_z=0.0, base_wobble=0.08):
    cs = np.array([c for c, _ in spheres])
    rs = np.array([r for _, r in spheres])
    lo = (cs - rs[:, None]).min(0)
    hi = (cs + rs[:, None]).max(0)
    lo[2] = max(lo[2], base_z - base_wobble)
    out = []
    while sum(len(o) for o in out) < n:
        p = rng.uniform(lo, hi, size=(8 * n, 3))
        inside = (((p[:, None, :] - cs[None]) ** 2).sum(-1) < rs[None] ** 2).any(1)
        # flat-ish base: a gently wobbling plane
        base = base_z + base_wobble * np.sin(1.3 * p[:, 0]) * np.cos(1.7 * p[:, 1])
        out.append(p[inside & (p[:, 2] > base)])
    return np.concatenate(out)[:n]


def _finish(name, rng, centers, tau_max, description, radius_scale=1.6):
    n = len(centers)
    lo, hi = centers.min(0), centers.max(0)
    # metaball spacing from the occupied volume (a convex-ish estimate via a voxel count)
    h = 0.25
    idx = np.floor((centers - lo) / h).astype(int)
    occupied = len(np.unique(idx, axis=0)) * h**3
    spacing = (occupied / n) ** (1 / 3)
    del hi
    radii = radius_scale * spacing * rng.uniform(0.7, 1.3, size=n)
    dens = rng.uniform(0.8, 1.2, size=n)
    c = Cloud(name, centers, radii, dens, description)
    tau, _ = max_axis_optical_depth(c)
    return Cloud(name, centers.copy(), radii.copy(), dens * (tau_max / tau), description)


_SPECS = {
    "cumulus_a": dict(seed=101, kind="a", tau_max=15.0, desc="main dome + 5 bumps, flat base"),
    "cumulus_b": dict(seed=202, kind="b", tau_max=15.0, desc="wide, two towers, flat base"),
    "cumulus_c": dict(seed=303, kind="c", tau_max=15.0, desc="tall lumpy tower, flat base"),
    "thin": dict(seed=101, kind="a", tau_max=1.5, desc="cumulus_a's shape, 10x thinner"),
    "dense": dict(seed=202, kind="b", tau_max=60.0, desc="cumulus_b's shape, 4x denser"),
    "ridge": dict(seed=404, kind="d", tau_max=15.0, desc="long low ridge along X (training)"),
    "tower": dict(seed=505, kind="e", tau_max=15.0, desc="narrow leaning column (training)"),
}
CLOUD_NAMES = tuple(_SPECS)
CUMULUS = ("cumulus_a", "cumulus_b", "cumulus_c")

_CACHE: dict[tuple, Cloud] = {}


def make_cloud(name: str, n: int = 3000, tau_max: float | None = None) -> Cloud:
    """Build one of the named test clouds (deterministic; memoised in-process)."""
    if name not in _SPECS:
        raise ValueError(f"unknown cloud {name!r}; choose from {CLOUD_NAMES}")
    spec = _SPECS[name]
    tau = spec["tau_max"] if tau_max is None else float(tau_max)
    key = (name, n, tau)
    if key not in _CACHE:
        rng = np.random.default_rng(spec["seed"])
        spheres = _cumulus_shape(rng, spec["kind"])
        centers = _sample_inside(rng, spheres, n)
        _CACHE[key] = _finish(name, rng, centers, tau, spec["desc"])
    return _CACHE[key]


def cloud_summary(cloud: Cloud) -> dict:
    lo, hi = cloud.centers.min(0), cloud.centers.max(0)
    tau, axis = max_axis_optical_depth(cloud)
    return {
        "name": cloud.name, "n": len(cloud), "extent": (hi - lo).round(3).tolist(),
        "radius_min_mean_max": [float(cloud.radii.min()), float(cloud.radii.mean()), float(cloud.radii.max())],
        "density_mean": float(cloud.density.mean()), "max_axis_tau": tau, "max_axis": axis,
        "peak_sigma_t": float(voxelize(cloud).values.max()), "digest": cloud.digest(),
    }


if __name__ == "__main__":
    import json
    import time

    for nm in CLOUD_NAMES:
        t = time.perf_counter()
        cl = make_cloud(nm)
        t1 = time.perf_counter() - t
        g = voxelize(cl)
        t2 = time.perf_counter() - t - t1
        info = cloud_summary(cl)
        info.update(grid=list(g.shape_xyz), voxel=g.voxel, t_make_s=round(t1, 2), t_voxelize_s=round(t2, 2))
        print(json.dumps(info))
