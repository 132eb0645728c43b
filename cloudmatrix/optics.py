"""Optical helpers: extinction of a Gaussian metaball, phase functions, luminance.

A metaball is a Gaussian blob of extinction coefficient ``density * exp(-|x-c|^2 / (2 sigma^2))``
with ``sigma = radius / 2``. Its footprint on the recording matrix is the disc of the full radius.
"""

from __future__ import annotations

import numpy as np

#: Rec. 709 luminance weights, used to compare the strength of coloured lights.
LUMA = np.array([0.2126, 0.7152, 0.0722])


def luminance(rgb) -> np.ndarray:
    """Luminance of RGB values along the last axis."""
    return np.asarray(rgb, dtype=np.float64) @ LUMA


def albedo_and_tint(rgb) -> tuple[float, np.ndarray]:
    """A scattering albedo colour -> (grey albedo, tint): the grey albedo is its luminance (the
    share of white light scattered, what the first pass carries from metaball to metaball); the
    tint (RGB, luminance 1) colours the light a metaball scatters, so albedo x tint = ``rgb``.
    Black: (0, white)."""
    c = np.clip(np.asarray(rgb, dtype=np.float64)[:3], 0.0, None)
    lum = float(c @ LUMA)
    if lum <= 0.0:
        return 0.0, np.ones(3)
    return min(lum, 1.0), c / lum


def peak_optical_depth(density, radius) -> np.ndarray:
    """Optical depth straight through the centre of a metaball: density * sigma * sqrt(2 pi)."""
    sigma = 0.5 * np.asarray(radius, dtype=np.float64)
    return np.asarray(density, dtype=np.float64) * sigma * np.sqrt(2.0 * np.pi)


def extinction_ratio(density, radius) -> np.ndarray:
    """The paper's extinction ratio e of a metaball: the share of light its footprint removes.

    The footprint (radius 2 sigma) takes the metaball's whole column mass, its Gaussian tails
    included: the mean optical depth over the disc is 2 pi sigma^2 tau0 / (pi (2 sigma)^2) =
    tau0 / 2, so e = 1 - exp(-tau0 / 2). Overlapping footprints then add up to the field's true
    optical depth on average (docs/algorithm.md)."""
    return 1.0 - np.exp(-0.5 * peak_optical_depth(density, radius))


def density_from_extinction(extinction, radius) -> np.ndarray:
    """Inverse of :func:`extinction_ratio`: the peak density giving extinction ratio e (< 1)."""
    tau0 = -2.0 * np.log1p(-np.asarray(extinction, dtype=np.float64))
    sigma = 0.5 * np.asarray(radius, dtype=np.float64)
    return tau0 / (sigma * np.sqrt(2.0 * np.pi))


def hg_forward_fraction(g: float, half_angle_deg: float) -> float:
    """Share of light a Henyey-Greenstein lobe scatters into the forward cone of the half angle."""
    if not -1.0 < g < 1.0:
        raise ValueError(f"phase_g = {g}: must be inside (-1, 1)")
    if not 0.0 < half_angle_deg <= 180.0:
        raise ValueError(f"cone_deg = {half_angle_deg}: must be in (0, 180]")
    if abs(g) < 1e-9:
        return float(0.5 * (1.0 - np.cos(np.radians(half_angle_deg))))
    mu0 = np.cos(np.radians(half_angle_deg))
    # CDF of cos(theta) for HG: P(mu <= m) = (1-g^2)/(2g) * ((1+g^2-2gm)^-1/2 - 1/(1+g))
    below = (1.0 - g * g) / (2.0 * g) * ((1.0 + g * g - 2.0 * g * mu0) ** -0.5 - 1.0 / (1.0 + g))
    return float(1.0 - below)


def rayleigh(cos_theta) -> np.ndarray:
    """The simple Rayleigh phase function 3/4 (1 + cos^2) used by Eq. 4 (mean 1 over the sphere)."""
    c = np.asarray(cos_theta, dtype=np.float64)
    return 0.75 * (1.0 + c * c)


def henyey_greenstein(cos_theta, g: float) -> np.ndarray:
    """HG phase normalised to mean 1 over the sphere (4 pi times the usual 1/sr form)."""
    c = np.asarray(cos_theta, dtype=np.float64)
    return (1.0 - g * g) / (1.0 + g * g - 2.0 * g * c) ** 1.5
