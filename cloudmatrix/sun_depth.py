"""The optical depth toward a sun at each metaball, from an additive recording matrix.

docs/evaluation.md item 16 ("The kernel, built"; row 11 the measure). A second matrix across the
sun, in the first pass's own processing order, that *adds* optical depth instead of blending
transmittances: each metaball, nearest the sun first, reads the depth at its centre by a
bilinear point sample (four elements) and its slope as the difference of two such reads half an
element either side (continuous where a centre crosses an element's edge: item 17b), then
writes its own Gaussian column ``tau0 exp(-d^2 / 2 sigma^2)`` over its stencil out to
:data:`REACH` sigma, its mass kept. To the read go the metaball's own half column tau0 / 2 and the depth of its neighbours at its own depth
that the soft order hides from it (:func:`cloudmatrix.own_layer.hidden_depth`).

The soft order carries over exactly because depths add: an element keeps the writes a reader at
depth z has not yet fully seen as ``sum_k val_k exp(-(z - z_k) / h)`` and the reader sees the
total less that. The decay is factored out of the elements, ``exp(-(z - z_ref) / h) sum_k val_k
exp((z_k - z_ref) / h)``, so a metaball pays one exp, not one per element; the sums are rescaled
when z passes z_ref by :data:`RESCALE` h.

The write is separable (the compiled loop pays three exps per axis, its Gaussian's ratio between
neighbouring elements a geometric sequence) and each axis's weight is the
Gaussian less its value at the stencil's edge, so an element entering or leaving a stencil as a
metaball moves does so at weight 0 (the depth is continuous in the sun's direction).

The shipped first pass calls it for each directional sun when the multiple-scattering solve is
on (``LightPart.sun_depth``; its own-layer pass's hidden depth handed over, not found twice), and
the per-point terms take the sun's beam and forward peak from it (docs/evaluation.md item 17).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import kernels
from .first_pass import ORDER_SOFTNESS, _element_size, default_pixel_size
from .layout import MAX_ELEMENTS, MAX_FOOTPRINT, Layout, _project, light_basis, make_layout
from .lights import DirectionalLight
from .metaballs import Metaballs
from .optics import peak_optical_depth
from .own_layer import hidden_depth

#: the Gaussian write's half-width in sigma (1.5 footprint radii: item 16 row 11; at the
#: footprint, 2 sigma, its edge puts steps into the slope)
REACH = 3.0
#: sigma in depth-matrix elements is kept within these (the sweep's footprint cap; below half an
#: element the write is a point, its mass kept)
SIGMA_MIN, SIGMA_MAX = 0.5, 0.5 * MAX_FOOTPRINT
#: the factored decay's sums are rescaled when the depth passes z_ref by this many soft depths
#: (exp(300) ~ 2e130, well inside float64)
RESCALE = 300.0


@dataclass
class SunDepth:
    """Per metaball (input order): ``tau`` (N,) the optical depth from its centre toward the sun;
    ``across`` (N, 2) its gradient across the sun, d tau / d(u, v) in 1 / world units, (u, v)
    the rows of ``axes`` (2, 3), the layout's basis (:func:`cloudmatrix.layout.light_basis`)."""

    tau: np.ndarray
    across: np.ndarray
    axes: np.ndarray

    @property
    def gradient(self) -> np.ndarray:
        """(N, 3) the gradient across the sun as a world vector (no component along it)."""
        return self.across @ self.axes


