"""Issue 14 candidate (b'): a delta-M discrete-ordinates solve on a coarse grid, fed by the beam.

    nice -n 10 .venv/bin/python -m benchmarks.ms_transport [--resolution 32] [--iterations 30]

Unlike the diffusion study's grid (a fitted gain was needed: unfitted diffusion is 3x too bright
from the side), this solves the transport equation itself, with the medium's HG phase split by
delta-M (f = the forward share, the rest a lobe of g' = (g - f) / (1 - f), e.g. Wiscombe 1977):

    dL/ds = -sigma_t' L + sigma_s' [D' p'(s . w) + (phi + 3 g' F . w) / 4 pi],
    sigma_t' = sigma_t - f sigma_s,  sigma_s' = (1 - f) sigma_s,

along the 26 lattice directions of the grid (upwind, exact exponential per cell step), the
scattered light's phase cut to its P1 part (phi the fluence, F the flux), source iteration from
zero. D' is the beam with the reduced extinction (what delta-M leaves in the forward peak):
``exp(-(1 - f albedo) tau)``, tau the exact optical depth toward the sun (study) or the first
pass's own beam with the density scaled by (1 - f albedo) (``--beam first_pass``, shippable).
Pass two per metaball, toward the eye e (mean-1 phase, before albedo / 4 pi as in the shipped
model): ``D' HG(cos, 0.85) + 4 pi f L(e) + (1 - f) (phi + 3 g' F . e)``; the columns are also
fitted (benchmarks.ms_candidates' fit, training clouds only) as a check of what a gain buys.
The grid is the diffusion study's (cubic cells, ``resolution`` along the longest axis, the
metaballs splatted mass-conserving).
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np

import cloudmatrix as cm
from cloudmatrix import kernels, multiple_scattering, shapes

from . import evaluate as ev
from . import ms_candidates as mc
from . import ms_features as mf
from .refs import scene

OFFSETS = multiple_scattering.OFFSETS  # the core's 26 lattice directions
DIRS = multiple_scattering.DIRECTIONS


def solid_angles(n=400_000, seed=1) -> np.ndarray:
    """Each lattice direction's share of the sphere (its Voronoi cell), in sr."""
    v = np.random.default_rng(seed).normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1)[:, None]
    near = np.argmax(v @ DIRS.T, axis=1)
    return np.bincount(near, minlength=len(DIRS)) / n * 4 * math.pi


OMEGA = solid_angles()


def _sweep_loop(sig, src, offsets, lengths, out):
    """One transport sweep per direction d: out[d] = upwind march of the source function
    src[d] (per unit extinction) through sig, zero light entering the grid."""
    nx, ny, nz = sig.shape
    for d in range(offsets.shape[0]):
        ox, oy, oz = offsets[d, 0], offsets[d, 1], offsets[d, 2]
        ds = lengths[d]
        for a in range(nx):
            x = a if ox >= 0 else nx - 1 - a
            for b in range(ny):
                y = b if oy >= 0 else ny - 1 - b
                for c in range(nz):
                    z = c if oz >= 0 else nz - 1 - c
                    ux, uy, uz = x - ox, y - oy, z - oz
                    s1, j1 = sig[x, y, z], src[d, x, y, z]
                    if 0 <= ux < nx and 0 <= uy < ny and 0 <= uz < nz:
                        l0, s0, j0 = out[d, ux, uy, uz], sig[ux, uy, uz], src[d, ux, uy, uz]
                    else:
                        l0, s0, j0 = 0.0, s1, j1
                    st = 0.5 * (s0 + s1) * ds
                    t = math.exp(-st)
                    out[d, x, y, z] = l0 * t + 0.5 * (j0 + j1) * (1.0 - t)
    return out


