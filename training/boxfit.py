"""Translation from the 2D box and a predicted rotation: fit t so that the model's projection fills the box.

Why: at ``make teacher-cpu``'s 320 x 256 px the ADD threshold 0.1 d asks for the depth to 1.7-3.6 %
(0.1 d / t_z of the six objects), about one pixel of their 75-150 px boxes. SITE's regressed depth
is off by ~9 % (its L1 after the protocol's 1500 steps), so most rotations that are right fail ADD on
translation. The box edges pin the depth to a fraction of a pixel wherever the rotation is right and
the edges are the object's own.

Model: with R_cam_obj = R_view(t) R_allo (the network predicts the allocentric R_allo, so the
egocentric rotation follows t) and model vertices X, the silhouette's extreme points project to the
hull edges (u_min, v_min, u_max, v_max). A BOP box spans the first to the last *covered pixel
centre*, on average half a pixel inside the hull, so the box edges predicted by t are
(u_min + 1/2, v_min + 1/2, u_max - 1/2, v_max - 1/2) (docs/conventions.md, "Pixels").

Four edges, three unknowns; Gauss-Newton on t with a numerical Jacobian, from the SITE translation.
An edge within a pixel of the image border (``image_wh`` given) is cut: the object may go on beyond
it, so it is the edge to drop in step 2 and step 1 is skipped; with two cut edges SITE's t stands.
1. all four edges: kept when every edge is matched to ``full_tol_px`` (the rotation explains the box's
   shape: the object is not cut by an occluder or the image border);
2. else each edge in turn dropped (one side occluded or cut): kept when the three others match to
   ``edge_tol_px``, the dropped edge's projection lies outside the box (an occluder only shrinks a
   box), and the depth is within ``max_log_dz`` of SITE's; of those, the one closest to SITE's depth;
3. else SITE's translation unchanged.

A visible box of an occluded object therefore never pulls the depth further than ``max_log_dz`` from
the network's estimate, and a box whose shape the rotation cannot explain changes nothing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .pose import allo_to_ego

__all__ = [
    "BoxFitConfig",
    "box_edges_px",
    "fit_translation_to_box",
    "silhouette_points",
    "model_hulls_m",
    "FIT_KINDS",
]

FIT_KINDS = ("full", "drop_one", "site")


@dataclass(frozen=True)
class BoxFitConfig:
    """Acceptance thresholds of ``fit_translation_to_box`` (module docstring)."""

    full_tol_px: float = 0.5
    edge_tol_px: float = 0.5
    max_log_dz: float = 0.3
    iters: int = 10


def silhouette_points(points_obj_m: np.ndarray) -> np.ndarray:
    """The vertices of the points' convex hull: a perspective projection (z > 0) maps convex sets to
    convex sets, so the image's extreme points are images of hull vertices and ``box_edges_px`` on
    these equals it on all points, 3-10x faster. Shape: (N, 3) -> (H, 3), H <= N.
    """
    from scipy.spatial import ConvexHull

    X = np.asarray(points_obj_m, np.float64)
    return X[np.sort(ConvexHull(X).vertices)]


def model_hulls_m(reader, obj_ids) -> dict[int, np.ndarray]:
    """``silhouette_points`` of each object's model vertices, in metres, from a ``DatasetReader``.

    Shape: -> {obj_id: (H, 3)}.
    """
    return {int(o): silhouette_points(reader.model_points_mm(o) * 1e-3) for o in obj_ids}


def box_edges_px(R_allo: np.ndarray, t_m: np.ndarray, points_obj_m: np.ndarray, K: np.ndarray) -> np.ndarray:
    """The BOP box edges (x0, y0, x1, y1) = (x, y, x + w, y + h) that the pose predicts (module docstring).

    Shape: R_allo (3, 3), t_m (..., 3), points_obj_m (N, 3), K (3, 3) -> (..., 4) float64 pixels.
    """
    t = torch.as_tensor(np.asarray(t_m, np.float64))
    R = allo_to_ego(torch.as_tensor(np.asarray(R_allo, np.float64)), t)  # (..., 3, 3)
    X = torch.as_tensor(np.asarray(points_obj_m, np.float64))
    P = X @ R.transpose(-1, -2) + t[..., None, :]  # (..., N, 3)
    uv = P @ torch.as_tensor(np.asarray(K, np.float64)).T
    uv = uv[..., :2] / uv[..., 2:3]
    lo, hi = uv.amin(-2), uv.amax(-2)
    return torch.cat([lo + 0.5, hi - 0.5], -1).numpy()


def _gauss_newton(R_allo, X, K, target, use, t, iters):
    """t minimising the edge residuals ``use`` selects; returns (t, residual of all four edges)."""
    for _ in range(iters):
        h = 1e-4 * t[2]
        e = box_edges_px(R_allo, t + np.vstack([np.zeros(3), h * np.eye(3)]), X, K)  # t, t + h e_j
        e0, J = e[0], (e[1:] - e[0]).T / h  # J (4 edges, 3)
        step = np.linalg.lstsq(J[use], -(e0 - target)[use], rcond=None)[0]
        t = t + step
        if t[2] <= 0:  # a step through the camera: no fit
            return t, np.full(4, np.inf)
        if np.abs(step).max() < 1e-7 * t[2]:
            break
    return t, box_edges_px(R_allo, t, X, K) - target


def fit_translation_to_box(
    R_allo: np.ndarray,
    t_site_m: np.ndarray,
    box_xywh,
    points_obj_m: np.ndarray,
    K: np.ndarray,
    cfg: BoxFitConfig = BoxFitConfig(),
    image_wh: tuple[int, int] | None = None,
) -> tuple[np.ndarray, str]:
    """Translation (metres) fitted to a BOP box, and which step of the module docstring gave it.

    Args:
        R_allo: the predicted allocentric rotation.
        t_site_m: the SITE translation (start point and fallback).
        box_xywh: the input box (GT ``bbox_visib`` or a detection), BOP (x, y, w, h) pixels.
        points_obj_m: model vertices in the object frame, metres (their hull is what projects).
        K: the frame's intrinsics.
        image_wh: the frame's (width, height) in pixels, to recognise edges cut by the border (None:
            no edge is taken as cut).

    Returns:
        (t_m (3,) float64, kind) with kind one of ``FIT_KINDS``.

    Shape: R_allo (3, 3), t_site_m (3,), points_obj_m (N, 3), K (3, 3).
    """
    R_allo = np.asarray(R_allo, np.float64)
    t0 = np.asarray(t_site_m, np.float64)
    X = np.asarray(points_obj_m, np.float64)
    K = np.asarray(K, np.float64)
    x, y, w, h = (float(v) for v in box_xywh)
    target = np.array([x, y, x + w, y + h])
    if not (np.all(np.isfinite(t0)) and t0[2] > 0 and w > 0 and h > 0):
        return t0, "site"
    cut = np.zeros(4, bool)  # edges on the image border: the object may go on beyond them
    if image_wh is not None:
        W, H = image_wh
        cut = np.array([x <= 0.5, y <= 0.5, x + w >= W - 1.5, y + h >= H - 1.5])
    if cut.sum() > 1:
        return t0, "site"
    all4 = np.ones(4, bool)
    t_full, res = _gauss_newton(R_allo, X, K, target, all4, t0.copy(), cfg.iters)
    if not cut.any() and np.all(np.abs(res) <= cfg.full_tol_px):
        return t_full, "full"
    best = None
    for k in np.flatnonzero(cut) if cut.any() else range(4):  # a border edge is the one to drop
        use = all4.copy()
        use[k] = False
        t, res = _gauss_newton(R_allo, X, K, target, use, t_full.copy(), cfg.iters)
        outside = -res[k] if k < 2 else res[k]  # x0, y0 further left / up; x1, y1 further right / down
        if not np.all(np.abs(res[use]) <= cfg.edge_tol_px) or outside < -cfg.edge_tol_px:
            continue
        dz = abs(float(np.log(t[2] / t0[2])))
        if dz <= cfg.max_log_dz and (best is None or dz < best[0]):
            best = (dz, t)
    if best is not None:
        return best[1], "drop_one"
    return t0, "site"
