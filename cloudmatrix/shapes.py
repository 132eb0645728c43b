"""Procedural clouds for samples, tests and benchmarks (seeded, deterministic).

Two kinds:

* :class:`CloudField`: an implicit density field, built like the clouds of the paper's figures
  (a skeleton of blobs, displaced by multi-scale "billow" noise for cauliflower turrets, cut flat
  at the base, eroded by finer noise into wisps at the edge), with a time parameter (turrets grow
  and rise, the cloud drifts with the wind, the noise evolves). Sampled on a voxel grid
  (:meth:`CloudField.grid`, e.g. for a VDB) or filled with metaballs (:meth:`CloudField.metaballs`:
  large ones inside, small ones at the edge, mass from the field). Makers: :func:`cumulus_field`,
  :func:`stratocumulus_field`, :func:`cumulonimbus_field`, :func:`cloudscape_field`,
  :func:`plume_field` (smoke).
* Quick metaball sets for tests and benchmarks: :func:`cumulus` (metaballs inside a union of
  spheres), :func:`box`, :func:`column`.

Units: density is the extinction coefficient sigma_t in 1/world unit. NumPy only.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .metaballs import Metaballs

# --------------------------------------------------------------------------- gradient noise

_GRADIENTS = np.array([(1, 1, 0), (-1, 1, 0), (1, -1, 0), (-1, -1, 0), (1, 0, 1), (-1, 0, 1),
                       (1, 0, -1), (-1, 0, -1), (0, 1, 1), (0, -1, 1), (0, 1, -1), (0, -1, -1)],
                      dtype=np.float64)


def _permutation(seed: int) -> np.ndarray:
    """Perlin's hash table for a seed: a permutation of 0..255, doubled (no wrap-around index)."""
    p = np.random.default_rng(seed).permutation(256)
    return np.concatenate([p, p]).astype(np.int64)


def _fade(t):
    return t * t * t * (t * (t * 6.0 - 15.0) + 10.0)


def perlin(points, seed: int = 0) -> np.ndarray:
    """Perlin's improved gradient noise at ``points`` (M, 3): values in about [-1, 1], period 256.

    Ken Perlin, "Improving Noise" (SIGGRAPH 2002): quintic fade, 12 edge gradients."""
    perm = _permutation(seed)
    p = np.asarray(points, dtype=np.float64)
    i0 = np.floor(p).astype(np.int64)
    f = p - i0
    i0 &= 255
    u = _fade(f)
    w = ((1.0 - u[:, 0], u[:, 0]), (1.0 - u[:, 1], u[:, 1]), (1.0 - u[:, 2], u[:, 2]))
    out = np.zeros(len(p))
    for ox in (0, 1):
        hx = perm[i0[:, 0] + ox]
        for oy in (0, 1):
            hxy = perm[hx + i0[:, 1] + oy]
            wxy = w[0][ox] * w[1][oy]
            for oz in (0, 1):
                g = _GRADIENTS[perm[hxy + i0[:, 2] + oz] % 12]
                dot = g[:, 0] * (f[:, 0] - ox) + g[:, 1] * (f[:, 1] - oy) + g[:, 2] * (f[:, 2] - oz)
                out += wxy * w[2][oz] * dot
    return out


def billow(points, seed: int = 0, octaves: int = 4, lacunarity: float = 2.03,
           gain: float = 0.6) -> np.ndarray:
    """Multi-scale "billow" noise: sum of |Perlin| octaves, in [0, 1) (mean about 0.3).

    The absolute value gives rounded bulges between sharp creases: added to a cloud's surface it
    reads as the cauliflower of a cumulus."""
    p = np.asarray(points, dtype=np.float64)
    out, amp, norm = np.zeros(len(p)), 1.0, 0.0
    for o in range(octaves):
        out += amp * np.abs(perlin(p * lacunarity**o, seed + 101 * o))
        norm += amp
        amp *= gain
    return out / norm


def fbm(points, seed: int = 0, octaves: int = 3, lacunarity: float = 2.03,
        gain: float = 0.5) -> np.ndarray:
    """Fractal (signed) Perlin noise in about [-1, 1]."""
    p = np.asarray(points, dtype=np.float64)
    out, amp, norm = np.zeros(len(p)), 1.0, 0.0
    for o in range(octaves):
        out += amp * perlin(p * lacunarity**o, seed + 211 * o)
        norm += amp
        amp *= gain
    return out / norm


def _smoothstep(e0, e1, x):
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