def _beam_loop(sig, s, h, tau):
    """Optical depth from each cell centre toward the light (travel direction s) through sig,
    slab by slab along s's dominant axis: tau(x) = tau(x - s dt) + sig dt, the upwind point
    bilinear in the previous slab (zero outside the grid)."""
    n = sig.shape
    ax = 0
    for a in range(3):
        if abs(s[a]) > abs(s[ax]):
            ax = a
    b1, b2 = (ax + 1) % 3, (ax + 2) % 3
    dt = h / abs(s[ax])  # path length per slab
    step = 1 if s[ax] > 0 else -1
    q1, q2 = -s[b1] * dt / h, -s[b2] * dt / h  # upwind offset in cells within the slab
    idx = np.zeros(3, np.int64)
    for m in range(n[ax]):
        i = m if step > 0 else n[ax] - 1 - m
        for j in range(n[b1]):
            for k in range(n[b2]):
                idx[ax], idx[b1], idx[b2] = i, j, k
                here = sig[idx[0], idx[1], idx[2]]
                up = 0.0
                upsig = 0.0
                iu = i - step
                if 0 <= iu < n[ax]:
                    u1, u2 = j + q1, k + q2
                    j0, k0 = int(math.floor(u1)), int(math.floor(u2))
                    f1, f2 = u1 - j0, u2 - k0
                    for dj in range(2):
                        for dk in range(2):
                            jj, kk = j0 + dj, k0 + dk
                            if 0 <= jj < n[b1] and 0 <= kk < n[b2]:
                                w = (f1 if dj else 1.0 - f1) * (f2 if dk else 1.0 - f2)
                                idx[ax], idx[b1], idx[b2] = iu, jj, kk
                                up += w * tau[idx[0], idx[1], idx[2]]
                                upsig += w * sig[idx[0], idx[1], idx[2]]
                idx[ax], idx[b1], idx[b2] = i, j, k
                tau[idx[0], idx[1], idx[2]] = up + 0.5 * (here + upsig) * dt
    return tau


def grid_beam(sig, sun_dir, h):
    """(nx, ny, nz) optical depth toward the sun from each cell centre."""
    tau = np.zeros_like(sig)
    return _loop(_beam_loop)(np.ascontiguousarray(sig), np.asarray(sun_dir, np.float64), h, tau)


def _loop(fn):
    return (kernels.compiled(fn) if kernels.active() == "numba" else None) or fn


def solve(sig_t, sig_s, sun_source, h, g_prime, iterations, radiance=None):
    """Radiance (26, nx, ny, nz) of the scattered light; ``sun_source`` (26, ...) is the first
    scattering's emission sigma_s' D' p'(s . w) per unit volume and sr."""
    sweep = _loop(_sweep_loop)
    lengths = h * np.linalg.norm(OFFSETS, axis=1).astype(np.float64)
    safe = np.maximum(sig_t, 1e-9)
    albedo = sig_s / safe
    rad = np.zeros((len(DIRS),) + sig_t.shape) if radiance is None else radiance
    for _ in range(iterations):
        phi = np.tensordot(OMEGA, rad, 1)
        flux = np.tensordot(DIRS.T * OMEGA, rad, 1)  # (3, ...)
        scat = (phi[None] + 3.0 * g_prime * np.tensordot(DIRS, flux, 1)) / (4 * math.pi)
        src = albedo[None] * scat + sun_source / safe[None]
        rad = sweep(sig_t, np.ascontiguousarray(src), OFFSETS, lengths, np.zeros_like(rad))
    return rad


def solve_fast(sig_t, sig_s, sun_emission, p_sun, h, g_prime, iterations, eye):
    """(fluence, flux (3, ...), radiance along lattice direction ``eye``) of :func:`solve`'s
    problem by the core's compiled source iteration (``multiple_scattering._iterate_loop``);
    sun_emission x p_sun[d] is its sun_source. The radiance along ``eye`` is that direction's
    sweep of the last iteration, run once more on its own."""
    safe = np.maximum(sig_t, 1e-9)
    trans = multiple_scattering._step_transmittance(sig_t, h)
    loop = _loop(multiple_scattering._iterate_loop)
    mom = np.zeros((4,) + sig_t.shape)

    def iterate(moments, directions, count, radiance):
        loop(trans[directions], sig_s / safe, sun_emission / safe, p_sun[directions],
             DIRS[directions], OMEGA[directions], OFFSETS[directions], 3.0 * g_prime, count,
             moments, radiance, np.zeros(sig_t.shape))

    every = np.arange(len(DIRS))
    if iterations > 1:
        iterate(mom, every, iterations - 1, np.zeros(sig_t.shape))
    l_eye = np.zeros(sig_t.shape)
    iterate(mom.copy(), np.array([eye]), 1, l_eye)
    iterate(mom, every, 1, np.zeros(sig_t.shape))
    return mom[0], mom[1:], l_eye


