"""Result files: the BOP results CSV (poses) and the ROI npz beside it (normals and masks per estimate).

BOP CSV (bop19): a header line ``scene_id,im_id,obj_id,score,R,t,time``, then one line per estimate:
R = 9 values row-major, t = 3 values in mm (each space-separated), time in seconds (-1 = unknown).

ROI npz (``{csv_stem}_roi.npz``, row-aligned with the CSV): ``scene_id, im_id, obj_id (M,) int64``,
``roi_xyxy (M, 4) float32``, ``normals (M, 64, 64, 3) float16`` (camera frame, unit),
``mask (M, 64, 64) float16`` (visible-mask probability).
``roi_xyxy`` are box edges in the pixel-centre convention (pixel (u, v) is centred at integer (u, v) and
covers [u - 1/2, u + 1/2] x [v - 1/2, v + 1/2]): a box exactly covering pixels u0..u1 has x0 = u0 - 1/2,
x1 = u1 + 1/2. ROI output pixel (i, j) (row, column) of an S x S map is centred at
x = x0 + (j + 1/2)(x1 - x0)/S, y = y0 + (i + 1/2)(y1 - y0)/S in image coordinates (see ``roi_sample_grid``).
"""

from __future__ import annotations

import io
import math
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from datagen.layout import atomic_write_bytes
from polar6d.errors import Polar6dError

BOP_HEADER = "scene_id,im_id,obj_id,score,R,t,time"
ROI_SIZE = 64
ROI_KEYS = ("scene_id", "im_id", "obj_id", "roi_xyxy", "normals", "mask")


class ResultsError(Polar6dError):
    """A malformed results file; the message names the file (and the line for CSVs)."""


@dataclass
class PoseEstimate:
    """One row of a BOP results CSV. ``line`` is its 1-based line number in the file (0 if not read)."""

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    R: np.ndarray  # (3, 3) float64, R_cam_obj
    t_mm: np.ndarray  # (3,) float64, t_cam_obj in mm
    time: float = -1.0
    line: int = 0


# ------------------------------------------------------------------------------------------- CSV


def _parse_int(field: str, name: str) -> int:
    try:
        return int(field.strip())
    except ValueError:
        raise ValueError(f"{name} must be an integer, got {field.strip()!r}") from None


def _parse_floats(field: str, name: str, count: int) -> np.ndarray:
    parts = field.split()
    if len(parts) != count:
        raise ValueError(f"{name} must have {count} space-separated values, got {len(parts)}")
    try:
        return np.array([float(x) for x in parts], dtype=np.float64)
    except ValueError:
        raise ValueError(f"{name} has a non-numeric value in {field.strip()!r}") from None


# a CSV rounded to ~4 significant digits still passes; a reflection or a scaled matrix does not
ROTATION_TOL = 1e-3


def _check_rotation(R: np.ndarray) -> None:
    """Raise ValueError unless |det R - 1| <= ROTATION_TOL and max|R^T R - I| <= ROTATION_TOL.

    ADD and ADD-S of a reflection or a scaled matrix are numbers without meaning, so such a file is
    refused rather than scored.
    """
    det = float(np.linalg.det(R))
    ortho = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if abs(det - 1.0) > ROTATION_TOL or ortho > ROTATION_TOL:
        extra = f", max|R^T R - I| {ortho:.3g}" if ortho > ROTATION_TOL else ""
        raise ValueError(f"R is not a rotation (det {det:.4g}{extra})")


def parse_bop_line(line: str) -> PoseEstimate:
    """Parse one data line of a BOP CSV (raises ValueError saying which field is wrong).

    NaN / inf in R or t are accepted (a failed estimate: scored as a miss); a NaN score is not
    (estimates are ranked by score). A finite R must be a rotation (``_check_rotation``).
    """
    fields = line.rstrip("\r\n").split(",")
    if len(fields) != 7:
        raise ValueError(f"expected 7 comma-separated fields ({BOP_HEADER}), got {len(fields)}")
    scene_id = _parse_int(fields[0], "scene_id")
    im_id = _parse_int(fields[1], "im_id")
    obj_id = _parse_int(fields[2], "obj_id")
    score = float(_parse_floats(fields[3], "score", 1)[0])
    if math.isnan(score):
        raise ValueError("score is NaN (estimates are ranked by score)")
    R = _parse_floats(fields[4], "R", 9).reshape(3, 3)
    if np.all(np.isfinite(R)):
        _check_rotation(R)
    t = _parse_floats(fields[5], "t", 3)
    time = float(_parse_floats(fields[6], "time", 1)[0]) if fields[6].strip() else -1.0
    return PoseEstimate(scene_id, im_id, obj_id, score, R, t, time)


