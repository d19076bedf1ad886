"""frame_features: the one-call frame pipeline equals the public functions, eager and compiled."""

import numpy as np
import pytest
import torch

import polarimetry as pol

ANGLES = [0.0, 45.0, 90.0, 135.0]


def _frame(H=6, W=7, C=3, seed=0):
    rng = np.random.default_rng(seed)
    s0 = rng.uniform(0.2, 1.0, (H, W, C))
    rho = rng.uniform(0.0, 0.6, (H, W, 1))
    phi = rng.uniform(0.0, np.pi, (H, W, 1))
    S = np.stack([s0, s0 * rho * np.cos(2 * phi), s0 * rho * np.sin(2 * phi)])
    return pol.intensities_from_stokes(S, ANGLES)  # (4, H, W, C)


K = np.array([[5.0, 0.0, 3.0], [0.0, 5.0, 2.5], [0.0, 0.0, 1.0]])


def _reference(I, eta, K):
    S = pol.stokes_from_intensities(I, ANGLES)
    n_d, n_s1, n_s2, ok = pol.normal_priors(S.mean(-1), eta, K=K, return_valid=True)
    return S, pol.dolp(S), pol.aolp(S), n_d, n_s1, n_s2, ok


def test_equals_public_functions_numpy_colour():
    I = _frame()
    f = pol.frame_features(I, ANGLES, 1.5, K)
    assert isinstance(f, pol.FrameFeatures) and isinstance(f.stokes, np.ndarray)
    for got, want in zip(f, _reference(I, 1.5, K), strict=True):
        assert got.shape == want.shape
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    assert f.valid.all()


def test_mono_torch_batched_and_invalid_pixels():
    I = torch.as_tensor(_frame(C=1)[..., 0]).float().expand(2, 4, 6, 7).clone()  # (B, N, H, W)
    I[1, 2, 3, 4] = float("nan")
    I[0, 0, 0, 0] = -1.0
    f = pol.frame_features(I, ANGLES, torch.tensor([1.4, 1.6]).view(2, 1, 1), colour=False)
    assert f.n_d.shape == (2, 6, 7, 3) and f.valid.shape == (2, 6, 7) and f.dolp.dtype == torch.float32
    assert not f.valid[1, 3, 4] and not f.valid[0, 0, 0] and f.valid.sum() == 2 * 42 - 2
    assert all(torch.isfinite(x).all() for x in f[:6])


def test_bad_arguments_name_themselves():
    I = _frame()
    with pytest.raises(ValueError, match="angles_deg"):
        pol.frame_features(I, [0.0, 90.0], 1.5)
    with pytest.raises(ValueError, match="eta"):
        pol.frame_features(I, ANGLES, 1.0)
    with pytest.raises(ValueError, match="I: expected"):
        pol.frame_features(I[:3], ANGLES, 1.5)
    with pytest.raises(ValueError, match="K: expected"):
        pol.frame_features(I, ANGLES, 1.5, K=np.eye(2))


@pytest.mark.slow
def test_compiled_equals_eager():
    """The torch.compile kernel (inductor, C++ on CPU) gives the eager values (float32 rounding)."""
    I = torch.as_tensor(_frame(H=16, W=20, seed=1)).float()
    eager = pol.frame_features(I, ANGLES, 1.5, K)
    comp = pol.frame_features(I, ANGLES, 1.5, K, compile=True)
    for name, a, b in zip(pol.FrameFeatures._fields, eager, comp, strict=True):
        if a.dtype == torch.bool:
            assert torch.equal(a, b), name
        else:
            torch.testing.assert_close(b, a, rtol=1e-5, atol=2e-5, msg=name)


def test_atan2_series_equals_atan2_in_every_octant():
    """The compile-path atan2 (series after octant reduction) against torch.atan2 on a dense grid."""
    from polarimetry._backend import atan2_series

    g = torch.linspace(-3.0, 3.0, 801, dtype=torch.float64)
    y, x = torch.meshgrid(g, g, indexing="ij")
    for dtype, tol in [(torch.float64, 1e-7), (torch.float32, 5e-7)]:
        d = (atan2_series(y.to(dtype), x.to(dtype)).double() - torch.atan2(y, x)).abs()
        d = torch.minimum(d, 2 * np.pi - d)  # +-pi on the negative x axis are the same angle
        assert d.max().item() < tol, dtype
    zero = torch.zeros(3)
    torch.testing.assert_close(atan2_series(zero, zero), zero)  # the origin: 0, as torch.atan2(0, 0)
    # the gradient matches d/dx atan2 = -y / r^2, d/dy = x / r^2 away from the origin
    y1 = torch.tensor([0.3, -1.2, 2.0], dtype=torch.float64, requires_grad=True)
    x1 = torch.tensor([-0.7, 0.4, 2.0], dtype=torch.float64, requires_grad=True)
    atan2_series(y1, x1).sum().backward()
    r2 = (x1 * x1 + y1 * y1).detach()
    torch.testing.assert_close(x1.grad, -y1.detach() / r2, atol=1e-6, rtol=0)
    torch.testing.assert_close(y1.grad, x1.detach() / r2, atol=1e-6, rtol=0)
