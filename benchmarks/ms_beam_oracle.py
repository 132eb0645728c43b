"""Issue 14: what the first pass's beam would reach with the exact optical depth toward the sun.

docs/evaluation.md item 16. The shipped model's beam D (the recording matrix's, per metaball), its
ramp ``cm_beam_grad`` (least squares over the neighbours' log D) and the forward peak's weight
(the forward series on the solve's grid depth, less D HG(1)) are replaced, one piece at a time, by
the exact ones from the analytic optical depth of the Gaussian blobs toward the sun
(:func:`sun_depths`), and every image of the 128-px set is scored through the shipped first pass
and compositor against the truth (the beam and the peak composited with their own ramps; the
composite is linear in the colours). Issue 14's rule on the training clouds (worst + 0.1 x mean)
says which would be chosen. ``--cost``: the exact depth's time against a cold shipped first pass
on bench_first_pass's 24 000-metaball clouds. ``--matrix OUT.json``: row 7 with a cheap depth
from a second, additive recording matrix (:func:`sun_depths_matrix`, item 16 row 11);
``--matrix-cost``: its loops' time.

    CLOUDMATRIX_REFS_CACHE=/work/refs-cache CLOUDMATRIX_REFS_TRUTH=/work/refs-cache-hi \\
        python -m benchmarks.ms_beam_oracle --out docs/ms_beam_oracle.json [--cost]
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import math
import time

import numpy as np

import cloudmatrix as cm
from cloudmatrix import kernels
from cloudmatrix import multiple_scattering as ms
from cloudmatrix.first_pass import point_attributes
from cloudmatrix.light_gradient import light_gradients
from cloudmatrix.optics import luminance

from . import ms_terms_fit as mt
from .evaluate import camera, load_truth, metaballs
from .refs import scene

#: the first pass the variants start from: the shipped one before item 17 (the recording
#: matrix's beam, the peak on the grid's depth), so that row 1 stays the model they replace
BEFORE = {**cm.presets.PHYSICAL_FIRST_PASS,
          "multiple_scattering": ms.MultipleScattering(sun_depth=False)}
TRAIN = ("cumulus_a", "thin", "dense", "ridge", "tower")
TEST = ("cumulus_b", "cumulus_c")
#: a blob counts where its column is above 1e-4 of its peak; one more than DOWN sigma
#: downstream of the point adds nothing (1 + erf(-4 / sqrt 2) = 6e-5)
CUT, DOWN = 2.0 * math.log(1e4), 4.0

#: name: (D: matrix / exact, the peak's depth: grid / exact / exact8 (the grid's where the exact
#: is over 8, if shallower) / matrix (-log D), the beam's ramp: lsq (of its D) / exact, the
#: peak's ramp: same (the beam's, as shipped) / lsq (of its weight) / exact / series
#: (d log series / d tau x grad tau, for both))
VARIANTS = {
    "shipped": ("matrix", "grid", "lsq", "same"),
    "exact D alone": ("exact", "grid", "lsq", "same"),
    "exact gradient alone": ("matrix", "grid", "exact", "same"),
    "exact D and gradient": ("exact", "grid", "exact", "same"),
    "exact D, beam and peak ramped apart": ("exact", "grid", "exact", "exact"),
    "+ peak on the exact depth": ("exact", "exact", "exact", "exact"),
    "+ the grid's depth beyond tau 8": ("exact", "exact8", "exact", "exact"),
    "exact8, least-squares ramps apart": ("exact", "exact8", "lsq", "lsq"),
    "exact8, one ramp (the series')": ("exact", "exact8", "series", "same"),
    "peak on the matrix's depth": ("matrix", "matrix", "lsq", "same"),
}


def _depth_loop(pu, pv, pt, sigma, amp, order, first, cell, nu, nv, reach, out):
    """Per point i: tau and d tau / d(u, v, t) summed over the blobs of the cells within reach."""
    for i in range(pu.shape[0]):
        cu, cv = int(pu[i] / cell), int(pv[i] / cell)
        tau = gu = gv = gt = 0.0
        for a in range(max(cu - reach, 0), min(cu + reach + 1, nu)):
            for b in range(max(cv - reach, 0), min(cv + reach + 1, nv)):
                for k in range(first[a * nv + b], first[a * nv + b + 1]):
                    j = order[k]
                    s = sigma[j]
                    t0 = pt[j] - pt[i]
                    du, dv = pu[j] - pu[i], pv[j] - pv[i]
                    rho2 = du * du + dv * dv
                    if t0 < -DOWN * s or rho2 > CUT * s * s:
                        continue
                    g = amp[j] * math.exp(-rho2 / (2.0 * s * s))
                    e = 1.0 + math.erf(t0 / (s * math.sqrt(2.0)))
                    tau += g * e
                    gu += g * e * du / (s * s)
                    gv += g * e * dv / (s * s)
                    gt -= g * math.sqrt(2.0 / math.pi) / s * math.exp(-t0 * t0 / (2.0 * s * s))
        out[i, 0], out[i, 1], out[i, 2], out[i, 3] = tau, gu, gv, gt


def sun_depths(centers, radii, density, toward) -> tuple[np.ndarray, np.ndarray]:
    """(tau (N,), grad tau (N, 3)): each centre's exact optical depth toward ``toward`` (the
    direction to the sun) through every blob (optics.py: sigma = radius / 2), summed as
    ``benchmarks.refs.clouds.halfline_optical_depth`` does, and its gradient; a 2-D hash across
    the sun's direction finds the blobs."""
    c = np.asarray(centers, np.float64).reshape(-1, 3)
    sigma = 0.5 * np.asarray(radii, np.float64)
    amp = np.asarray(density, np.float64) * sigma * math.sqrt(math.pi / 2.0)
    w = np.asarray(toward, np.float64) / np.linalg.norm(toward)
    u = np.cross(w, [1.0, 0.0, 0.0] if abs(w[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(w, u)
    pu, pv, pt = c @ u, c @ v, c @ w
    pu, pv = pu - pu.min(), pv - pv.min()
    cell = max(0.5 * math.sqrt(CUT) * float(sigma.max()), 1e-12)
    nu, nv = int(pu.max() / cell) + 1, int(pv.max() / cell) + 1
    keys = (pu / cell).astype(np.int64) * nv + (pv / cell).astype(np.int64)
    first = np.zeros(nu * nv + 1, np.int64)
    np.cumsum(np.bincount(keys, minlength=nu * nv), out=first[1:])
    out = np.zeros((len(c), 4))
    loop = kernels.compiled(_depth_loop) or _depth_loop
    loop(pu, pv, pt, sigma, amp, np.argsort(keys, kind="stable"), first, cell, nu, nv, 2, out)
    return out[:, 0], out[:, 1:2] * u + out[:, 2:3] * v + out[:, 3:4] * w


def _split_loop(pu, pv, pt, sigma, amp, h, nu, nv, order_pts, order_far, far_key, cell_first,
                cell_order, cell, ncu, ncv, smax, out):
    """:func:`_depth_loop`'s sums, the far blobs (more than DOWN sigma upstream, erf = 1) splatted
    into maps across the sun (tau and its gradient) in the sun's order and read bilinearly."""
    tmap = np.zeros((nu, nv))
    umap = np.zeros((nu, nv))
    vmap = np.zeros((nu, nv))
    q = 0
    nb = pu.shape[0]
    eb = np.zeros(nv)
    db = np.zeros(nv)
    for ii in range(order_pts.shape[0]):
        i = order_pts[ii]
        ti = pt[i]
        while q < nb and far_key[order_far[q]] > ti:  # j: far upstream of every later point
            j = order_far[q]
            q += 1
            s = sigma[j]
            rr = math.sqrt(CUT) * s
            a0 = max(int((pu[j] - rr) / h), 0)
            a1 = min(int((pu[j] + rr) / h) + 1, nu - 1)
            b0 = max(int((pv[j] - rr) / h), 0)
            b1 = min(int((pv[j] + rr) / h) + 1, nv - 1)
            inv = 1.0 / (2.0 * s * s)
            inv_s2 = 1.0 / (s * s)
            for b in range(b0, b1 + 1):
                dv = b * h - pv[j]
                eb[b - b0] = math.exp(-dv * dv * inv)
                db[b - b0] = dv * inv_s2
            for a in range(a0, a1 + 1):
                du = a * h - pu[j]
                ea = 2.0 * amp[j] * math.exp(-du * du * inv)
                dua = du * inv_s2
                for b in range(b0, b1 + 1):
                    g = ea * eb[b - b0]
                    tmap[a, b] += g
                    umap[a, b] -= g * dua  # d/dp: + (c - p) / s^2, c - p = -(du, dv)
                    vmap[a, b] -= g * db[b - b0]
        # bilinear read
        x, y = pu[i] / h, pv[i] / h
        a, b = int(x), int(y)
        fx, fy = x - a, y - b
        a = min(a, nu - 2)
        b = min(b, nv - 2)
        w00, w10, w01, w11 = (1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy
        tau = (w00 * tmap[a, b] + w10 * tmap[a + 1, b] + w01 * tmap[a, b + 1]
               + w11 * tmap[a + 1, b + 1])
        gu = (w00 * umap[a, b] + w10 * umap[a + 1, b] + w01 * umap[a, b + 1]
              + w11 * umap[a + 1, b + 1])
        gv = (w00 * vmap[a, b] + w10 * vmap[a + 1, b] + w01 * vmap[a, b + 1]
              + w11 * vmap[a + 1, b + 1])
        gt = 0.0
        # near blobs: not yet splatted (far_key <= ti), within DOWN sigma downstream
        cu, cv = int(pu[i] / cell), int(pv[i] / cell)
        for ca in range(max(cu - 2, 0), min(cu + 3, ncu)):
            for cb in range(max(cv - 2, 0), min(cv + 3, ncv)):
                key = ca * ncv + cb
                lo, hi = cell_first[key], cell_first[key + 1]
                # blobs of a cell are sorted by t: start where t >= ti - DOWN smax
                tlo = ti - DOWN * smax
                left, right = lo, hi
                while left < right:
                    m = (left + right) // 2
                    if pt[cell_order[m]] < tlo:
                        left = m + 1
                    else:
                        right = m
                for k in range(left, hi):
                    j = cell_order[k]
                    s = sigma[j]
                    t0 = pt[j] - ti
                    if t0 > DOWN * smax:
                        break
                    if far_key[j] > ti or t0 < -DOWN * s:
                        continue  # splatted already, or downstream
                    du, dv = pu[j] - pu[i], pv[j] - pv[i]
                    rho2 = du * du + dv * dv
                    if rho2 > CUT * s * s:
                        continue
                    g = amp[j] * math.exp(-rho2 / (2.0 * s * s))
                    e = 1.0 + math.erf(t0 / (s * math.sqrt(2.0)))
                    tau += g * e
                    gu += g * e * du / (s * s)
                    gv += g * e * dv / (s * s)
                    gt -= g * math.sqrt(2.0 / math.pi) / s * math.exp(-t0 * t0 / (2.0 * s * s))
        out[i, 0], out[i, 1], out[i, 2], out[i, 3] = tau, gu, gv, gt


def sun_depths_split(centers, radii, density, toward, step=0.5):
    """:func:`sun_depths` with the far blobs on maps of ``step`` x the smallest sigma (within 1 %
    of it on the 128-px set's clouds): a prototype of a cheaper exact depth, timed by --cost."""
    c = np.asarray(centers, np.float64).reshape(-1, 3)
    sigma = 0.5 * np.asarray(radii, np.float64)
    amp = np.asarray(density, np.float64) * sigma * math.sqrt(math.pi / 2.0)
    w = np.asarray(toward, np.float64) / np.linalg.norm(toward)
    u = np.cross(w, [1.0, 0.0, 0.0] if abs(w[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(w, u)
    pu, pv, pt = c @ u, c @ v, c @ w
    smax = float(sigma.max())
    margin = math.sqrt(CUT) * smax + 1e-9
    pu, pv = pu - pu.min() + margin, pv - pv.min() + margin
    h = step * float(sigma.min())
    nu, nv = int((pu.max() + margin) / h) + 2, int((pv.max() + margin) / h) + 2
    far_key = pt - DOWN * sigma
    cell = 0.5 * math.sqrt(CUT) * smax
    ncu, ncv = int(pu.max() / cell) + 1, int(pv.max() / cell) + 1
    keys = (pu / cell).astype(np.int64) * ncv + (pv / cell).astype(np.int64)
    first = np.zeros(ncu * ncv + 1, np.int64)
    np.cumsum(np.bincount(keys, minlength=ncu * ncv), out=first[1:])
    out = np.zeros((len(c), 4))
    kernels.compiled(_split_loop)(pu, pv, pt, sigma, amp, h, nu, nv, np.argsort(-pt, kind="stable"),
                                  np.argsort(-far_key, kind="stable"), far_key, first,
                                  np.lexsort((pt, keys)), cell, ncu, ncv, smax, out)
    return out[:, 0], out[:, 1:2] * u + out[:, 2:3] * v + out[:, 3:4] * w


def _matrix_loop(x, y, z, order, tau0, sig, rad, half, gauss, inv_h, reach, m, rec, at, out):
    """The additive recording matrix: per metaball in ``order`` (nearest the light first) the
    seen depth and its slope read bilinearly at its centre (``out[i]``: tau, d/dx, d/dy in
    elements), then its column written over its stencil, summed: a Gaussian ``tau0 exp(-d^2 /
    2 sig^2)`` out to ``reach`` sigma, its mass kept (``gauss``), or the transmittance write's
    mean depth over the anti-aliased footprint (``half``: tau0 / 2 x disc / covered area). Soft
    order (``inv_h`` > 0): each element keeps its recent writes' depth ``rec`` decayed to the last
    write's depth ``at``; a reader at z sees ``m - rec exp(-(z - at) / h)``."""
    for ii in range(order.shape[0]):
        i = order[ii]
        a, b = int(x[i]), int(y[i])
        fx, fy = x[i] - a, y[i] - b
        s = np.zeros(4)
        for k in range(4):
            ea, eb = a + k % 2, b + k // 2
            v = m[ea, eb]
            if inv_h > 0.0:
                v -= rec[ea, eb] * math.exp(max((at[ea, eb] - z[i]) * inv_h, -40.0))
            s[k] = v
        out[i, 0] = ((1 - fx) * (1 - fy) * s[0] + fx * (1 - fy) * s[1] + (1 - fx) * fy * s[2]
                     + fx * fy * s[3])
        out[i, 1] = (1 - fy) * (s[1] - s[0]) + fy * (s[3] - s[2])
        out[i, 2] = (1 - fx) * (s[2] - s[0]) + fx * (s[3] - s[1])
        rr = reach * sig[i] if gauss else rad[i] + 0.5
        a0, a1 = max(int(x[i] - rr), 0), min(int(x[i] + rr) + 1, m.shape[0] - 1)
        b0, b1 = max(int(y[i] - rr), 0), min(int(y[i] + rr) + 1, m.shape[1] - 1)
        total = 0.0
        for ea in range(a0, a1 + 1):  # the write's weights, for its mass
            for eb in range(b0, b1 + 1):
                d2 = (ea - x[i]) ** 2 + (eb - y[i]) ** 2
                if gauss:
                    total += math.exp(-d2 / (2.0 * sig[i] ** 2)) if d2 <= rr * rr else 0.0
                else:
                    total += min(max(rad[i] + 0.5 - math.sqrt(d2), 0.0), 1.0)
        if total <= 0.0:
            total = 1.0
        scale = (tau0[i] * 2.0 * math.pi * sig[i] ** 2 if gauss
                 else half[i] * math.pi * rad[i] ** 2) / total
        for ea in range(a0, a1 + 1):
            for eb in range(b0, b1 + 1):
                d2 = (ea - x[i]) ** 2 + (eb - y[i]) ** 2
                if gauss:
                    w = math.exp(-d2 / (2.0 * sig[i] ** 2)) if d2 <= rr * rr else 0.0
                else:
                    w = min(max(rad[i] + 0.5 - math.sqrt(d2), 0.0), 1.0)
                if w == 0.0:
                    continue
                val = scale * w
                m[ea, eb] += val
                if inv_h > 0.0:
                    rec[ea, eb] = rec[ea, eb] * math.exp(
                        max((at[ea, eb] - z[i]) * inv_h, -40.0)) + val
                    at[ea, eb] = z[i]


def _matrix_loop_separable(x, y, z, order, tau0, sig, reach, inv_h, m, rec, at, ex, ey, out):
    """:func:`_matrix_loop`'s Gaussian write over the square of half-width ``reach`` sigma (its
    corners exp(-reach^2) of the peak), the weight separable (one exp per row and column, as a
    kernel's per-class tables would hold it): a kernel-like loop, for the time only."""
    for ii in range(order.shape[0]):
        i = order[ii]
        a, b = int(x[i]), int(y[i])
        fx, fy = x[i] - a, y[i] - b
        s0 = s1 = s2 = s3 = 0.0
        for k in range(4):
            ea, eb = a + k % 2, b + k // 2
            v = m[ea, eb]
            if inv_h > 0.0:
                v -= rec[ea, eb] * math.exp(max((at[ea, eb] - z[i]) * inv_h, -40.0))
            if k == 0:
                s0 = v
            elif k == 1:
                s1 = v
            elif k == 2:
                s2 = v
            else:
                s3 = v
        out[i, 0] = (1 - fx) * (1 - fy) * s0 + fx * (1 - fy) * s1 + (1 - fx) * fy * s2 + fx * fy * s3
        out[i, 1] = (1 - fy) * (s1 - s0) + fy * (s3 - s2)
        out[i, 2] = (1 - fx) * (s2 - s0) + fx * (s3 - s1)
        rr = reach * sig[i]
        a0, a1 = max(int(x[i] - rr), 0), min(int(x[i] + rr) + 1, m.shape[0] - 1)
        b0, b1 = max(int(y[i] - rr), 0), min(int(y[i] + rr) + 1, m.shape[1] - 1)
        inv = 1.0 / (2.0 * sig[i] ** 2)
        sa = sb = 0.0
        for ea in range(a0, a1 + 1):
            ex[ea - a0] = math.exp(-(ea - x[i]) ** 2 * inv)
            sa += ex[ea - a0]
        for eb in range(b0, b1 + 1):
            ey[eb - b0] = math.exp(-(eb - y[i]) ** 2 * inv)
            sb += ey[eb - b0]
        scale = tau0[i] * 2.0 * math.pi * sig[i] ** 2 / max(sa * sb, 1e-300)
        for ea in range(a0, a1 + 1):
            wa = scale * ex[ea - a0]
            for eb in range(b0, b1 + 1):
                val = wa * ey[eb - b0]
                m[ea, eb] += val
                if inv_h > 0.0:
                    rec[ea, eb] = rec[ea, eb] * math.exp(
                        max((at[ea, eb] - z[i]) * inv_h, -40.0)) + val
                    at[ea, eb] = z[i]


def _matrix_loop_factored(x, y, z, order, tau0, sig, reach, inv_h, m, rec, ex, ey, out):
    """:func:`_matrix_loop_separable` with the soft order's decay factored out of the elements:
    the depth adds, so ``sum_k val_k exp(-(z - z_k) / h) = exp(-(z - z_ref) / h) sum_k val_k
    exp((z_k - z_ref) / h)``; ``rec`` holds the sum (one exp per metaball, none per element), the
    whole matrix rescaled when z passes z_ref by 300 h. The same values to rounding."""
    z_ref = z[order[0]] if order.shape[0] else 0.0
    for ii in range(order.shape[0]):
        i = order[ii]
        if (z[i] - z_ref) * inv_h > 300.0:
            f = math.exp((z_ref - z[i]) * inv_h)
            for ea in range(rec.shape[0]):
                for eb in range(rec.shape[1]):
                    rec[ea, eb] *= f
            z_ref = z[i]
        seen = math.exp((z_ref - z[i]) * inv_h)
        a, b = int(x[i]), int(y[i])
        fx, fy = x[i] - a, y[i] - b
        s0 = m[a, b] - seen * rec[a, b]
        s1 = m[a + 1, b] - seen * rec[a + 1, b]
        s2 = m[a, b + 1] - seen * rec[a, b + 1]
        s3 = m[a + 1, b + 1] - seen * rec[a + 1, b + 1]
        out[i, 0] = (1 - fx) * (1 - fy) * s0 + fx * (1 - fy) * s1 + (1 - fx) * fy * s2 + fx * fy * s3
        out[i, 1] = (1 - fy) * (s1 - s0) + fy * (s3 - s2)
        out[i, 2] = (1 - fx) * (s2 - s0) + fx * (s3 - s1)
        rr = reach * sig[i]
        a0, a1 = max(int(x[i] - rr), 0), min(int(x[i] + rr) + 1, m.shape[0] - 1)
        b0, b1 = max(int(y[i] - rr), 0), min(int(y[i] + rr) + 1, m.shape[1] - 1)
        inv = 1.0 / (2.0 * sig[i] ** 2)
        sa = sb = 0.0
        for ea in range(a0, a1 + 1):
            ex[ea - a0] = math.exp(-(ea - x[i]) ** 2 * inv)
            sa += ex[ea - a0]
        for eb in range(b0, b1 + 1):
            ey[eb - b0] = math.exp(-(eb - y[i]) ** 2 * inv)
            sb += ey[eb - b0]
        scale = tau0[i] * 2.0 * math.pi * sig[i] ** 2 / max(sa * sb, 1e-300)
        back = 1.0 / seen
        for ea in range(a0, a1 + 1):
            wa = scale * ex[ea - a0]
            for eb in range(b0, b1 + 1):
                val = wa * ey[eb - b0]
                m[ea, eb] += val
                rec[ea, eb] += val * back


def _extinction_loop(pu, pv, pt, sigma, dens, order, first, cell, nu, nv, reach, out):
    """Per point i: the extinction coefficient at its centre (the blobs within sqrt(CUT) sigma),
    -d tau / dt of the depth toward the sun: the near pairs' sum, as own_layer's pass has them."""
    for i in range(pu.shape[0]):
        cu, cv = int(pu[i] / cell), int(pv[i] / cell)
        acc = 0.0
        for a in range(max(cu - reach, 0), min(cu + reach + 1, nu)):
            for b in range(max(cv - reach, 0), min(cv + reach + 1, nv)):
                for k in range(first[a * nv + b], first[a * nv + b + 1]):
                    j = order[k]
                    s = sigma[j]
                    d2 = (pu[j] - pu[i]) ** 2 + (pv[j] - pv[i]) ** 2 + (pt[j] - pt[i]) ** 2
                    if d2 < CUT * s * s:
                        acc += dens[j] * math.exp(-d2 / (2.0 * s * s))
        out[i] = acc


def sun_depths_matrix(centers, radii, density, toward, profile="gauss", soft=True, scale=0.5,
                      hidden=True, reach=3.0, along=True):
    """(tau, grad tau): the cheap depth of docs/evaluation.md item 16 row 11, a second recording
    matrix of the first pass's element size (median radius / 10 / ``scale``) and order that sums
    each metaball's column (``profile`` "gauss" or "tophat", :func:`_matrix_loop`), read at the
    centre bilinearly, plus the metaball's own half column tau0 / 2 and own_layer's hidden depth
    of its neighbours (``hidden``, at the first pass's soft depth; ``soft``: the same soft order
    on the matrix, else sharp and no hidden depth); the gradient from the matrix's slope across
    the sun and the extinction at the centre along it (none with ``along`` False)."""
    from cloudmatrix.first_pass import ORDER_SOFTNESS
    from cloudmatrix.optics import peak_optical_depth
    from cloudmatrix.own_layer import hidden_depth

    c = np.asarray(centers, np.float64).reshape(-1, 3)
    r = np.asarray(radii, np.float64)
    sigma = 0.5 * r
    tau0 = peak_optical_depth(density, r)
    w = np.asarray(toward, np.float64) / np.linalg.norm(toward)
    u = np.cross(w, [1.0, 0.0, 0.0] if abs(w[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(w, u)
    elem = float(np.median(r)) / 10.0 / scale
    pad = reach * float(sigma.max()) / elem + 3.0
    x, y = c @ u / elem, c @ v / elem
    x, y = x - x.min() + pad, y - y.min() + pad
    z = -(c @ w)  # depth from the light
    h = ORDER_SOFTNESS * float(np.median(r)) if soft else 0.0
    shape = (int(x.max() + pad) + 2, int(y.max() + pad) + 2)
    m, rec, at = np.zeros(shape), np.zeros(shape), np.full(shape, -1e30)
    out = np.zeros((len(c), 3))
    kernels.compiled(_matrix_loop)(x, y, z, np.argsort(z, kind="stable"), tau0, sigma / elem,
                                   r / elem, 0.5 * tau0, profile == "gauss",
                                   1.0 / h if h > 0 else 0.0, reach, m, rec, at, out)
    tau = out[:, 0] + 0.5 * tau0
    if hidden and soft:
        tau = tau + hidden_depth(c, r, tau0, -w, h)
    if not along:
        return tau, (out[:, 1:2] * u + out[:, 2:3] * v) / elem
    # the extinction at the centre, by a 2-D hash across the sun as sun_depths
    pu, pv, pt = c @ u, c @ v, c @ w
    pu, pv = pu - pu.min(), pv - pv.min()
    cell = max(0.5 * math.sqrt(CUT) * float(sigma.max()), 1e-12)
    nu, nv = int(pu.max() / cell) + 1, int(pv.max() / cell) + 1
    keys = (pu / cell).astype(np.int64) * nv + (pv / cell).astype(np.int64)
    first = np.zeros(nu * nv + 1, np.int64)
    np.cumsum(np.bincount(keys, minlength=nu * nv), out=first[1:])
    ext = np.zeros(len(c))
    kernels.compiled(_extinction_loop)(pu, pv, pt, sigma, np.asarray(density, np.float64),
                                       np.argsort(keys, kind="stable"), first, cell, nu, nv, 2,
                                       ext)
    grad = (out[:, 1:2] * u + out[:, 2:3] * v) / elem - ext[:, None] * w
    return tau, grad


#: the cheap depths scored by --matrix: (profile, soft order + hidden depth, the Gaussian's reach
#: in sigma: 3 = 1.5 footprint radii, 2 = the footprint)
MATRIX_FORMS = {"matrix, Gaussian write, soft + hidden": ("gauss", True, 3.0),
                "matrix, Gaussian write, sharp": ("gauss", False, 3.0),
                "matrix, footprint (top-hat) write, soft + hidden": ("tophat", True, 3.0),
                "matrix, Gaussian write to 2 sigma, soft + hidden": ("gauss", True, 2.0),
                "matrix, Gaussian write to 2 sigma, sharp": ("gauss", False, 2.0),
                "matrix, Gaussian write, soft + hidden, no gradient along the sun":
                    ("gauss", True, 3.0, False)}
BANDS = (0.0, 0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0, np.inf)


def _band_stats(tau_e, grad_e, tau_m, grad_m) -> list[dict]:
    """Per exact-depth band: count, the depth ratio's 10/50/90th percentiles, the gradient's
    slope ratio (its projection on the exact one over the exact's length) and its relative
    error |g - g_exact| / |g_exact|, medians."""
    rows = []
    for lo, hi in zip(BANDS[:-1], BANDS[1:], strict=True):
        sel = (tau_e >= lo) & (tau_e < hi)
        if sel.sum() < 5:
            continue
        ge, gm = grad_e[sel], grad_m[sel]
        n2 = np.maximum((ge * ge).sum(1), 1e-30)
        q = np.percentile(tau_m[sel] / np.maximum(tau_e[sel], 1e-12), [10, 50, 90])
        rows.append(dict(band=[lo, None if np.isinf(hi) else hi], n=int(sel.sum()),
                         tau_ratio_p10=q[0], tau_ratio_p50=q[1], tau_ratio_p90=q[2],
                         slope_ratio_p50=float(np.median((ge * gm).sum(1) / n2)),
                         grad_rel_err_p50=float(np.median(np.sqrt(((gm - ge) ** 2).sum(1) / n2)))))
    return rows


def matrix_probe(log=print) -> dict:
    """Row 7 with the cheap depth of :func:`sun_depths_matrix` in place of the exact one: its
    ratio to the exact by depth band (all images' centres pooled), the summaries as
    :func:`score`'s, and its time per image against the shipped first pass."""
    truth = load_truth(128)
    spec = VARIANTS["+ the grid's depth beyond tau 8"]
    names = ["exact"] + list(MATRIX_FORMS)
    rows = {v: {} for v in names}
    pooled = {v: [] for v in MATRIX_FORMS}
    secs = {v: 0.0 for v in ["first_pass", *MATRIX_FORMS]}
    for name, sun in sorted(k for k in truth if k[0] in TRAIN + TEST):
        mb, ref = metaballs(name), truth[(name, sun)][0]
        cam = camera(name, ref.shape[1])
        light = cm.DirectionalLight(scene.sun_direction(sun))
        t0 = time.perf_counter()
        res = cm.first_pass(mb, [light], pixel_size=float(np.median(mb.radii)) / 10.0,
                            scale=0.5, **BEFORE)
        secs["first_pass"] += time.perf_counter() - t0
        lobe_grad = point_attributes(res, mb).light_grad
        toward = -np.asarray(light.direction)
        exact = sun_depths(mb.centers, mb.radii, mb.density, toward)
        got = {"exact": exact}
        for v, (prof, soft, reach, *along) in MATRIX_FORMS.items():
            t0 = time.perf_counter()
            got[v] = sun_depths_matrix(mb.centers, mb.radii, mb.density, toward, prof, soft,
                                       reach=reach, along=bool(along[0]) if along else True)
            secs[v] += time.perf_counter() - t0
            pooled[v].append((exact[0], exact[1], *got[v]))
        for v, est in got.items():
            rx, pa, bg, pg = _variant(res, mb, light, est, spec)
            e = scene.block_error(render(mb, rx, cam, pa, lobe_grad, bg, pg), ref)
            rows[v][f"{name}/{sun}"] = (e["mae_rel"], e["bias_rel"])
        log(f"{name}/{sun}: " + " ".join(f"{r[f'{name}/{sun}'][0]:.3f}" for r in rows.values()))
    out = {"rows": {v: {"images": r, **_summary(r)} for v, r in rows.items()},
           "bands": {v: _band_stats(*(np.concatenate([p[k] for p in ps]) for k in range(4)))
                     for v, ps in pooled.items()},
           "seconds_all_images": secs}
    for v, r in out["rows"].items():
        log(f"{v:<48} rule {r['objective']:.4f}  train {r['train_mean']:.3f} / "
            f"{r['train_worst']:.3f} ({r['train_worst_image']})  test {r['test_mean']:.3f} / "
            f"{r['test_worst']:.3f} ({r['test_worst_image']})  dense {r['dense_mean']:.3f} / "
            f"{r['dense_worst']:.3f}")
    for v, bands in out["bands"].items():
        log(v)
        for b in bands:
            log(f"  tau {b['band'][0]}-{b['band'][1]}: n {b['n']}  tau ratio "
                f"{b['tau_ratio_p10']:.2f} / {b['tau_ratio_p50']:.2f} / {b['tau_ratio_p90']:.2f}"
                f"  slope {b['slope_ratio_p50']:.2f}  grad err {b['grad_rel_err_p50']:.2f}")
    return out


def _series_dlog(tau, mb, model, peak: bool) -> np.ndarray:
    """d log / d tau of the forward series (peak: less the beam's D HG(1), the peak's weight)."""
    def f(t):
        s = ms.forward_peak(t, mb.albedo, model)
        if peak:
            s = s - np.exp(-t) * float(ms.henyey_greenstein(1.0, model.g))
        return np.log(np.maximum(s, 1e-30))
    h, lo = 1e-3, np.maximum(tau - 1e-3, 0.0)
    return (f(tau + h) - f(lo)) / (tau + h - lo)


def _variant(res, mb, light, exact, spec):
    """(result, beam ramp, peak ramp) of one VARIANTS row."""
    d_src, p_src, b_ramp, p_ramp = spec
    tau, grad = exact  # grad of tau; the log-gradient of D is -grad
    sc0 = res.scattering[0]
    model, f = sc0.model, sc0.model.forward_share
    rx = copy.copy(res)
    rx.parts = [copy.copy(p) for p in res.parts]
    if d_src == "exact":
        d = (np.exp(-tau)[:, None] * np.asarray(light.rgb, float)[None]).astype(np.float32)
        rx.parts[0].rgb = rx.parts[0].direct = d
    grid = ms._grid_depth(sc0, mb, model)
    matrix = -np.log(np.maximum(point_attributes(res, mb).direct.mean(1).astype(float), 1e-30))
    peak_tau = {"grid": None, "exact": tau, "matrix": matrix,
                "exact8": np.where(tau > 8.0, np.minimum(grid, tau), tau)}[p_src]
    if peak_tau is not None:
        rx.scattering = [dataclasses.replace(s, beam=np.exp(-(1 - f * mb.albedo) * peak_tau))
                         for s in res.scattering]
    pa = point_attributes(rx, mb)
    # grad log f(tau) = f'/f grad tau (the beam's f = exp(-tau): -grad tau)
    ramps = {"lsq": pa.beam_grad, "exact": -grad,
             "series": _series_dlog(tau, mb, model, False)[:, None] * grad}
    beam = ramps[b_ramp]
    peak = {"same": beam, "lsq": light_gradients(mb.centers, mb.radii, pa.beam_extra),
            "exact": _series_dlog(tau, mb, model, True)[:, None] * grad}[p_ramp]
    return rx, pa, beam, peak


def render(mb, res, cam, pa, lobe_grad, beam_grad, peak_grad) -> np.ndarray:
    """The shipped pass two's image / 4 pi, the beam and the peak each with its own ramp."""
    cols = mt.term_colours(mb, res, -cam.forward, pa)
    zero = np.zeros((len(mb), 3))
    img = cm.composite(mb, res, cam, colours=cols["vmf"] + cols["iso"] + cols["p1"],
                       gradients=lobe_grad, beam_colours=cols["beam"], beam_gradients=beam_grad)
    peak = cm.composite(mb, res, cam, colours=zero, gradients=lobe_grad,
                        beam_colours=cols["peak"], beam_gradients=peak_grad)
    img[..., :3] = (img[..., :3] + peak[..., :3]) / (4 * math.pi)
    return img


def _summary(per: dict) -> dict:
    tr = {k: v[0] for k, v in per.items() if k.split("/")[0] in TRAIN}
    te = {k: v[0] for k, v in per.items() if k.split("/")[0] in TEST}
    dn = [v[0] for k, v in per.items() if k.startswith("dense/")]
    return dict(objective=max(tr.values()) + 0.1 * float(np.mean(list(tr.values()))),
                train_mean=float(np.mean(list(tr.values()))), train_worst=max(tr.values()),
                train_worst_image=max(tr, key=tr.get), test_mean=float(np.mean(list(te.values()))),
                test_worst=max(te.values()), test_worst_image=max(te, key=te.get),
                dense_mean=float(np.mean(dn)), dense_worst=max(dn))


def score(log=print, images=None) -> dict:
    """{variant: {"images": {name/sun: (error, bias)}, summary}} over the training and test
    clouds' cached images; ``images``: {(name, sun): {variant: image}} to keep, filled (then
    only those images are scored)."""
    truth = load_truth(128)
    rows = {v: {} for v in VARIANTS}
    keys = sorted(k for k in truth if k[0] in TRAIN + TEST and (images is None or k in images))
    for name, sun in keys:
        mb, ref = metaballs(name), truth[(name, sun)][0]
        cam = camera(name, ref.shape[1])
        light = cm.DirectionalLight(scene.sun_direction(sun))
        res = cm.first_pass(mb, [light], pixel_size=float(np.median(mb.radii)) / 10.0,
                            scale=0.5, **BEFORE)
        lobe_grad = point_attributes(res, mb).light_grad
        exact = sun_depths(mb.centers, mb.radii, mb.density, -np.asarray(light.direction))
        for v, spec in VARIANTS.items():
            rx, pa, bg, pg = _variant(res, mb, light, exact, spec)
            img = render(mb, rx, cam, pa, lobe_grad, bg, pg)
            e = scene.block_error(img, ref)
            rows[v][f"{name}/{sun}"] = (e["mae_rel"], e["bias_rel"])
            if images is not None:
                images[(name, sun)][v] = img
        if images is not None:
            images[(name, sun)]["truth"] = ref
        log(f"{name}/{sun}: " + " ".join(f"{r[f'{name}/{sun}'][0]:.3f}" for r in rows.values()))
    return {v: {"images": r, **_summary(r)} for v, r in rows.items()}


def shipped(log=print, images=None) -> dict:
    """The shipped path (first_pass(**PHYSICAL_FIRST_PASS), composite(phase=PHYSICAL_PHASE),
    image / 4 pi) on every training and test image, and the same with the model before item 17
    (:data:`BEFORE`): {row: {"images": {name/sun: (error, bias)}, summary}} (docs/evaluation.md
    item 17: row 7 wired, scored as shipped). ``images``: as :func:`score`'s."""
    truth = load_truth(128)
    forms = {"shipped (item 17)": cm.presets.PHYSICAL_FIRST_PASS, "before item 17": BEFORE}
    rows = {v: {} for v in forms}
    keys = sorted(k for k in truth if k[0] in TRAIN + TEST and (images is None or k in images))
    for name, sun in keys:
        mb, ref = metaballs(name), truth[(name, sun)][0]
        cam = camera(name, ref.shape[1])
        light = cm.DirectionalLight(scene.sun_direction(sun))
        for v, kw in forms.items():
            res = cm.first_pass(mb, [light], pixel_size=float(np.median(mb.radii)) / 10.0,
                                scale=0.5, **kw)
            img = cm.composite(mb, res, cam, phase=cm.presets.PHYSICAL_PHASE)
            img[..., :3] /= 4 * math.pi
            e = scene.block_error(img, ref)
            rows[v][f"{name}/{sun}"] = (e["mae_rel"], e["bias_rel"])
            if images is not None:
                images[(name, sun)][v] = img
        if images is not None:
            images[(name, sun)]["truth"] = ref
        log(f"{name}/{sun}: " + " ".join(f"{r[f'{name}/{sun}'][0]:.3f}" for r in rows.values()))
    if images is not None:
        return {}
    out = {v: {"images": r, **_summary(r)} for v, r in rows.items()}
    for v, r in out.items():
        log(f"{v:<20} rule {r['objective']:.4f}  train {r['train_mean']:.3f} / "
            f"{r['train_worst']:.3f} ({r['train_worst_image']})  test {r['test_mean']:.3f} / "
            f"{r['test_worst']:.3f} ({r['test_worst_image']})  dense {r['dense_mean']:.3f} / "
            f"{r['dense_worst']:.3f}")
    return out


def figure(path, shown=("cumulus_b", "cumulus_a", "dense"), row="+ the grid's depth beyond tau 8",
           wired=False):
    """Luminance of the shipped model, ``row`` and the truth, back-lit
    (docs/beam_oracle_back.png); ``wired``: the model before item 17, the shipped one and the
    truth through the shipped path (:func:`shipped`; docs/sun_depth_back.png)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    images = {(name, "back"): {} for name in shown}
    if wired:
        shipped(log=lambda *_: None, images=images)
        first, row = "before item 17", "shipped (item 17)"
    else:
        score(log=lambda *_: None, images=images)
        first = "shipped"
    fig, axes = plt.subplots(len(shown), 3, figsize=(9, 2.6 * len(shown)))
    for ax, name in zip(axes, shown, strict=True):
        got = images[(name, "back")]
        lum = {k: luminance(got[k][..., :3]) for k in (first, row, "truth")}
        top = np.percentile(lum["truth"], 99.5)
        for a, (k, im) in zip(ax, lum.items(), strict=True):
            a.imshow(np.clip(im / top, 0, 1) ** (1 / 2.2), cmap="gray", vmin=0, vmax=1)
            label = k if wired or k != row else "exact depth, item 16 row 7"
            a.set_title(f"{name} back: {label}", fontsize=8)
            a.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=64)


def tolerance(log=print) -> dict:
    """Row 7 (``+ the grid's depth beyond tau 8``) with a less exact tau: the split prototype at
    twice the smallest sigma, tau (and its gradient) x 0.9 / 1.1, the gradient x 0.7; the
    summaries as :func:`score`'s."""
    truth = load_truth(128)
    spec = VARIANTS["+ the grid's depth beyond tau 8"]
    forms = {"exact": lambda t, g, mb, w: (t, g),
             "split, step 2": lambda t, g, mb, w: sun_depths_split(mb.centers, mb.radii,
                                                                    mb.density, w, step=2.0),
             "tau x 0.9": lambda t, g, mb, w: (0.9 * t, 0.9 * g),
             "tau x 1.1": lambda t, g, mb, w: (1.1 * t, 1.1 * g),
             "gradient x 0.7": lambda t, g, mb, w: (t, 0.7 * g)}
    rows = {v: {} for v in forms}
    for name, sun in sorted(k for k in truth if k[0] in TRAIN + TEST):
        mb, ref = metaballs(name), truth[(name, sun)][0]
        cam = camera(name, ref.shape[1])
        light = cm.DirectionalLight(scene.sun_direction(sun))
        res = cm.first_pass(mb, [light], pixel_size=float(np.median(mb.radii)) / 10.0,
                            scale=0.5, **BEFORE)
        lobe_grad = point_attributes(res, mb).light_grad
        toward = -np.asarray(light.direction)
        tau, grad = sun_depths(mb.centers, mb.radii, mb.density, toward)
        for v, form in forms.items():
            rx, pa, bg, pg = _variant(res, mb, light, form(tau, grad, mb, toward), spec)
            e = scene.block_error(render(mb, rx, cam, pa, lobe_grad, bg, pg), ref)
            rows[v][f"{name}/{sun}"] = (e["mae_rel"], e["bias_rel"])
    out = {v: _summary(r) for v, r in rows.items()}
    for v, r in out.items():
        log(f"{v:<16} rule {r['objective']:.4f}  train {r['train_mean']:.3f} / "
            f"{r['train_worst']:.3f}  test {r['test_mean']:.3f} / {r['test_worst']:.3f}  dense "
            f"{r['dense_mean']:.3f} / {r['dense_worst']:.3f}")
    return out


def cost(repeats=3, log=print) -> dict:
    """ms of the exact depths (:func:`sun_depths`, :func:`sun_depths_split`) against the shipped
    first pass (cold: a new cloud each call) on bench_first_pass's 24 000-metaball clouds,
    fastest and median, in one process."""
    from cloudmatrix import shapes
    out = {}
    sun = cm.DirectionalLight(scene.sun_direction("deg45"))
    toward = -np.asarray(sun.direction)
    for name, width in (("cumulus", 24.0), ("compact", 12.0)):
        c = shapes.cumulus(24_000, seed=1, width=width)
        for f in (sun_depths, sun_depths_split):  # compile
            f(c.centers[:10], c.radii[:10], c.density[:10], toward)
        times = {"first_pass": [], "sun_depths": [], "sun_depths_split": []}
        for k in range(repeats):
            cloud = cm.Metaballs(c.centers + 1e-9 * (k + 1), c.radii, density=c.density,
                                 albedo=c.albedo)
            t0 = time.perf_counter()
            cm.first_pass(cloud, [sun], **cm.presets.PHYSICAL_FIRST_PASS)
            times["first_pass"].append(time.perf_counter() - t0)
            for f in (sun_depths, sun_depths_split):
                t0 = time.perf_counter()
                f(c.centers, c.radii, c.density, toward)
                times[f.__name__].append(time.perf_counter() - t0)
        out[name] = {k: dict(fastest_ms=1e3 * min(t), median_ms=1e3 * float(np.median(t)))
                     for k, t in times.items()}
        log(f"{name}: " + ", ".join(f"{k} {v['fastest_ms']:.0f} / {v['median_ms']:.0f} ms"
                                    for k, v in out[name].items()))
    with open("/proc/loadavg") as f:
        out["loadavg"] = f.read().split()[:3]
    return out


def matrix_cost(repeats=5, log=print) -> dict:
    """ms of :func:`sun_depths_matrix`'s two loops (the additive matrix, Gaussian write out to 3 /
    2 sigma; the extinction at the centres) against the shipped cold first pass and its sun's
    beam-only sweep (``timings["sweep"]``) on bench_first_pass's 24 000-metaball clouds, fastest
    and median, in one process. The prototype loop takes two exps per stencil entry; the
    kernel's per-class tables would take none."""
    from cloudmatrix import shapes
    from cloudmatrix.optics import peak_optical_depth
    out = {}
    sun = cm.DirectionalLight(scene.sun_direction("deg45"))
    w = -np.asarray(sun.direction)
    for name, width in (("cumulus", 24.0), ("compact", 12.0)):
        c = shapes.cumulus(24_000, seed=1, width=width)
        sun_depths_matrix(c.centers[:50], c.radii[:50], c.density[:50], w)  # compile
        times = {"first_pass": [], "its sun sweep": [], "matrix 3 sigma": [],
                 "matrix 2 sigma": [], "separable 3 sigma": [], "separable 3 sigma, sharp": [],
                 "separable 2 sigma": [], "factored 3 sigma": [], "factored 2 sigma": [],
                 "extinction": []}
        r, sigma = np.asarray(c.radii, float), 0.5 * np.asarray(c.radii, float)
        u = np.cross(w, [1.0, 0.0, 0.0] if abs(w[0]) < 0.9 else [0.0, 1.0, 0.0])
        u /= np.linalg.norm(u)
        v = np.cross(w, u)
        elem = float(np.median(r)) / 10.0 / 0.5
        for k in range(repeats):
            cloud = cm.Metaballs(c.centers + 1e-9 * (k + 1), c.radii, density=c.density,
                                 albedo=c.albedo)
            t0 = time.perf_counter()
            res = cm.first_pass(cloud, [sun], **cm.presets.PHYSICAL_FIRST_PASS)
            times["first_pass"].append(time.perf_counter() - t0)
            times["its sun sweep"].append(1e-3 * res.timings["sweep"])
            for reach in (3.0, 2.0):
                pad = reach * float(sigma.max()) / elem + 3.0
                x, y = c.centers @ u / elem, c.centers @ v / elem
                x, y = x - x.min() + pad, y - y.min() + pad
                z = -(c.centers @ w)
                shape = (int(x.max() + pad) + 2, int(y.max() + pad) + 2)
                m, rec, at = np.zeros(shape), np.zeros(shape), np.full(shape, -1e30)
                got = np.zeros((len(r), 3))
                tau0 = peak_optical_depth(c.density, r)
                order = np.argsort(z, kind="stable")  # the layout's, outside its sweep's time
                t0 = time.perf_counter()
                kernels.compiled(_matrix_loop)(x, y, z, order, tau0,
                                               sigma / elem, r / elem, 0.5 * tau0, True,
                                               1.0 / (0.25 * float(np.median(r))), reach, m,
                                               rec, at, got)
                times[f"matrix {reach:.0f} sigma"].append(time.perf_counter() - t0)
                for soft in (True, False) if reach == 3.0 else (True,):
                    m, rec, at = np.zeros(shape), np.zeros(shape), np.full(shape, -1e30)
                    side = np.zeros(int(2 * reach * sigma.max() / elem) + 4)
                    t0 = time.perf_counter()
                    kernels.compiled(_matrix_loop_separable)(
                        x, y, z, order, tau0, sigma / elem, reach,
                        1.0 / (0.25 * float(np.median(r))) if soft else 0.0, m, rec, at, side,
                        side.copy(), got)
                    key = f"separable {reach:.0f} sigma" + ("" if soft else ", sharp")
                    times[key].append(time.perf_counter() - t0)
                m, rec = np.zeros(shape), np.zeros(shape)
                t0 = time.perf_counter()
                kernels.compiled(_matrix_loop_factored)(
                    x, y, z, order, tau0, sigma / elem, reach, 1.0 / (0.25 * float(np.median(r))),
                    m, rec, side, side.copy(), got)
                times[f"factored {reach:.0f} sigma"].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            pu, pv, pt = c.centers @ u, c.centers @ v, c.centers @ w
            pu, pv = pu - pu.min(), pv - pv.min()
            cell = 0.5 * math.sqrt(CUT) * float(sigma.max())
            nu, nv = int(pu.max() / cell) + 1, int(pv.max() / cell) + 1
            keys = (pu / cell).astype(np.int64) * nv + (pv / cell).astype(np.int64)
            first = np.zeros(nu * nv + 1, np.int64)
            np.cumsum(np.bincount(keys, minlength=nu * nv), out=first[1:])
            ext = np.zeros(len(r))
            kernels.compiled(_extinction_loop)(pu, pv, pt, sigma, np.asarray(c.density, float),
                                               np.argsort(keys, kind="stable"), first, cell,
                                               nu, nv, 2, ext)
            times["extinction"].append(time.perf_counter() - t0)
        out[name] = {k: dict(fastest_ms=1e3 * min(t), median_ms=1e3 * float(np.median(t)))
                     for k, t in times.items()}
        log(f"{name}: " + ", ".join(f"{k} {v['fastest_ms']:.0f} / {v['median_ms']:.0f} ms"
                                    for k, v in out[name].items()))
    with open("/proc/loadavg") as f:
        out["loadavg"] = f.read().split()[:3]
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="docs/ms_beam_oracle.json")
    ap.add_argument("--cost", action="store_true", help="also time the exact depth")
    ap.add_argument("--cost-only", action="store_true", help="only time it")
    ap.add_argument("--png", help="only draw the back-lit figure (docs/beam_oracle_back.png)")
    ap.add_argument("--tolerance", action="store_true",
                    help="only row 7 with a less exact tau (printed)")
    ap.add_argument("--matrix", help="only row 7 with the additive matrix's depth (json here)")
    ap.add_argument("--matrix-cost", action="store_true",
                    help="only time the additive matrix's loops")
    ap.add_argument("--shipped", help="only the shipped path and the model before item 17 "
                    "on every image (json here)")
    ap.add_argument("--shipped-png", help="only their back-lit figure (docs/sun_depth_back.png)")
    args = ap.parse_args(argv)
    if args.shipped_png:
        figure(args.shipped_png, wired=True)
        return
    if args.shipped:
        with open(args.shipped, "w") as f:
            json.dump(shipped(), f, indent=1)
        return
    if args.matrix_cost:
        print(json.dumps(matrix_cost(), indent=1))
        return
    if args.matrix:
        with open(args.matrix, "w") as f:
            json.dump(matrix_probe(), f, indent=1)
        return
    if args.tolerance:
        tolerance()
        return
    if args.png:
        figure(args.png)
        return
    if args.cost_only:
        print(json.dumps(cost(), indent=1))
        return
    report = {"variants": {k: list(v) for k, v in VARIANTS.items()}, "rows": score()}
    if args.cost:
        report["cost"] = cost()
    for v, r in sorted(report["rows"].items(), key=lambda kv: kv[1]["objective"]):
        print(f"{v:<38} rule {r['objective']:.4f}  train {r['train_mean']:.3f} / "
              f"{r['train_worst']:.3f} ({r['train_worst_image']})  test {r['test_mean']:.3f} / "
              f"{r['test_worst']:.3f} ({r['test_worst_image']})  dense {r['dense_mean']:.3f} / "
              f"{r['dense_worst']:.3f}")
    with open(args.out, "w") as f:
        json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
