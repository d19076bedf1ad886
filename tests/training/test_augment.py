"""Augmentation keeps the polarisation physics (common gains, tone, blur, noise on intensities,
physical Stokes) and survives the per-crop input normalisation."""

import numpy as np
import pytest
import torch

from polarimetry import aolp, dolp, intensities_from_stokes
from training.augment import (
    ANGLES_DEG,
    AugmentConfig,
    augment_stokes,
    blur,
    colour_gain,
    intensity_noise,
    project_physical,
    tone_curve,
)
from training.modalities import assemble_inputs


def _stokes(rng, H=20, W=24):
    s0 = rng.uniform(0.1, 1.0, (H, W, 3))
    rho = rng.uniform(0.0, 0.95, (H, W, 3))
    phi = rng.uniform(0, np.pi, (H, W, 3))
    return np.stack([s0, s0 * rho * np.cos(2 * phi), s0 * rho * np.sin(2 * phi)]).astype(np.float32)


def test_gain_keeps_dolp_aolp_and_scales_all_angles_alike():
    rng = np.random.default_rng(0)
    S = _stokes(rng)
    cfg = AugmentConfig(p_colour=1.0, p_tone=0.0, p_blur=0.0, p_noise=0.0)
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


def test_tone_curve_keeps_polarisation_per_pixel_and_changes_contrast():
    S = _stokes(np.random.default_rng(4))
    T = tone_curve(S, 0.7)
    assert T.dtype == S.dtype and T.shape == S.shape
    assert np.allclose(dolp(T, axis=0), dolp(S, axis=0), atol=1e-6)
    assert np.allclose(aolp(T, axis=0), aolp(S, axis=0), atol=1e-5)
    # S0_grey -> m (S0_grey / m)^gamma: the bright / dark ratio is raised to the power gamma
    g0, g1 = S[0].mean(-1), T[0].mean(-1)
    i, j = np.unravel_index(np.argmax(g0), g0.shape), np.unravel_index(np.argmin(g0), g0.shape)
    assert g1[i] / g1[j] == pytest.approx((g0[i] / g0[j]) ** 0.7, rel=1e-4)
    assert np.array_equal(tone_curve(S, 1.0), S)


def test_blur_is_the_same_kernel_on_every_component():
    rng = np.random.default_rng(6)
    S = _stokes(rng)
    B = blur(S, 0.8)
    assert B.shape == S.shape and B.dtype == S.dtype and not np.allclose(B, S)
    # linear and common: blurring S0 of colour c alone gives the same plane
    one = blur(np.broadcast_to(S[:1, ..., :1], (3,) + S.shape[1:3] + (1,)).copy(), 0.8)
    assert np.allclose(one[0, ..., 0], B[0, ..., 0], atol=1e-6)
    # a uniformly polarised region stays as polarised (the Stokes inequality holds for a mixture)
    U = np.broadcast_to(np.array([1.0, 0.3, -0.2], np.float32)[:, None, None, None], S.shape).copy()
    U *= rng.uniform(0.5, 1.0, (1,) + S.shape[1:]).astype(np.float32)
    assert np.allclose(dolp(blur(U, 1.0), axis=0), dolp(U, axis=0), atol=1e-5)


def _normalised_inputs(S):
    batch = {
        "stokes": torch.from_numpy(np.moveaxis(S, 3, 1)[None].copy()),  # (1, 3, C, R, R)
        "K_crop": torch.tensor([[[40.0, 0, 11.5], [0, 40.0, 9.5], [0, 0, 1]]]),
        "prior_eta": torch.tensor([1.5]),
    }
    out = assemble_inputs(batch, "polrgb", "cpu")
    return torch.cat([out["pol"].flatten(), out["dolp"].flatten(), out["aolp"].flatten()])


def test_augmentations_survive_the_input_normalisation():
    S = _stokes(np.random.default_rng(9), 20, 20)  # a square crop
    base = _normalised_inputs(S)
    # a global brightness gain is undone by the per-crop gain: why augment_stokes has none
    assert torch.allclose(_normalised_inputs(colour_gain(S, [1.7, 1.7, 1.7])), base, atol=1e-5)
    changed = {
        "colour": colour_gain(S, [1.15, 1.0, 0.85]),
        "tone": tone_curve(S, 0.75),
        "blur": blur(S, 0.7),
        "noise": intensity_noise(S, np.random.default_rng(1), read_sigma=0.02, shot_scale=0.0),
    }
    for name, A in changed.items():
        diff = float((_normalised_inputs(A) - base).abs().mean())
        assert diff > 5e-3, (name, diff)  # a global gain: < 1e-6
    # and the default configuration changes what the network sees on most crops
    n = sum(
        float((_normalised_inputs(augment_stokes(S, np.random.default_rng(k))) - base).abs().mean()) > 1e-3
        for k in range(20)
    )
    assert n >= 15, n
