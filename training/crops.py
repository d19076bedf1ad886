"""Square regions of interest, dynamic zoom-in (DZI), crop+resize and the intrinsics of the crop.

Pixel convention (docs/conventions.md, "Pixels"): pixel (u, v) is centred at integer coordinates.
A square ROI with centre (c_x, c_y) and side s (full-image pixels) resampled to out_res x out_res
maps full-image coordinates to crop coordinates by

    u_crop = (u - (c_x - s/2)) k - 1/2,   k = out_res / s,

so the crop's pixel centres tile the ROI square exactly. K_crop = A K with A that affine map, hence
a 3-D point projects with K_crop to the same crop content it projects to with K. OpenCV's
warpAffine uses the same integer-centre convention, so images go through ``cv2.warpAffine``.

BOP boxes (x, y, w, h) are taken as bop_toolkit computes them: x..x+w are the first and last
pixel centres covered, so the box centre is (x + w/2, y + h/2).
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["bbox_center_size", "scale_shift_box", "roi_fixed", "roi_dzi", "crop_affine", "crop_intrinsics"]
__all__ += ["warp_linear", "warp_nearest", "crop_coords2d", "DZI_DEFAULTS"]

# GDR-Net / PPP-Net training augmentation: scale x(1 +- 0.25), shift +- 0.25 of the box size, pad 1.5
DZI_DEFAULTS = {"scale_range": 0.25, "shift_range": 0.25, "pad": 1.5}


def bbox_center_size(bbox_xywh) -> tuple[np.ndarray, np.ndarray]:
    """BOP box (x, y, w, h) -> (centre (2,), (w, h)) in full-image pixels, float64."""
    b = np.asarray(bbox_xywh, dtype=np.float64).reshape(-1)
    if b.shape != (4,) or not np.all(np.isfinite(b)) or b[2] < 0 or b[3] < 0:
        raise ValueError(f"bbox: expected finite (x, y, w, h) with w, h >= 0, got {b.tolist()}")
    wh = np.maximum(b[2:], 1.0)
    return b[:2] + 0.5 * b[2:], wh


def scale_shift_box(bbox_xywh, scale: float, shift_x: float, shift_y: float) -> tuple[float, ...]:
    """The box (x, y, w, h) scaled by ``scale`` about its centre and moved by ``shift_x`` of its width
    and ``shift_y`` of its height (full-image pixels)."""
    c, _ = bbox_center_size(bbox_xywh)
    w, h = (float(v) for v in np.asarray(bbox_xywh, np.float64)[2:])
    cx, cy = c[0] + shift_x * w, c[1] + shift_y * h
    return (cx - 0.5 * scale * w, cy - 0.5 * scale * h, scale * w, scale * h)


def _clip_size(size: float, image_hw: tuple[int, int] | None) -> float:
    return float(min(size, max(image_hw))) if image_hw is not None else float(size)


def roi_fixed(bbox_xywh, pad: float = 1.5, image_hw: tuple[int, int] | None = None):
    """Test-time ROI: the box centre and side pad * max(w, h) (clipped to the image's larger side).

    Returns:
        (centre (2,) float64, side float) in full-image pixels.
    """
    c, wh = bbox_center_size(bbox_xywh)
    return c, _clip_size(pad * float(wh.max()), image_hw)


def roi_dzi(
    bbox_xywh,
    rng: np.random.Generator,
    image_hw: tuple[int, int] | None = None,
    scale_range: float = 0.25,
    shift_range: float = 0.25,
    pad: float = 1.5,
):
    """Training ROI with dynamic zoom-in: side x U(1 - scale_range, 1 + scale_range), centre shifted by
    U(-shift_range, shift_range) * (w, h), then pad * max(w, h) * ratio (clipped to the image).

    Returns:
        (centre (2,) float64, side float) in full-image pixels.
    """
    c, wh = bbox_center_size(bbox_xywh)
    ratio = 1.0 + scale_range * (2.0 * rng.random() - 1.0)
    shift = shift_range * (2.0 * rng.random(2) - 1.0)
    return c + shift * wh, _clip_size(pad * float(wh.max()) * ratio, image_hw)


def crop_affine(center, size: float, out_res: int) -> np.ndarray:
    """The (2, 3) affine map full-image pixel coordinates -> crop pixel coordinates (module docstring)."""
    if not size > 0:
        raise ValueError(f"ROI side must be > 0, got {size}")
    cx, cy = np.asarray(center, dtype=np.float64).reshape(2)
    k = out_res / float(size)
    return np.array(
        [[k, 0.0, -(cx - 0.5 * size) * k - 0.5], [0.0, k, -(cy - 0.5 * size) * k - 0.5]], dtype=np.float64
    )


def crop_intrinsics(K, center, size: float, out_res: int) -> np.ndarray:
    """Intrinsics of the resized crop: K_crop = [A; 0 0 1] K. Shape: (3, 3) -> (3, 3) float64."""
    A = np.vstack([crop_affine(center, size, out_res), [0.0, 0.0, 1.0]])
    return A @ np.asarray(K, dtype=np.float64)


def _warp(img: np.ndarray, center, size: float, out_res: int, flags: int) -> np.ndarray:
    a = np.asarray(img)
    if a.ndim not in (2, 3):
        raise ValueError(f"image: expected (H, W) or (H, W, C), got shape {a.shape}")
    A = crop_affine(center, size, out_res)
    chans = a.shape[2] if a.ndim == 3 else 0
    out = [
        cv2.warpAffine(
            np.ascontiguousarray(a[..., i : i + 512] if chans else a),
            A,
            (out_res, out_res),
            flags=flags,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0,
        )
        for i in range(0, max(chans, 1), 512)
    ]
    res = out[0] if len(out) == 1 else np.concatenate(out, axis=2)
    if chans == 1 and res.ndim == 2:  # OpenCV drops a singleton channel axis
        res = res[..., None]
    return res


def warp_linear(img: np.ndarray, center, size: float, out_res: int) -> np.ndarray:
    """Bilinear crop+resize of a **linear** image (Stokes, polariser intensities); 0 outside the image.

    Shape:
        (H, W[, C]) -> (out_res, out_res[, C]), dtype kept (float32 recommended).
    """
    return _warp(img, center, size, out_res, cv2.INTER_LINEAR)


def warp_nearest(img: np.ndarray, center, size: float, out_res: int) -> np.ndarray:
    """Nearest-neighbour crop+resize for labels and maps that must not be blended (mask, NOCS, normals).

    Shape:
        (H, W[, C]) -> (out_res, out_res[, C]); bool input gives bool output.
    """
    a = np.asarray(img)
    if a.dtype == bool:
        return _warp(a.astype(np.uint8), center, size, out_res, cv2.INTER_NEAREST).astype(bool)
    return _warp(a, center, size, out_res, cv2.INTER_NEAREST)


def crop_coords2d(center, size: float, out_res: int, width: int, height: int) -> np.ndarray:
    """Full-image coordinates of the crop's pixel centres, normalised (u / width, v / height).

    Computed in closed form (no resampling): u = c_x - s/2 + (j + 1/2) s / out_res.

    Shape:
        -> (2, out_res, out_res) float32, channel 0 = u / width, 1 = v / height.
    """
    cx, cy = np.asarray(center, dtype=np.float64).reshape(2)
    j = (np.arange(out_res, dtype=np.float64) + 0.5) * (float(size) / out_res)
    u = (cx - 0.5 * size + j) / width
    v = (cy - 0.5 * size + j) / height
    uu, vv = np.meshgrid(u, v, indexing="xy")
    return np.stack([uu, vv]).astype(np.float32)
