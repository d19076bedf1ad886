"""Procedural backgrounds: object pixels untouched, physical Stokes, the drawn level and DoLP, seeds,
and the detector dataset's use of the visible masks."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from training.background import BackgroundConfig, paste_background, random_background
from training.detect.data import DetectionDataset

from .fixtures import make_tiny_dataset

FLAT = BackgroundConfig(
    level=(2.0, 2.0),
    saturation=(0.0, 0.0),
    shading_sigma=(0.0, 0.0),
    p_edge=0.0,
    p_stripes=0.0,
    grain_sigma=(0.0, 0.0),
    dolp_max=(0.2, 0.2),
    pol_noise=(0.0, 0.0),
)


def test_flat_background_has_the_drawn_level_and_bounded_dolp():
    S = random_background(np.random.default_rng(3), (12, 17), 3, grey_level=0.25, cfg=FLAT)
    assert S.shape == (3, 12, 17, 3) and S.dtype == np.float32
    np.testing.assert_allclose(S[0], 0.5, rtol=1e-6)  # level 2 x grey 0.25, grey colour
    dolp = np.hypot(S[1], S[2]) / S[0]
    assert dolp.max() <= 0.2 + 1e-6 and dolp.min() >= 0.0
    # the same DoLP and AoLP in every colour: polarisation of a surface, not of a channel
    np.testing.assert_allclose(dolp[..., 0], dolp[..., 2], rtol=1e-5)
    # per-pixel polarisation noise: rougher DoLP, still physical
    noisy = random_background(
        np.random.default_rng(3), (12, 17), 3, 0.25, replace(FLAT, pol_noise=(0.5, 0.5))
    )
    d2 = np.hypot(noisy[1], noisy[2]) / noisy[0]
    assert (
        d2.max() <= 1 + 1e-5
        and np.abs(np.diff(d2[..., 0], axis=1)).mean() > 5 * np.abs(np.diff(dolp[..., 0], axis=1)).mean()
    )


def test_paste_keeps_object_pixels_and_is_physical_and_seeded():
    rng = np.random.default_rng(0)
    S = rng.uniform(0.1, 1.0, (3, 20, 30, 3)).astype(np.float32)
    S[1:] *= 0.05
    keep = np.zeros((20, 30), bool)
    keep[5:12, 8:20] = True
    a = paste_background(S, keep, np.random.default_rng(7))
    b = paste_background(S, keep, np.random.default_rng(7))
    c = paste_background(S, keep, np.random.default_rng(8))
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a[:, ~keep], c[:, ~keep])
    np.testing.assert_array_equal(a[:, keep], S[:, keep])
    assert not np.allclose(a[:, ~keep], S[:, ~keep])
    bg = a[:, ~keep]
    assert (bg[0] >= 0).all() and (np.hypot(bg[1], bg[2]) <= bg[0] * (1 + 1e-5)).all()
    # the level follows the pixels it replaces: ten times brighter surroundings, ten times the level
    lvl = [paste_background(S * k, keep, np.random.default_rng(7), FLAT)[0][~keep].mean() for k in (1, 10)]
    assert lvl[1] == pytest.approx(10 * lvl[0], rel=1e-5)
    with pytest.raises(ValueError, match="keep"):
        paste_background(S, keep[:-1], np.random.default_rng(0))


def test_detection_dataset_replaces_only_pixels_outside_the_visible_masks(tmp_path):
    root = make_tiny_dataset(tmp_path / "d", n_frames=2, split="train", seed=0)
    plain = DetectionDataset(root, "train", train=True, hflip=False)
    ds = DetectionDataset(root, "train", train=True, hflip=False, p_background=1.0)
    off = type(plain.augment)(p_colour=0, p_tone=0, p_blur=0, p_noise=0)
    plain.augment = ds.augment = off
    keep = ds.object_pixels(0, 0)
    assert keep.any() and not keep.all()
    x, x0 = ds[0]["image"], plain[0]["image"]
    k = torch.from_numpy(keep)
    # the input is S0 over the frame's mean grey: object pixels change by one common factor only
    ratio = x[:, k] / x0[:, k]
    torch.testing.assert_close(ratio, torch.full_like(ratio, float(ratio.mean())), rtol=1e-4, atol=1e-6)
    assert not torch.allclose(x[:, ~k], x0[:, ~k] * ratio.mean())
    torch.testing.assert_close(ds[0]["boxes"], plain[0]["boxes"])
    assert DetectionDataset(root, "train", p_background=1.0).p_background == 0.0  # evaluation: never
    with pytest.raises(ValueError, match="p_background"):
        DetectionDataset(root, "train", train=True, p_background=1.5)