def read_bop_results(path: str | Path) -> list[PoseEstimate]:
    """Read a BOP results CSV. The header line is optional (skipped if line 1 contains it, as
    bop_toolkit does); blank lines are skipped; an empty file is refused. Raises ``ResultsError``
    naming the file and line.
    """
    path = Path(path)
    if not path.is_file():
        raise ResultsError(f"{path}: results file not found")
    try:
        text = path.read_text()
    except UnicodeDecodeError as e:
        raise ResultsError(f"{path}: not a text file ({e})") from e
    if not text.strip():  # even a run with no estimates writes the header: an empty file is a failed write
        raise ResultsError(f"{path}: empty file (not even the header line {BOP_HEADER})")
    out: list[PoseEstimate] = []
    for line_no, line in enumerate(text.splitlines(), start=1):
        if not line.strip() or (line_no == 1 and BOP_HEADER in line):
            continue
        try:
            est = parse_bop_line(line)
        except ValueError as e:
            raise ResultsError(f"{path}:{line_no}: {e}") from None
        est.line = line_no
        out.append(est)
    return out


def format_bop_line(est: PoseEstimate) -> str:
    """One CSV line; floats with ``repr`` so reading back gives the same float64 bits."""
    R = " ".join(repr(float(x)) for x in np.asarray(est.R, dtype=np.float64).reshape(9))
    t = " ".join(repr(float(x)) for x in np.asarray(est.t_mm, dtype=np.float64).reshape(3))
    ids = f"{int(est.scene_id)},{int(est.im_id)},{int(est.obj_id)}"
    return f"{ids},{float(est.score)!r},{R},{t},{float(est.time)!r}"


def write_bop_results(path: str | Path, estimates: list[PoseEstimate]) -> None:
    """Write a BOP results CSV (header + one line per estimate), atomically."""
    lines = [BOP_HEADER] + [format_bop_line(e) for e in estimates]
    atomic_write_bytes(path, ("\n".join(lines) + "\n").encode())


# ------------------------------------------------------------------------------------------- ROI


def roi_npz_path(csv_path: str | Path) -> Path:
    """The ROI file beside a results CSV: ``{dir}/{csv_stem}_roi.npz``."""
    p = Path(csv_path)
    return p.with_name(f"{p.stem}_roi.npz")


@dataclass
class RoiPredictions:
    """Contents of a ROI npz (see the module docstring). M rows, row-aligned with the results CSV."""

    scene_id: np.ndarray  # (M,) int64
    im_id: np.ndarray  # (M,) int64
    obj_id: np.ndarray  # (M,) int64
    roi_xyxy: np.ndarray  # (M, 4) float32
    normals: np.ndarray  # (M, S, S, 3) float16
    mask: np.ndarray  # (M, S, S) float16

    def __len__(self) -> int:
        return int(self.scene_id.shape[0])


def _validate_roi(arrays: dict, where: str) -> RoiPredictions:
    missing = [k for k in ROI_KEYS if k not in arrays]
    if missing:
        raise ResultsError(f"{where}: missing arrays {missing} (needs {list(ROI_KEYS)})")
    ids = {}
    for k in ("scene_id", "im_id", "obj_id"):
        a = np.asarray(arrays[k])
        if a.ndim != 1 or not (np.issubdtype(a.dtype, np.integer) or a.size == 0):
            raise ResultsError(f"{where}: '{k}' must be a 1-D integer array, got {a.dtype} {a.shape}")
        ids[k] = a.astype(np.int64)
    M = ids["scene_id"].shape[0]
    expected = {
        "im_id": (M,),
        "obj_id": (M,),
        "roi_xyxy": (M, 4),
        "normals": (M, ROI_SIZE, ROI_SIZE, 3),
        "mask": (M, ROI_SIZE, ROI_SIZE),
    }
    for k, shape in expected.items():
        if np.shape(arrays[k]) != shape:
            raise ResultsError(f"{where}: '{k}' must have shape {shape}, got {np.shape(arrays[k])}")
    for k in ("roi_xyxy", "normals", "mask"):
        if not np.issubdtype(np.asarray(arrays[k]).dtype, np.floating):
            raise ResultsError(f"{where}: '{k}' must be floating point, got {np.asarray(arrays[k]).dtype}")
    box = np.asarray(arrays["roi_xyxy"], dtype=np.float32)
    if not np.all(np.isfinite(box)) or np.any(box[:, 2] <= box[:, 0]) or np.any(box[:, 3] <= box[:, 1]):
        bad = np.flatnonzero(
            ~np.all(np.isfinite(box), axis=1) | (box[:, 2] <= box[:, 0]) | (box[:, 3] <= box[:, 1])
        )
        raise ResultsError(f"{where}: 'roi_xyxy' row {int(bad[0])} is not a finite box with x1 > x0, y1 > y0")
    return RoiPredictions(
        scene_id=ids["scene_id"],
        im_id=ids["im_id"],
        obj_id=ids["obj_id"],
        roi_xyxy=box,
        normals=np.asarray(arrays["normals"], dtype=np.float16),
        mask=np.asarray(arrays["mask"], dtype=np.float16),
    )


