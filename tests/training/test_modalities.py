"""Network inputs from cropped Stokes: crop intrinsics in the priors, resample-then-derive, normalisation."""

import numpy as np
import pytest
import torch

from polarimetry import dolp, normal_priors
from training.crops import crop_intrinsics, warp_linear
from training.modalities import CHANNELS, MODALITIES, assemble_inputs, input_channels

K_FULL = np.array([[90.0, 0.0, 21.3], [0.0, 92.0, 17.8], [0.0, 0.0, 1.0]])


def _physical_stokes(rng, H, W):
    """Random per-pixel linear Stokes with S0 > 0 and DoLP < 1, colour last: (3, H, W, 3)."""
    s0 = rng.uniform(0.2, 1.0, (H, W, 3))
    rho = rng.uniform(0.0, 0.9, (H, W, 1))
    phi = rng.uniform(0, np.pi, (H, W, 1))
    return np.stack([s0, s0 * rho * np.cos(2 * phi), s0 * rho * np.sin(2 * phi)]).astype(np.float32)


def _batch(crops, Ks, etas):
    return {
        "stokes": torch.from_numpy(np.stack([np.moveaxis(c, 3, 1) for c in crops])),  # (B, 3, C, R, R)
        "K_crop": torch.from_numpy(np.stack(Ks)).float(),
        "prior_eta": torch.tensor(etas, dtype=torch.float32),
    }


def test_priors_of_a_crop_use_the_crop_intrinsics():
    rng = np.random.default_rng(0)
    H, W, R = 40, 50, 16
    S = _physical_stokes(rng, H, W)
    windows = [(7, 5), (30, 20)]  # integer windows at scale 1: bilinear sampling is exact there
    crops, Ks, etas = [], [], [1.5, 2.75]
    for x0, y0 in windows:
        center = (x0 + R / 2 - 0.5, y0 + R / 2 - 0.5)
        crop = warp_linear(np.moveaxis(S, 0, 2).reshape(H, W, 9), center, R, R).reshape(R, R, 3, 3)
        crops.append(np.moveaxis(crop, 2, 0))
        Ks.append(crop_intrinsics(K_FULL, center, R, R))
    out = assemble_inputs(_batch(crops, Ks, etas), "polrgb+phyn", "cpu")
    S_grey = torch.from_numpy(S.mean(-1)).double()
    for b, (x0, y0) in enumerate(windows):
        full = normal_priors(S_grey, etas[b], K=torch.from_numpy(K_FULL), axis=0)
        ref = torch.cat(full, -1)[y0 : y0 + R, x0 : x0 + R].permute(2, 0, 1).float()
        assert torch.allclose(out["priors"][b], ref, atol=2e-5)
        # the same crop with the full image's K (frames of the wrong pixels) is measurably different
        wrong = torch.cat(
            normal_priors(S_grey[:, y0 : y0 + R, x0 : x0 + R], etas[b], K=torch.from_numpy(K_FULL)), -1
        )
        assert (wrong.permute(2, 0, 1).float() - ref).abs().max() > 1e-2
    assert out["valid_in"].bool().all()


def test_channels_per_modality():
    rng = np.random.default_rng(1)
    R = 8
    crops = [np.moveaxis(_physical_stokes(rng, R, R), 0, 0) for _ in range(3)]
    K = crop_intrinsics(K_FULL, (20, 15), 10, R)
    batch = _batch(crops, [K] * 3, [1.5] * 3)
    assert set(MODALITIES) == {"rgb", "polrgb", "polrgb+phyn"}
    for modality, fields in MODALITIES.items():
        out = assemble_inputs(batch, modality)
        for f in fields:
            x = out[f]
            assert x.dtype == torch.float32 and x.shape[0] == 3 and x.shape[-2:] == (R, R)
            assert x[0].numel() // (R * R) == CHANNELS[f] == input_channels(modality)[f]
        assert ("priors" in out) == ("priors" in fields)
        assert out["pol"].shape == (3, 4, 3, R, R) and out["valid_in"].shape == (3, 1, R, R)
    with pytest.raises(ValueError, match="modality"):
        assemble_inputs(batch, "depth")
    bad = dict(batch, stokes=batch["stokes"][:, :, :, :, :-1])
    with pytest.raises(ValueError, match="stokes"):
        assemble_inputs(bad, "rgb")


def test_aolp_dolp_are_derived_after_resampling():
    # two regions with orthogonal-ish polarisation: blending Stokes lowers DoLP at the boundary,
    # blending DoLP maps would not
    H, W = 16, 16
    S = np.zeros((3, H, W, 3), np.float32)
    S[0] = 1.0
    S[1, :, :8] = 0.5
    S[2, :, 8:] = 0.5
    center, size, R = (7.75, 7.5), 8.0, 8  # half-pixel offset: bilinear mixes columns 7 and 8
    crop = np.moveaxis(
        warp_linear(np.moveaxis(S, 0, 2).reshape(H, W, 9), center, size, R).reshape(R, R, 3, 3), 2, 0
    )
    out = assemble_inputs(_batch([crop], [np.eye(3)], [1.5]), "polrgb")
    expected = dolp(crop.mean(-1), axis=0)
    assert np.allclose(out["dolp"][0, 0].numpy(), expected, atol=1e-6)
    resampled_dolp = warp_linear(dolp(S.mean(-1), axis=0).astype(np.float32), center, size, R)
    assert np.allclose(resampled_dolp, 0.5, atol=1e-6)
    assert out["dolp"][0, 0].min() < 0.45  # the mixed column
    c2 = out["aolp"][0, 0] ** 2 + out["aolp"][0, 1] ** 2
    assert torch.allclose(c2, torch.ones_like(c2), atol=1e-5)


def test_one_gain_per_sample_keeps_polarisation():
    rng = np.random.default_rng(2)
    R = 12
    crop = _physical_stokes(rng, R, R)
    K = crop_intrinsics(K_FULL, (20, 15), 14, R)
    a = assemble_inputs(_batch([crop, crop], [K, K], [1.5, 1.5]), "polrgb+phyn")
    b = assemble_inputs(_batch([7.0 * crop, 0.01 * crop], [K, K], [1.5, 1.5]), "polrgb+phyn")
    for k in ("pol", "rgb", "aolp", "dolp", "priors"):
        assert torch.allclose(a[k], b[k], atol=1e-5), k
    # normalised: the mean grey S0 over the crop is 1, and the four angles sum to 2 S0
    assert torch.allclose(a["rgb"].mean((1, 2, 3)), torch.ones(2), atol=1e-5)
    assert torch.allclose(a["pol"].sum(1), 2 * a["rgb"], atol=1e-5)
    # invalid (no signal) pixels are flagged and zeroed
    dark = crop.copy()
    dark[:, :3] = 0.0
    c = assemble_inputs(_batch([dark], [K], [1.5]), "polrgb+phyn")
    assert not c["valid_in"][0, 0, :3].any() and c["valid_in"][0, 0, 3:].all()
    assert (c["priors"][0, :, :3] == 0).all() and (c["dolp"][0, 0, :3] == 0).all()


def test_mono_stokes_is_replicated():
    rng = np.random.default_rng(3)
    R = 6
    crop = _physical_stokes(rng, R, R)[..., :1]
    K = crop_intrinsics(K_FULL, (20, 15), 8, R)
    out = assemble_inputs(_batch([crop], [K], [1.5]), "polrgb")
    assert out["pol"].shape == (1, 4, 3, R, R)
    assert torch.equal(out["pol"][:, :, 0], out["pol"][:, :, 2])
