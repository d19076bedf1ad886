"""Pose parametrisations of the pose head: rot6d, allocentric rotation, SITE translation (GDR-Net).

All functions take torch tensors with any leading batch dims, float32 or float64, and are
differentiable. Camera frame OpenCV (x right, y down, z forward); pixel (u, v) centred at integer
coordinates; translations in metres.

* rot6d = the first two columns of R, concatenated (c1, c2) (GDR-Net's convention).
* Allocentric rotation: R_allo = R_view^T R_ego, where R_view is the smallest rotation taking the
  optical axis (0, 0, 1) to the ray t / |t| through the object centre. An object that keeps its
  appearance while moving across the image keeps R_allo. On the optical axis R_allo = R_ego.
* SITE (scale-invariant translation), with c = the projection of t, b = the ROI centre, s = the
  (square) ROI side in full-image pixels, f = (f_x + f_y) / 2 of the frame's K and d = the object's
  diameter (models_info, in the units of t):
      delta_x = (c_x - b_x) / s,  delta_y = (c_y - b_y) / s,  z = ln(t_z s / (f d)).
  f d / t_z is the object's projected diameter in pixels, so e^z = ROI side / projected diameter:
  what the resampled crop shows (the crop alone cannot show f), independent of the focal length and
  of the output resolution. e^z is at most about pad = 1.5 for an unoccluded object (its box is at
  most its projected diameter) and DZI scales it by 0.75-1.25, so z is of order 0.1 like delta;
  an L1 error in z is the relative depth error. The log was measured against e^z itself (Patch-PnP
  on ground-truth maps): equal with translation in its own branch, better in a trunk shared with
  the rotation. GDR-Net's z_ratio = t_z / (out_res / s) is neither scale-free nor focal-free: it
  grows with t_z and with f (a crop of the same object under 1.27x the focal length has 1.27x the
  z_ratio), and at out_res 16 it is ~6 while delta is ~0.1. GDR-Net divides delta by the unpadded
  box width/height b_w, b_h; the ROI here is square so b_w = b_h = s (the padded side), which only
  rescales delta by the pad.
"""

from __future__ import annotations

import torch

__all__ = ["rot6d_to_matrix", "matrix_to_rot6d", "view_rotation", "allo_to_ego", "ego_to_allo"]
__all__ += ["site_encode", "site_decode"]


def _normalise(v: torch.Tensor, eps: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Unit vector along v and a mask of vectors longer than eps; short ones get an all-zero vector."""
    n = torch.linalg.norm(v, dim=-1, keepdim=True)
    ok = n > eps
    return v / torch.where(ok, n, torch.ones_like(n)) * ok, ok


def _any_orthogonal(b1: torch.Tensor) -> torch.Tensor:
    """A unit vector orthogonal to unit b1: b1 x (the basis axis least aligned with b1)."""
    eye = torch.eye(3, dtype=b1.dtype, device=b1.device)
    axis = eye[torch.argmin(b1.abs(), dim=-1)]
    o = torch.linalg.cross(b1, axis, dim=-1)
    return o / torch.linalg.norm(o, dim=-1, keepdim=True)


def rot6d_to_matrix(x: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Rotation matrix from the 6-D representation by Gram-Schmidt.

    b1 = a1/|a1|; b2 = normalise(a2 - (b1.a2) b1); b3 = b1 x b2; R = [b1 b2 b3] (columns).
    Degenerate inputs stay a proper rotation: |a1| <= eps uses b1 = +x, and a residual
    |a2 - (b1.a2) b1| <= eps (a2 parallel to a1) uses a fixed vector orthogonal to b1.

    Args:
        x: (a1, a2) concatenated; a1, a2 are the predicted first and second columns.
        eps: length below which a vector counts as zero.

    Shape:
        (..., 6) -> (..., 3, 3).
    """
    if x.shape[-1] != 6:
        raise ValueError(f"rot6d: expected (..., 6), got shape {tuple(x.shape)}")
    a1, a2 = x[..., :3], x[..., 3:]
    b1, ok1 = _normalise(a1, eps)
    ex = torch.zeros_like(a1)
    ex[..., 0] = 1.0
    b1 = torch.where(ok1, b1, ex)
    r = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    b2, ok2 = _normalise(r, eps)
    b2 = torch.where(ok2, b2, _any_orthogonal(b1.detach()))
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def matrix_to_rot6d(R: torch.Tensor) -> torch.Tensor:
    """First two columns of R, concatenated (c1, c2). Shape: (..., 3, 3) -> (..., 6)."""
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"R: expected (..., 3, 3), got shape {tuple(R.shape)}")
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