def write_roi_npz(path: str | Path, scene_id, im_id, obj_id, roi_xyxy, normals, mask) -> None:
    """Write a ROI npz (validated, cast to the stored dtypes, compressed, atomic).

    Shape: scene_id/im_id/obj_id (M,), roi_xyxy (M, 4), normals (M, 64, 64, 3), mask (M, 64, 64).
    """
    arrays = {
        "scene_id": np.asarray(scene_id).astype(np.int64) if np.size(scene_id) else np.zeros(0, np.int64),
        "im_id": np.asarray(im_id).astype(np.int64) if np.size(im_id) else np.zeros(0, np.int64),
        "obj_id": np.asarray(obj_id).astype(np.int64) if np.size(obj_id) else np.zeros(0, np.int64),
        "roi_xyxy": np.asarray(roi_xyxy, dtype=np.float32),
        "normals": np.asarray(normals, dtype=np.float16),
        "mask": np.asarray(mask, dtype=np.float16),
    }
    roi = _validate_roi(arrays, str(path))
    buf = io.BytesIO()
    np.savez_compressed(buf, **{k: getattr(roi, k) for k in ROI_KEYS})
    atomic_write_bytes(path, buf.getvalue())


def read_roi_npz(path: str | Path) -> RoiPredictions:
    """Read and validate a ROI npz (raises ``ResultsError`` naming the file and the array)."""
    path = Path(path)
    if not path.is_file():
        raise ResultsError(f"{path}: ROI file not found")
    # an .npz is a zip archive; np.load would take anything else for a pickle and suggest loading it
    # with allow_pickle=True, which runs whatever code the file carries
    if not zipfile.is_zipfile(path):
        raise ResultsError(f"{path}: not an .npz file (not a zip archive: empty, truncated or other format)")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as e:  # zipfile / numpy raise many types for a corrupt file
        raise ResultsError(f"{path}: not a readable .npz file ({type(e).__name__}: {e})") from e
    return _validate_roi(arrays, str(path))


def check_roi_alignment(roi: RoiPredictions, estimates: list[PoseEstimate], roi_path, csv_path) -> None:
    """The ROI file must be row-aligned with the CSV: same length and the same (scene, im, obj) per row."""
    if len(roi) != len(estimates):
        raise ResultsError(f"{roi_path}: {len(roi)} rows but {csv_path} has {len(estimates)} estimates")
    for i, e in enumerate(estimates):
        got = (int(roi.scene_id[i]), int(roi.im_id[i]), int(roi.obj_id[i]))
        if got != (e.scene_id, e.im_id, e.obj_id):
            raise ResultsError(
                f"{roi_path}: row {i} is (scene {got[0]}, im {got[1]}, obj {got[2]}) but {csv_path}:{e.line} "
                f"is (scene {e.scene_id}, im {e.im_id}, obj {e.obj_id})"
            )


def roi_sample_grid(roi_xyxy, size: int = ROI_SIZE) -> tuple[np.ndarray, np.ndarray]:
    """Image coordinates of the centres of an S x S ROI map's pixels (pixel-centre convention).

    Shape: roi_xyxy (4,) -> (x (S,), y (S,)) float64: output pixel (i, j) is at (x[j], y[i]).
    """
    x0, y0, x1, y1 = (float(v) for v in np.asarray(roi_xyxy, dtype=np.float64).reshape(4))
    c = (np.arange(size, dtype=np.float64) + 0.5) / size
    return x0 + c * (x1 - x0), y0 + c * (y1 - y0)


def resample_nearest(image: np.ndarray, roi_xyxy, size: int = ROI_SIZE, fill=0) -> np.ndarray:
    """Nearest-neighbour resampling of ``image`` into an S x S ROI; samples outside the image get ``fill``.

    The nearest pixel of image coordinate x is floor(x + 1/2) (pixel u covers [u - 1/2, u + 1/2)).

    Shape: image (H, W, ...) -> (S, S, ...).
    """
    H, W = image.shape[:2]
    xs, ys = roi_sample_grid(roi_xyxy, size)
    u = np.floor(xs + 0.5).astype(np.int64)
    v = np.floor(ys + 0.5).astype(np.int64)
    inside = (v[:, None] >= 0) & (v[:, None] < H) & (u[None, :] >= 0) & (u[None, :] < W)
    out = image[np.clip(v, 0, H - 1)[:, None], np.clip(u, 0, W - 1)[None, :]]
    out = np.array(out, copy=True)
    out[~inside] = fill
    return out