# --------------------------------------------------------------------------- the field

#: CloudField.grid tests blocks of _BLOCK^3 voxels for emptiness before evaluating them
_BLOCK = 4


@dataclass
class Blobs:
    """The skeleton of a cloud: ellipsoids that grow in and rise.

    centers (B, 3), axes (B, 3) semi-axes at full size; birth (B,) time the blob starts to grow,
    grow (B,) time it takes to reach full size (it grows as the square root, like a rising
    thermal); rise (B,) upward speed while it grows (world units per unit time)."""

    centers: np.ndarray
    axes: np.ndarray
    birth: np.ndarray
    grow: np.ndarray
    rise: np.ndarray

    @classmethod
    def still(cls, centers, axes) -> Blobs:
        centers = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
        axes = np.asarray(axes, dtype=np.float64)
        axes = np.broadcast_to(axes.reshape(len(axes), -1), (len(centers), 3)).copy()
        b = len(centers)
        return cls(centers, axes, np.full(b, -1.0), np.ones(b), np.zeros(b))

    def __add__(self, other: Blobs) -> Blobs:
        return Blobs(*(np.concatenate([getattr(self, k), getattr(other, k)])
                       for k in ("centers", "axes", "birth", "grow", "rise")))

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(centres, semi-axes) at time t; blobs not yet born have zero size."""
        age = np.clip((t - self.birth) / self.grow, 0.0, 1.0)
        size = np.sqrt(age)
        rising = np.minimum(np.maximum(t - self.birth, 0.0), self.grow)
        c = self.centers + np.outer(self.rise * (rising - self.grow), (0.0, 0.0, 1.0))
        return c, self.axes * size[:, None]


@dataclass
class CloudField:
    """An implicit cloud: extinction coefficient at points and times.

    density(x, t) = density_scale * profile(s) * erosion, where s is the signed depth (world
    units, > 0 inside) below the surface of the skeleton's smooth union, pushed outward by
    ``turret`` x billow noise (more toward the top: cauliflower), cut by the flat base plane at
    ``base`` (and the top at ``top``, for decks and anvils), and the edge (depth < ``edge``) is
    thinned by ``wisp`` x finer noise into wisps. ``wind`` (3,) moves the whole cloud and its
    noise per unit time; ``churn`` moves the noise upward through the cloud (it boils).
    """

    blobs: Blobs
    seed: int = 0
    density_scale: float = 3.0
    base: float = 0.0
    top: float | None = None
    blend: float = 1.0  # smooth-union radius of the skeleton (world units)
    turret: float = 1.2  # amplitude of the cauliflower displacement (world units)
    turret_scale: float = 3.0  # size of the biggest turrets (world units)
    turret_octaves: int = 4
    edge: float = 0.6  # depth over which density ramps up from the surface
    wisp: float = 0.5  # erosion of the edge by fine noise, 0..1
    wisp_scale: float = 0.7
    base_softness: float = 0.25
    core_power: float = 0.7  # density profile steepness inside (1 = linear ramp to the core)
    wind: np.ndarray = field(default_factory=lambda: np.zeros(3))
    churn: float = 0.0

    def bounds(self, t: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned box (lo, hi) outside which the density is zero at time t."""
        c, a = self.blobs.at(t)
        live = a.max(1) > 0
        pad = self.blend + self.turret + self.edge
        lo = (c[live] - a[live]).min(0) - pad + np.asarray(self.wind) * t
        hi = (c[live] + a[live]).max(0) + pad + np.asarray(self.wind) * t
        lo[2] = max(lo[2], self.base - self.base_softness)
        if self.top is not None:
            hi[2] = min(hi[2], self.top + self.base_softness)
        return lo, hi

    def _skeleton_depth(self, p, t):
        """Smooth-union signed depth (> 0 inside) of the skeleton's ellipsoids; -1e9 far away."""
        c, a = self.blobs.at(t)
        live = a.max(1) > 1e-6
        d = np.full(len(p), 1e9)
        k = self.blend
        reach = self.blend + self.turret * 1.5 + 2.0 * self.edge
        order = np.argsort(p[:, 0], kind="stable")  # each blob then looks at a slab of x only
        xs = p[order, 0]
        for ci, ai in zip(c[live], a[live], strict=True):
            i0, i1 = np.searchsorted(xs, (ci[0] - ai[0] - reach, ci[0] + ai[0] + reach))
            m = order[i0:i1]
            m = m[(np.abs(p[m, 1] - ci[1]) <= ai[1] + reach) & (np.abs(p[m, 2] - ci[2]) <= ai[2] + reach)]
            if not len(m):
                continue
            q = (p[m] - ci) / ai
            di = (np.sqrt(q[:, 0] ** 2 + q[:, 1] ** 2 + q[:, 2] ** 2) - 1.0) * ai.min()
            dm = d[m]
            h = np.clip(0.5 + 0.5 * (dm - di) / k, 0.0, 1.0)  # polynomial smooth minimum
            d[m] = di * h + dm * (1.0 - h) - k * h * (1.0 - h)
        return -d

    def support(self, points, t: float = 0.0, margin: float = 0.0) -> np.ndarray:
        """(M,) bool: points within ``margin`` of where the density can be non-zero (the
        skeleton's depth is a distance bound: it changes by at most the distance moved)."""
        p = np.asarray(points, dtype=np.float64) - np.asarray(self.wind) * t
        reach = self.turret * 1.5 + 2.0 * self.edge
        return self._skeleton_depth(p, t) > -(reach + margin)

    def density(self, points, t: float = 0.0) -> np.ndarray:
        """(M,) extinction coefficient at world points (M, 3) at time t."""
        p = np.asarray(points, dtype=np.float64) - np.asarray(self.wind) * t
        out = np.zeros(len(p))
        for s in range(0, len(p), 1 << 18):  # bounded memory
            out[s : s + (1 << 18)] = self._density(p[s : s + (1 << 18)], t)
        return out

    def _density(self, p, t):
        s0 = self._skeleton_depth(p, t)
        reach = self.turret * 1.5 + 2.0 * self.edge
        # the noise only matters in a band around the skeleton's surface; deeper is solid
        band = (s0 > -reach) & (s0 < reach)
        s = np.where(s0 >= reach, s0, -1.0)
        if band.any():
            s[band] = self._surface(p[band], s0[band], t)
        s = np.minimum(s, (p[:, 2] - self.base) * 2.0)  # the flat base
        if self.top is not None:
            s = np.minimum(s, (self.top - p[:, 2]) * 2.0)
        ramp = _smoothstep(0.0, self.edge, s)
        edge = (s > 0) & (s < 2.0 * self.edge)
        if self.wisp > 0 and edge.any():
            boil = p[edge] - np.array([0.0, 0.0, self.churn * t])
            w = fbm(boil / self.wisp_scale, self.seed + 7, 3) * 0.5 + 0.5
            zone = 1.0 - _smoothstep(0.0, 2.0 * self.edge, s[edge])
            ramp[edge] *= np.clip(1.0 - self.wisp * zone * 1.5 * w, 0.0, 1.0)
        core = np.clip(s0 / max(self.turret_scale, 1e-9), 0.0, 1.0) ** self.core_power
        return self.density_scale * ramp * (0.35 + 0.65 * core)

    def _surface(self, q, s, t):
        """Depth pushed outward by billow noise, more toward the top (cauliflower turrets)."""
        height = np.clip((q[:, 2] - self.base) / max(self.turret_scale * 2.0, 1e-9), 0.0, 1.0)
        boil = q - np.array([0.0, 0.0, self.churn * t])
        n = billow(boil / self.turret_scale, self.seed, self.turret_octaves)
        return s + self.turret * (0.35 + 0.65 * height) * (n - 0.3) * 2.0

    def grid(self, voxel: float, t: float = 0.0, lo=None, hi=None):
        """The field at voxel centres: (values (nx, ny, nz) float32 indexed [x, y, z], origin (3,)).

        Voxel (i, j, k) is centred at ``origin + (i, j, k) * voxel`` (origin = the first voxel's
        centre). ``lo``, ``hi``: the box to cover (default :meth:`bounds` at t)."""
        blo, bhi = self.bounds(t)
        lo = blo if lo is None else np.asarray(lo, dtype=np.float64)
        hi = bhi if hi is None else np.asarray(hi, dtype=np.float64)
        n = np.maximum(np.ceil((hi - lo) / voxel).astype(np.int64), 1)
        origin = lo + 0.5 * voxel
        # blocks of B^3 voxels tested at their centres first: most of the box is empty sky
        nb = -(-n // _BLOCK)
        centres = [origin[a] + (np.arange(nb[a]) * _BLOCK + (_BLOCK - 1) / 2) * voxel
                   for a in range(3)]
        cpts = np.stack(np.meshgrid(*centres, indexing="ij"), -1).reshape(-1, 3)
        near = self.support(cpts, t, margin=_BLOCK * voxel * np.sqrt(3) / 2).reshape(tuple(nb))
        axes = [origin[a] + np.arange(n[a]) * voxel for a in range(3)]
        idx = np.stack(np.meshgrid(*(np.arange(k) for k in n), indexing="ij"), -1).reshape(-1, 3)
        keep = near[tuple((idx // _BLOCK).T)]
        pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)[keep]
        values = np.zeros(int(np.prod(n)))
        values[keep] = self.density(pts, t)
        return values.reshape(tuple(n)).astype(np.float32), origin

    def metaballs(self, n: int, t: float = 0.0, *, voxel: float | None = None,
                  albedo: float = 0.99) -> Metaballs:
        """About ``n`` metaballs that reproduce the field (see :func:`fill_grid`)."""
        lo, hi = self.bounds(t)
        if voxel is None:  # about half a million voxels
            voxel = float(np.prod(hi - lo) / 5e5) ** (1 / 3)
        values, origin = self.grid(voxel, t)
        return fill_grid(values, origin, voxel, n, albedo=albedo)


# --------------------------------------------------------------------------- metaball fill

#: sum over a cubic lattice (spacing h) of Gaussians exp(-d^2 / (2 s^2)) with s = h / 2:
#: (2 pi)^(3/2) s^3 / h^3, exact to 0.7 % (Poisson summation)
LATTICE_SUM = (2.0 * np.pi) ** 1.5 / 8.0


def _sample(values, origin, voxel, pts):
    """Trilinear interpolation of a voxel grid at world points; 0 outside."""
    u = (pts - origin) / voxel
    i0 = np.floor(u).astype(np.int64)
    f = u - i0
    shape = np.array(values.shape)
    out = np.zeros(len(pts))
    for corner in range(8):
        o = np.array([(corner >> a) & 1 for a in range(3)])
        idx = i0 + o
        ok = np.all((idx >= 0) & (idx < shape), axis=1)
        w = np.prod(np.where(o == 1, f, 1.0 - f), axis=1)
        out[ok] += w[ok] * values[idx[ok, 0], idx[ok, 1], idx[ok, 2]]
    return out


def _two_level(values, origin, voxel, h, inner=0.4, floor=0.02):
    """Big metaballs (spacing 2h) where a cell and its neighbours are dense, eight small ones
    (spacing h) per cell elsewhere. Returns (centres, radii, peak densities)."""
    vmax = float(values.max())
    lo = origin - 0.5 * voxel
    hi = lo + np.array(values.shape) * voxel
    big = 2.0 * h
    axes = [np.arange(lo[a] + big / 2, hi[a], big) for a in range(3)]
    cells = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    offs = np.array([[(c >> a) & 1 for a in range(3)] for c in range(8)]) - 0.5  # +-1/2
    probes = cells[:, None, :] + offs[None] * big * 0.9  # near the cell's corners
    dense = _sample(values, origin, voxel, probes.reshape(-1, 3)).reshape(len(cells), 8)
    interior = dense.min(1) >= inner * vmax
    touched = dense.max(1) >= floor * vmax
    c_big = cells[interior]
    small = (cells[touched & ~interior][:, None, :] + offs[None] * h).reshape(-1, 3)
    rho_big = _sample(values, origin, voxel, c_big)
    rho_small = _sample(values, origin, voxel, small)
    # subtract what the big metaballs already put at the small ones' centres (their tails)
    if len(c_big) and len(small):
        rho_small = rho_small - _lattice_field(c_big, rho_big / LATTICE_SUM, big, small, lo)
    keep = rho_small > floor * vmax
    small, rho_small = small[keep], rho_small[keep]
    centers = np.concatenate([c_big, small])
    radii = np.concatenate([np.full(len(c_big), big), np.full(len(small), h)])
    peak = np.concatenate([rho_big, rho_small]) / LATTICE_SUM
    return centers, radii, peak


def _lattice_field(centers, peaks, spacing, pts, lo):
    """Field at ``pts`` of Gaussians (s = spacing / 2) at lattice nodes ``centers`` (spacing apart,
    anchored at lo + spacing / 2), summed over the 5 x 5 x 5 nodes around each point."""
    key = np.round((centers - lo - spacing / 2) / spacing).astype(np.int64)
    dims = key.max(0) + 5
    lut = np.zeros(tuple(dims + 4))
    lut[tuple((key + 2).T)] = peaks
    base = np.round((pts - lo - spacing / 2) / spacing).astype(np.int64) + 2
    s2 = 2.0 * (spacing / 2) ** 2
    out = np.zeros(len(pts))
    for dx in range(-2, 3):
        for dy in range(-2, 3):
            for dz in range(-2, 3):
                idx = base + (dx, dy, dz)
                ok = np.all((idx >= 0) & (idx < lut.shape), axis=1)
                node = lo + spacing / 2 + (idx[ok] - 2) * spacing
                d2 = ((pts[ok] - node) ** 2).sum(1)
                out[ok] += lut[idx[ok, 0], idx[ok, 1], idx[ok, 2]] * np.exp(-d2 / s2)
    return out


def fill_grid(values, origin, voxel: float, n: int, *, albedo: float = 0.99) -> Metaballs:
    """About ``n`` metaballs (within ~10 %) reproducing a density grid (indexed [x, y, z],
    voxel centres at ``origin + ijk * voxel``; extinction per world unit).

    Two levels on one lattice: where a cell of the coarse lattice is dense at all its corners
    (deep inside, hidden), one metaball of radius 2h; elsewhere (the edge, where the eye sees
    detail) up to eight of radius h. Each metaball's peak density is the field at its centre over
    the lattice sum of its level, so the metaballs' summed field matches the grid (the small ones
    take off the big ones' tails), then all are scaled to the grid's total mass (a few percent
    that point samples miss). h is found by bisection on the count."""
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 3 or not np.isfinite(values).all() or values.max() <= 0:
        raise ValueError("fill_grid: values must be a finite 3D grid with some density > 0")
    if n < 1:
        raise ValueError(f"fill_grid: n = {n}: must be >= 1")
    filled = float((values > 0.02 * values.max()).sum()) * voxel**3
    h_lo, h_hi = voxel * 0.5, max(2.0 * (filled / n) ** (1 / 3), voxel) * 4.0
    best = None
    for _ in range(24):
        h = np.sqrt(h_lo * h_hi)
        res = _two_level(values, origin, voxel, h)
        count = len(res[0])
        if best is None or abs(count - n) < abs(len(best[0]) - n):
            best = res
        if abs(count - n) <= 0.03 * n:
            break
        h_lo, h_hi = (h, h_hi) if count > n else (h_lo, h)
    centers, radii, peak = best
    if not len(centers):
        raise ValueError("fill_grid: the grid gives no metaball (too thin for the lattice)")
    peak = np.maximum(peak, 0.0)
    # point samples miss a little (wisps under the floor, curvature): rescale to the grid's mass
    mass = float((peak * (2.0 * np.pi) ** 1.5 * (radii / 2) ** 3).sum())
    peak *= float(values.sum()) * voxel**3 / max(mass, 1e-30)
    return Metaballs(centers, radii, density=peak, albedo=albedo)


def splat(metaballs: Metaballs, voxel: float, *, pad_sigmas: float = 3.0, cutoff: float = 3.0):
    """The metaballs' own Gaussian field on a voxel grid: (values [x, y, z] float32, origin of
    the first voxel's centre). What CloudMatrix draws, as a volume (e.g. for a path tracer)."""
    s = metaballs.sigma
    lo = (metaballs.centers - pad_sigmas * s[:, None]).min(0)
    hi = (metaballs.centers + pad_sigmas * s[:, None]).max(0)
    n = np.maximum(np.ceil((hi - lo) / voxel).astype(np.int64), 1)
    origin = lo + 0.5 * voxel
    vals = np.zeros(tuple(n))
    for c, si, di in zip(metaballs.centers, s, metaballs.density, strict=True):
        sl, ws = [], []
        for a in range(3):
            i0 = max(int(np.floor((c[a] - cutoff * si - origin[a]) / voxel)), 0)
            i1 = min(int(np.ceil((c[a] + cutoff * si - origin[a]) / voxel)) + 1, n[a])
            x = origin[a] + np.arange(i0, i1) * voxel
            sl.append(slice(i0, i1))
            ws.append(np.exp(-((x - c[a]) ** 2) / (2 * si * si)))
        vals[sl[0], sl[1], sl[2]] += di * ws[0][:, None, None] * ws[1][None, :, None] * ws[2]
    return vals.astype(np.float32), origin


# --------------------------------------------------------------------------- cloud makers


def _cauliflower(rng, parents_c, parents_r, levels, per, shrink, up=0.55, spread=0.8):
    """Child blobs on the upper surfaces of parents, ``levels`` deep (cumulus turrets)."""
    cs, rs = [parents_c], [parents_r]
    pc, pr = parents_c, parents_r
    for _ in range(levels):
        d = rng.normal(size=(len(pc), per, 3))
        d[..., 2] = np.abs(d[..., 2]) + up
        d /= np.linalg.norm(d, axis=2, keepdims=True)
        kc = pc[:, None, :] + d * (pr[:, None, None] * spread)
        kr = pr[:, None] * rng.uniform(shrink * 0.8, shrink * 1.2, (len(pc), per))
        pc, pr = kc.reshape(-1, 3), kr.ravel()
        cs.append(pc)
        rs.append(pr)
    return np.concatenate(cs), np.concatenate(rs)


def cumulus_field(*, seed: int = 0, width: float = 24.0, height: float = 9.0,
                  density: float = 4.0, growth: float = 0.0, wind=(0.0, 0.0, 0.0),
                  wisp: float = 0.5) -> CloudField:
    """A cumulus ``width`` across (x), about ``height`` tall, flat base at z = 0: a row of body
    blobs with two generations of turrets on top.

    growth > 0: the turrets are born one after another over about [-0.8, 0.6] x growth (time
    units; the big ones first, then the small ones on them), each growing for growth / 2 and
    rising as it grows (an evolving cumulus: at t = 0 most big turrets are up, the small ones come
    later). growth = 0: fully grown at every t."""
    rng = np.random.default_rng(seed)
    n_body = max(3, int(round(width / height * 1.6)))
    bx = np.linspace(-0.5, 0.5, n_body) * (width - 0.9 * height)
    bx += rng.uniform(-0.08, 0.08, n_body) * height
    by = rng.uniform(-0.1, 0.1, n_body) * width
    dome = 1.0 - (bx / (0.5 * width)) ** 2  # taller in the middle: a dome, not a loaf
    br = height * (0.26 + 0.22 * dome) * rng.uniform(0.92, 1.08, n_body)
    bz = br * 0.75 + rng.uniform(-0.03, 0.03, n_body) * height
    c, r = _cauliflower(rng, np.stack([bx, by, bz], 1), br, 2, 3, 0.58, up=1.0)
    turrets = np.arange(len(r)) >= n_body
    axes = np.stack([r, r, r], 1)
    axes[:n_body, :2] *= 1.3  # a wide body
    blobs = Blobs.still(c, axes)
    if growth > 0:  # big turrets first, then the small ones on them
        gen2 = np.arange(len(r)) >= len(r) - n_body * 9
        start = np.where(gen2, -0.3, -0.8) * growth
        blobs.birth[turrets] = (start + rng.uniform(0.0, 0.9 * growth, len(r)))[turrets]
        blobs.grow[turrets] = growth / 2
        blobs.rise[turrets] = r[turrets] / (growth / 2) * 0.6
    return CloudField(blobs, seed=seed, density_scale=density, blend=0.12 * height,
                      turret=0.14 * height, turret_scale=0.25 * height, edge=0.035 * height,
                      wisp=wisp, wisp_scale=0.08 * height, wind=np.asarray(wind, float),
                      churn=0.05 * height if growth > 0 else 0.0)


def stratocumulus_field(*, seed: int = 0, size=(60.0, 40.0), thickness: float = 3.0,
                        base: float = 0.0, cell: float = 6.0, cover: float = 0.8,
                        density: float = 2.0) -> CloudField:
    """A deck of stratocumulus: a layer ``thickness`` thick over ``size`` (x, y) made of rounded
    cells about ``cell`` across, ``cover`` of the sky covered, gaps between some cells."""
    rng = np.random.default_rng(seed)
    nx, ny = (int(np.ceil(s / cell)) for s in size)
    gx, gy = np.meshgrid((np.arange(nx) + 0.5) / nx - 0.5, (np.arange(ny) + 0.5) / ny - 0.5,
                         indexing="ij")
    xy = np.stack([gx.ravel() * size[0], gy.ravel() * size[1]], 1)
    xy += rng.uniform(-0.3, 0.3, xy.shape) * cell
    xy = xy[rng.random(len(xy)) < cover]
    z = base + thickness * rng.uniform(0.45, 0.6, len(xy))
    axes = np.stack([np.full(len(xy), 0.6 * cell), np.full(len(xy), 0.6 * cell),
                     np.full(len(xy), 0.5 * thickness)], 1) * rng.uniform(0.8, 1.15, (len(xy), 1))
    return CloudField(Blobs.still(np.column_stack([xy, z]), axes), seed=seed,
                      density_scale=density, base=base, top=base + thickness * 1.15,
                      blend=0.25 * cell, turret=0.3 * thickness, turret_scale=0.35 * cell,
                      turret_octaves=3, edge=0.25 * thickness, wisp=0.6, wisp_scale=0.5 * thickness,
                      base_softness=0.2 * thickness, core_power=0.5)


def cumulonimbus_field(*, seed: int = 0, height: float = 40.0, base_width: float = 22.0,
                       anvil_width: float = 50.0, density: float = 4.0) -> CloudField:
    """A towering cumulonimbus: a broad base, a tower of stacked, turreted blobs ``height`` tall,
    an overshooting top, and an anvil spreading downwind (+x) under the tropopause (a flat cut
    just above ``height``)."""
    rng = np.random.default_rng(seed)
    levels = 7
    z = np.linspace(0.1, 0.72, levels) * height
    r = np.linspace(0.62, 0.36, levels) * base_width * rng.uniform(0.9, 1.1, levels)
    x = np.cumsum(rng.uniform(0.0, 0.03, levels)) * height
    tower_c = np.stack([x, rng.uniform(-0.04, 0.04, levels) * base_width, z], 1)
    c, rr = _cauliflower(rng, tower_c, r, 1, 5, 0.5, up=0.0, spread=0.85)
    axes = np.stack([rr, rr, rr], 1)
    anvil_n = 7
    u = np.linspace(0.0, 1.0, anvil_n)
    ax = x[-1] + u * anvil_width * 0.75
    anvil_c = np.stack([ax, rng.uniform(-0.05, 0.05, anvil_n) * anvil_width,
                        (0.84 + 0.08 * u) * height], 1)
    anvil_a = np.stack([np.full(anvil_n, 0.2 * anvil_width), (0.16 + 0.24 * u) * anvil_width,
                        (0.16 - 0.11 * u) * height], 1)  # flaring out, thinning downwind
    over_c, over_a = np.array([[x[-1], 0.0, 0.93 * height]]), np.full((1, 3), 0.16 * base_width)
    blobs = Blobs.still(c, axes) + Blobs.still(anvil_c, anvil_a) + Blobs.still(over_c, over_a)
    return CloudField(blobs, seed=seed, density_scale=density, top=height * 1.02,
                      blend=0.06 * height, turret=0.05 * height, turret_scale=0.1 * height,
                      edge=0.025 * height, wisp=0.6, wisp_scale=0.03 * height,
                      base_softness=0.01 * height)


def plume_field(*, seed: int = 0, height: float = 10.0, radius: float = 0.5,
                spread: float = 0.3, bend: float = 3.0, density: float = 1.5,
                rise: float = 0.5) -> CloudField:
    """A smoke plume rising from a source of ``radius`` at the origin: it widens by ``spread``
    per unit of height, bends ``bend`` units downwind (+x) at the top, and its billows rise
    through it at ``rise`` units per time unit; strong erosion tears its edge into wisps."""
    rng = np.random.default_rng(seed)
    k = 16
    z = np.linspace(0.0, 1.0, k) ** 1.3 * height
    r = radius + spread * z
    x = bend * (z / height) ** 2 + rng.normal(0.0, 0.15, k) * r
    y = rng.normal(0.0, 0.15, k) * r
    blobs = Blobs.still(np.stack([x, y, z], 1), np.stack([r, r, 0.9 * r], 1))
    return CloudField(blobs, seed=seed, density_scale=density, base=0.0, blend=0.6 * radius,
                      turret=0.5 * radius + 0.12 * spread * height, turret_scale=2.0 * radius,
                      turret_octaves=3, edge=1.2 * radius, wisp=0.95, wisp_scale=0.8 * radius,
                      base_softness=0.1, core_power=0.4, churn=rise)


@dataclass
class Cloudscape:
    """Several fields side by side: ``fields`` with their ``offsets`` (world units)."""

    fields: list
    offsets: np.ndarray

    def bounds(self, t: float = 0.0):
        los, his = zip(*(f.bounds(t) for f in self.fields), strict=True)
        return (np.min(np.asarray(los) + self.offsets, 0),
                np.max(np.asarray(his) + self.offsets, 0))

    def density(self, points, t: float = 0.0) -> np.ndarray:
        p = np.asarray(points, dtype=np.float64)
        out = np.zeros(len(p))
        for f, o in zip(self.fields, self.offsets, strict=True):
            lo, hi = f.bounds(t)
            inside = np.all((p >= lo + o) & (p <= hi + o), axis=1)
            if inside.any():
                out[inside] += f.density(p[inside] - o, t)
        return out

    def support(self, points, t: float = 0.0, margin: float = 0.0) -> np.ndarray:
        p = np.asarray(points, dtype=np.float64)
        out = np.zeros(len(p), bool)
        for f, o in zip(self.fields, self.offsets, strict=True):
            lo, hi = f.bounds(t)
            inside = np.all((p >= lo + o - margin) & (p <= hi + o + margin), axis=1)
            if inside.any():
                out[inside] |= f.support(p[inside] - o, t, margin)
        return out

    grid = CloudField.grid
    metaballs = CloudField.metaballs


def cloudscape_field(placements, *, density: float = 2.5) -> Cloudscape:
    """Cumulus clouds at ``placements``: rows of (x, y, z, size factor, seed); a cloud of size
    factor 1 is 22 units wide and 7 tall."""
    fields, offsets = [], []
    for x, y, z, s, seed in placements:
        fields.append(cumulus_field(seed=int(seed), width=22.0 * s, height=7.0 * s,
                                    density=density))
        offsets.append((x, y, z))
    return Cloudscape(fields, np.asarray(offsets, dtype=np.float64))


# --------------------------------------------------------------------------- quick metaball sets


def _bumps(rng, n_bumps, width, height):
    """Cumulus-like union of spheres: a flat base row and smaller towers on top."""
    cx = rng.uniform(-0.5, 0.5, n_bumps) * width
    cy = rng.uniform(-0.25, 0.25, n_bumps) * width
    rad = rng.uniform(0.25, 0.45, n_bumps) * height * 1.4
    cz = rad * rng.uniform(0.2, 0.8, n_bumps)
    return np.stack([cx, cy, cz], axis=1), rad


def cumulus(n=24_000, *, seed=0, width=None, height=None, radius=0.35, spread=0.3,
            n_bumps=9, extinction=0.4, albedo=0.99) -> Metaballs:
    """A cumulus: metaballs inside a union of spheres with a flat base at z = 0 (quick; for tests
    and benchmarks; :func:`cumulus_field` looks like a cloud).

    radius: mean metaball radius (world units), varied by +-``spread``. By default the cloud
    grows with n so that neighbours stay about one radius apart (24 000 metaballs of radius 0.35
    make a cloud about 24 units wide), as in a metaball model built by marching cubes.
    """
    if width is None:
        width = 24.0 * (n / 24_000) ** (1 / 3) * radius / 0.35
    if height is None:
        height = 0.35 * width
    rng = np.random.default_rng(seed)
    bc, br = _bumps(rng, n_bumps, width, height)
    lo = (bc - br[:, None]).min(axis=0)
    hi = (bc + br[:, None]).max(axis=0)
    lo[2] = 0.0
    pts = np.zeros((0, 3))
    while len(pts) < n:
        cand = rng.uniform(lo, hi, size=(4 * n, 3))
        d2 = ((cand[:, None, :] - bc[None]) ** 2).sum(-1) / br[None] ** 2
        pts = np.concatenate([pts, cand[(d2 <= 1.0).any(axis=1)]])
    pts = pts[:n]
    radii = radius * rng.uniform(1 - spread, 1 + spread, n)
    return Metaballs(pts, radii, extinction=extinction, albedo=albedo)


def box(n, size=(4.0, 4.0, 4.0), *, seed=0, radius=0.3, extinction=0.4, albedo=0.99):
    """Uniformly random metaballs inside an axis-aligned box centred at the origin."""
    rng = np.random.default_rng(seed)
    half = 0.5 * np.asarray(size, dtype=np.float64)
    pts = rng.uniform(-half, half, size=(n, 3))
    radii = radius * rng.uniform(0.7, 1.3, n)
    return Metaballs(pts, radii, extinction=extinction, albedo=albedo)


def column(n, *, spacing=0.5, radius=0.5, axis=2, extinction=0.4, albedo=0.99):
    """A straight column of equal metaballs along ``axis``, starting at the origin."""
    pts = np.zeros((n, 3))
    pts[:, axis] = np.arange(n) * spacing
    return Metaballs(pts, np.full(n, radius), extinction=extinction, albedo=albedo)