def _skew(v: torch.Tensor) -> torch.Tensor:
    z = torch.zeros_like(v[..., 0])
    return torch.stack(
        [
            torch.stack([z, -v[..., 2], v[..., 1]], -1),
            torch.stack([v[..., 2], z, -v[..., 0]], -1),
            torch.stack([-v[..., 1], v[..., 0], z], -1),
        ],
        dim=-2,
    )


def view_rotation(t: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """The smallest rotation taking the optical axis (0, 0, 1) to the ray t / |t|.

    Rodrigues with v = z x d, c = z . d: R = I + [v]x + [v]x^2 / (1 + c). Singular only for t
    pointing straight backwards (c = -1, behind the camera), guarded by eps.

    Shape:
        t (..., 3) -> (..., 3, 3).
    """
    if t.shape[-1] != 3:
        raise ValueError(f"t: expected (..., 3), got shape {tuple(t.shape)}")
    d = t / torch.linalg.norm(t, dim=-1, keepdim=True).clamp_min(eps)
    v = torch.stack([-d[..., 1], d[..., 0], torch.zeros_like(d[..., 0])], dim=-1)  # (0,0,1) x d
    c = d[..., 2]
    Vx = _skew(v)
    eye = torch.eye(3, dtype=t.dtype, device=t.device).expand(Vx.shape)
    return eye + Vx + (Vx @ Vx) / (1.0 + c).clamp_min(eps)[..., None, None]


def allo_to_ego(R_allo: torch.Tensor, t: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """Egocentric rotation R_cam_obj = R_view(t) R_allo. Shape: (..., 3, 3), (..., 3) -> (..., 3, 3)."""
    return view_rotation(t, eps) @ R_allo


def ego_to_allo(R_ego: torch.Tensor, t: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """Allocentric rotation R_view(t)^T R_cam_obj. Shape: (..., 3, 3), (..., 3) -> (..., 3, 3)."""
    return view_rotation(t, eps).transpose(-1, -2) @ R_ego


def _focal_px(K: torch.Tensor) -> torch.Tensor:
    """f = (f_x + f_y) / 2 of intrinsics K, the focal length SITE's z uses. Shape: (..., 3, 3) -> (..., 1)."""
    return 0.5 * (K[..., 0, 0] + K[..., 1, 1])[..., None]


def site_encode(
    t_m: torch.Tensor,
    K: torch.Tensor,
    roi_center_px: torch.Tensor,
    roi_size_px: torch.Tensor,
    diameter_m: torch.Tensor,
    eps: float = 1e-8,
) -> torch.Tensor:
    """Translation -> SITE (delta_x, delta_y, z) (module docstring for the definition).

    Args:
        t_m: object centre in the camera frame, metres (t_z > 0).
        K: the full frame's intrinsics (pixels).
        roi_center_px: (b_x, b_y) ROI centre in full-image pixels.
        roi_size_px: s, side of the square ROI in full-image pixels.
        diameter_m: the object's diameter, metres (the units of t_m).

    Returns:
        (delta_x, delta_y) in ROI sides and z = ln(t_z s / (f d)), all dimensionless.

    Shape:
        t_m (..., 3), K (..., 3, 3), roi_center_px (..., 2), roi_size_px (...), diameter_m (...)
        -> (..., 3).
    """
    s = roi_size_px[..., None]
    p = (K @ t_m[..., None])[..., 0]
    c = p[..., :2] / p[..., 2:3].clamp_min(eps)
    delta = (c - roi_center_px) / s
    z = torch.log(t_m[..., 2:3].clamp_min(eps) * s / (_focal_px(K) * diameter_m[..., None]))
    return torch.cat([delta, z], dim=-1)


def site_decode(
    site: torch.Tensor,
    K: torch.Tensor,
    roi_center_px: torch.Tensor,
    roi_size_px: torch.Tensor,
    diameter_m: torch.Tensor,
) -> torch.Tensor:
    """SITE (delta_x, delta_y, z) -> translation t_m (metres): the inverse of ``site_encode``.

    c = b + delta s, t_z = e^z f d / s, t = t_z K^-1 (c_x, c_y, 1), with the frame's K
    (f = (f_x + f_y) / 2) and the object's diameter d (metres).

    Shape:
        site (..., 3), K (..., 3, 3), roi_center_px (..., 2), roi_size_px (...), diameter_m (...)
        -> (..., 3).
    """
    s = roi_size_px[..., None]
    c = roi_center_px + site[..., :2] * s
    t_z = torch.exp(site[..., 2:3]) * _focal_px(K) * diameter_m[..., None] / s
    uv1 = torch.cat([c, torch.ones_like(c[..., :1])], dim=-1)
    ray = torch.linalg.solve(K, uv1[..., None])[..., 0]
    return ray / ray[..., 2:3] * t_z