def hg_per_sr(cos, g):
    return (1 - g * g) / (4 * math.pi * (1 + g * g - 2 * g * cos) ** 1.5)


class Transport:
    def __init__(self, dif, resolution=32, f=0.7225, g=0.85, iterations=30, fast=True):
        self.dif, self.f, self.g, self.fast = dif, f, g, fast
        self.g_prime = (g - f) / (1 - f)
        self.model = dif.DiffusionModel(resolution=resolution)
        self.iterations = iterations

    def columns(self, mb, sun_dir, d_reduced, eye):
        """(N, 3): the beam, 4 pi f L(e) and (1 - f)(phi + 3 g' F.e) at each metaball, per unit
        irradiance; d_reduced: D' per metaball."""
        dif = self.dif
        grid = dif.make_grid(mb, self.model)
        mass = dif.gaussian_mass(mb)
        alb = mb.albedo
        if d_reduced is None:  # the beam marched on the grid itself
            fields = dif.splat(mb, grid, np.stack([mass, mass * alb], 1))
            sig_t = fields[..., 0] - self.f * fields[..., 1]
            beam_grid = np.exp(-grid_beam(sig_t, sun_dir, grid.h))
            fields = np.concatenate([fields, (fields[..., 1] * beam_grid)[..., None]], -1)
            self.beam_at = dif._gather([beam_grid], grid, mb.centers)[:, 0]
        else:
            fields = dif.splat(mb, grid, np.stack([mass, mass * alb, mass * alb * d_reduced], 1))
        sig_t = fields[..., 0] - self.f * fields[..., 1]
        sig_s = (1 - self.f) * fields[..., 1]
        p = hg_per_sr(DIRS @ sun_dir, self.g_prime)
        p = p / (p * OMEGA).sum()  # the discrete phase keeps the scattered energy
        near = int(np.argmax(DIRS @ eye))
        if self.fast:
            phi, flux, l_eye = solve_fast(sig_t, sig_s, (1 - self.f) * fields[..., 2], p,
                                          grid.h, self.g_prime, self.iterations, near)
            rad = None
        else:
            sun_source = (1 - self.f) * fields[None, ..., 2] * p[:, None, None, None]
            rad = solve(sig_t, sig_s, sun_source, grid.h, self.g_prime, self.iterations)
            phi = np.tensordot(OMEGA, rad, 1)
            flux = np.tensordot(DIRS.T * OMEGA, rad, 1)
            l_eye = rad[near]
        got = dif._gather([phi, flux[0], flux[1], flux[2], l_eye], grid, mb.centers)
        fe = got[:, 1:4] @ eye
        self.phi_at, self.fe_at = got[:, 0], fe
        return np.stack([4 * math.pi * self.f * got[:, 4],
                         (1 - self.f) * (got[:, 0] + 3 * self.g_prime * fe)], 1), rad


def reduced_beam(mb, sun_dir, f, tau=None, pixel=None):
    if tau is not None:
        return np.exp(-(1 - f * 0.99) * tau)
    thin = cm.Metaballs(mb.centers, mb.radii, density=mb.density * (1 - f * mb.albedo),
                        albedo=mb.albedo)
    res = cm.first_pass(thin, [cm.DirectionalLight(sun_dir)], pixel_size=pixel, scale=0.5,
                        forward_fraction=0.0)
    return res.parts[0].scalar.astype(np.float64)


