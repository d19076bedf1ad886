"""Camera intrinsics presets and the K bookkeeping of binning / resizing.

Pixel convention (OpenCV / BOP, docs/conventions.md, "Pixels"): pixel (u, v) is centred at integer
coordinates, so pixel u covers [u - 0.5, u + 0.5]. Binning by s or scaling by a maps a point x to
``(x + 0.5) * a - 0.5`` (a = 1/s); a centre crop by (ox, oy) pixels subtracts the offset. Mitsuba's
perspective sensor models square pixels without skew, so every K here has fx = fy and K[0, 1] = 0.

The Sony IMX250 (2448 x 2048, 3.45 um pixels) is the sensor of the IMX250MZR/MYR polarisation
cameras; a 2x2 polariser super-pixel gives 1224 x 1024 per-angle images, and PPP-Net's data is a
further 2x binning (612 x 512). Presets carry a realistic, slightly off-centre principal point.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

IMX250_PIXEL_PITCH_M = 3.45e-6
IMX250_SIZE = (2448, 2048)  # (width, height)


@dataclass(frozen=True)
class CameraPreset:
    """Pinhole intrinsics in pixels (pixel-centre convention) at a native (width, height)."""

    width: int
    height: int
    f_px: float
    cx: float
    cy: float
    doc: str

    def K(self) -> np.ndarray:
        """Shape: -> (3, 3) float64."""
        return intrinsics_matrix(self.f_px, self.cx, self.cy)


def intrinsics_matrix(f_px: float, cx: float, cy: float) -> np.ndarray:
    """Shape: -> (3, 3) float64 with square pixels and no skew."""
    return np.array([[f_px, 0.0, cx], [0.0, f_px, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


def _imx250(lens_mm: float, dcx_px: float, dcy_px: float, binning: int, doc: str) -> CameraPreset:
    W, H = IMX250_SIZE
    f = lens_mm * 1e-3 / IMX250_PIXEL_PITCH_M
    cx, cy = (W - 1) / 2 + dcx_px, (H - 1) / 2 + dcy_px
    K = scale_K(intrinsics_matrix(f, cx, cy), 1.0 / binning)
    return CameraPreset(W // binning, H // binning, float(K[0, 0]), float(K[0, 2]), float(K[1, 2]), doc)


def scale_K(K: np.ndarray, a: float) -> np.ndarray:
    """Intrinsics of the image scaled by ``a`` (a = 1/s for s x s binning), pixel-centre convention.

    Shape: K (3, 3) -> (3, 3).
    """
    K2 = np.array(K, dtype=np.float64)
    K2[0, 0] *= a
    K2[1, 1] *= a
    K2[0, 1] *= a
    K2[0, 2] = (K[0, 2] + 0.5) * a - 0.5
    K2[1, 2] = (K[1, 2] + 0.5) * a - 0.5
    return K2


# principal-point offsets (native pixels) of the kind a real calibration reports
CAMERA_PRESETS: dict[str, CameraPreset] = {
    "IMX250_2448x2048": _imx250(12.0, 9.6, -6.4, 1, "IMX250 native, 12 mm lens (HFOV 38.8 deg)"),
    "IMX250_1224x1024": _imx250(12.0, 9.6, -6.4, 2, "IMX250 per-polariser-angle resolution, 12 mm lens"),
    "IMX250_612x512": _imx250(12.0, 9.6, -6.4, 4, "IMX250 binned 4x (PPP-Net's image size), 12 mm lens"),
    "IMX250_2448x2048_f8": _imx250(8.0, -14.8, 11.2, 1, "IMX250 native, 8 mm lens (HFOV 55.6 deg)"),
    "IMX250_1224x1024_f8": _imx250(8.0, -14.8, 11.2, 2, "IMX250 per-angle resolution, 8 mm lens"),
    "IMX250_612x512_f8": _imx250(8.0, -14.8, 11.2, 4, "IMX250 binned 4x, 8 mm lens"),
}


def resize_intrinsics(K: np.ndarray, width: int, height: int, new_width: int, new_height: int) -> np.ndarray:
    """K of the image scaled uniformly to cover (new_width, new_height), then centre-cropped to it.

    Uniform scaling keeps pixels square; when the aspect ratio changes, the excess is cropped
    symmetrically (the principal point moves by the crop offset). Shape: K (3, 3) -> (3, 3).
    """
    a = max(new_width / width, new_height / height)
    K2 = scale_K(K, a)
    K2[0, 2] -= (width * a - new_width) / 2.0
    K2[1, 2] -= (height * a - new_height) / 2.0
    return K2


def intrinsics_problem(K: np.ndarray, width: int, height: int, rtol: float = 1e-9) -> str | None:
    """Why Mitsuba's perspective sensor cannot render ``K`` at (width, height), or None if it can."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        return f"expected a finite 3x3 matrix, got shape {list(K.shape)}"
    if not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[1, 0] != 0.0:
        return f"must have K[1][0] = 0 and last row [0, 0, 1], got {K.tolist()}"
    fx, fy = K[0, 0], K[1, 1]
    if fx <= 0 or fy <= 0:
        return f"focal lengths must be > 0, got fx={fx}, fy={fy}"
    if abs(K[0, 1]) > rtol * fx:
        return f"skew K[0][1] = {K[0, 1]} is not supported (Mitsuba's perspective sensor has none)"
    if abs(fx - fy) > rtol * fx:
        return f"non-square pixels (fx={fx} != fy={fy}) are not supported by Mitsuba's perspective sensor"
    if not (-0.5 <= K[0, 2] <= width - 0.5 and -0.5 <= K[1, 2] <= height - 0.5):
        return f"principal point ({K[0, 2]}, {K[1, 2]}) lies outside the {width}x{height} image"
    return None
