"""Fresnel DoP: the paper's formulas against Fresnel coefficients computed from Snell's law, and the
closed-form inverses against the forward model."""

import math

import numpy as np
import pytest
import torch

import polarimetry as pol

ETAS = [1.3, 1.5, 1.8, 2.2, 2.8]


def fresnel_reflectances(theta_i, eta):
    """Rs, Rp for light from air into a medium of index eta (textbook amplitude coefficients)."""
    ci = np.cos(theta_i)
    st = np.sin(theta_i) / eta
    ct = np.sqrt(1 - st**2)
    rs = (ci - eta * ct) / (ci + eta * ct)
    rp = (eta * ci - ct) / (eta * ci + ct)
    return rs**2, rp**2


def fresnel_exit_transmittances(theta_air, eta):
    """Ts, Tp for light leaving the medium towards the camera at angle theta_air (diffuse model).

    Fresnel transmittance is reciprocal, so it equals 1 - R of the air-side angle pair.
    """
    Rs, Rp = fresnel_reflectances(theta_air, eta)
    return 1 - Rs, 1 - Rp


class TestForward:
    @pytest.mark.parametrize("eta", ETAS)
    def test_specular_equals_fresnel_ratio(self, eta):
        th = np.linspace(0.01, np.pi / 2 - 0.01, 500)
        Rs, Rp = fresnel_reflectances(th, eta)
        np.testing.assert_allclose(pol.rho_specular(th, eta), (Rs - Rp) / (Rs + Rp), atol=1e-12)

    @pytest.mark.parametrize("eta", ETAS)
    def test_diffuse_equals_fresnel_transmission_ratio(self, eta):
        th = np.linspace(0.01, np.pi / 2 - 0.01, 500)
        Ts, Tp = fresnel_exit_transmittances(th, eta)
        np.testing.assert_allclose(pol.rho_diffuse(th, eta), (Tp - Ts) / (Tp + Ts), atol=1e-12)

    @pytest.mark.parametrize("eta", ETAS)
    def test_brewster_and_normal_incidence(self, eta):
        tb = pol.brewster_angle(eta)
        assert math.tan(tb) == pytest.approx(eta)
        assert pol.rho_specular(tb, eta) == pytest.approx(1.0, abs=1e-12)
        assert pol.rho_specular(0.0, eta) == pytest.approx(0.0, abs=1e-15)
        assert pol.rho_diffuse(0.0, eta) == pytest.approx(0.0, abs=1e-15)
        th = np.linspace(0, np.pi / 2, 2001)
        assert np.argmax(pol.rho_specular(th, eta)) == pytest.approx(np.argmin(np.abs(th - tb)), abs=1)

    @pytest.mark.parametrize("eta", ETAS)
    def test_diffuse_monotonic_to_its_max(self, eta):
        th = np.linspace(0, np.pi / 2, 5001)
        rd = pol.rho_diffuse(th, eta)
        assert np.all(np.diff(rd) > 0)
        assert rd[-1] == pytest.approx(pol.rho_diffuse_max(eta))

    def test_eta_must_exceed_one(self):
        for bad in [1.0, 0.5, np.array([1.5, 0.9])]:
            with pytest.raises(ValueError, match="eta"):
                pol.rho_specular(0.3, bad)
        with pytest.raises(ValueError, match="eta"):
            pol.zenith_diffuse(0.1, float("nan"))

    def test_broadcasting_eta_array(self):
        th = np.full((4, 1), 0.7)
        eta = np.array([1.3, 1.5, 2.0])
        out = pol.rho_specular(th, eta)
        assert out.shape == (4, 3)
        assert out[0, 1] == pytest.approx(pol.rho_specular(0.7, 1.5))


class TestInverse:
    @pytest.mark.parametrize("eta", np.linspace(1.3, 2.8, 7))
    def test_diffuse_round_trip(self, eta):
        th = np.linspace(0, np.pi / 2, 20001)
        back = pol.zenith_diffuse(pol.rho_diffuse(th, eta), eta)
        np.testing.assert_allclose(back, th, atol=1e-5)

    @pytest.mark.parametrize("eta", np.linspace(1.3, 2.8, 7))
    def test_specular_round_trip_both_branches(self, eta):
        th = np.linspace(0, np.pi / 2, 20001)
        tb = np.arctan(eta)
        t1, t2 = pol.zenith_specular(pol.rho_specular(th, eta), eta)
        assert np.all(t1 <= tb + 1e-12) and np.all(t2 >= tb - 1e-12)
        # well posed away from Brewster (d rho / d theta = 0 there)
        below, above = th < tb - 1e-3, th > tb + 1e-3
        np.testing.assert_allclose(t1[below], th[below], atol=1e-5)
        np.testing.assert_allclose(t2[above], th[above], atol=1e-5)

    def test_float32_accuracy(self):
        th = torch.linspace(0.05, 1.5, 1000, dtype=torch.float32)
        back = pol.zenith_diffuse(pol.rho_diffuse(th, 1.5), 1.5)
        assert back.dtype == torch.float32
        assert float((back - th).abs().max()) < 2e-4

    def test_out_of_range_clamped_and_flagged(self):
        eta = 1.5
        rmax = pol.rho_diffuse_max(eta)
        rho = np.array([-0.1, 0.0, 0.2, rmax + 0.05, 1.2, np.nan])
        td, vd = pol.zenith_diffuse(rho, eta, return_valid=True)
        assert vd.tolist() == [False, True, True, False, False, False]
        assert np.all(np.isfinite(td))
        assert td[3] == pytest.approx(np.pi / 2) and td[0] == 0 and td[5] == 0
        t1, t2, vs = pol.zenith_specular(rho, eta, return_valid=True)
        assert vs.tolist() == [False, True, True, True, False, False]
        assert t1[4] == pytest.approx(np.arctan(eta)) and t2[4] == pytest.approx(np.arctan(eta))
        assert t1[1] == 0 and t2[1] == pytest.approx(np.pi / 2)
        assert np.all(np.isfinite(t1)) and np.all(np.isfinite(t2))

    def test_inverse_gradcheck_away_from_singularities(self):
        rho = torch.tensor([0.05, 0.2, 0.3], dtype=torch.float64, requires_grad=True)
        eta = torch.tensor(1.6, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(lambda r, e: pol.zenith_diffuse(r, e), (rho, eta))
        rho_s = torch.tensor([0.1, 0.5, 0.9], dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(lambda r, e: pol.zenith_specular(r, e), (rho_s, eta))
