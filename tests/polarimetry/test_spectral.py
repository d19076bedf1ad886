"""polarimetry.spectral: Mitsuba's sRGB matrix, the NNLS camera matrix and the Stokes inequality."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from polarimetry import spectral as sp


def _mitsuba():
    mi = pytest.importorskip("mitsuba")
    mi.set_variant("llvm_ad_spectral_polarized")
    return mi


def test_xyz_to_srgb_is_mitsubas_matrix():
    mi = _mitsuba()
    cols = [np.array(mi.xyz_to_srgb(mi.Color3f(*map(float, e)))).ravel() for e in np.eye(3)]
    M_mi = np.stack(cols, axis=1)
    np.testing.assert_allclose(sp.XYZ_TO_SRGB, M_mi, atol=1e-6)
    np.testing.assert_allclose(sp.SRGB_TO_XYZ @ sp.XYZ_TO_SRGB, np.eye(3), atol=1e-12)
    assert (sp.XYZ_TO_SRGB < 0).any()  # the reason sRGB Stokes can be unphysical


def test_recovered_xyz_of_a_rendered_spectrum_matches_cie_integration():
    """Render a band-limited constant emitter; SRGB_TO_XYZ of Mitsuba's S0 = CIE 1931 integral of it."""
    mi = _mitsuba()
    import colour

    lo, hi = 580.0, 640.0  # orange band: a saturated colour with negative sRGB blue
    scene = mi.load_dict(
        {
            "type": "scene",
            "integrator": {"type": "stokes", "integrator": {"type": "path", "max_depth": 1}},
            "sensor": {
                "type": "perspective",
                "film": {"type": "hdrfilm", "width": 16, "height": 16, "rfilter": {"type": "box"}},
                "sampler": {"type": "independent", "sample_count": 64},
            },
            "env": {
                "type": "constant",
                "radiance": {"type": "regular", "wavelength_min": lo, "wavelength_max": hi, "values": "1, 1"},
            },
        }
    )
    mi.render(scene, seed=1)
    bmp = scene.sensors()[0].film().bitmap()
    names = [f.name for f in bmp.struct_()]
    arr = np.array(bmp)
    srgb = np.stack([arr[..., names.index(f"S0.{c}")] for c in "RGB"], -1).reshape(-1, 3).mean(0)
    assert srgb.min() < 0  # unphysical in sRGB
    xyz = sp.SRGB_TO_XYZ @ srgb
    cmf = colour.MSDS_CMFS["CIE 1931 2 Degree Standard Observer"]
    wl = np.arange(360.0, 830.5, 0.5)
    bar = np.stack([np.interp(wl, cmf.wavelengths, cmf.values[:, i]) for i in range(3)], 1)
    band = ((wl >= lo) & (wl <= hi)).astype(float)
    xyz_ref = (bar * band[:, None]).sum(0) / bar[:, 1].sum()  # Mitsuba normalises by the integral of y-bar
    assert np.all(xyz > 0)
    np.testing.assert_allclose(xyz, xyz_ref, rtol=0.03)
    np.testing.assert_allclose(xyz[:2] / xyz.sum(), xyz_ref[:2] / xyz_ref.sum(), atol=0.005)


@pytest.mark.parametrize("name", sp.camera_names())
def test_camera_matrix_non_negative_white_balanced_and_fitted(name):
    import colour

    M = sp.xyz_to_camera_matrix(name)
    assert M.shape == (3, 3) and np.all(M >= 0) and np.all(M.sum(1) > 0)
    np.testing.assert_allclose(M @ sp.SRGB_TO_XYZ @ np.ones(3), np.ones(3), atol=1e-12)
    # NNLS optimality (up to the white-balance scale): no non-negative row fits the sensitivities better
    sens = colour.MSDS_CAMERA_SENSITIVITIES[name]
    cmf = colour.MSDS_CMFS["CIE 1931 2 Degree Standard Observer"]
    xyz = np.stack([np.interp(sens.wavelengths, cmf.wavelengths, cmf.values[:, i]) for i in range(3)], 1)

    def rel_residual(row, c):  # best scale k of the fitted curve, residual relative to the target
        a, b = xyz @ row, sens.values[:, c]
        return np.linalg.norm((a @ b) / (a @ a) * a - b) / np.linalg.norm(b)

    lstsq = np.linalg.lstsq(xyz, sens.values, rcond=None)[0].T
    rng = np.random.default_rng(0)
    for c in range(3):
        best = rel_residual(M[c], c)
        assert best < 0.5
        assert best <= rel_residual(np.clip(lstsq[c], 0, None), c) + 1e-9
        for _ in range(50):
            cand = np.clip(M[c] + rng.normal(scale=0.05, size=3), 0, None)
            if cand.sum() > 0:
                assert best <= rel_residual(cand, c) + 1e-9
    np.testing.assert_allclose(sp.srgb_to_camera_matrix(name), M @ sp.SRGB_TO_XYZ)


def _physical_xyz_stokes(rng, n):
    """Random physical Stokes per XYZ channel: |(S1, S2, S3)| <= S0, saturated colours included."""
    s0 = rng.uniform(0, 1, (n, 3)) ** 4  # heavy spread across channels = saturated colours
    direction = rng.normal(size=(n, 3, 3))
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    p = rng.uniform(0, 1, (n, 3)) ** 0.3
    S = np.zeros((4, n, 3))
    S[0] = s0
    S[1:] = np.moveaxis(direction * (p * s0)[..., None], -1, 0)
    return S


def _violations(S):
    return np.mean(S[0] < np.sqrt(S[1] ** 2 + S[2] ** 2) - 1e-12)


def test_camera_rgb_keeps_stokes_physical_where_srgb_does_not():
    rng = np.random.default_rng(0)
    S_xyz = _physical_xyz_stokes(rng, 20000)
    assert _violations(S_xyz) == 0
    S_srgb = S_xyz @ sp.XYZ_TO_SRGB.T
    assert _violations(S_srgb) > 0.05
    S_cam = sp.stokes_srgb_to_camera(S_srgb)
    assert _violations(S_cam) == 0
    assert np.all(np.abs(S_cam[3]) <= S_cam[0] + 1e-12)
    # the inequality fails for a matrix with a negative entry, so the test can fail
    M_bad = sp.xyz_to_camera_matrix() - 0.2 * np.eye(3)[[1, 2, 0]]
    assert _violations(S_xyz @ M_bad.T) > 0


def test_numpy_torch_parity_shapes_and_errors():
    rng = np.random.default_rng(1)
    S = rng.normal(size=(4, 5, 6, 3)).astype(np.float32)
    out_np = sp.stokes_srgb_to_camera(S)
    out_t = sp.stokes_srgb_to_camera(torch.from_numpy(S))
    assert isinstance(out_t, torch.Tensor) and out_t.dtype == torch.float32 and out_np.dtype == np.float32
    np.testing.assert_allclose(out_np, out_t.numpy(), rtol=1e-6)
    np.testing.assert_allclose(out_np, S @ sp.srgb_to_camera_matrix().T, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="colour axis"):
        sp.stokes_srgb_to_camera(np.zeros((4, 5, 2)))
    with pytest.raises(ValueError, match="unknown camera"):
        sp.xyz_to_camera_matrix("No Such Camera")
    St = torch.from_numpy(S.astype(np.float64)).requires_grad_(True)
    sp.stokes_srgb_to_camera(St).sum().backward()
    assert St.grad is not None and torch.all(torch.isfinite(St.grad))
