"""rot6d, allocentric rotation and SITE translation: round trips, degenerate inputs, gradients."""

import math

import pytest
import torch

from training.pose import (
    allo_to_ego,
    ego_to_allo,
    matrix_to_rot6d,
    rot6d_to_matrix,
    site_decode,
    site_encode,
    view_rotation,
)


def _random_rotations(n, gen, dtype=torch.float64):
    q = torch.randn(n, 4, generator=gen, dtype=dtype)
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def _assert_rotation(R, tol):
    eye = torch.eye(3, dtype=R.dtype).expand(R.shape)
    assert torch.isfinite(R).all()
    assert torch.allclose(R.transpose(-1, -2) @ R, eye, atol=tol)
    assert torch.allclose(torch.linalg.det(R), torch.ones(R.shape[:-2], dtype=R.dtype), atol=tol)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_rot6d_round_trip(dtype):
    g = torch.Generator().manual_seed(0)
    R = _random_rotations(64, g).to(dtype)
    x = matrix_to_rot6d(R)
    assert x.shape == (64, 6) and torch.equal(x[:, :3], R[:, :, 0]) and torch.equal(x[:, 3:], R[:, :, 1])
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    assert torch.allclose(rot6d_to_matrix(x), R, atol=tol)
    # any scaling of the columns and any component of a2 along a1 is removed by Gram-Schmidt
    a1, a2 = 3.0 * R[:, :, 0], 0.5 * R[:, :, 1] + 2.0 * R[:, :, 0]
    assert torch.allclose(rot6d_to_matrix(torch.cat([a1, a2], -1)), R, atol=10 * tol)


def test_rot6d_degenerate_inputs_stay_rotations():
    g = torch.Generator().manual_seed(1)
    a1 = torch.randn(32, 3, generator=g, dtype=torch.float64)
    near = a1 * 1.7 + 1e-9 * torch.randn(32, 3, generator=g, dtype=torch.float64)  # near parallel
    x = torch.cat([torch.cat([a1, near], -1), torch.cat([a1, torch.zeros_like(a1)], -1)])
    x = torch.cat([x, torch.zeros(1, 6, dtype=torch.float64)])
    R = rot6d_to_matrix(x)
    _assert_rotation(R, 1e-9)
    # first column still follows a1 wherever a1 is non-zero
    assert torch.allclose(R[:64, :, 0], torch.cat([a1, a1]) / torch.cat([a1, a1]).norm(dim=-1, keepdim=True))
    x32 = x.float().requires_grad_()
    R32 = rot6d_to_matrix(x32)
    R32.sum().backward()
    assert torch.isfinite(x32.grad).all()