def sun_depth(metaballs: Metaballs, light: DirectionalLight, layout: Layout | None = None, *,
              pixel_size: float | None = None, scale: float = 1.0,
              order_softness: float = ORDER_SOFTNESS, hidden: np.ndarray | None = None,
              coarsen: float = 1.0) -> SunDepth:
    """The depth toward ``light`` at every metaball and its gradient across the light.

    layout: the sun's layout of a first pass (``FirstPassResult.parts[i].layout``): its order,
    depths, element size and soft depth are used; None builds it as :func:`first_pass` does from
    ``pixel_size``, ``scale`` and ``order_softness``. hidden: :func:`own_layer.hidden_depth`
    along the light at the layout's soft depth (not as shown), if the caller has it. coarsen:
    the depth matrix's element in the layout's elements (1: the same).
    """
    if not isinstance(metaballs, Metaballs):
        raise ValueError(f"metaballs: expected cloudmatrix.Metaballs, got {type(metaballs).__name__}")
    if not isinstance(light, DirectionalLight):
        raise ValueError(f"light: expected a DirectionalLight (a point light's cube map is not "
                         f"built), got {type(light).__name__}")
    if not (np.isfinite(coarsen) and coarsen > 0):
        raise ValueError(f"coarsen = {coarsen}: must be > 0")
    n = len(metaballs)
    u, v = light_basis(light.direction)
    axes = np.stack([u, v])
    if n == 0:
        return SunDepth(np.zeros(0), np.zeros((0, 2)), axes)
    if layout is None:
        layout = _sun_layout(metaballs, light, pixel_size, scale, order_softness)
    _check_layout(layout, metaballs, light)
    tau0 = peak_optical_depth(metaballs.density, metaballs.radii)
    read = _matrix_depth(metaballs.centers, layout, u, v, tau0, layout.element_size * coarsen)
    tau = read[:, 0] + 0.5 * tau0
    if hidden is None and layout.soft_depth > 0:
        hidden = hidden_depth(metaballs.centers, metaballs.radii, tau0, light.direction,
                              layout.soft_depth)
    if hidden is not None:
        hidden = np.asarray(hidden, np.float64)
        if hidden.shape != (n,):
            raise ValueError(f"hidden: expected shape ({n},), got {hidden.shape}")
        tau = tau + hidden
    return SunDepth(tau, read[:, 1:] / (layout.element_size * coarsen), axes)


def _check_layout(layout, metaballs, light) -> None:
    """A layout of this cloud (its count) and this sun (its depths along the light)."""
    n = len(metaballs)
    if len(layout.order) != n:
        raise ValueError(f"layout: made for {len(layout.order)} metaballs, not {n}")
    depth = _project(metaballs.centers, light.direction)
    tol = 1e-9 * max(float(np.abs(depth).max()), 1.0)
    if np.shape(layout.distance) != (n,) or np.abs(layout.distance - depth).max() > tol:
        raise ValueError("layout: not this sun's (its depths are not along the light's "
                         "direction: another light, or a point light's cube map)")


def _sun_layout(metaballs, light, pixel_size, scale, order_softness) -> Layout:
    """The sun's layout as :func:`first_pass` builds it (no ring: the depth reads none)."""
    if pixel_size is None:
        pixel_size = default_pixel_size(metaballs)
    for name, value in (("pixel_size", pixel_size), ("scale", scale)):
        if not (np.isfinite(value) and value > 0):
            raise ValueError(f"{name} = {value}: must be > 0")
    if not (np.isfinite(order_softness) and order_softness >= 0):
        raise ValueError(f"order_softness = {order_softness}: must be >= 0")
    soft = order_softness * float(np.median(metaballs.radii))
    return make_layout(metaballs.centers, metaballs.radii, light,
                       _element_size(light, metaballs, pixel_size, scale), 0.0, soft)


