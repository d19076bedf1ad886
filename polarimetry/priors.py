"""The three physical normal priors (n_d, n_s1, n_s2) and the inverted physical model.

Both live in each pixel's ray frame (``frames.py``), so the same geometry feeds the network inputs,
the render validation and the self-supervised physics loss.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from ._backend import ArrayLike, check_eta, from_torch, is_torch, mod_pi, safe_atan2, to_torch
from .frames import RayFrames, angles_from_normal, frames_for
from .fresnel import (
    clean_rho_diffuse,
    clean_rho_specular,
    rho_diffuse_from_cos,
    rho_specular_from_cos,
    zenith_diffuse_sincos,
    zenith_specular_sincos,
)
from .stokes import _component_axis, aolp_cos_sin, dolp

__all__ = ["normal_priors", "inverse_model", "InverseModel"]


def normal_priors(
    S: ArrayLike,
    eta: ArrayLike,
    K: ArrayLike | None = None,
    axis: int = 0,
    eps: float = 1e-8,
    *,
    return_valid: bool = False,
):
    """Physical normal priors from a linear Stokes image (PPP-Net / the paper's Sec. 3).

    The diffuse prior takes azimuth = AoLP and zenith theta_d; the two specular priors take azimuth
    AoLP - 90 deg and zenith theta_s1 (below Brewster) or theta_s2 (above). The azimuth keeps its pi
    ambiguity. Where the DoLP exceeds what diffuse reflection allows, theta_d is clamped to 90 deg.

    Args:
        S: Stokes image with (S0, S1, S2[, S3]) on ``axis``; with K the last two remaining dims are
            (H, W); without K any remaining dims (a flat (3, N) array of pixels, a single pixel (3,)).
        eta: real refractive index (> 1): scalar, or broadcastable against (..., H, W).
        K: intrinsics (3, 3) or (..., 3, 3) of this image (pixel centres at integer coordinates);
            None for the orthographic approximation (every ray along +z).
        eps: S0 <= eps is treated as no signal.
        return_valid: also return a mask, False where S0 <= eps, S is non-finite or DoLP > 1.

    Returns:
        (n_d, n_s1, n_s2) unit normals, OpenCV camera frame, facing the camera [, valid].

    Shape:
        S (..., 3, ..., H, W) -> each normal (..., H, W, 3); valid (..., H, W).
        Without K: S (..., 3, ...) -> each normal (..., ..., 3), e.g. (3, N) -> (N, 3).
    """
    as_np = not is_torch(S, eta, K)
    St, e = to_torch(S, eta)
    check_eta(e)
    ax = _component_axis(St, axis, (3, 4), "S")
    St = St.movedim(ax, 0)
    Kt = None
    if K is not None:  # per-pixel rays need the pixel grid; without K any layout of pixels works
        if St.ndim < 3:
            raise ValueError(f"S: with K, expected an image (component axis + H, W), got {tuple(St.shape)}")
        (Kt,) = to_torch(K)
        if Kt.shape[-2:] != (3, 3):
            raise ValueError(f"K: expected (..., 3, 3), got shape {tuple(Kt.shape)}")
    out = priors_from_stokes(St, e, Kt, eps)
    return from_torch(out if return_valid else out[:3], as_np)


def priors_from_stokes(St: torch.Tensor, e: torch.Tensor, Kt: torch.Tensor | None, eps: float):
    """Torch core of ``normal_priors`` (no argument checks): S (3+, ..., H, W) with components first.

    Returns (n_d, n_s1, n_s2, valid), normals (..., H, W, 3), valid (..., H, W). Without K the
    trailing dims need not be (H, W): S (3+, ...) -> normals (..., 3).
    """
    H, W = St.shape[-2:] if Kt is not None else (0, 0)
    rho, ok = dolp(St, 0, eps, return_valid=True)
    # azimuth as (cos, sin) and zeniths as (sin, cos): algebraic, no trigonometry on the hot path
    cos_phi, sin_phi = aolp_cos_sin(torch.where(ok, St[1], 0 * St[1]), torch.where(ok, St[2], 0 * St[2]))
    fr = frames_for(Kt, H, W, St.dtype, St.device)
    r_d, _, e_d = clean_rho_diffuse(rho, e)
    r_s, _, e_s = clean_rho_specular(rho, e)
    n_d = _compose(*zenith_diffuse_sincos(r_d, e_d), cos_phi, sin_phi, fr)
    (sin1, cos1), (sin2, cos2) = zenith_specular_sincos(r_s, e_s)
    # specular azimuth = AoLP - 90 deg: (cos, sin) -> (sin, -cos)
    n_s1 = _compose(sin1, cos1, sin_phi, -cos_phi, fr)
    n_s2 = _compose(sin2, cos2, sin_phi, -cos_phi, fr)
    return n_d, n_s1, n_s2, ok


def _compose(sin_t, cos_t, cos_a, sin_a, fr: RayFrames) -> torch.Tensor:
    """n = cos(a) sin(t) x_r + sin(a) sin(t) y_r - cos(t) d from sines and cosines. (...) -> (..., 3)."""
    a, b = cos_a * sin_t, sin_a * sin_t
    if fr.d.ndim == 1:  # orthographic: x_r, y_r, d are the camera axes, n = (a, b, -cos)
        return torch.stack([a, b, -cos_t], dim=-1)
    return a[..., None] * fr.x + b[..., None] * fr.y - cos_t[..., None] * fr.d


class InverseModel(NamedTuple):
    """Polarisation predicted from normals: diffuse / specular DoP and AoLP (radians in [0, pi))."""

    rho_d: torch.Tensor
    rho_s: torch.Tensor
    aolp_d: torch.Tensor
    aolp_s: torch.Tensor


def inverse_model(
    normals: ArrayLike, eta: ArrayLike, K: ArrayLike | None = None, eps: float = 1e-8, *, return_valid=False
):
    """The inverted physical model: normal map (+ ray frames) -> predicted DoP and AoLP.

    theta_v comes from cos(theta) = -n . d and sin^2 = 1 - cos^2 (no arccos), so gradients stay
    finite at fronto-parallel pixels (n = -d). Pixels whose normal is ~0 (background) or faces away
    from the camera get cos(theta) = 0 and are flagged invalid.

    Args:
        normals: camera-frame normals, channels-last; need not be exactly unit length.
        eta: real refractive index (> 1), broadcastable against (..., H, W).
        K: intrinsics (3, 3) or (..., 3, 3); None for orthographic rays (+z).
        eps: normals shorter than this are invalid.

    Returns:
        InverseModel(rho_d, rho_s, aolp_d, aolp_s) [, valid].

    Shape:
        normals (..., H, W, 3) -> each field (..., H, W). Without K any leading dims: (N, 3) -> (N,).
    """
    as_np = not is_torch(normals, eta, K)
    n, e = to_torch(normals, eta)
    check_eta(e)
    if n.ndim < 1 or n.shape[-1] != 3:
        raise ValueError(f"normals: expected (..., 3) channels-last, got shape {tuple(n.shape)}")
    H, W, Kt = 0, 0, None
    if K is not None:  # per-pixel rays need the pixel grid; without K any layout of pixels works
        if n.ndim < 3:
            raise ValueError(f"normals: with K, expected (..., H, W, 3), got shape {tuple(n.shape)}")
        H, W = n.shape[-3], n.shape[-2]
        (Kt,) = to_torch(K)
    fr = frames_for(Kt, H, W, n.dtype, n.device)
    norm2 = (n * n).sum(-1, keepdim=True)
    has_n = norm2 > eps * eps
    n_unit = torch.where(has_n, n / torch.sqrt(torch.where(has_n, norm2, torch.ones_like(norm2))), 0 * n)
    cos_t, nx, ny = angles_from_normal(n_unit, fr)
    valid = has_n[..., 0] & (cos_t > 0)
    cos_t = cos_t.clamp(0.0, 1.0)
    rho_d = rho_diffuse_from_cos(cos_t, e)
    rho_s = rho_specular_from_cos(cos_t, e)
    alpha = safe_atan2(ny, nx)
    aolp_d = mod_pi(alpha)
    aolp_s = mod_pi(alpha + 0.5 * math.pi)
    res = InverseModel(rho_d, rho_s, aolp_d, aolp_s)
    if return_valid:
        return from_torch((res, valid), as_np)
    return from_torch(res, as_np)
