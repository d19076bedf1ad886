"""ROIs, DZI, crop intrinsics and resampling of linear images."""

import numpy as np
import pytest

from training.crops import (
    crop_affine,
    crop_coords2d,
    crop_intrinsics,
    roi_dzi,
    roi_fixed,
    warp_linear,
    warp_nearest,
)

K = np.array([[500.0, 0.0, 63.7], [0.0, 505.0, 47.2], [0.0, 0.0, 1.0]])


def _project(K, X):
    p = X @ K.T
    return p[:, :2] / p[:, 2:]


def test_crop_intrinsics_project_like_the_crop_map():
    rng = np.random.default_rng(0)
    X = np.column_stack([rng.uniform(-0.1, 0.1, (50, 2)), rng.uniform(0.4, 1.0, 50)])
    for center, size, res in [((60.3, 41.9), 37.5, 64), ((10.0, 90.0), 200.0, 256), ((64, 48), 16, 16)]:
        A = crop_affine(center, size, res)
        uv = _project(K, X)
        mapped = uv @ A[:, :2].T + A[:, 2]
        assert np.abs(mapped - _project(crop_intrinsics(K, center, size, res), X)).max() <= 1e-4
        # the ROI square's corners map to the crop's outer pixel edges (-1/2 and res - 1/2)
        corner = np.array([center[0] - size / 2, center[1] - size / 2])
        assert np.allclose(A[:, :2] @ corner + A[:, 2], [-0.5, -0.5])


def test_warp_follows_the_pixel_centre_convention():
    # an image equal to its own u coordinate: every crop pixel must read the u its centre maps back to
    H, W = 48, 64
    u = np.tile(np.arange(W, dtype=np.float32), (H, 1))
    center, size, res = (30.2, 20.7), 24.0, 32
    out = warp_linear(u[..., None], center, size, res)[..., 0]
    j = (np.arange(res) + 0.5) * size / res + center[0] - size / 2
    assert np.abs(out - j[None, :]).max() < 1e-3
    coords = crop_coords2d(center, size, res, W, H)
    assert np.abs(coords[0] * W - out).max() < 1e-3


def test_linear_resample_of_constant_stokes_stays_constant():
    S = np.zeros((48, 64, 9), np.float32)
    S[..., :3] = [0.7, 0.5, 0.3]
    S[..., 3:6] = [0.1, -0.05, 0.02]
    S[..., 6:] = [-0.2, 0.1, 0.0]
    out = warp_linear(S, (31.0, 23.5), 20.5, 64)  # inside the image: zoom-in
    assert np.allclose(out, S[0, 0], atol=1e-6)
    out_small = warp_linear(S, (31.0, 23.5), 40.0, 16)  # zoom-out
    assert np.allclose(out_small, S[0, 0], atol=1e-6)
    # outside the image it is 0 (no signal), not a smeared edge
    out_border = warp_linear(S, (0.0, 0.0), 40.0, 16)
    assert np.all(out_border[:6, :6] == 0) and np.allclose(out_border[-1, -1], S[0, 0], atol=1e-6)


def test_nearest_keeps_labels():
    lab = np.zeros((48, 64), bool)
    lab[10:30, 20:50] = True
    out = warp_nearest(lab, (35.0, 20.0), 40.0, 20)
    assert out.dtype == bool and out.any() and not out.all()
    vec = np.random.default_rng(1).random((48, 64, 3)).astype(np.float32)
    outv = warp_nearest(vec, (35.0, 20.0), 40.0, 20)
    # every output value is one of the input values (no blending)
    flat = {tuple(v) for v in vec.reshape(-1, 3)}
    assert all(tuple(v) in flat for v in outv.reshape(-1, 3))


def test_dzi_ranges_and_determinism():
    bbox = (40.0, 30.0, 20.0, 10.0)
    c0, s0 = roi_fixed(bbox, pad=1.5)
    assert np.allclose(c0, [50.0, 35.0]) and s0 == pytest.approx(30.0)
    rng = np.random.default_rng(123)
    draws = [roi_dzi(bbox, rng) for _ in range(500)]
    cs = np.array([d[0] for d in draws])
    ss = np.array([d[1] for d in draws])
    assert np.all(np.abs(cs[:, 0] - 50) <= 0.25 * 20 + 1e-9) and np.all(
        np.abs(cs[:, 1] - 35) <= 0.25 * 10 + 1e-9
    )
    assert np.all(ss >= 1.5 * 20 * 0.75 - 1e-9) and np.all(ss <= 1.5 * 20 * 1.25 + 1e-9)
    assert ss.std() > 2.0 and cs[:, 0].std() > 1.0  # it does vary
    rng2 = np.random.default_rng(123)
    again = [roi_dzi(bbox, rng2) for _ in range(500)]
    assert all(np.array_equal(a[0], b[0]) and a[1] == b[1] for a, b in zip(draws, again))
    # clipped to the image's larger side
    assert roi_fixed((0, 0, 200, 100), image_hw=(48, 64))[1] == 64


def test_bad_boxes_raise():
    with pytest.raises(ValueError, match="bbox"):
        roi_fixed((0, 0, -1, 5))
    with pytest.raises(ValueError, match="bbox"):
        roi_fixed((0, 0, np.nan, 5))
    with pytest.raises(ValueError, match="side"):
        crop_affine((0, 0), 0.0, 16)