def add_columns(data, tr: Transport, beam: str, log=print):
    """data[name/sun/ms_beam|ms_fe|ms_p1] for every image."""
    for name in mf.CLOUDS:
        mb = ev.metaballs(name)
        pixel = float(np.median(mb.radii)) / 10.0
        for _, sun in mf.images(data, (name,)):
            k = f"{name}/{sun}/"
            d = scene.sun_direction(sun)
            if beam == "grid":
                cols, _ = tr.columns(mb, d, None, ev.TO_EYE)
                dr = tr.beam_at
            else:
                dr = reduced_beam(mb, d, tr.f, data[k + "tau"] if beam == "exact" else None,
                                  pixel)
                cols, _ = tr.columns(mb, d, dr, ev.TO_EYE)
            data[k + "ms_beam"], data[k + "ms_fe"], data[k + "ms_p1"] = dr, cols[:, 0], cols[:, 1]
            data[k + "ms_phi"], data[k + "ms_flux_e"] = tr.phi_at, tr.fe_at
        log(f"  {name} done")


def hg_prime(f, cos):
    return mc.hg(cos, (0.85 - F_SHARE[0]) / (1 - F_SHARE[0]))


F_SHARE = [0.7225]  # set by main from --f


def diffuse(f):
    return f["ms_fe"] + f["ms_p1"]


#: pass-two variants of the beam's own single scattering toward the eye (the diffuse part is
#: the solve's): "delta-M" the reduced beam with the full lobe (double counts the forward
#: peak), "truncated" the reduced beam with delta-M's truncated lobe, "TMS" (Nakajima &
#: Tanaka 1988) the exact single scattering of the unreduced beam exp(-tau) in its place,
#: "TMS first pass" the same with the shipped first pass's beam D.
BEAMS = {
    "delta-M": lambda f: f["ms_beam"] * mc.hg(f["cos"], 0.85),
    "truncated": lambda f: f["ms_beam"] * (1 - F_SHARE[0]) * hg_prime(f, f["cos"]),
    "TMS": lambda f: np.exp(-f["tau"]) * mc.hg(f["cos"], 0.85),
    "TMS first pass": lambda f: f["D"] * mc.hg(f["cos"], 0.85),
}
#: ... and the light delta-M keeps in the beam (D' - exp(-tau): scattered into the forward
#: peak) scattered toward the eye with a broader lobe g_peak, one constant fitted on training
PEAK_GS = (0.5, 0.6, 0.65, 0.7, 0.75, 0.8)
for _g in PEAK_GS:
    BEAMS[f"TMS + peak {_g}"] = (lambda g: lambda f: np.exp(-f["tau"]) * mc.hg(f["cos"], 0.85)
                                 + (f["ms_beam"] - np.exp(-f["tau"])) * mc.hg(f["cos"], g))(_g)
    BEAMS[f"TMS first pass + peak {_g}"] = (
        lambda g: lambda f: f["D"] * mc.hg(f["cos"], 0.85)
        + np.maximum(f["ms_beam"] - f["D"], 0.0) * mc.hg(f["cos"], g))(_g)


def peak_lobe(cos, g_peak=0.85):
    """The part of HG(g_peak) that delta-M's truncated lobe (1 - f) HG(g') leaves out, >= 0:
    the forward peak alone (zero toward the side)."""
    f = F_SHARE[0]
    return max(mc.hg(cos, g_peak) - (1 - f) * mc.hg(cos, (0.85 - f) / (1 - f)), 0.0)


for _g in (0.85, 0.8, 0.75, 0.7, 0.65, 0.6, 0.5):
    BEAMS[f"TMS first pass + clipped peak {_g}"] = (
        lambda g: lambda f: f["D"] * mc.hg(f["cos"], 0.85)
        + np.maximum(f["ms_beam"] - f["D"], 0.0) * peak_lobe(f["cos"], g))(_g)


def p1_diffuse(f):
    """The scattered light's in-scatter toward the eye from its P1 moments alone: delta-M's
    f L(e) + (1 - f) (phi + 3 g' F.e) with L(e) ~ (phi + 3 F.e) / 4 pi is phi + 3 g F.e."""
    return f["ms_phi"] + 3 * 0.85 * f["ms_flux_e"]


def unfitted(beam):
    return lambda f: (BEAMS[beam](f) + diffuse(f))[:, None]


