"""Augmentation keeps the polarisation physics: common gains, noise on intensities, physical Stokes."""

import numpy as np
import pytest

from polarimetry import aolp, dolp, intensities_from_stokes
from training.augment import (
    ANGLES_DEG,
    AugmentConfig,
    augment_stokes,
    colour_gain,
    intensity_noise,
    project_physical,
)


def _stokes(rng, H=20, W=24):
    s0 = rng.uniform(0.1, 1.0, (H, W, 3))
    rho = rng.uniform(0.0, 0.95, (H, W, 3))
    phi = rng.uniform(0, np.pi, (H, W, 3))
    return np.stack([s0, s0 * rho * np.cos(2 * phi), s0 * rho * np.sin(2 * phi)]).astype(np.float32)


def test_gain_keeps_dolp_aolp_and_scales_all_angles_alike():
    rng = np.random.default_rng(0)
    S = _stokes(rng)
    cfg = AugmentConfig(p_colour=1.0, p_noise=0.0)
    A = augment_stokes(S, np.random.default_rng(5), cfg)
    assert not np.allclose(A, S)
    assert np.allclose(dolp(A, axis=0), dolp(S, axis=0), atol=1e-6)
    assert np.allclose(aolp(A, axis=0), aolp(S, axis=0), atol=1e-5)
    ratio = intensities_from_stokes(A, ANGLES_DEG) / intensities_from_stokes(S, ANGLES_DEG)  # (4, H, W, 3)
    g = ratio[0, 0, 0]  # one gain per colour ...
    assert np.allclose(ratio, g, rtol=1e-5)  # ... the same at every angle and pixel
    assert np.ptp(g) > 1e-3  # colours do get different gains
    with pytest.raises(ValueError, match="gain_rgb"):
        colour_gain(S, [1.0, -1.0, 1.0])


def test_noise_is_on_intensities_zero_mean_and_physical():
    rng = np.random.default_rng(1)
    S = np.broadcast_to(_stokes(rng, 1, 1), (3, 200, 200, 3)).copy()
    N = intensity_noise(S, np.random.default_rng(2), read_sigma=0.05, shot_scale=0.0)
    assert N.dtype == S.dtype and N.shape == S.shape
    assert (N[0] >= 0).all() and (dolp(N, axis=0) <= 1 + 1e-6).all()
    # unbiased away from the clipping region; noise std ~ 0.05 * mean intensity on each intensity
    I, In = intensities_from_stokes(S, ANGLES_DEG), intensities_from_stokes(N, ANGLES_DEG)
    assert np.allclose(In.mean((1, 2)), I.mean((1, 2)), atol=3e-3)
    sd = (In - I).std((1, 2))
    assert np.allclose(sd, 0.05 * I.mean(), rtol=0.15)


def test_project_physical():
    # pixels (columns): over-polarised, negative S0, physical
    S = np.array([[1.0, -0.5, 0.3], [0.9, 0.2, 0.1], [0.8, 0.0, 0.1]])
    P = project_physical(S)
    d = dolp(P)
    assert d[0] == pytest.approx(1.0) and aolp(P)[0] == pytest.approx(aolp(S)[0])  # onto the cone, AoLP kept
    assert P[0, 1] == 0.0 and P[1, 1] == 0.0 and P[2, 1] == 0.0  # negative S0 -> dark, unpolarised
    assert np.array_equal(P[:, 2], S[:, 2])  # physical pixels untouched
    assert np.array_equal(S[1, 0], 0.9)  # input not modified in place


def test_deterministic_per_generator():
    S = _stokes(np.random.default_rng(3))
    cfg = AugmentConfig(p_colour=1.0, p_noise=1.0)
    a = augment_stokes(S, np.random.default_rng(7), cfg)
    b = augment_stokes(S, np.random.default_rng(7), cfg)
    c = augment_stokes(S, np.random.default_rng(8), cfg)
    assert np.array_equal(a, b) and not np.allclose(a, c)
    assert (dolp(a, axis=0) <= 1 + 1e-6).all() and (a[0] >= 0).all()
