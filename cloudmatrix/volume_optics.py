"""A volume shader's inputs -> the optics of a metaball cloud (no bpy).

Cycles' Principled Volume (``intern/cycles/kernel/svm/closure.h``, ``svm_node_principled_volume``)
gives, per colour channel, with ``D`` = Density x the density grid's value::

    scattering  = D * color
    absorption  = D * max(1 - color, 0) * max(1 - sqrt(absorption_color), 0)
    extinction  = scattering + absorption            (per scene unit)

and a Henyey-Greenstein lobe of g = Anisotropy. Volume Scatter: scattering = extinction = D * color
(albedo 1); Volume Absorption: absorption = D * (1 - color), nothing scattered. A CloudMatrix
cloud has one scalar extinction and albedo, so the channels are reduced with the Rec. 709
luminance weights (the brightness a grey light sees).

:func:`block_peak_density` turns an extinction coefficient per unit, averaged over a lattice block,
into the peak coefficient of the Gaussian metaball standing for that block, keeping the block's
optical mass (extinction x volume, the integral that decides how much light the block removes).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .optics import LUMA, albedo_and_tint

#: integral of exp(-|x|^2 / (2 sigma^2)) over space, divided by sigma^3
GAUSS_VOLUME = (2.0 * math.pi) ** 1.5


@dataclass(frozen=True)
class VolumeOptics:
    """What a volume shader asks for, in the cloud's scalar terms.

    density: extinction coefficient per scene unit at grid value 1 (Cycles' Density input times the
    luminance share of the extinction colour). albedo: scattered share of the extinction, [0, 1].
    g: Henyey-Greenstein anisotropy, (-1, 1). grid: the grid the shader reads ('' = not said).
    tint: the colour of the scattering albedo (RGB, luminance 1; ``optics.albedo_and_tint``), kept
    out of the repr and comparisons (the signatures of clouds saved before it existed).
    """

    density: float
    albedo: float
    g: float
    grid: str = ""
    tint: tuple = field(default=(1.0, 1.0, 1.0), repr=False, compare=False)


def _tint(scatter, extinction) -> tuple:
    """The tint of the per-channel albedo scatter / extinction (white where nothing is)."""
    ext = np.asarray(extinction, np.float64)
    rgb = np.divide(scatter, ext, out=np.zeros(3), where=ext > 0)
    return tuple(float(v) for v in albedo_and_tint(rgb)[1])


def _lum(rgb) -> float:
    return float(np.asarray(rgb, np.float64)[:3] @ LUMA)


def _g(anisotropy: float) -> float:
    return float(np.clip(anisotropy, -0.99, 0.99))


def from_principled(density, color, absorption_color, anisotropy, grid="") -> VolumeOptics:
    """Principled Volume inputs (colours RGB in [0, inf)) -> optics, as Cycles evaluates them."""
    c = np.clip(np.asarray(color, np.float64)[:3], 0.0, None)
    ac = np.sqrt(np.clip(np.asarray(absorption_color, np.float64)[:3], 0.0, None))
    scatter = c
    absorb = np.clip(1.0 - c, 0.0, None) * np.clip(1.0 - ac, 0.0, None)
    ext = _lum(scatter + absorb)
    albedo = _lum(scatter) / ext if ext > 0 else 0.0
    return VolumeOptics(max(float(density), 0.0) * ext, float(np.clip(albedo, 0, 1)), _g(anisotropy),
                        grid, _tint(scatter, scatter + absorb))


def from_scatter(density, color, anisotropy) -> VolumeOptics:
    """Volume Scatter: scattering = density x colour, nothing absorbed. The cloud's extinction is
    the luminance of the scattering colour times the density, its albedo 1."""
    c = np.clip(np.asarray(color, np.float64)[:3], 0.0, None)
    return VolumeOptics(max(float(density), 0.0) * _lum(c), 1.0, _g(anisotropy))


def from_absorption(density, color) -> VolumeOptics:
    """Volume Absorption: absorption = density x (1 - colour) (colour is what passes); albedo 0."""
    c = np.clip(np.asarray(color, np.float64)[:3], 0.0, 1.0)
    return VolumeOptics(max(float(density), 0.0) * _lum(1.0 - c), 0.0, 0.0)


def block_peak_density(extinction, spacing, radius) -> np.ndarray:
    """Peak extinction coefficient of Gaussian metaballs (sigma = radius / 2) that carry the optical
    mass of cubic blocks of side ``spacing`` with mean extinction ``extinction`` (per unit):
    peak x (2 pi)^(3/2) sigma^3 = extinction x spacing^3. Shapes broadcast; units: 1 / length."""
    return gaussian_peak(np.asarray(extinction, np.float64) * np.asarray(spacing, np.float64) ** 3,
                         radius)


def gaussian_peak(mass, radius) -> np.ndarray:
    """Peak extinction coefficient of Gaussian metaballs (sigma = radius / 2) of optical mass
    ``mass`` (extinction x volume): peak x (2 pi)^(3/2) sigma^3 = mass."""
    sigma = 0.5 * np.asarray(radius, np.float64)
    return mass / (GAUSS_VOLUME * sigma**3)


def split_lobes(g: float, fitted_direct_g: float, fitted_diffuse_g: float) -> tuple[float, float]:
    """(direct g, diffuse g) of the split phase model for a medium of anisotropy ``g``: the direct
    beam gets the medium's lobe; the already-scattered light the fitted broader lobe scaled by the
    same ratio (an isotropic medium scatters its diffuse light isotropically too)."""
    ratio = fitted_diffuse_g / fitted_direct_g if abs(fitted_direct_g) > 1e-9 else 0.0
    return float(g), float(np.clip(g * ratio, -0.99, 0.99))