def fitted(beam):
    return lambda f: np.stack([BEAMS[beam](f), f["ms_fe"], f["ms_p1"]], 1)


def _best(fn, repeats):
    fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(1e3 * (time.perf_counter() - t0))
    return round(min(ts), 2), round(float(np.median(ts)), 2)


#: the split model's first pass (presets.PHYSICAL_FIRST_PASS before issue 14), without its sky
SPLIT_FIRST_PASS = {"forward_fraction": None, "ring_factor": None, "sample_depth": 1.0,
                    "direct": True, "exact_mass": True, "own_layer": True}
#: the split model's pass two (presets.PHYSICAL_PHASE before issue 14)
SPLIT_PHASE = cm.SplitPhase(direct_g=0.85, diffuse_g=0.5, diffuse_gain=4.9)
#: the shipped model's first pass without its solve was the split model's until issue 14's item 12
#: (docs/evaluation.md); since then it is the beam alone (forward fraction 0, the sky's own
#: fraction apart): "beam only + solve" below is the shipped path, "split's first pass + solve"
#: the one before (the labels of docs/ms_transport_timing.json, measured before item 12)
#: the multiple-scattering model's first pass without its solve (the beam: forward fraction 0)
BEAM_FIRST_PASS = {"forward_fraction": 0.0, "ring_factor": None, "sample_depth": 1.0,
                   "exact_mass": True, "own_layer": True}


def timing_clouds(repeats=9) -> dict:
    """:func:`timing` on the bench's 24 000-metaball cumulus and on the study's cumulus_b (3000
    metaballs, its pixel size: median radius / 10)."""
    study = ev.metaballs("cumulus_b")
    return {"cumulus 24000 (bench_first_pass)": timing(repeats),
            "cumulus_b 3000 (study)": timing(repeats, study,
                                             float(np.median(study.radii)) / 10.0)}


