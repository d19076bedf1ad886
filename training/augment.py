"""Colour and noise augmentation that keeps the polarisation physics consistent.

A polarisation camera sees one scene through four analysers, so anything that changes the light or
the sensor response acts on all four angles alike:

* colour / brightness: one gain per colour channel, applied to every Stokes component (equivalently
  to every polariser angle) -> DoLP and AoLP unchanged. No per-angle independent jitter.
* noise: added to the four polariser intensities (shot-like + read-like Gaussian), clipped at 0,
  then Stokes re-derived by least squares. Noise can push DoLP above 1; those pixels get S1, S2
  scaled back onto the physical cone S0 = |S12| (AoLP kept).

Randomness only from the ``numpy.random.Generator`` passed in.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from polarimetry import intensities_from_stokes, stokes_from_intensities

__all__ = [
    "AugmentConfig",
    "ANGLES_DEG",
    "colour_gain",
    "intensity_noise",
    "project_physical",
    "augment_stokes",
]

ANGLES_DEG = (0.0, 45.0, 90.0, 135.0)


@dataclass(frozen=True)
class AugmentConfig:
    """Augmentation strengths (defaults: PPP-Net applies colour augmentation with p = 0.8)."""

    p_colour: float = 0.8
    """probability of a brightness + per-colour gain"""
    brightness: tuple[float, float] = (0.5, 1.5)
    """global gain range (uniform)"""
    colour: tuple[float, float] = (0.8, 1.2)
    """per-colour gain range (uniform, independent per colour, the same on all angles)"""
    p_noise: float = 0.5
    """probability of intensity noise"""
    read_sigma: tuple[float, float] = (0.0, 0.02)
    """Gaussian std range, relative to the sample's mean intensity"""
    shot_scale: tuple[float, float] = (0.0, 0.01)
    """shot-like std = sqrt(shot_scale * mean_I * I), range of shot_scale"""


def colour_gain(S: np.ndarray, gain_rgb) -> np.ndarray:
    """Multiply every Stokes component of colour c by gain_rgb[c]. Shape: (3|4, ..., C) -> same."""
    g = np.asarray(gain_rgb, dtype=S.dtype).reshape(-1)
    if g.shape[0] != S.shape[-1] or np.any(g < 0) or not np.all(np.isfinite(g)):
        raise ValueError(f"gain_rgb: expected {S.shape[-1]} finite non-negative gains, got {g.tolist()}")
    return S * g


def project_physical(S: np.ndarray, axis: int = 0) -> np.ndarray:
    """Clamp S0 >= 0 and scale (S1, S2) down where |S12| > S0 (DoLP <= 1, AoLP kept). Shape: kept."""
    S = np.moveaxis(np.array(S, copy=True), axis, 0)
    S[0] = np.maximum(S[0], 0.0)
    r = np.sqrt(S[1] ** 2 + S[2] ** 2)
    over = r > S[0]
    f = np.where(over, S[0] / np.where(over, r, 1.0), 1.0)
    S[1] *= f
    S[2] *= f
    return np.moveaxis(S, 0, axis)


def intensity_noise(
    S: np.ndarray, rng: np.random.Generator, read_sigma: float, shot_scale: float
) -> np.ndarray:
    """Add noise to the four polariser intensities of a linear Stokes image and re-derive Stokes.

    std = sqrt(read_sigma^2 m^2 + shot_scale m I), m = the mean intensity of the sample, then
    intensities clipped at 0, Stokes by least squares, ``project_physical``.

    Shape:
        S (3, ..., C) -> (3, ..., C), same dtype.
    """
    dt = np.float64 if S.dtype == np.float64 else np.float32
    I = intensities_from_stokes(S[:3].astype(dt), ANGLES_DEG, axis=0)
    m = max(float(I.mean()), 1e-12)
    std = np.sqrt(dt((read_sigma * m) ** 2) + dt(shot_scale * m) * np.maximum(I, 0.0))
    I = np.maximum(I + std * rng.standard_normal(I.shape, dtype=dt), 0.0)
    return project_physical(stokes_from_intensities(I, ANGLES_DEG, axis=0)).astype(S.dtype)


def augment_stokes(
    S: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig = AugmentConfig()
) -> np.ndarray:
    """Random physically consistent colour gain and intensity noise (module docstring).

    Shape:
        S (3|4, H, W, C) linear Stokes, colour last -> (3, H, W, C).
    """
    S = np.asarray(S)[:3]
    if rng.random() < cfg.p_colour:
        g = rng.uniform(*cfg.brightness) * rng.uniform(*cfg.colour, size=S.shape[-1])
        S = colour_gain(S, g)
    if rng.random() < cfg.p_noise:
        S = intensity_noise(S, rng, rng.uniform(*cfg.read_sigma), rng.uniform(*cfg.shot_scale))
    return S
