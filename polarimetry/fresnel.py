"""Degree of polarisation of diffuse and specular reflection (Fresnel) and its closed-form inverse.

Forward (the paper's Eq. 2, Atkinson & Hancock 2006), theta the zenith (viewing) angle, eta the
real refractive index relative to air:

    rho_d = (eta - 1/eta)^2 sin^2 / (2 + 2 eta^2 - (eta + 1/eta)^2 sin^2 + 4 cos sqrt(eta^2 - sin^2))
    rho_s = 2 sin^2 cos sqrt(eta^2 - sin^2) / (eta^2 - sin^2 - eta^2 sin^2 + 2 sin^4)

Inverse, both in closed form (no tables, no iteration):

* diffuse: rho_d = (Tp - Ts)/(Tp + Ts) with Tp/Ts = 1/cos^2(theta - theta_t), so
  cos(delta) = sqrt((1 - rho)/(1 + rho)) with delta = theta - theta_t, and Snell's law gives
  tan(theta) = eta sin(delta) / (eta cos(delta) - 1).
* specular: rho_s = (Rs - Rp)/(Rs + Rp) with Rp/Rs = ((1 - q)/(1 + q))^2, q = tan(theta) tan(theta_t).
  So q1 = rho / (1 + sqrt(1 - rho^2)) (below Brewster) or q2 = 1/q1 (above), and
  q^2 (1 - s)(eta^2 - s) = s^2 with s = sin^2(theta) is a quadratic in s whose root in [0, 1] is
  s = 2 q eta^2 / (q (1 + eta^2) + sqrt(q^2 (eta^2 - 1)^2 + 4 eta^2)).
"""

from __future__ import annotations

import torch

from ._backend import ArrayLike, check_eta, from_torch, is_torch, safe_sqrt, to_torch

__all__ = [
    "rho_diffuse",
    "rho_specular",
    "rho_diffuse_from_cos",
    "rho_specular_from_cos",
    "rho_diffuse_max",
    "zenith_diffuse",
    "zenith_specular",
    "brewster_angle",
]


def _rho_diffuse(sin2: torch.Tensor, cos_t: torch.Tensor, eta: torch.Tensor) -> torch.Tensor:
    """Diffuse DoP from sin^2(theta) and cos(theta): polynomial in both, smooth at theta = 0."""
    e2 = eta * eta
    num = (eta - 1.0 / eta) ** 2 * sin2
    den = 2.0 + 2.0 * e2 - (eta + 1.0 / eta) ** 2 * sin2 + 4.0 * cos_t * torch.sqrt(e2 - sin2)
    return num / den


def _rho_specular(sin2: torch.Tensor, cos_t: torch.Tensor, eta: torch.Tensor) -> torch.Tensor:
    """Specular DoP from sin^2(theta) and cos(theta)."""
    e2 = eta * eta
    num = 2.0 * sin2 * cos_t * torch.sqrt(e2 - sin2)
    den = e2 - sin2 - e2 * sin2 + 2.0 * sin2 * sin2
    return num / den


def rho_diffuse_from_cos(cos_t: torch.Tensor, eta: torch.Tensor) -> torch.Tensor:
    """Diffuse DoP from cos(theta) (torch only). Polynomial in cos and sin^2: smooth at theta = 0."""
    return _rho_diffuse((1.0 - cos_t * cos_t).clamp_min(0.0), cos_t, eta)


def rho_specular_from_cos(cos_t: torch.Tensor, eta: torch.Tensor) -> torch.Tensor:
    """Specular DoP from cos(theta) (torch only)."""
    return _rho_specular((1.0 - cos_t * cos_t).clamp_min(0.0), cos_t, eta)


def _rho_of_theta(rho_core, theta: ArrayLike, eta: ArrayLike):
    """numpy / torch front of ``_rho_diffuse`` / ``_rho_specular``: checks eta, evaluates at theta.

    sin^2 comes from sin(theta), not from 1 - cos^2: near theta = 0 the latter keeps no relative
    precision (cos rounds to 1 below theta ~ 1e-8 rad in float64), and the zenith inverse would
    lose it too.
    """
    as_np = not is_torch(theta, eta)
    t, e = to_torch(theta, eta)
    check_eta(e)
    s = torch.sin(t)
    return from_torch(rho_core(s * s, torch.cos(t), e), as_np)


def rho_diffuse(theta: ArrayLike, eta: ArrayLike):
    """Diffuse degree of polarisation at zenith angle ``theta`` (radians, [0, pi/2]).

    Shape:
        theta and eta broadcast together -> their broadcast shape.
    """
    return _rho_of_theta(_rho_diffuse, theta, eta)


def rho_specular(theta: ArrayLike, eta: ArrayLike):
    """Specular degree of polarisation at zenith angle ``theta`` (radians, [0, pi/2]); 1 at Brewster.

    Shape:
        theta and eta broadcast together -> their broadcast shape.
    """
    return _rho_of_theta(_rho_specular, theta, eta)


def _rho_diffuse_max(e: torch.Tensor) -> torch.Tensor:
    # theta = 90 deg: sin^2 = 1, cos = 0
    return (e - 1.0 / e) ** 2 / (2.0 + 2.0 * e * e - (e + 1.0 / e) ** 2)


def rho_diffuse_max(eta: ArrayLike):
    """Largest diffuse DoP that refractive index ``eta`` allows (reached at grazing view)."""
    as_np = not is_torch(eta)
    (e,) = to_torch(eta)
    check_eta(e)
    return from_torch(_rho_diffuse_max(e), as_np)