def timing(repeats=9, mb=None, pixel_size=None) -> dict:
    """ms (fastest, median of ``repeats``, interleaved rounds) on the 24 000-metaball cumulus of
    benchmarks/bench_first_pass.py (its sun, scale 0.5, default pixel size, no sky, numba): the
    plain first pass (defaults), the split model's, the multiple-scattering model's without and
    with its solve (the sun turned on an unchanged cloud: the grid kept; cold: every cache of
    the solve cleared), its per-point terms, and the solve's steps; ratios to the plain first
    pass of the same run."""
    mb = shapes.cumulus(24_000, seed=1) if mb is None else mb
    suns = [cm.DirectionalLight((0.35 + 0.01 * k, 0.25, -1.0)) for k in range(2)]
    turn = iter(range(10**9))
    model = multiple_scattering.MultipleScattering()
    moments = multiple_scattering.MultipleScattering(lobe_fit=None)

    def pass_of(kw, cold=False):
        def run():
            if cold:
                multiple_scattering._MEDIA.clear()
            return cm.first_pass(mb, [suns[next(turn) % 2]], scale=0.5, pixel_size=pixel_size,
                                 **kw)
        return run

    res = cm.first_pass(mb, [suns[0]], scale=0.5, pixel_size=pixel_size, **BEAM_FIRST_PASS,
                        multiple_scattering=model)
    (medium,) = multiple_scattering._medium(mb, model)  # one cloud: one piece
    grid, sig_t = medium.grid, medium.sig_t
    s = np.asarray(suns[0].direction, np.float64)
    beam = multiple_scattering.march(sig_t, np.zeros_like(sig_t), s, grid.h, entering=1.0)
    mass = multiple_scattering.gaussian_mass(mb)
    loop = multiple_scattering._loop(multiple_scattering._iterate_loop)

    def iterate():
        loop(medium.trans, medium.albedo, medium.albedo * beam,
             multiple_scattering.sun_phase(s, model.g_prime), DIRS,
             multiple_scattering.solid_angles(), OFFSETS, 3.0 * model.g_prime, model.iterations,
             np.zeros((4,) + grid.shape), np.zeros(grid.shape), np.zeros(grid.shape))

    cases = {
        "plain first pass": pass_of({}),
        "split model's first pass (direct=True)": pass_of(SPLIT_FIRST_PASS),
        "beam only (forward_fraction 0)": pass_of(BEAM_FIRST_PASS),
        "before item 12: split's first pass + solve, sun turned (grid kept)":
            pass_of({**SPLIT_FIRST_PASS, "multiple_scattering": model}),
        "before item 12: split's first pass + solve, cold (grid splatted)":
            pass_of({**SPLIT_FIRST_PASS, "multiple_scattering": model}, cold=True),
        "before the lobe fit (lobe_fit None), sun turned":
            pass_of({**SPLIT_FIRST_PASS, "multiple_scattering": moments}),
        "before the lobe fit (lobe_fit None), cold":
            pass_of({**SPLIT_FIRST_PASS, "multiple_scattering": moments}, cold=True),
        "shipped: beam only + solve, sun turned (grid kept)":
            pass_of({**BEAM_FIRST_PASS, "multiple_scattering": model}),
        "shipped: beam only + solve, cold (grid splatted)":
            pass_of({**BEAM_FIRST_PASS, "multiple_scattering": model}, cold=True),
        "per-point terms (point_terms)": lambda: multiple_scattering.point_terms(mb, res),
        "solve: splat": lambda: multiple_scattering.splat(mb, grid, np.stack(
            [mass, mass * mb.albedo], 1)),
        "solve: step transmittances": lambda: multiple_scattering._step_transmittance(
            sig_t, grid.h),
        "solve: beam march": lambda: multiple_scattering.march(sig_t, np.zeros_like(sig_t), s,
                                                               grid.h, entering=1.0),
        f"solve: {model.iterations} source iterations": iterate,
        "solve: the lobe fit (radiance along 26 directions + fit)":
            lambda: multiple_scattering.fit_lobe(
                res.scattering[0].pieces[0], medium.trans, s, model,
                multiple_scattering._read_cells(grid, mb.centers)),
        "solve: gather at the metaballs": lambda: multiple_scattering.gather(
            [beam, *res.scattering[0].moments], grid, mb.centers),
    }
    times = {k: [] for k in cases}
    for fn in cases.values():
        fn()  # compile / warm
    for _ in range(repeats):  # interleaved: the machine's load drifts alike for every row
        for k, fn in cases.items():
            t0 = time.perf_counter()
            fn()
            times[k].append(1e3 * (time.perf_counter() - t0))
    multiple_scattering._MEDIA.clear()
    plain = min(times["plain first pass"]), float(np.median(times["plain first pass"]))
    out = {"grid": list(grid.shape), "metaballs": len(mb)}
    for k, ts in times.items():
        ms_ = (round(min(ts), 2), round(float(np.median(ts)), 2))
        out[k] = dict(ms=ms_, x_plain=(round(ms_[0] / plain[0], 3), round(ms_[1] / plain[1], 3)))
    return out


#: the core rows: multiple_scattering.colours with each toward-eye form, and the shipped path
#: (composite's shade with MultipleScatteringPhase, from the per-point terms, at the camera)
#: "B+E": beam_term B (multiple_scattering.BEAM_TERMS; "excess": the model as first shipped,
#: "series": multiple_scattering.forward_series at every angle) with eye_term E
CORE_FORMS = multiple_scattering.EYE_TERMS + ("shipped", "excess+lobe", "series+lobe",
                                              "series+march")


def core_colours(mb, res, form, model):
    """(N,) per-metaball radiance per unit albedo / 4 pi of one core form."""
    if form == "shipped":
        col = cm.shade(mb, res, ev.TO_EYE, orthographic=True,  # the study camera's
                       phase=cm.MultipleScatteringPhase(model.g, model.peak_g))[:, 0] / (4 * math.pi)
    elif "+" in form:
        beam, eye = form.split("+")
        col = multiple_scattering.colours(mb, res, ev.TO_EYE, model, eye_term=eye,
                                          beam_term=beam)[:, 0]
    else:
        col = multiple_scattering.colours(mb, res, ev.TO_EYE, model, eye_term=form)[:, 0]
    return col / (mb.albedo / (4 * math.pi))


