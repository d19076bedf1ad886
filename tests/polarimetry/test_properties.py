"""Property-based round trips (hypothesis): Stokes <-> polariser intensities, Fresnel DoP <-> zenith,
full-resolution polariser images <-> sensor mosaic.

Tolerances are float rounding bounds, in units of the dtype's machine epsilon ``eps``:

* Stokes: intensities and Stokes are each a 3- or 4-term dot product with coefficients of size
  <= 1/2 (analyser matrix) and <= 1/2 (its pseudo-inverse), so each component is off by a few eps
  times S0 (S0 >= |S1|, |S2| for a physical vector); 32 eps S0 bounds it with margin. DoLP then
  moves by <= 2 * that / S0, AoLP by <= that / |S12| (the angle of a vector of length |S12|).
* Zenith: the forward DoP is computed to a few eps relative; to first order the zenith then moves
  by (relative DoP error) * rho / |d rho / d theta| (rho' by autograd), plus the inverse's own
  rounding, relative to theta. The diffuse inverse forms eta cos(delta) - 1 (about eta - 1 at small
  zeniths), which loses a factor eta / (eta - 1) (about 100 at eta = 1.01): so
  |theta' - theta| <= 16 eps eta / (eta - 1) (theta + rho / |rho'|) (measured: at most 1.25 eps
  eta / (eta - 1) (theta + rho / |rho'|) for the diffuse inverse, 8 eps (...) for the specular one).
  The specular DoP peaks at Brewster's angle (rho' = 0): there the first-order bound does not hold
  and the inverse is ill-posed, so theta within 1e-4 rad of Brewster only checks the backward error.
* Mosaic: demosaicing is a normalised convolution whose weight at a sample's own site is 1 and whose
  other taps at that site see no sample (weight 0), so a sampled value comes back bit for bit.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import polarimetry as pol
from polarimetry.sensor import PATTERNS, demosaic, mosaic

ANGLES = [0, 45, 90, 135]
SETTINGS = settings(max_examples=50, deadline=None)
DTYPES = st.sampled_from([np.float64, np.float32])

# the documented layout (docs/conventions.md, "Sensor mosaic"), written out independently of the code:
# polariser angle at (row % 2, col % 2) of a 2x2 super-pixel, and the RGGB colour of the super-pixel
# at (super-row % 2, super-col % 2) of the colour sensor
ANGLE_AT = {(0, 0): 90, (0, 1): 45, (1, 0): 135, (1, 1): 0}
COLOUR_AT = {(0, 0): 0, (0, 1): 1, (1, 0): 1, (1, 1): 2}


def _angle_diff(a, b):
    """|a - b| modulo pi, in [0, pi/2]."""
    d = np.mod(np.asarray(a, np.float64) - np.asarray(b, np.float64), math.pi)
    return np.minimum(d, math.pi - d)


# ------------------------------------------------------------------------------------------ Stokes


@st.composite
def stokes_vectors(draw):
    """(S (3, n) physical: S0 >= sqrt(S1^2 + S2^2), its AoLP psi (n,)) for 1..4 pixels, float64."""
    n = draw(st.integers(1, 4))
    s0 = np.array(draw(st.lists(st.floats(1e-3, 1e3), min_size=n, max_size=n)))
    p = np.array(draw(st.lists(st.floats(0.0, 1.0), min_size=n, max_size=n)))  # degree of polarisation
    psi = np.array(draw(st.lists(st.floats(0.0, math.pi, exclude_max=True), min_size=n, max_size=n)))
    s1, s2 = s0 * p * np.cos(2 * psi), s0 * p * np.sin(2 * psi)
    S0 = np.maximum(s0, np.hypot(s1, s2))  # exactly physical despite the rounding of cos / sin
    return np.stack([S0, s1, s2]), psi


@SETTINGS
@given(sv=stokes_vectors(), dtype=DTYPES)
def test_stokes_intensities_round_trip(sv, dtype):
    S64, psi = sv
    S = S64.astype(dtype)
    eps = float(np.finfo(dtype).eps)
    I = pol.intensities_from_stokes(S, ANGLES, axis=0)
    assert I.shape == (4, S.shape[1]) and I.dtype == dtype
    # Malus: I(phi) = S0/2 (1 + DoLP cos 2(phi - psi)) >= 0 for a physical vector, up to rounding
    assert np.all(I >= -32 * eps * S[0])
    S_back = pol.stokes_from_intensities(I, ANGLES, axis=0)
    assert S_back.shape == S.shape and S_back.dtype == dtype
    tol = 32 * eps * S64[0]
    assert np.all(np.abs(S_back.astype(np.float64) - S64) <= tol)

    rho, rho_back = pol.dolp(S, 0), pol.dolp(S_back, 0)
    assert np.all(np.abs(rho_back - rho) <= 2 * tol / S64[0] + 4 * eps)
    assert np.all(rho_back <= 1 + 4 * eps)
    lin = np.hypot(S64[1], S64[2])
    polarised = lin > 1e3 * tol  # the AoLP of a (nearly) unpolarised vector is not defined
    phi, phi_back = pol.aolp(S, 0), pol.aolp(S_back, 0)
    assert np.all((phi_back >= 0) & (phi_back < math.pi))
    phi_tol = (2 * tol / np.maximum(lin, 1e-300) + 8 * eps)[polarised]
    assert np.all(_angle_diff(phi_back, phi)[polarised] <= phi_tol)
    # and the AoLP is the angle of the polarisation the vector was made with
    assert np.all(_angle_diff(phi_back, psi)[polarised] <= phi_tol)


# ----------------------------------------------------------------------------------------- zenith

ETAS = st.floats(1.01, 4.0)
# uniform zeniths and small ones on a log scale (the forward DoP goes as theta^2 there)
ZENITHS = st.one_of(st.floats(0.0, math.pi / 2), st.floats(1e-12, 1e-2))


# the DoP goes as k theta^2 (k >= ~1e-5 for eta >= 1.01): it underflows float64 below ~1e-150 rad
UNDERFLOW_RAD = 1e-150


def _rho_and_slope(rho_fn, theta: float, eta: float) -> tuple[float, float]:
    t = torch.tensor(theta, dtype=torch.float64, requires_grad=True)
    rho = rho_fn(t, eta)
    (slope,) = torch.autograd.grad(rho, t)
    return float(rho.detach()), float(slope)


def _zenith_tolerance(theta: float, eta: float, rho: float, slope: float) -> float:
    eps = float(np.finfo(np.float64).eps)
    cond = rho / abs(slope) if slope != 0 else 0.0  # rho = slope = 0 only at theta = 0
    return 16 * eps * eta / (eta - 1) * (theta + cond) + UNDERFLOW_RAD


@SETTINGS
@given(theta=ZENITHS, eta=ETAS)
def test_zenith_diffuse_inverts_rho_diffuse(theta, eta):
    rho, slope = _rho_and_slope(pol.rho_diffuse, theta, eta)
    assert 0.0 <= rho <= pol.rho_diffuse_max(eta) * (1 + 1e-15)
    back, valid = pol.zenith_diffuse(np.float64(rho), eta, return_valid=True)
    assert 0.0 <= back <= math.pi / 2
    assert abs(back - theta) <= _zenith_tolerance(theta, eta, rho, slope), (back - theta, theta, eta)
    if theta < math.pi / 2 - 1e-6:  # at grazing view rho may round just past rho_d_max (clamped)
        assert valid


@SETTINGS
@given(theta=ZENITHS, eta=ETAS)
def test_zenith_specular_inverts_rho_specular_on_each_branch(theta, eta):
    rho, slope = _rho_and_slope(pol.rho_specular, theta, eta)
    assert 0.0 <= rho <= 1.0 + 1e-15
    t1, t2 = pol.zenith_specular(np.float64(rho), eta)
    brewster = math.atan(eta)
    assert 0.0 <= t1 <= brewster + 1e-12 and brewster - 1e-12 <= t2 <= math.pi / 2
    back = t1 if theta <= brewster else t2  # the branch theta lies on
    # backward error: the zenith found has the DoP we started from
    assert abs(float(pol.rho_specular(back, eta)) - rho) <= 1e-14
    if abs(theta - brewster) > 1e-4:
        assert abs(back - theta) <= _zenith_tolerance(theta, eta, rho, slope), (back - theta, theta, eta)


# ----------------------------------------------------------------------------------------- mosaic


@st.composite
def polariser_images(draw):
    """(pattern name, 4 full-resolution polariser images in the order 0, 45, 90, 135 deg)."""
    name = draw(st.sampled_from(sorted(PATTERNS)))
    block = PATTERNS[name].block  # 2 (mono) or 4 (colour)
    H, W = draw(st.integers(1, 3)) * block, draw(st.integers(1, 3)) * block
    shape = (4, H, W) if PATTERNS[name].bayer is None else (4, H, W, 3)
    dtype = draw(st.sampled_from([np.float32, np.float64, np.uint16]))
    if dtype == np.uint16:
        elements = st.integers(0, 65535)
    else:
        elements = st.floats(-1e6, 1e6, width=32 if dtype == np.float32 else 64)
    return name, draw(hnp.arrays(dtype, shape, elements=elements))


@SETTINGS
@given(case=polariser_images())
def test_demosaic_returns_the_sampled_values_at_their_sites(case):
    name, images = case
    colour = images.ndim == 4
    H, W = images.shape[1:3]
    rr, cc = np.indices((H, W))
    angle = np.vectorize(lambda r, c: ANGLE_AT[(r % 2, c % 2)])(rr, cc)
    k = np.searchsorted(ANGLES, angle)  # index into the stack order 0, 45, 90, 135
    if colour:
        ch = np.vectorize(lambda r, c: COLOUR_AT[((r // 2) % 2, (c // 2) % 2)])(rr, cc)
    sampled = images[k, rr, cc, ch] if colour else images[k, rr, cc]
    raw = mosaic(images, name)
    assert raw.shape == (H, W) and raw.dtype == images.dtype
    np.testing.assert_array_equal(raw, sampled)  # each pixel sees its own angle (and colour)

    full = demosaic(raw, name)
    assert full.shape == images.shape
    back = full[k, rr, cc, ch] if colour else full[k, rr, cc]
    np.testing.assert_array_equal(back, sampled.astype(full.dtype))


# ------------------------------------------------------------------------------------ inverse model


@SETTINGS
@given(
    n=hnp.arrays(np.float64, (3, 3), elements=st.floats(-1.0, 1.0)).filter(
        lambda a: (np.linalg.norm(a, axis=1) > 1e-3).all()
    ),
    eta=st.floats(1.01, 3.0),
)
def test_inverse_model_aolp_in_half_open_range(n, eta):
    """Both AoLPs of the inverse model lie in [0, pi) and differ by pi/2 (modulo pi), for any normal:
    also where the in-plane angle is -tiny, whose remainder modulo pi rounds to pi itself."""
    n = np.concatenate([n, [[1.0, -1e-20, -1.0]]])  # the rounding case, found by this test
    res = pol.inverse_model(n / np.linalg.norm(n, axis=1, keepdims=True), eta)
    for a in (res.aolp_d, res.aolp_s):
        assert ((a >= 0) & (a < math.pi)).all()
    assert np.allclose(_angle_diff(res.aolp_s, res.aolp_d), math.pi / 2, atol=1e-12)