def brewster_angle(eta: ArrayLike):
    """Brewster's angle arctan(eta) in radians, where rho_specular = 1."""
    as_np = not is_torch(eta)
    (e,) = to_torch(eta)
    check_eta(e)
    return from_torch(torch.atan(e), as_np)


def _clean_rho(rho: torch.Tensor, upper: torch.Tensor | float):
    finite = torch.isfinite(rho)
    r = torch.where(finite, rho, torch.zeros_like(rho))
    valid = finite & (r >= 0) & (r <= upper)
    r = torch.minimum(r.clamp_min(0.0), torch.as_tensor(upper, dtype=r.dtype, device=r.device))
    return r, valid


def zenith_diffuse_sincos(r: torch.Tensor, e: torch.Tensor):
    """(sin theta_d, cos theta_d) of a clamped diffuse DoP (torch only, no trigonometry).

    tan theta = e sin(delta) / (e cos(delta) - 1) and |(e sin, e cos - 1)| = sqrt(e^2 + 1 - 2 e cos).
    """
    cos_d = torch.sqrt((1.0 - r) / (1.0 + r))
    sin_d = safe_sqrt(2.0 * r / (1.0 + r))
    y, x = e * sin_d, (e * cos_d - 1.0).clamp_min(0.0)
    norm = torch.sqrt(y * y + x * x)
    return y / norm, x / norm


def zenith_specular_sincos(r: torch.Tensor, e: torch.Tensor):
    """((sin, cos) of theta_s1, (sin, cos) of theta_s2) of a clamped specular DoP (torch only)."""
    e2 = e * e
    q = r / (1.0 + safe_sqrt(1.0 - r * r))  # tan(i) tan(t) below Brewster; 1/q above
    # below Brewster: s1 = 2 q e2 / den1,  1 - s1 = 4 e2 / ((sqrt(D1) + q (e2 - 1)) den1)
    sqrt_d1 = torch.sqrt(q * q * (e2 - 1.0) ** 2 + 4.0 * e2)
    den1 = q * (1.0 + e2) + sqrt_d1
    s1 = 2.0 * q * e2 / den1
    c1 = 4.0 * e2 / ((sqrt_d1 + q * (e2 - 1.0)) * den1)
    # above Brewster (q -> 1/q): s2 = 2 e2 / den2,  1 - s2 = 4 e2 q^2 / ((sqrt(D2) + e2 - 1) den2)
    sqrt_d2 = torch.sqrt((e2 - 1.0) ** 2 + 4.0 * e2 * q * q)
    den2 = (1.0 + e2) + sqrt_d2
    s2 = 2.0 * e2 / den2
    c2 = 4.0 * e2 * q * q / ((sqrt_d2 + e2 - 1.0) * den2)
    return (safe_sqrt(s1), safe_sqrt(c1)), (safe_sqrt(s2), safe_sqrt(c2))


def clean_rho_diffuse(rho: torch.Tensor, e: torch.Tensor):
    """Broadcast, clamp into [0, rho_d_max(e)] (NaN -> 0) and flag out-of-range values."""
    r, e = torch.broadcast_tensors(rho, e)
    return (*_clean_rho(r, _rho_diffuse_max(e)), e)


def clean_rho_specular(rho: torch.Tensor, e: torch.Tensor):
    """Broadcast, clamp into [0, 1] (NaN -> 0) and flag out-of-range values."""
    r, e = torch.broadcast_tensors(rho, e)
    return (*_clean_rho(r, 1.0), e)


def zenith_diffuse(rho: ArrayLike, eta: ArrayLike, *, return_valid: bool = False):
    """Zenith angle theta_d in [0, pi/2] whose diffuse DoP is ``rho``.

    Out-of-range input (rho < 0, rho > rho_diffuse_max(eta), non-finite) is clamped into range
    (NaN -> 0) and flagged False in the mask of ``return_valid=True``.

    Shape:
        rho and eta broadcast together -> their broadcast shape.
    """
    as_np = not is_torch(rho, eta)
    r, e = to_torch(rho, eta)
    check_eta(e)
    r, valid, e = clean_rho_diffuse(r, e)
    sin_t, cos_t = zenith_diffuse_sincos(r, e)
    theta = torch.atan2(sin_t, cos_t)
    return from_torch((theta, valid) if return_valid else theta, as_np)


def zenith_specular(rho: ArrayLike, eta: ArrayLike, *, return_valid: bool = False):
    """The two zenith angles (theta_s1, theta_s2), theta_s1 <= Brewster <= theta_s2, of specular DoP rho.

    rho = 0 gives (0, pi/2); rho = 1 gives Brewster's angle twice. Out-of-range input (rho < 0,
    rho > 1, non-finite) is clamped (NaN -> 0) and flagged False in the mask of ``return_valid``.

    Returns:
        (theta_s1, theta_s2) or (theta_s1, theta_s2, valid).
    """
    as_np = not is_torch(rho, eta)
    r, e = to_torch(rho, eta)
    check_eta(e)
    r, valid, e = clean_rho_specular(r, e)
    (sin1, cos1), (sin2, cos2) = zenith_specular_sincos(r, e)
    t1, t2 = torch.atan2(sin1, cos1), torch.atan2(sin2, cos2)
    out = (t1, t2, valid) if return_valid else (t1, t2)
    return from_torch(out, as_np)