def core_candidate(data, model=None, forms=CORE_FORMS, log=print, **first_pass_kw) -> dict:
    """The core model, cloudmatrix.multiple_scattering through first_pass's option (on the
    shipped first pass, the split model's without its sky, unless ``first_pass_kw``), scored on every image of the 128-px set per form of its toward-eye
    term (multiple_scattering.EYE_TERMS; "shipped": the composite's path from the per-point
    terms, the shader's)."""
    model = model or multiple_scattering.MultipleScattering()
    errors = {form: {} for form in forms}
    for name in mf.CLOUDS:
        mb = ev.metaballs(name)
        pixel = float(np.median(mb.radii)) / 10.0
        for img in mf.images(data, (name,)):
            res = cm.first_pass(mb, [cm.DirectionalLight(scene.sun_direction(img[1]))],
                                pixel_size=pixel, scale=0.5,
                                **{**(first_pass_kw or SPLIT_FIRST_PASS),
                                   "multiple_scattering": model})
            for form in forms:
                per = core_colours(mb, res, form, model)
                errors[form][img] = mc.err(*mc.design(data, img,
                                                      lambda f, per=per: per[:, None]),
                                           np.ones(1))
    out = {}
    for form, errs in errors.items():
        out[form] = row = dict(
            train=mc.summary({k: v for k, v in errs.items() if k[0] in mf.TRAIN}),
            test=mc.summary({k: v for k, v in errs.items() if k[0] in mf.TEST}),
            images={f"{k[0]}/{k[1]}": v for k, v in errs.items()})
        log(f"core {form:8s}: train {row['train']['mean']:.3f}/{row['train']['worst']:.3f} "
            f"test {row['test']['mean']:.3f}/{row['test']['worst']:.3f} "
            + " ".join(f"{s}:{v:.2f}" for s, v in row["test"]["per_sun"].items()))
    return dict(model=str(model), forms=out)


RENDER_SUNS = ("above", "side", "back", "low5_back")