def _matrix_depth(centers, layout, u, v, tau0, elem) -> np.ndarray:
    """(N, 3): the depth matrix's read at each centre, its slope along x and y in elements."""
    sig = np.clip(0.5 * layout.radius_elements * layout.element_size / elem, SIGMA_MIN, SIGMA_MAX)
    pad = REACH * float(sig.max()) + 3.0
    x = _project(centers, u) / elem  # no BLAS: its threads spin beside the sky's worker
    y = _project(centers, v) / elem
    x, y = x - x.min() + pad, y - y.min() + pad
    shape = (int(x.max() + pad) + 2, int(y.max() + pad) + 2)
    if shape[0] * shape[1] > MAX_ELEMENTS:
        raise ValueError(f"depth matrix would be {shape[0]} x {shape[1]} elements (element "
                         f"{elem:.4g}); raise pixel_size, lower scale or coarsen")
    h = layout.soft_depth
    args = (x, y, np.asarray(layout.distance, np.float64), np.asarray(layout.order, np.int64),
            np.asarray(tau0, np.float64), sig, 1.0 / h if h > 0 else 0.0)
    out = np.zeros((len(x), 3))
    loop = kernels.compiled(_depth_loop) if kernels.active() == "numba" else None
    if loop is None:
        _depth_numpy(*args, shape, out)
    else:
        side = np.empty(int(2.0 * REACH * sig.max()) + 4)
        loop(*args, REACH, RESCALE, np.zeros((*shape, 2)), side, side.copy(), out)
    return out


def _bilinear(m, rec, seen, px, py) -> float:
    """The bilinear read of the seen depth (``m - seen rec``) at the point (px, py)."""
    a, b = int(px), int(py)
    fx, fy = px - a, py - b
    s0 = m[a, b] - seen * rec[a, b]
    s1 = m[a + 1, b] - seen * rec[a + 1, b]
    s2 = m[a, b + 1] - seen * rec[a, b + 1]
    s3 = m[a + 1, b + 1] - seen * rec[a + 1, b + 1]
    return ((1 - fx) * (1 - fy) * s0 + fx * (1 - fy) * s1 + (1 - fx) * fy * s2
            + fx * fy * s3)


def _read(m, rec, seen, px, py, out_row) -> None:
    """The depth at a centre and its x / y slope: the bilinear read there, the slope the
    difference of the bilinear reads half an element either side. That is the bilinear slope
    box-filtered over one element: continuous as the centre crosses an element's edge (the
    bilinear slope itself is constant within an element and jumps there, which a turning sun
    shows as popping; docs/evaluation.md item 17b)."""
    out_row[0] = _bilinear(m, rec, seen, px, py)
    out_row[1] = -_bilinear(m, rec, seen, px - 0.5, py) + _bilinear(m, rec, seen, px + 0.5, py)
    out_row[2] = -_bilinear(m, rec, seen, px, py - 0.5) + _bilinear(m, rec, seen, px, py + 0.5)


