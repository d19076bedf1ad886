"""Pose, normal and mask metrics (numpy, float64), with bop_toolkit's definitions.

Pose errors follow bop_toolkit's ``pose_error``: ``add`` (Hinterstoisser's ADD), ``adds`` (= bop_toolkit's
``adi``: nearest-neighbour distance from each GT-posed vertex to the estimate-posed vertices), ``re``
(degrees) and ``te`` (unit of t). They use every model vertex, as bop_toolkit does.

Comparisons follow bop_toolkit too: an error counts as correct iff ``error < threshold`` (strict), and
NaN never passes a comparison, so a NaN error is a miss.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

ArrayLike = np.ndarray | list | tuple | float


def _as_R(R) -> np.ndarray:
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3):
        raise ValueError(f"rotation must have shape (3, 3), got {R.shape}")
    return R


def _as_t(t) -> np.ndarray:
    t = np.asarray(t, dtype=np.float64)
    if t.size != 3:
        raise ValueError(f"translation must have 3 values, got shape {t.shape}")
    return t.reshape(3)


def _as_pts(pts) -> np.ndarray:
    pts = np.asarray(pts, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] == 0:
        raise ValueError(f"model points must have shape (V, 3) with V > 0, got {pts.shape}")
    return pts


def transform_pts(R, t, pts) -> np.ndarray:
    """Points posed by (R, t): R p + t.

    Shape: R (3, 3), t (3,) or (3, 1), pts (V, 3) -> (V, 3).
    """
    return _as_pts(pts) @ _as_R(R).T + _as_t(t)


def add(R_e, t_e, R_g, t_g, pts) -> float:
    """ADD: mean over model points p of ||(R_e p + t_e) - (R_g p + t_g)|| (unit of t and pts).

    Shape: R_* (3, 3), t_* (3,), pts (V, 3) -> scalar.
    """
    d = transform_pts(R_e, t_e, pts) - transform_pts(R_g, t_g, pts)
    return float(np.linalg.norm(d, axis=1).mean())


def adds(R_e, t_e, R_g, t_g, pts) -> float:
    """ADD-S (bop_toolkit's ``adi``): mean over GT-posed points of the distance to the nearest
    estimate-posed point (KD-tree over the estimated points, queried with the GT points).

    Non-finite poses give NaN (a miss), not a KD-tree error.

    Shape: R_* (3, 3), t_* (3,), pts (V, 3) -> scalar.
    """
    p_e = transform_pts(R_e, t_e, pts)
    p_g = transform_pts(R_g, t_g, pts)
    if not (np.all(np.isfinite(p_e)) and np.all(np.isfinite(p_g))):
        return float("nan")
    dist, _ = cKDTree(p_e).query(p_g, k=1)
    return float(dist.mean())


def ad(R_e, t_e, R_g, t_g, pts, symmetric: bool) -> float:
    """ADD(-S): ``adds`` for symmetric objects, ``add`` otherwise (bop_toolkit's ``ad``).

    Shape: as ``add``.
    """
    return adds(R_e, t_e, R_g, t_g, pts) if symmetric else add(R_e, t_e, R_g, t_g, pts)


def re(R_e, R_g) -> float:
    """Rotation error in degrees: arccos((tr(R_e^T R_g) - 1) / 2), the cosine clipped to [-1, 1].

    Shape: R_e (3, 3), R_g (3, 3) -> scalar in [0, 180] (NaN for non-finite input).
    """
    R_e, R_g = _as_R(R_e), _as_R(R_g)
    cos = 0.5 * (np.trace(R_e.T @ R_g) - 1.0)
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def te(t_e, t_g) -> float:
    """Translation error ||t_e - t_g|| in the unit of t.

    Shape: t_e (3,), t_g (3,) -> scalar.
    """
    return float(np.linalg.norm(_as_t(t_e) - _as_t(t_g)))


def re_te_sym(R_e, t_e, R_g, t_g, sym_R, sym_t) -> tuple[float, float]:
    """Rotation / translation error to the closest symmetry-equivalent GT pose.

    The GT pose composed with symmetry S = (S_R, S_t) (model frame) is (R_g S_R, R_g S_t + t_g); the
    symmetry with the smallest rotation error is chosen (first one on ties) and its (re, te) returned.
    With only the identity this is exactly (``re``, ``te``).

    Shape: R_* (3, 3), t_* (3,), sym_R (S, 3, 3), sym_t (S, 3) -> (deg, unit of t).
    """
    R_e, R_g, t_e, t_g = _as_R(R_e), _as_R(R_g), _as_t(t_e), _as_t(t_g)
    sym_R = np.asarray(sym_R, dtype=np.float64).reshape(-1, 3, 3)
    sym_t = np.asarray(sym_t, dtype=np.float64).reshape(-1, 3)
    R_gs = R_g @ sym_R  # (S, 3, 3)
    t_gs = sym_t @ R_g.T + t_g  # (S, 3)
    cos = 0.5 * (np.einsum("ij,sij->s", R_e, R_gs) - 1.0)  # tr(R_e^T R_gs) = sum_ij R_e[ij] R_gs[ij]
    ang = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    if not np.any(np.isfinite(ang)):
        return float("nan"), float("nan")
    k = int(np.nanargmin(ang))
    return float(ang[k]), float(np.linalg.norm(t_e - t_gs[k]))


def recall(errors, threshold):
    """Fraction of errors strictly below ``threshold`` (bop_toolkit: ``error < th``); NaN is a miss.

    ``threshold`` may be a scalar (-> float) or an array (-> array of the same shape). An empty error
    list has recall 0 (as bop_toolkit's ``calc_recall``).

    Shape: errors (N,), threshold () or (T,) -> () or (T,).
    """
    e = np.asarray(errors, dtype=np.float64).reshape(-1)
    th = np.asarray(threshold, dtype=np.float64)
    if e.size == 0:
        out = np.zeros(th.shape)
    else:
        # count(e < t) = left insertion index of t among the sorted non-NaN errors (NaN never counts)
        e_sorted = np.sort(e[~np.isnan(e)])
        out = np.searchsorted(e_sorted, th, side="left") / e.size
        out = np.where(np.isnan(th), 0.0, out)
    return float(out) if out.ndim == 0 else out


def auc(errors, max_threshold: float, steps: int | None = None) -> float:
    """Area under the recall-threshold curve for thresholds in [0, max_threshold], normalised to [0, 1].

    AUC = (1 / max) * integral_0^max recall(t) dt with recall(t) = mean(error < t) — the accuracy-
    threshold curve of PoseCNN / YCB-Video (there with max = 0.1 m for ADD(-S)).
    ``steps=None`` gives the exact integral, which equals mean(clip(1 - error / max, 0, 1)) (NaN -> 0);
    an integer ``steps`` uses the trapezoidal rule on ``steps`` equal intervals (error <= 1 / steps).

    Shape: errors (N,) -> scalar.
    """
    if not (np.isfinite(max_threshold) and max_threshold > 0):
        raise ValueError(f"max_threshold must be a positive finite number, got {max_threshold}")
    e = np.asarray(errors, dtype=np.float64).reshape(-1)
    if e.size == 0:
        return 0.0
    if steps is None:
        gain = np.clip(1.0 - e / max_threshold, 0.0, 1.0)
        return float(np.where(np.isnan(gain), 0.0, gain).mean())
    if int(steps) < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    th = np.linspace(0.0, max_threshold, int(steps) + 1)
    r = recall(e, th)
    return float(np.sum(0.5 * (r[1:] + r[:-1])) / int(steps))


def normal_angles_deg(n_pred, n_gt) -> np.ndarray:
    """Angle between two vector fields in degrees, atan2(|a x b|, a . b) (accurate near 0 and 180).

    Vectors need not be unit length. A zero-length or non-finite vector gives NaN.

    Shape: n_pred (..., 3), n_gt (..., 3) -> (...).
    """
    a = np.asarray(n_pred, dtype=np.float64)
    b = np.asarray(n_gt, dtype=np.float64)
    if a.shape != b.shape or a.shape[-1] != 3:
        raise ValueError(f"normal maps must have equal shapes (..., 3), got {a.shape} and {b.shape}")
    ang = np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1)))
    degenerate = ~(np.linalg.norm(a, axis=-1) > 0) | ~(np.linalg.norm(b, axis=-1) > 0)
    ang[degenerate] = np.nan
    return ang


NORMAL_THRESHOLDS_DEG = {"pct_11_25": 11.25, "pct_22_5": 22.5, "pct_30": 30.0}


def normal_angle_metrics(n_pred, n_gt, mask) -> dict:
    """Normal-angle statistics (degrees) over the pixels of ``mask`` (PPP-Net's normal metrics).

    Returns ``{mean, median, pct_11_25, pct_22_5, pct_30, n_px}``: mean / median angle and the
    percentage of pixels with angle strictly below 11.25 / 22.5 / 30 degrees. Pixels where the GT normal
    is zero or non-finite are left out (no ground truth there); a zero or non-finite *predicted* normal
    counts as 180 degrees (a miss, never a pass). No valid pixel -> NaN statistics, ``n_px = 0``.

    Shape: n_pred (..., 3), n_gt (..., 3), mask (...) bool -> dict of floats.
    """
    ang = angles_in_mask(n_pred, n_gt, mask)
    return summarise_angles(ang)


def angles_in_mask(n_pred, n_gt, mask) -> np.ndarray:
    """The per-pixel angles (degrees) that ``normal_angle_metrics`` summarises (see there).

    Shape: n_pred (..., 3), n_gt (..., 3), mask (...) -> (K,) for the K valid mask pixels.
    """
    n_gt = np.asarray(n_gt, dtype=np.float64)
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != n_gt.shape[:-1]:
        raise ValueError(f"mask shape {mask.shape} does not match normal map shape {n_gt.shape}")
    gt_ok = np.all(np.isfinite(n_gt), axis=-1) & (np.linalg.norm(np.nan_to_num(n_gt), axis=-1) > 0)
    ang = normal_angles_deg(n_pred, n_gt)[mask & gt_ok]
    return np.where(np.isnan(ang), 180.0, ang)


def summarise_angles(ang_deg) -> dict:
    """Statistics of a flat array of angles (degrees); see ``normal_angle_metrics``.

    Shape: ang_deg (K,) -> dict of floats.
    """
    ang = np.asarray(ang_deg, dtype=np.float64).reshape(-1)
    out: dict = {"n_px": int(ang.size)}
    if ang.size == 0:
        out.update(
            mean=float("nan"), median=float("nan"), **dict.fromkeys(NORMAL_THRESHOLDS_DEG, float("nan"))
        )
        return out
    out["mean"] = float(ang.mean())
    out["median"] = float(np.median(ang))
    for key, th in NORMAL_THRESHOLDS_DEG.items():
        out[key] = 100.0 * float(np.mean(ang < th))
    return out


def mask_iou(pred, gt, threshold: float = 0.5) -> float:
    """Intersection over union of two masks. A float mask (probability) is binarised as ``pred >= 0.5``;
    NaN probabilities count as background. Both masks empty -> NaN (undefined).

    Shape: pred (...), gt (...) -> scalar.
    """
    p, g = np.asarray(pred), np.asarray(gt)
    if p.shape != g.shape:
        raise ValueError(f"mask shapes differ: {p.shape} vs {g.shape}")
    p = p if p.dtype == bool else p >= threshold
    g = g if g.dtype == bool else g >= threshold
    union = np.count_nonzero(p | g)
    if union == 0:
        return float("nan")
    return float(np.count_nonzero(p & g) / union)
