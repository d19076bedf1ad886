"""Images for people: AoLP as periodic hue, DoLP and signed Stokes through colormaps, normals, instance
masks, the sRGB tone map of the dataset's rgb/ PNGs, and labelled contact sheets.

Every function returns uint8 (H, W, 3) RGB. Non-finite inputs become black pixels. matplotlib is
used only through its colormap objects (imported lazily; never pyplot).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np

__all__ = [
    "aolp_to_rgb",
    "dolp_to_rgb",
    "signed_to_rgb",
    "normals_to_rgb",
    "mask_to_rgb",
    "tonemap_srgb8",
    "contact_sheet",
]


def _to_u8(rgb01: np.ndarray) -> np.ndarray:
    return np.floor(np.clip(rgb01, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def _image2d(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 2:
        raise ValueError(f"{name}: expected an (H, W) image, got shape {a.shape}")
    return a


def _colormap(name: str, t: np.ndarray) -> np.ndarray:
    from matplotlib import colormaps  # lazy: matplotlib is slow to import and not needed elsewhere

    return colormaps[name](t)[..., :3]


def aolp_to_rgb(aolp, dolp=None, dolp_max: float = 1.0) -> np.ndarray:
    """AoLP as hue, periodic with period pi (0 and pi get the same colour).

    Args:
        aolp: angle of linear polarisation, radians (any range; taken mod pi).
        dolp: if given, the brightness (HSV value) is DoLP / dolp_max clipped to [0, 1], so
            unpolarised pixels, whose AoLP is noise, go dark.
        dolp_max: DoLP shown at full brightness.

    Shape:
        aolp (H, W), dolp (H, W) -> (H, W, 3) uint8.
    """
    from matplotlib.colors import hsv_to_rgb

    a = _image2d(aolp, "aolp")
    ok = np.isfinite(a)
    hue = np.mod(np.where(ok, a, 0.0), math.pi) / math.pi
    hue = np.where(hue >= 1.0, 0.0, hue)  # mod can round up to pi
    val = np.ones_like(a)
    if dolp is not None:
        if not dolp_max > 0:
            raise ValueError(f"dolp_max: must be > 0, got {dolp_max}")
        d = _image2d(dolp, "dolp")
        if d.shape != a.shape:
            raise ValueError(f"dolp: shape {d.shape} differs from aolp's {a.shape}")
        ok &= np.isfinite(d)
        val = np.clip(np.where(ok, d, 0.0) / dolp_max, 0.0, 1.0)
    rgb = hsv_to_rgb(np.stack([hue, np.ones_like(a), val], axis=-1))
    return _to_u8(np.where(ok[..., None], rgb, 0.0))


def dolp_to_rgb(dolp, vmax: float = 1.0, cmap: str = "viridis") -> np.ndarray:
    """DoLP through a sequential colormap over [0, vmax].

    Shape:
        (H, W) -> (H, W, 3) uint8.
    """
    if not vmax > 0:
        raise ValueError(f"vmax: must be > 0, got {vmax}")
    d = _image2d(dolp, "dolp")
    ok = np.isfinite(d)
    rgb = _colormap(cmap, np.clip(np.where(ok, d, 0.0) / vmax, 0.0, 1.0))
    return _to_u8(np.where(ok[..., None], rgb, 0.0))


def signed_to_rgb(x, vmax: float | None = None, cmap: str = "RdBu_r") -> np.ndarray:
    """A signed quantity (S1, S2, errors) through a diverging colormap over [-vmax, vmax] (0 at its centre).

    Args:
        vmax: half-range; default max |x| over finite pixels (1 if all are 0).

    Shape:
        (H, W) -> (H, W, 3) uint8.
    """
    a = _image2d(x, "x")
    ok = np.isfinite(a)
    if vmax is None:
        m = float(np.abs(a[ok]).max()) if ok.any() else 0.0
        vmax = m if m > 0 else 1.0
    if not vmax > 0:
        raise ValueError(f"vmax: must be > 0, got {vmax}")
    t = 0.5 + 0.5 * np.clip(np.where(ok, a, 0.0) / vmax, -1.0, 1.0)
    return _to_u8(np.where(ok[..., None], _colormap(cmap, t), 0.0))


def normals_to_rgb(n) -> np.ndarray:
    """Unit normals as (n + 1) / 2 RGB; background (all-zero or non-finite vectors) black.

    Shape:
        (H, W, 3) -> (H, W, 3) uint8.
    """
    a = np.asarray(n, dtype=np.float64)
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"n: expected an (H, W, 3) normal map, got shape {a.shape}")
    fg = np.isfinite(a).all(axis=-1) & (a != 0).any(axis=-1)
    return _to_u8(np.where(fg[..., None], (np.nan_to_num(a) + 1.0) / 2.0, 0.0))


def mask_to_rgb(labels) -> np.ndarray:
    """Instance labels as distinct colours (golden-ratio hue steps); label 0 (background) black.

    Shape:
        (H, W) int or bool -> (H, W, 3) uint8.
    """
    from matplotlib.colors import hsv_to_rgb

    lab = np.asarray(labels)
    if lab.ndim != 2 or not (np.issubdtype(lab.dtype, np.integer) or lab.dtype == np.bool_):
        raise ValueError(f"labels: expected an (H, W) integer or bool image, got {lab.dtype} {lab.shape}")
    lab = lab.astype(np.int64)
    if (lab < 0).any():
        raise ValueError("labels: must be >= 0 (0 = background)")
    hue = np.mod(lab * 0.6180339887498949, 1.0)
    rgb = hsv_to_rgb(np.stack([hue, np.full(hue.shape, 0.75), np.ones(hue.shape)], axis=-1))
    return _to_u8(np.where((lab > 0)[..., None], rgb, 0.0))


def tonemap_srgb8(linear_rgb, exposure: float = 1.0) -> np.ndarray:
    """The dataset's rgb/ tone map: exposure * linear values, clipped to [0, 1], sRGB transfer curve, 8 bit.

    Shape:
        (H, W, 3) or gray (H, W) -> (H, W, 3) uint8.
    """
    a = np.asarray(linear_rgb, dtype=np.float64)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=-1)
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"linear_rgb: expected (H, W, 3) or (H, W), got shape {a.shape}")
    if not (math.isfinite(exposure) and exposure > 0):
        raise ValueError(f"exposure: must be a finite number > 0, got {exposure}")
    x = np.clip(np.where(np.isfinite(a), a, 0.0) * exposure, 0.0, 1.0)
    # IEC 61966-2-1 sRGB encoding: linear segment near black, 1/2.4 power law above
    srgb = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1.0 / 2.4) - 0.055)
    return _to_u8(srgb)


def contact_sheet(
    tiles: Sequence[tuple[str, np.ndarray]], columns: int = 4, pad: int = 2, font_scale: float = 0.4
) -> np.ndarray:
    """Tile labelled images into one image, row by row; each label is drawn in a strip above its tile.

    Args:
        tiles: (label, image) pairs; images uint8, (H, W, 3) or gray (H, W), sizes may differ
            (each cell is as large as the largest tile).
        columns: tiles per row.
        pad: black border between cells, pixels.

    Shape:
        -> (rows * (cell_h + label_h + pad) + pad, columns * (cell_w + pad) + pad, 3) uint8.
    """
    if not isinstance(columns, int) or isinstance(columns, bool) or columns < 1:
        raise ValueError(f"columns: must be an integer >= 1, got {columns!r}")
    if not isinstance(pad, int) or pad < 0:
        raise ValueError(f"pad: must be an integer >= 0, got {pad!r}")
    if len(tiles) == 0:
        raise ValueError("tiles: need at least one (label, image) pair")
    imgs = []
    for i, t in enumerate(tiles):
        if not (isinstance(t, (tuple, list)) and len(t) == 2 and isinstance(t[0], str)):
            raise ValueError(f"tiles[{i}]: expected a (label, image) pair")
        label, img = t
        img = np.asarray(img)
        if img.dtype != np.uint8:
            raise ValueError(f"tiles[{i}] ({label!r}): expected uint8, got {img.dtype}")
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, axis=-1)
        if img.ndim != 3 or img.shape[2] != 3 or img.size == 0:
            raise ValueError(f"tiles[{i}] ({label!r}): expected (H, W, 3) or (H, W), got shape {img.shape}")
        imgs.append((label, img))
    font, thick = cv2.FONT_HERSHEY_SIMPLEX, 1
    (_, text_h), base = cv2.getTextSize("Ag", font, font_scale, thick)
    label_h = text_h + base + 4
    cell_h = max(im.shape[0] for _, im in imgs)
    cell_w = max(im.shape[1] for _, im in imgs)
    rows = math.ceil(len(imgs) / columns)
    step_y, step_x = cell_h + label_h + pad, cell_w + pad
    sheet = np.zeros((rows * step_y + pad, columns * step_x + pad, 3), np.uint8)
    for i, (label, im) in enumerate(imgs):
        y0, x0 = pad + (i // columns) * step_y, pad + (i % columns) * step_x
        sheet[y0 : y0 + label_h, x0 : x0 + cell_w] = 40  # label strip, dark grey
        strip = np.ascontiguousarray(sheet[y0 : y0 + label_h, x0 : x0 + cell_w])
        cv2.putText(strip, label, (2, text_h + 2), font, font_scale, (255, 255, 255), thick, cv2.LINE_AA)
        sheet[y0 : y0 + label_h, x0 : x0 + cell_w] = (
            strip  # drawn on a copy: text cannot spill into the next cell
        )
        sheet[y0 + label_h : y0 + label_h + im.shape[0], x0 : x0 + im.shape[1]] = im
    return sheet
