"""Procedural backgrounds behind the labelled objects (cut-and-paste domain randomisation).

A synthetic training set shows its objects on one kind of support and room (``teacher_cpu.yaml``:
a wooden table, an environment map); a capture shows them on paper, in front of lab walls. A
detector trained on the former learns the wood as "not an object" and nothing about other
surroundings. ``paste_background`` keeps the pixels of the labelled objects (the union of their
visible masks) and replaces every other pixel by a random surface, so that the only thing common to
all backgrounds is that they are not one of the objects. (Measured at the detector presets' budget
it did not help: docs/detect.md; so it is opt-in, ``detect train --background P``.)

A background is linear Stokes light (3, H, W, C), drawn as:

* a level: the original background's mean grey S0 times a log-uniform factor (``level``), so the
  contrast of the objects against their surroundings varies in both directions;
* a colour: a random RGB gain, mixed towards grey by a random amount (paper and walls are near
  grey, tables are not), with grey mean 1 so that the level stays the level;
* shading: a smooth log-normal field (bicubic from a coarse random grid: light fall-off, soft
  shadows) and, with probability ``p_edge``, a straight edge across the frame with a second
  level and colour on one side (a wall meeting the table);
* texture: with probability ``p_stripes`` a sinusoidal grain of random orientation and period
  (wood, fabric), and per-pixel grain noise;
* polarisation: a smooth DoLP field up to ``dolp_max`` (diffuse surfaces polarise weakly) with a
  smooth AoLP field, the same for every colour, plus per-pixel noise on S1 and S2 (``pol_noise``,
  relative to S0: a rendered or sensed background is not smooth in DoLP, and a smooth one would
  tell the detector where the objects are); scaled back onto |S12| <= S0 where the noise crosses it.

Randomness only from the ``numpy.random.Generator`` passed in.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .augment import project_physical

__all__ = ["BackgroundConfig", "smooth_field", "random_background", "paste_background"]


@dataclass(frozen=True)
class BackgroundConfig:
    """Ranges of the procedural background (module docstring)."""

    level: tuple[float, float] = (0.3, 3.0)
    """background grey level over the original's (log-uniform)"""
    saturation: tuple[float, float] = (0.0, 1.0)
    """mix of the random colour gain against grey (0: grey)"""
    shading_sigma: tuple[float, float] = (0.0, 0.6)
    """std of the log-normal shading field"""
    shading_cells: tuple[int, int] = (2, 8)
    """coarse grid size of the shading field (cells along the short side)"""
    p_edge: float = 0.5
    """probability of a straight edge with a second surface beyond it"""
    p_stripes: float = 0.5
    """probability of a sinusoidal grain"""
    stripe_amplitude: tuple[float, float] = (0.05, 0.4)
    stripe_period_px: tuple[float, float] = (3.0, 40.0)
    grain_sigma: tuple[float, float] = (0.0, 0.1)
    """std of the per-pixel multiplicative grain"""
    dolp_max: tuple[float, float] = (0.0, 0.3)
    """range of the DoLP field's maximum"""
    pol_noise: tuple[float, float] = (0.0, 0.15)
    """range of the per-pixel std of S1 and S2 over S0"""


def smooth_field(rng: np.random.Generator, shape: tuple[int, int], cells: int) -> np.ndarray:
    """Standard-normal values on a coarse grid (``cells`` along the short side), resized bicubically.

    Shape: -> (H, W) float32.
    """
    import cv2

    H, W = shape
    gh = max(2, round(cells * H / min(H, W)))
    gw = max(2, round(cells * W / min(H, W)))
    coarse = rng.standard_normal((gh, gw)).astype(np.float32)
    return cv2.resize(coarse, (W, H), interpolation=cv2.INTER_CUBIC)


def _colour(rng: np.random.Generator, C: int, cfg: BackgroundConfig) -> np.ndarray:
    """A random colour gain of grey mean 1. Shape: -> (C,)."""
    g = rng.uniform(0.2, 1.0, size=C)
    s = rng.uniform(*cfg.saturation)
    g = (1.0 - s) + s * g / g.mean()
    return g / g.mean()


def random_background(
    rng: np.random.Generator,
    shape: tuple[int, int],
    n_colours: int,
    grey_level: float,
    cfg: BackgroundConfig = BackgroundConfig(),
) -> np.ndarray:
    """One procedural background of mean grey S0 about ``grey_level`` times the drawn level.

    Shape: -> (3, H, W, C) float32, with |S12| <= S0 at every pixel.
    """
    H, W = shape
    lo, hi = np.log(cfg.level)
    level = grey_level * float(np.exp(rng.uniform(lo, hi)))
    s0 = np.full((H, W, n_colours), level, np.float32) * _colour(rng, n_colours, cfg)
    cells = int(rng.integers(cfg.shading_cells[0], cfg.shading_cells[1] + 1))
    s0 *= np.exp(rng.uniform(*cfg.shading_sigma) * smooth_field(rng, shape, cells))[..., None]
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    if rng.random() < cfg.p_edge:
        a = rng.uniform(0.0, np.pi)
        d = (xx - rng.uniform(0, W)) * np.cos(a) + (yy - rng.uniform(0, H)) * np.sin(a)
        other = float(np.exp(rng.uniform(lo, hi) - rng.uniform(lo, hi))) * _colour(rng, n_colours, cfg)
        s0 = np.where((d > 0)[..., None], s0 * other.astype(np.float32), s0)
    if rng.random() < cfg.p_stripes:
        a, period = rng.uniform(0.0, np.pi), rng.uniform(*cfg.stripe_period_px)
        phase = (xx * np.cos(a) + yy * np.sin(a)) * (2 * np.pi / period) + rng.uniform(0, 2 * np.pi)
        s0 *= (1.0 + rng.uniform(*cfg.stripe_amplitude) * np.sin(phase))[..., None]
    s0 *= np.maximum(1.0 + rng.uniform(*cfg.grain_sigma) * rng.standard_normal((H, W, 1)), 0.0)
    dolp = rng.uniform(*cfg.dolp_max) / (1.0 + np.exp(-2.0 * smooth_field(rng, shape, cells)))
    two_phi = 2.0 * np.pi * (rng.uniform() + 0.25 * smooth_field(rng, shape, cells))
    S = np.empty((3, H, W, n_colours), np.float32)
    S[0] = s0
    sigma = rng.uniform(*cfg.pol_noise)
    for k, trig in ((1, np.cos), (2, np.sin)):
        S[k] = s0 * (dolp * trig(two_phi) + sigma * rng.standard_normal((H, W)))[..., None]
    return project_physical(S)


def paste_background(
    S: np.ndarray, keep: np.ndarray, rng: np.random.Generator, cfg: BackgroundConfig = BackgroundConfig()
) -> np.ndarray:
    """``S`` where ``keep``, a ``random_background`` elsewhere (its level set by the replaced pixels).

    Shape:
        S (3|4, H, W, C) linear Stokes, keep (H, W) bool -> (3, H, W, C) float32.
    """
    S = np.asarray(S, np.float32)[:3]
    keep = np.asarray(keep, bool)
    if keep.shape != S.shape[1:3]:
        raise ValueError(f"keep: shape {keep.shape} does not match the image's {S.shape[1:3]}")
    grey = S[0].mean(-1)
    level = float(grey[~keep].mean()) if (~keep).any() else float(grey.mean())
    bg = random_background(rng, keep.shape, S.shape[-1], max(level, 1e-6), cfg)
    return np.where(keep[None, ..., None], S, bg)
