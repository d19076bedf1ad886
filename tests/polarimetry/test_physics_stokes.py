"""Stokes estimation, forward model, DoLP and AoLP against closed forms and Malus's law."""

import math

import numpy as np
import pytest
import torch

import polarimetry as pol

ANGLES = [0, 45, 90, 135]


def malus_intensities(S0_unpol, psi_deg, analyser_deg):
    """Unpolarised light of intensity S0 through an ideal polariser at psi, then an analyser: Malus."""
    d = np.deg2rad(np.asarray(analyser_deg) - psi_deg)
    return 0.5 * S0_unpol * np.cos(d) ** 2


class TestStokes:
    def test_polariser_at_45_gives_half_zero_half(self):
        # Mitsuba's own test: unpolarised white light through an ideal polariser at 45 deg
        I = malus_intensities(1.0, 45.0, ANGLES)
        S = pol.stokes_from_intensities(I, ANGLES)
        np.testing.assert_allclose(S, [0.5, 0.0, 0.5], atol=1e-12)
        assert pol.aolp(S) == pytest.approx(math.pi / 4)
        assert pol.dolp(S) == pytest.approx(1.0)

    @pytest.mark.parametrize("psi", [0.0, 30.0, 90.0, 120.0, 179.0])
    def test_polariser_angle_is_aolp(self, psi):
        I = malus_intensities(2.0, psi, [0, 60, 120])
        S = pol.stokes_from_intensities(I, [0, 60, 120])
        assert pol.aolp(S) == pytest.approx(math.radians(psi) % math.pi, abs=1e-9)

    def test_round_trip_random_angle_sets(self):
        rng = np.random.default_rng(0)
        for _ in range(20):
            n = int(rng.integers(3, 9))
            angles = np.sort(rng.choice(np.arange(0, 180, 7.5), size=n, replace=False))
            s0 = rng.uniform(0.1, 2.0, size=(5, 7))
            r = rng.uniform(0, 1, size=(5, 7)) * s0
            phi = rng.uniform(0, np.pi, size=(5, 7))
            S = np.stack([s0, r * np.cos(2 * phi), r * np.sin(2 * phi)], axis=-1)  # component axis last
            I = pol.intensities_from_stokes(S, angles, axis=-1)
            assert I.shape == (5, 7, n)
            S_back = pol.stokes_from_intensities(I, angles, axis=-1)
            np.testing.assert_allclose(S_back, S, atol=1e-12)
            np.testing.assert_allclose(pol.dolp(S_back, axis=-1), r / s0, atol=1e-12)
            d = np.abs(pol.aolp(S_back, axis=-1) - phi)
            np.testing.assert_allclose(np.minimum(d, np.pi - d), 0, atol=1e-9)

    def test_forward_model_formula(self):
        S = np.array([1.0, 0.3, -0.2])
        phi = np.deg2rad(np.array([0, 45, 90, 135]))
        expected = 0.5 * (S[0] + S[1] * np.cos(2 * phi) + S[2] * np.sin(2 * phi))
        np.testing.assert_allclose(pol.intensities_from_stokes(S, ANGLES), expected)

    def test_S3_ignored_by_linear_analyser(self):
        S4 = np.array([1.0, 0.1, 0.2, 0.5])
        np.testing.assert_allclose(
            pol.intensities_from_stokes(S4, ANGLES), pol.intensities_from_stokes(S4[:3], ANGLES)
        )

    def test_torch_in_torch_out_dtype_and_grad(self):
        I = torch.rand(4, 3, 5, dtype=torch.float32)
        S = pol.stokes_from_intensities(I, ANGLES)
        assert isinstance(S, torch.Tensor) and S.dtype == torch.float32 and S.shape == (3, 3, 5)
        Id = torch.rand(4, 2, 2, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(lambda x: pol.stokes_from_intensities(x, ANGLES), (Id,))

    def test_numpy_float32_stays_float32(self):
        I = np.random.default_rng(1).random((4, 3, 3)).astype(np.float32)
        S = pol.stokes_from_intensities(I, ANGLES)
        assert isinstance(S, np.ndarray) and S.dtype == np.float32

    def test_aolp_range_and_wrap(self):
        S = np.array([[1.0, 1.0, 1.0], [-1e-3, -1.0, 0.5], [-1e-12, 1e-12, -0.5]]).T  # (3, N)
        a = pol.aolp(S)
        assert np.all((a >= 0) & (a < np.pi))
        S32 = torch.tensor([[1.0], [-1.0], [-1e-8]], dtype=torch.float32)
        assert float(pol.aolp(S32)) < math.pi


class TestStokesBadInput:
    @pytest.mark.parametrize("angles", [[0, 45], [0, 45, 45], [0, 90, 180], [0, 45, float("nan")]])
    def test_bad_angles(self, angles):
        with pytest.raises(ValueError, match="angles_deg"):
            pol.stokes_from_intensities(np.ones((len(angles), 2)), angles)

    def test_mismatched_axis(self):
        with pytest.raises(ValueError, match="I: axis 0 has size 3, expected 4"):
            pol.stokes_from_intensities(np.ones((3, 2)), ANGLES)
        with pytest.raises(ValueError, match="S"):
            pol.intensities_from_stokes(np.ones((2, 5)), ANGLES)

    def test_nan_and_negative_intensities_are_flagged_not_propagated(self):
        I = np.ones((4, 3))
        I[1, 0] = np.nan
        I[2, 1] = -0.5
        S, valid = pol.stokes_from_intensities(I, ANGLES, return_valid=True)
        assert np.all(np.isfinite(S))
        assert valid.tolist() == [False, False, True]
        rho, ok = pol.dolp(S, return_valid=True)
        phi = pol.aolp(S)
        assert np.all(np.isfinite(rho)) and np.all(np.isfinite(phi))

    def test_dark_pixels_and_unphysical_dolp_invalid(self):
        S = np.array([[0.0, 0.0, 0.0], [1.0, 0.5, 0.0], [1.0, 1.5, 0.0], [np.nan, 0, 0]]).T
        rho, ok = pol.dolp(S, return_valid=True)
        assert ok.tolist() == [False, True, False, False]
        assert np.all(np.isfinite(rho)) and rho[0] == 0 and rho[1] == pytest.approx(0.5)

    def test_dolp_gradient_finite_at_zero_polarisation(self):
        S = torch.tensor([[1.0], [0.0], [0.0]], dtype=torch.float64, requires_grad=True)
        pol.dolp(S).sum().backward()
        assert torch.all(torch.isfinite(S.grad))