def test_rot6d_gradcheck():
    g = torch.Generator().manual_seed(2)
    x = torch.randn(5, 6, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(rot6d_to_matrix, (x,))


def test_view_rotation_maps_axis_to_ray():
    g = torch.Generator().manual_seed(3)
    t = torch.randn(50, 3, generator=g, dtype=torch.float64)
    t[:, 2] = t[:, 2].abs() + 0.2
    V = view_rotation(t)
    _assert_rotation(V, 1e-12)
    z = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    assert torch.allclose(V @ z, t / t.norm(dim=-1, keepdim=True), atol=1e-12)
    # the smallest rotation: its axis is perpendicular to both z and the ray (it fixes z x d)
    axis = torch.linalg.cross(z.expand_as(t), t, dim=-1)
    assert torch.allclose((V @ axis[..., None])[..., 0], axis, atol=1e-12)


def test_allo_ego_round_trip_and_on_axis():
    g = torch.Generator().manual_seed(4)
    R = _random_rotations(40, g)
    t = torch.randn(40, 3, generator=g, dtype=torch.float64) * 0.2
    t[:, 2] = t[:, 2].abs() + 0.3
    Ra = ego_to_allo(R, t)
    _assert_rotation(Ra, 1e-12)
    assert torch.allclose(allo_to_ego(Ra, t), R, atol=1e-12)
    assert not torch.allclose(Ra, R, atol=1e-3)  # off axis they differ
    t_axis = torch.tensor([0.0, 0.0, 0.7], dtype=torch.float64).expand(40, 3)
    assert torch.allclose(ego_to_allo(R, t_axis), R, atol=1e-15)
    assert torch.allclose(allo_to_ego(R, t_axis), R, atol=1e-15)


def test_allocentric_is_invariant_to_moving_along_the_view():
    # rotating object and camera ray together (a pure camera rotation about its centre) keeps R_allo
    z = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    t0 = 0.5 * z
    R0 = _random_rotations(1, torch.Generator().manual_seed(5))[0]
    ang = math.radians(15)
    Ry = torch.tensor(
        [[math.cos(ang), 0, math.sin(ang)], [0, 1, 0], [-math.sin(ang), 0, math.cos(ang)]],
        dtype=torch.float64,
    )
    assert torch.allclose(ego_to_allo(Ry @ R0, Ry @ t0), R0, atol=1e-12)


def test_allo_gradcheck():
    g = torch.Generator().manual_seed(6)
    R = _random_rotations(3, g)
    t = torch.tensor([[0.1, -0.05, 0.6], [0.0, 0.2, 0.4], [-0.3, 0.1, 0.9]], dtype=torch.float64)
    t.requires_grad_()
    assert torch.autograd.gradcheck(lambda tt: allo_to_ego(R, tt), (t,))


def _site_case(B, seed, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    t = torch.randn(B, 3, generator=g, dtype=torch.float64) * 0.1
    t[:, 2] = t[:, 2].abs() + 0.4
    K = torch.tensor([[600.0, 0.5, 320.0], [0.0, 610.0, 240.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    K = K.expand(B, 3, 3)
    c = torch.rand(B, 2, generator=g, dtype=torch.float64) * 400 + 100
    s = torch.rand(B, generator=g, dtype=torch.float64) * 200 + 40
    d = torch.rand(B, generator=g, dtype=torch.float64) * 0.2 + 0.02
    return tuple(x.to(dtype) for x in (t, K, c, s, d))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_site_round_trip(dtype):
    t, K, c, s, d = _site_case(30, 7, dtype)
    site = site_encode(t, K, c, s, d)
    tol = 1e-4 if dtype == torch.float32 else 1e-12
    assert torch.allclose(site_decode(site, K, c, s, d), t, atol=tol)
    # the definition itself: delta = (projected centre - roi centre) / side, z = ln(t_z s / (f d))
    p = (K @ t[..., None])[..., 0]
    proj = p[:, :2] / p[:, 2:]
    assert torch.allclose(site[:, :2], (proj - c) / s[:, None], atol=tol)
    f = 0.5 * (K[:, 0, 0] + K[:, 1, 1])
    assert torch.allclose(site[:, 2], torch.log(t[:, 2] * s / (f * d)), atol=tol)


def test_site_is_the_same_for_the_same_crop_under_another_focal_length():
    # a camera with k x the focal length (K scaled with the image) sees the object k x larger: box,
    # ROI centre and side all scale by k and the resampled crop is the same image. Its SITE target
    # must be the same, and the same network output must decode to the same translation in both.
    t, K, c, s, d = _site_case(20, 8)
    for k in (455.0 / 580.0, 2.0):
        A = torch.diag(torch.tensor([k, k, 1.0], dtype=torch.float64))
        K2, c2, s2 = A @ K, c * k, s * k
        site1, site2 = site_encode(t, K, c, s, d), site_encode(t, K2, c2, s2, d)
        assert torch.allclose(site1, site2, atol=1e-12)
        out = site1 + torch.tensor([0.03, -0.02, 0.1], dtype=torch.float64)  # any prediction
        t1, t2 = site_decode(out, K, c, s, d), site_decode(out, K2, c2, s2, d)
        assert torch.allclose(t1, t2, atol=1e-12)
        assert (t1 - t).norm(dim=-1).min() > 1e-3  # the prediction was not the GT
    # depth is what the crop shows: twice as far away (half the projected size) is ln 2 more z
    far = site_encode(t * torch.tensor([1.0, 1.0, 2.0], dtype=torch.float64), K, c, s, d)
    assert torch.allclose(
        far[:, 2] - site_encode(t, K, c, s, d)[:, 2], torch.full((20,), math.log(2), dtype=torch.float64)
    )


def test_site_gradcheck():
    t, K, c, s, d = _site_case(3, 9)
    site = site_encode(t, K, c, s, d).requires_grad_()
    assert torch.autograd.gradcheck(lambda x: site_decode(x, K, c, s, d), (site,))


def test_rot6d_rejects_wrong_shape():
    with pytest.raises(ValueError, match="rot6d"):
        rot6d_to_matrix(torch.zeros(3, 5))
    with pytest.raises(ValueError, match="R"):
        matrix_to_rot6d(torch.zeros(3, 3, 2))