def renders(path, cloud="cumulus_b", suns=RENDER_SUNS, log=print) -> dict:
    """Contact sheet, rows = suns: Mitsuba | the split model | the multiple-scattering model
    before the lobe fit (``lobe_fit=None``) | as shipped (all by cloudmatrix.composite from
    their first pass and phase, the shipped path) at the truth's 128 px, each row at the truth's
    exposure; returns each model's bias (mean / the truth's mean - 1) over the cloud blocks.
    Suns without a cached truth for the cloud are skipped."""
    from PIL import Image

    truth = ev.load_truth(mf.WIDTH)
    mb = ev.metaballs(cloud)
    cam = ev.camera(cloud, mf.WIDTH)
    pixel = float(np.median(mb.radii)) / 10.0
    models = {"before the lobe fit": multiple_scattering.MultipleScattering(lobe_fit=None),
              "multiple scattering": multiple_scattering.MultipleScattering()}
    rows, bias = [], {}
    for sun in [s for s in suns if (cloud, s) in truth]:
        ref = truth[(cloud, sun)][0]
        light = cm.DirectionalLight(scene.sun_direction(sun))
        images = {"split": cm.composite(mb, cm.first_pass(mb, [light], pixel_size=pixel,
                                                          scale=0.5, **SPLIT_FIRST_PASS),
                                        cam, phase=SPLIT_PHASE)}
        for label, model in models.items():
            res = cm.first_pass(mb, [light], pixel_size=pixel, scale=0.5, **SPLIT_FIRST_PASS,
                                multiple_scattering=model)
            images[label] = cm.composite(mb, res, cam,
                                         phase=cm.MultipleScatteringPhase(model.g, model.peak_g))
        for img in images.values():
            img[..., :3] /= 4 * math.pi  # the models' images / 4 pi are radiance
        _, exposure = scene.tonemap(ref)
        rows.append(np.concatenate([scene.tonemap(img, exposure)[0]
                                    for img in (ref, *images.values())], 1))
        m = scene.cloud_blocks(ref)
        r = scene.luminance_blocks(ref)[m].mean()
        bias[sun] = {k: float(scene.luminance_blocks(img)[m].mean() / r - 1)
                     for k, img in images.items()}
        log(f"{cloud} {sun}: bias " + ", ".join(f"{k} {v:+.2f}" for k, v in bias[sun].items()))
    Image.fromarray(np.concatenate(rows, 0)).save(path)
    return bias


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", default=mf.DEFAULT_CACHE)
    ap.add_argument("--resolution", type=int, default=32)
    ap.add_argument("--iterations", type=int, default=30)
    ap.add_argument("--f", type=float, default=0.7225)
    ap.add_argument("--beam", choices=("exact", "first_pass", "grid"), default="exact")
    ap.add_argument("--time", action="store_true")
    ap.add_argument("--repeats", type=int, default=9, help="--time's interleaved rounds")
    ap.add_argument("--fit", action="store_true", help="also fit the three columns' weights")
    ap.add_argument("--save", help="keep the solve's columns in this .npz")
    ap.add_argument("--reuse", help="read the solve's columns from --save's .npz")
    ap.add_argument("--renders", metavar="PNG", help="only the contact sheet (--cloud)")
    ap.add_argument("--cloud", default="cumulus_b", help="--renders' cloud")
    ap.add_argument("--suns", default=",".join(RENDER_SUNS), help="--renders' suns")
    ap.add_argument("--core", action="store_true",
                    help="score cloudmatrix.multiple_scattering (the core form) only")
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    if args.renders:
        renders(args.renders, args.cloud, tuple(args.suns.split(",")))
        return
    if args.core:
        row = core_candidate(mf.load(args.cache))
        if args.out:
            with open(args.out, "w") as fh:
                json.dump(row, fh, indent=1)
        return
    if args.time:
        print(json.dumps(timing_clouds(args.repeats), indent=1))
        return
    dif = mf.diffusion_module()
    tr = Transport(dif, args.resolution, args.f, iterations=args.iterations)
    data = mf.load(args.cache)
    if args.reuse:
        data.update(mf.load(args.reuse))
    else:
        add_columns(data, tr, args.beam)
        if args.save:
            np.savez(args.save, **{k: v for k, v in data.items() if "/ms_" in k})
    F_SHARE[0] = args.f
    report = {}
    for beam in BEAMS:
        tr_e = mc.score(data, unfitted(beam), np.ones(1), mf.TRAIN)
        te_e = mc.score(data, unfitted(beam), np.ones(1), mf.TEST)
        report[f"unfitted, {beam}"] = row = dict(train=mc.summary(tr_e), test=mc.summary(te_e))
        print(f"unfitted, {beam:<16} train {row['train']['mean']:.3f}/{row['train']['worst']:.3f}"
              f" test {row['test']['mean']:.3f}/{row['test']['worst']:.3f}",
              " ".join(f"{s}:{v:.2f}" for s, v in row["test"]["per_sun"].items()), flush=True)
    for g in (0.75, 0.7, 0.65):
        basis = (lambda gp: lambda f: (BEAMS[f"TMS first pass + clipped peak {gp}"](f)
                                       + p1_diffuse(f))[:, None])(g)
        tr_e = mc.score(data, basis, np.ones(1), mf.TRAIN)
        te_e = mc.score(data, basis, np.ones(1), mf.TEST)
        report[f"unfitted, P1 diffuse, clipped peak {g}"] = row = dict(
            train=mc.summary(tr_e), test=mc.summary(te_e))
        print(f"unfitted, P1 diffuse, clipped peak {g}: train {row['train']['mean']:.3f}/"
              f"{row['train']['worst']:.3f} test {row['test']['mean']:.3f}/"
              f"{row['test']['worst']:.3f}",
              " ".join(f"{s}:{v:.2f}" for s, v in row["test"]["per_sun"].items()), flush=True)
    if args.fit:
        for beam in BEAMS:
            report[f"fitted, {beam}"] = mc.run_candidate(data, f"S_N fitted, {beam}",
                                                         {"3 weights": fitted(beam)})
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(dict(settings=vars(args), **report), fh, indent=1)


if __name__ == "__main__":
    main()
