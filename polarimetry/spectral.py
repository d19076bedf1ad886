"""Spectral radiance -> stored RGB Stokes that stay physical (S0 >= sqrt(S1^2 + S2^2) per channel).

Mitsuba's ``stokes`` integrator turns each spectral Stokes component into linear sRGB with the fixed
matrix ``XYZ_TO_SRGB`` (Mitsuba 3.9 ``xyz_to_srgb``, read back numerically from ``mi.xyz_to_srgb``;
its ``srgb_to_xyz`` is a separately rounded matrix, not this one's inverse). That matrix has negative
entries, so saturated colours break the Stokes inequality per channel. We undo it exactly
(``SRGB_TO_XYZ = inv(XYZ_TO_SRGB)``): XYZ Stokes are physical because the CIE 1931 colour-matching
functions are non-negative (each XYZ component is a non-negative mix of physical spectral Stokes).
Then a **non-negative** 3x3 matrix maps XYZ to the RGB of a real camera, fitted by NNLS to its
spectral sensitivities (colour-science ``MSDS_CAMERA_SENSITIVITIES``; default ``"Nikon 5100 (NPL)"``)
and white-balanced so that sRGB white (1, 1, 1) -> camera RGB (1, 1, 1).

Why a non-negative matrix keeps Stokes physical: if every input channel k has |s_k| <= S0_k
(s = (S1, S2)) and M >= 0, then |sum_k M_ck s_k| <= sum_k M_ck |s_k| <= sum_k M_ck S0_k (triangle
inequality), i.e. each output channel c again has |s_c| <= S0_c. The same holds for |S3|.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import torch

from ._backend import ArrayLike, from_torch, is_torch, to_torch

__all__ = [
    "XYZ_TO_SRGB",
    "SRGB_TO_XYZ",
    "DEFAULT_CAMERA",
    "camera_names",
    "xyz_to_camera_matrix",
    "srgb_to_camera_matrix",
    "stokes_srgb_to_camera",
]

# Mitsuba 3.9.1 xyz_to_srgb (float32 constants, row = output sRGB channel).
XYZ_TO_SRGB = np.array(
    [
        [3.240479, -1.537150, -0.498535],
        [-0.969256, 1.875991, 0.041556],
        [0.055648, -0.204043, 1.057311],
    ],
    dtype=np.float64,
)
SRGB_TO_XYZ = np.linalg.inv(XYZ_TO_SRGB)
SRGB_TO_XYZ.setflags(write=False)
XYZ_TO_SRGB.setflags(write=False)

DEFAULT_CAMERA = "Nikon 5100 (NPL)"


def camera_names() -> list[str]:
    """Cameras with spectral sensitivities in colour-science."""
    import colour

    return sorted(colour.MSDS_CAMERA_SENSITIVITIES.keys())


@lru_cache(maxsize=8)
def _fit_xyz_to_camera(name: str) -> np.ndarray:
    import colour
    from scipy.optimize import nnls

    if name not in colour.MSDS_CAMERA_SENSITIVITIES:
        raise ValueError(f"camera: unknown camera {name!r}; known: {camera_names()}")
    sens = colour.MSDS_CAMERA_SENSITIVITIES[name]
    wl = np.asarray(sens.wavelengths, dtype=np.float64)
    cam = np.asarray(sens.values, dtype=np.float64)  # (L, 3) red, green, blue
    cmfs = colour.MSDS_CMFS["CIE 1931 2 Degree Standard Observer"]
    xyz = np.stack([np.interp(wl, cmfs.wavelengths, cmfs.values[:, i]) for i in range(3)], axis=1)  # (L, 3)
    M = np.stack([nnls(xyz, cam[:, c])[0] for c in range(3)], axis=0)  # (3 camera, 3 XYZ), >= 0
    white_xyz = SRGB_TO_XYZ @ np.ones(3)
    M = M / (M @ white_xyz)[:, None]  # white balance: sRGB white -> camera (1, 1, 1)
    M.setflags(write=False)
    return M


def xyz_to_camera_matrix(name: str = DEFAULT_CAMERA) -> np.ndarray:
    """Non-negative XYZ -> camera-RGB matrix fitted by NNLS to ``name``'s sensitivities.

    Rows are white-balanced: ``M @ SRGB_TO_XYZ @ (1, 1, 1) = (1, 1, 1)``.

    Shape:
        (3, 3) float64, row = camera channel (R, G, B), column = X, Y, Z.
    """
    return _fit_xyz_to_camera(str(name)).copy()


def srgb_to_camera_matrix(name: str = DEFAULT_CAMERA) -> np.ndarray:
    """Mitsuba linear sRGB -> camera RGB: ``xyz_to_camera_matrix(name) @ SRGB_TO_XYZ``. (3, 3)."""
    return _fit_xyz_to_camera(str(name)) @ SRGB_TO_XYZ


def stokes_srgb_to_camera(S: ArrayLike, camera: str = DEFAULT_CAMERA):
    """Re-express RGB Stokes from Mitsuba's linear sRGB in a camera's (non-negative) RGB.

    Linear per Stokes component, so it can be applied to S0..S3 alike (and to any linear
    combination of them, e.g. polariser intensities).

    Args:
        S: Stokes (or intensity) images with the colour axis last, in Mitsuba's linear sRGB.
        camera: a name from ``camera_names()``.

    Returns:
        The same array kind (numpy / torch) and dtype, colours in camera RGB.

    Shape:
        (..., 3) -> (..., 3).
    """
    as_np = not is_torch(S)
    (St,) = to_torch(S)
    if St.ndim == 0 or St.shape[-1] != 3:
        raise ValueError(f"S: expected the colour axis last with size 3, got shape {tuple(St.shape)}")
    M = torch.as_tensor(srgb_to_camera_matrix(camera), dtype=St.dtype, device=St.device)
    return from_torch(St @ M.T, as_np)
