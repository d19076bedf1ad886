"""Colour, tone, blur and noise augmentation that keeps the polarisation physics consistent.

A polarisation camera sees one scene through four analysers, so anything that changes the light or
the sensor response acts on all four angles alike. The network's inputs are normalised per crop
(``training.modalities``: one gain, 1 / the mean grey S0), so a global brightness gain is undone
exactly and is not used; every change below survives that normalisation:

* colour: one gain per colour channel, applied to every Stokes component (equivalently to every
  polariser angle) -> DoLP and AoLP unchanged; the normalisation keeps the colour ratios.
* tone: a per-pixel gain (S0_grey / m)^(gamma - 1) on all Stokes components of the pixel (m = the
  crop's mean grey S0), i.e. S0_grey -> m (S0_grey / m)^gamma: a contrast / exposure-curve change
  that keeps DoLP and AoLP at every pixel.
* blur: the same Gaussian kernel on every Stokes component (Stokes are linear in the light, so this
  is the Stokes image of blurred polariser images: defocus); DoLP may only drop where AoLP varies.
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
    "tone_curve",
    "blur",
    "intensity_noise",
    "project_physical",
    "augment_stokes",
]

ANGLES_DEG = (0.0, 45.0, 90.0, 135.0)


@dataclass(frozen=True)
class AugmentConfig:
    """Augmentation strengths (defaults: PPP-Net applies colour augmentation with p = 0.8)."""

    p_colour: float = 0.8
    """probability of a per-colour gain"""
    colour: tuple[float, float] = (0.8, 1.2)
    """per-colour gain range (uniform, independent per colour, the same on all angles)"""
    p_tone: float = 0.5
    """probability of a tone curve"""
    gamma: tuple[float, float] = (0.7, 1.4)
    """tone-curve exponent range (log-uniform)"""
    p_blur: float = 0.3
    """probability of a Gaussian blur"""
    blur_sigma: tuple[float, float] = (0.3, 1.0)
    """blur standard deviation range, pixels of the crop at input resolution"""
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


def tone_curve(S: np.ndarray, gamma: float) -> np.ndarray:
    """S * (S0_grey / m)^(gamma - 1) per pixel, m = the mean grey S0 over pixels with S0 > 0 (module
    docstring); dark pixels stay dark. Shape: (3|4, ..., C) -> same."""
    s0 = np.maximum(S[0].mean(-1), 0.0)
    lit = s0 > 0
    if not lit.any():
        return S.copy()
    m = float(s0[lit].mean())
    f = np.where(lit, (np.where(lit, s0, m) / m) ** (gamma - 1.0), 0.0)
    return (S * f[..., None]).astype(S.dtype)


def blur(S: np.ndarray, sigma_px: float) -> np.ndarray:
    """The same Gaussian blur (std ``sigma_px``, border reflected) on every Stokes component and colour.

    Shape: (3|4, H, W, C) -> same.
    """
    import cv2

    a = np.moveaxis(np.asarray(S), 0, -1)  # (H, W, C, 3)
    H, W = a.shape[:2]
    out = cv2.GaussianBlur(
        np.ascontiguousarray(a.reshape(H, W, -1)),
        (0, 0),
        sigmaX=float(sigma_px),
        borderType=cv2.BORDER_REFLECT,
    )
    return np.moveaxis(out.reshape(a.shape), -1, 0).astype(S.dtype)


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
    """Random physically consistent colour gain, tone curve, blur and intensity noise, in this order
    (module docstring).

    Shape:
        S (3|4, H, W, C) linear Stokes, colour last -> (3, H, W, C).
    """
    S = np.asarray(S)[:3]
    if rng.random() < cfg.p_colour:
        S = colour_gain(S, rng.uniform(*cfg.colour, size=S.shape[-1]))
    if rng.random() < cfg.p_tone:
        S = tone_curve(S, float(np.exp(rng.uniform(*np.log(cfg.gamma)))))
    if rng.random() < cfg.p_blur:
        S = blur(S, rng.uniform(*cfg.blur_sigma))
    if rng.random() < cfg.p_noise:
        S = intensity_noise(S, rng, rng.uniform(*cfg.read_sigma), rng.uniform(*cfg.shot_scale))
    return S