def _depth_loop(x, y, z, order, tau0, sig, inv_h, reach, rescale, mr, ex, ey, out):
    """The compiled sweep: per metaball in ``order`` the read (``out[i]``), then the write.
    ``mr`` (rows, cols, 2): per element the sum of every write (``m``, :func:`_bilinear`) and
    the writes' factored soft-order sums (``rec``; none with ``inv_h`` 0) side by side, so a
    write's two adds and a read's two loads share a cache line (0.89x of two matrices)."""
    z_ref = z[order[0]]
    for ii in range(order.shape[0]):
        i = order[ii]
        if inv_h > 0.0 and (z[i] - z_ref) * inv_h > rescale:
            f = math.exp((z_ref - z[i]) * inv_h)
            for ea in range(mr.shape[0]):
                for eb in range(mr.shape[1]):
                    mr[ea, eb, 1] *= f
            z_ref = z[i]
        seen = math.exp((z_ref - z[i]) * inv_h) if inv_h > 0.0 else 0.0
        for k in range(5):  # the centre, then x -/+ 1/2, then y -/+ 1/2 (see _read)
            px = x[i] + (0.5 if k == 2 else -0.5 if k == 1 else 0.0)
            py = y[i] + (0.5 if k == 4 else -0.5 if k == 3 else 0.0)
            a, b = int(px), int(py)
            fx, fy = px - a, py - b
            s0 = mr[a, b, 0] - seen * mr[a, b, 1]
            s1 = mr[a + 1, b, 0] - seen * mr[a + 1, b, 1]
            s2 = mr[a, b + 1, 0] - seen * mr[a, b + 1, 1]
            s3 = mr[a + 1, b + 1, 0] - seen * mr[a + 1, b + 1, 1]
            val = ((1 - fx) * (1 - fy) * s0 + fx * (1 - fy) * s1 + (1 - fx) * fy * s2
                   + fx * fy * s3)
            if k == 0:
                out[i, 0] = val
            elif k % 2 == 1:
                out[i, (k + 1) // 2] = -val
            else:
                out[i, k // 2] += val
        s = sig[i]
        rr = reach * s
        inv = 1.0 / (2.0 * s * s)
        edge = math.exp(-reach * reach * 0.5)
        a0, a1 = int(x[i] - rr), int(x[i] + rr) + 1
        b0, b1 = int(y[i] - rr), int(y[i] + rr) + 1
        step = math.exp(-2.0 * inv)
        sa = sb = 0.0
        # Each axis's weights max(exp(-d^2 inv) - edge, 0) at d = d0, d0 + 1, ...: three exps,
        # not one an element. The Gaussian at d + 1 is its value at d times a ratio that is
        # itself multiplied by exp(-2 inv) each element (within ~5e-15 of an exp per element
        # on a 20-element stencil, the NumPy path's; the cold frame's depth matrix 0.64x).
        for axis in range(2):
            w, d, count = (ex, a0 - x[i], a1 - a0 + 1) if axis == 0 else (ey, b0 - y[i],
                                                                          b1 - b0 + 1)
            g, ratio, total = math.exp(-d * d * inv), math.exp(-(2.0 * d + 1.0) * inv), 0.0
            for k in range(count):
                value = max(g - edge, 0.0)
                w[k] = value
                total += value
                g *= ratio
                ratio *= step
            if axis == 0:
                sa = total
            else:
                sb = total
        scale = tau0[i] * 2.0 * math.pi * s * s / max(sa * sb, 1e-300)
        back = 1.0 / seen if inv_h > 0.0 else 0.0
        for ea in range(a0, a1 + 1):
            wa = scale * ex[ea - a0]
            if wa == 0.0:
                continue
            row = mr[ea]
            for eb in range(b0, b1 + 1):
                val = wa * ey[eb - b0]
                row[eb, 0] += val
                row[eb, 1] += val * back


def _write_weights(dx, dy, s) -> np.ndarray:
    """A write's weights on its stencil, (len(dx), len(dy)), from the offsets (elements) of its
    rows and columns: per axis the Gaussian less its value at REACH sigma, clipped at 0."""
    edge = math.exp(-0.5 * REACH * REACH)
    inv = 0.5 / (s * s)
    wa = np.maximum(np.exp(-(dx * dx) * inv) - edge, 0.0)
    wb = np.maximum(np.exp(-(dy * dy) * inv) - edge, 0.0)
    return np.outer(wa, wb)


def _depth_numpy(x, y, z, order, tau0, sig, inv_h, shape, out):
    """:func:`_depth_loop` in NumPy, a metaball at a time, its stencil as arrays."""
    m, rec = np.zeros(shape), np.zeros(shape)
    z_ref = z[order[0]]
    for i in order:
        if inv_h > 0.0 and (z[i] - z_ref) * inv_h > RESCALE:
            rec *= math.exp((z_ref - z[i]) * inv_h)
            z_ref = z[i]
        seen = math.exp((z_ref - z[i]) * inv_h) if inv_h > 0.0 else 0.0
        _read(m, rec, seen, x[i], y[i], out[i])
        rr = REACH * sig[i]
        a0, b0 = int(x[i] - rr), int(y[i] - rr)
        w = _write_weights(np.arange(a0, int(x[i] + rr) + 2) - x[i],
                           np.arange(b0, int(y[i] + rr) + 2) - y[i], sig[i])
        val = w * (tau0[i] * 2.0 * math.pi * sig[i] ** 2 / max(w.sum(), 1e-300))
        m[a0:a0 + w.shape[0], b0:b0 + w.shape[1]] += val
        if inv_h > 0.0:
            rec[a0:a0 + w.shape[0], b0:b0 + w.shape[1]] += val / seen
