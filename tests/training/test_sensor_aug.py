"""A target camera simulated on clean frames: an ideal camera returns the frame, a real one keeps the
level and adds the polarisation noise shot noise predicts, seeded; the detector dataset applies it
to the share it is given, only in training, and refuses what it cannot simulate; so does the pose
dataset of pretraining."""

import dataclasses

import numpy as np
import pytest
import torch

from datagen.reader import DatasetReader
from polarimetry import dolp
from polarimetry.sensor import CAMERA_PRESETS
from tests.polarimetry.test_sensor import _flat_stokes as _flat
from training.data import PoseDataset
from training.detect.data import DetectionDataset
from training.sensor_aug import check_frame_size, sensor_roundtrip

from .fixtures import make_tiny_dataset


def test_an_ideal_camera_returns_the_frame_to_quantisation():
    cam = CAMERA_PRESETS["ideal_rgb"]
    S = _flat(16, 24, 0.6, rho=0.3, phi=0.4) * np.array([1.0, 0.8, 0.5])
    out = sensor_roundtrip(S, cam, np.random.default_rng(0), exposure=(1.0, 1.0))
    assert out.shape == S.shape and out.dtype == np.float32
    np.testing.assert_allclose(out, S, atol=1.0 / (cam.gain_dn_per_e * cam.exposure_e))


def test_the_capture_camera_keeps_the_level_and_adds_shot_noise_polarisation():
    """Unpolarised flat grey light: S0 is kept (calibrated), and the DoLP the noise makes falls as
    1 / sqrt(electrons): 16x the exposure, 4x less DoLP (the noise is shot-dominated here)."""
    cam = dataclasses.replace(CAMERA_PRESETS["IMX250MYR"], psf_sigma_px=0.0)
    S = _flat(64, 64, 0.4)
    mean_dolp = {}
    for k in (0.25, 4.0):
        out = sensor_roundtrip(S, cam, np.random.default_rng(1), exposure=(k, k))
        assert out[0].mean() == pytest.approx(0.4, rel=0.01)
        mean_dolp[k] = float(dolp(out[:, 4:-4, 4:-4].mean(-1), axis=0).mean())
    assert mean_dolp[4.0] > 0  # noise reads as polarisation
    assert mean_dolp[0.25] / mean_dolp[4.0] == pytest.approx(4.0, rel=0.15)


def test_seeded_and_the_exposure_is_drawn():
    cam = CAMERA_PRESETS["IMX250MYR"]
    S = _flat(16, 16, 0.4, rho=0.2)
    a, b, c = (sensor_roundtrip(S, cam, np.random.default_rng(s)) for s in (3, 3, 4))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_frame_size_must_tile_the_mosaic():
    cam = CAMERA_PRESETS["IMX250MYR"]
    check_frame_size(cam, 256, 320, "x")
    with pytest.raises(ValueError, match=r"data/train: .*4x4 mosaic cell.*66x48"):
        check_frame_size(cam, 48, 66, "data/train")


def test_detection_dataset_applies_the_share_in_training_only(tmp_path):
    root = make_tiny_dataset(tmp_path / "d", n_frames=2, with_raw=True)
    cam = DatasetReader(root).sensor_camera()
    kw = dict(inputs="rgb+pol", train=True, seed=5)
    plain = DetectionDataset(root, "train", **kw)
    seen = DetectionDataset(root, "train", **kw, p_sensor=1.0, sensor_camera=cam)
    for i in range(len(plain)):
        a, b = plain[i], seen[i]
        torch.testing.assert_close(a["boxes"], b["boxes"])  # the same flip and targets
        assert not torch.equal(a["image"], b["image"]) and torch.isfinite(b["image"]).all()
    # evaluation frames are never simulated
    ev = [DetectionDataset(root, "train", p_sensor=p, sensor_camera=cam)[0]["image"] for p in (0, 1)]
    torch.testing.assert_close(ev[0], ev[1])
    with pytest.raises(ValueError, match="needs a sensor_camera"):
        DetectionDataset(root, "train", train=True, p_sensor=0.5)
    with pytest.raises(ValueError, match="source 'pol'"):
        DetectionDataset(root, "train", train=True, source="raw", p_sensor=0.5, sensor_camera=cam)
    odd = make_tiny_dataset(tmp_path / "odd", n_frames=1, width=66)
    with pytest.raises(ValueError, match="does not tile 66x48"):
        DetectionDataset(odd, "train", train=True, p_sensor=0.5, sensor_camera=cam)


def test_pose_dataset_applies_the_share_in_training_only(tmp_path):
    """The whole frame goes through the camera before the crop: the same DZI box, a different and
    finite Stokes crop whose level the calibrated camera keeps; seeded per (seed, epoch, sample)."""
    root = make_tiny_dataset(tmp_path / "d", n_frames=2, with_raw=True)
    cam = DatasetReader(root).sensor_camera()
    kw = dict(input_res=16, output_res=4, train=True, seed=5, augment=False)
    plain = PoseDataset(root, "train", **kw)
    seen = PoseDataset(root, "train", **kw, p_sensor=1.0, sensor_camera=cam)
    for i in range(len(plain)):
        a, b = plain[i], seen[i]
        np.testing.assert_array_equal(a["roi_center_px"], b["roi_center_px"])
        assert not np.array_equal(a["stokes"], b["stokes"]) and np.isfinite(b["stokes"]).all()
        assert b["stokes"][0].mean() == pytest.approx(a["stokes"][0].mean(), rel=0.1)
        np.testing.assert_array_equal(b["stokes"], seen[i]["stokes"])
    seen.set_epoch(1)
    assert not np.array_equal(
        seen[0]["stokes"], PoseDataset(root, "train", **kw, p_sensor=1.0, sensor_camera=cam)[0]["stokes"]
    )
    test_kw = dict(input_res=16, output_res=4, train=False, sensor_camera=cam)
    ev = [PoseDataset(root, "train", **test_kw, p_sensor=p)[0] for p in (0, 1)]
    np.testing.assert_array_equal(ev[0]["stokes"], ev[1]["stokes"])
    with pytest.raises(ValueError, match="needs a sensor_camera"):
        PoseDataset(root, "train", train=True, p_sensor=0.5)
    with pytest.raises(ValueError, match="source 'pol'"):
        PoseDataset(root, "train", train=True, source="raw", p_sensor=0.5, sensor_camera=cam)
    with pytest.raises(ValueError, match=r"p_sensor: .*\[0, 1\]"):
        PoseDataset(root, "train", train=True, p_sensor=2.0, sensor_camera=cam)
    odd = make_tiny_dataset(tmp_path / "odd", n_frames=1, width=66)
    with pytest.raises(ValueError, match="does not tile 66x48"):
        PoseDataset(odd, "train", train=True, p_sensor=0.5, sensor_camera=cam)
