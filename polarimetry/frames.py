"""Per-pixel ray frames: the reference frame of each pixel's Stokes vector, AoLP, zenith and azimuth.

Pixel (u, v) (column, row) is centred at integer coordinates; its ray is d = normalise(K^-1 (u, v, 1))
in the OpenCV camera frame (x right, y down, z forward). Its polarisation frame is

    x_r = normalise(d x (0, -1, 0)) = normalise((d_z, 0, -d_x)),    y_r = d x x_r,

so on the optical axis x_r = +x (image right) and y_r = +y (image down). A normal n has zenith
theta = arccos(-n . d) and azimuth alpha = atan2(n . y_r, n . x_r), and
n = cos(alpha) sin(theta) x_r + sin(alpha) sin(theta) y_r - cos(theta) d.
Without K the frames are orthographic: d = +z, x_r = +x, y_r = +y for every pixel.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from ._backend import ArrayLike, from_torch, is_torch, to_torch

__all__ = ["RayFrames", "ray_frames", "frames_for", "normal_from_angles", "angles_from_normal"]


class RayFrames(NamedTuple):
    """Unit ray direction ``d`` and polarisation axes ``x``, ``y`` of each pixel, channels-last."""

    d: torch.Tensor
    x: torch.Tensor
    y: torch.Tensor


def _frames_torch(K: torch.Tensor, height: int, width: int) -> RayFrames:
    if K.shape[-2:] != (3, 3):
        raise ValueError(f"K: expected (..., 3, 3) intrinsics, got shape {tuple(K.shape)}")
    dt, dev = K.dtype, K.device
    v, u = torch.meshgrid(
        torch.arange(height, dtype=dt, device=dev), torch.arange(width, dtype=dt, device=dev), indexing="ij"
    )
    uv1 = torch.stack([u, v, torch.ones_like(u)], dim=-1)  # (H, W, 3)
    Kinv = torch.linalg.inv(K)  # (..., 3, 3)
    d = torch.einsum("...ij,hwj->...hwi", Kinv, uv1)
    # rsqrt of the summed squares: torch.linalg.norm over a last axis of 3 is ~10x slower on CPU
    d = d * torch.rsqrt((d * d).sum(-1, keepdim=True))
    x = torch.stack([d[..., 2], torch.zeros_like(d[..., 0]), -d[..., 0]], dim=-1)
    x = x * torch.rsqrt((x * x).sum(-1, keepdim=True))
    y = torch.linalg.cross(d, x, dim=-1)
    return RayFrames(d, x, y)


def _ortho_torch(dtype: torch.dtype, device: torch.device) -> RayFrames:
    eye = torch.eye(3, dtype=dtype, device=device)
    return RayFrames(eye[2], eye[0], eye[1])


def frames_for(K: torch.Tensor | None, height: int, width: int, dtype: torch.dtype, device) -> RayFrames:
    """Torch-side helper: per-pixel frames (..., H, W, 3) from K, or broadcastable (3,) ones without K."""
    if K is None:
        return _ortho_torch(dtype, device)
    return _frames_torch(K.to(dtype=dtype, device=device), height, width)


def ray_frames(K: ArrayLike, height: int, width: int) -> RayFrames:
    """Per-pixel ray direction and polarisation frame axes.

    Args:
        K: camera intrinsics, (3, 3) or batched (..., 3, 3); skew is allowed.
        height, width: image size in pixels.

    Returns:
        RayFrames(d, x, y), each unit vectors in the OpenCV camera frame.

    Shape:
        K (..., 3, 3) -> each (..., H, W, 3).
    """
    if height <= 0 or width <= 0:
        raise ValueError(f"ray_frames: image size must be positive, got height={height}, width={width}")
    as_np = not is_torch(K)
    (Kt,) = to_torch(K)
    return from_torch(_frames_torch(Kt, int(height), int(width)), as_np)


def normal_from_angles(theta: torch.Tensor, alpha: torch.Tensor, frames: RayFrames) -> torch.Tensor:
    """n = cos(a) sin(t) x_r + sin(a) sin(t) y_r - cos(t) d, facing the camera.

    Shape:
        theta, alpha (..., H, W) -> (..., H, W, 3).
    """
    st = torch.sin(theta)[..., None]
    return (
        (torch.cos(alpha)[..., None] * st) * frames.x
        + (torch.sin(alpha)[..., None] * st) * frames.y
        - torch.cos(theta)[..., None] * frames.d
    )


def angles_from_normal(n: torch.Tensor, frames: RayFrames):
    """(cos(theta), n . x_r, n . y_r) of unit normals in their pixels' frames; (..., 3) -> 3 x (...)."""
    cos_t = -(n * frames.d).sum(-1)
    return cos_t, (n * frames.x).sum(-1), (n * frames.y).sum(-1)
