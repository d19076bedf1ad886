"""Rotation from predicted ROI maps by template matching: the teacher's normals and mask against a bank
of rendered views of the CAD model (LINEMOD-style, with normals instead of gradients).

Why: the learned Patch-PnP head generalises poorly for the objects whose turn about their main axis
only a small part shows (the cup's handle, the teapot's spout). Trained on *ground-truth* maps it
reaches test ``ad_gt_t`` 27 % / 39 % on them; this matcher reaches 42.5 % / 43.7 % on ground-truth
maps at the teacher's 16 x 16 output, with no training (``benchmarks/templates.py --maps gt``; README,
"Teacher protocol"). It needs no labels, so it also runs on captures.

Bank (``render_bank``): allocentric views, i.e. the object origin on the optical axis at distance
``z0_mm`` = 8 diameters, rotations R_allo from ``view_rotations`` (view directions on a Fibonacci
sphere x in-plane angles). Each view is ray cast (``training.diffrender.cast_rays``, Mitsuba's
``llvm_ad_rgb``) at S x S pixels with focal ``f_px`` such that the diameter spans
``BANK_FILL`` x S pixels: hit mask and camera-frame normals, facing the camera as in the dataset's
normal maps (docs/conventions.md, "Frames"). A second pass moves each view's principal point so that
its mask centroid lands on the image centre (``offset_px``: centroid - centre in the first pass), so
a crop only needs to be centred on its own mask centroid to be compared with every template.

Crop (``rectify``): the 64 x 64 ROI maps (``training.predict.roi_maps``) are resampled into the
template camera by the rotation-only homography x_img ~ K R_view(t) K_v^-1 x_tpl, where t is the
input translation (its direction gives the allocentric frame, its length the scale: K_v's focal is
f_px |t| / z0_mm x sigma for each sigma of ``scales``, because the depth is uncertain), recentred on
the resampled mask's centroid, and the normals turned into the allocentric frame (R_view(t)^T n).

Score: sum(P M_j (n . N_j)) / sum(P + M_j - P M_j), a soft IoU weighted by the normals' agreement (P
the predicted mask probability, M_j the template's mask; n, N_j unit normals). Two matrix products
per crop for all templates and scales.

Decode: R_allo_j of the best (template, scale), so R_cam_obj = R_view(t) R_allo_j; the translation
stays the caller's (``predict``: SITE's, or fitted to the box at this rotation).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch
from torch.nn import functional as F

from .pose import view_rotation

__all__ = ["TemplateBank", "fibonacci_sphere", "view_rotations", "render_bank", "rectify", "match_rotations"]
__all__ += ["match_candidates"]
__all__ += ["BANK_FILL", "DEFAULT_SCALES", "DEFAULT_VIEWS"]

BANK_FILL = 0.6  # the object's diameter spans this fraction of the template's side
BANK_DEPTH_DIAMETERS = 8.0  # z0_mm = this x diameter: close to weak perspective, like the crops
DEFAULT_VIEWS = (300, 36)  # view directions x in-plane angles: 10 800 templates, 0.18 GB at 32 px
DEFAULT_SCALES = (0.88, 0.92, 0.96, 1.0, 1.04, 1.08, 1.12)  # depth uncertainty of the input t (SITE: ~5 %)


class TemplateBank(NamedTuple):
    """Rendered allocentric views of one object (module docstring).

    R_allo: (N, 3, 3) float64 rotations of the views.
    mask: (N, S*S) float32 hit masks (row-major pixels).
    normals: (N, 3*S*S) float32 camera-frame unit normals, pixel-major (x, y, z per pixel), 0 off the
        object. (float32 so that matching multiplies them in place: 0.18 GB for 300 x 36 views at 32 px.)
    offset_px: (N, 2) float64 mask centroid - image centre of the uncentred view (u, v pixels).
    f_px: focal length of the template camera (pixels). z0_mm: the object's distance (mm). size: S.
    """

    R_allo: np.ndarray
    mask: np.ndarray
    normals: np.ndarray
    offset_px: np.ndarray
    f_px: float
    z0_mm: float
    size: int


def fibonacci_sphere(n: int) -> np.ndarray:
    """Near-uniform unit vectors: the Fibonacci lattice (z uniform, golden-angle azimuths).
    Shape: -> (n, 3) float64."""
    i = np.arange(n) + 0.5
    polar = np.arccos(1.0 - 2.0 * i / n)
    azimuth = math.pi * (1.0 + 5**0.5) * i
    return np.stack([np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar), np.cos(polar)], 1)


def view_rotations(n_views: int, n_inplane: int) -> np.ndarray:
    """R_cam_obj of n_views x n_inplane allocentric views: the camera's z axis (in the object frame)
    points at the origin from each Fibonacci direction, turned about it by 2 pi k / n_inplane.

    Shape: -> (n_views * n_inplane, 3, 3) float64, view-major.
    """
    if n_views < 1 or n_inplane < 1:
        raise ValueError(f"n_views, n_inplane: must be >= 1, got {n_views}, {n_inplane}")
    out = []
    for v in fibonacci_sphere(n_views):
        z = -v  # the optical axis, object frame
        a = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        x = np.cross(a, z)
        x /= np.linalg.norm(x)
        R0 = np.stack([x, np.cross(z, x), z])  # rows: the camera axes in the object frame
        for k in range(n_inplane):
            c, s = math.cos(2 * math.pi * k / n_inplane), math.sin(2 * math.pi * k / n_inplane)
            out.append(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ R0)
    return np.stack(out)


def _cast(scene, R: np.ndarray, z0: float, f: float, S: int, offset: np.ndarray | None):
    """Ray cast views R (B, 3, 3) with the principal point moved by offset (B, 2) px (None: centred).
    -> hit (B, S*S) bool, camera-frame normals (B, S*S, 3) float32."""
    from .diffrender import cast_rays

    B, c = len(R), (S - 1) / 2
    v, u = np.divmod(np.arange(S * S, dtype=np.float64), S)
    off = np.zeros((B, 2)) if offset is None else offset
    d_cam = np.stack(
        [(u[None] + off[:, :1] - c) / f, (v[None] + off[:, 1:] - c) / f, np.ones((B, S * S))], -1
    )
    d_obj = np.einsum("bji,bpj->bpi", R, d_cam / np.linalg.norm(d_cam, axis=-1, keepdims=True))
    o_obj = -R[:, 2, :] * z0  # camera centre in the object frame: -R^T (0, 0, z0)
    o_obj = np.repeat(o_obj[:, None], S * S, 1).reshape(-1, 3)
    hit, n_obj = cast_rays(scene, o_obj, d_obj.reshape(-1, 3))
    n_cam = np.einsum("bij,bpj->bpi", R, n_obj.reshape(B, S * S, 3)).astype(np.float32)
    return hit.reshape(B, S * S), n_cam


def render_bank(
    vertices_mm,
    faces,
    vertex_normals,
    diameter_mm: float,
    n_views: int = DEFAULT_VIEWS[0],
    n_inplane: int = DEFAULT_VIEWS[1],
    size: int = 32,
    chunk: int = 1024,
    progress=None,
) -> TemplateBank:
    """Ray cast the template bank of one object (module docstring).

    Args:
        vertices_mm (V, 3), faces (F, 3), vertex_normals (V, 3): the model (the PLY's normals).
        diameter_mm: its diameter (models_info), which sets the bank's scale.
        n_views, n_inplane: view directions and in-plane angles (300 x 36: ~12 deg and 10 deg apart).
        size: template side S in pixels. chunk: views per ray cast.
        progress: optional callable(n_done) after each chunk.
    """
    if not diameter_mm > 0:
        raise ValueError(f"diameter_mm: must be > 0, got {diameter_mm}")
    R = view_rotations(n_views, n_inplane)
    z0 = BANK_DEPTH_DIAMETERS * float(diameter_mm)
    f = BANK_FILL * size * z0 / float(diameter_mm)
    from .diffrender import static_scene

    _, scene, _ = static_scene(np.asarray(vertices_mm), np.asarray(faces), np.asarray(vertex_normals))
    c = (size - 1) / 2
    v, u = np.divmod(np.arange(size * size, dtype=np.float64), size)
    mask = np.zeros((len(R), size * size), np.float32)
    normals = np.zeros((len(R), size * size * 3), np.float32)
    offset = np.zeros((len(R), 2))
    for s0 in range(0, len(R), chunk):
        Rc = R[s0 : s0 + chunk]
        hit, _ = _cast(scene, Rc, z0, f, size, None)
        area = np.maximum(hit.sum(1), 1)
        off = np.stack([(hit * u).sum(1) / area - c, (hit * v).sum(1) / area - c], 1)
        hit, n_cam = _cast(scene, Rc, z0, f, size, off)
        mask[s0 : s0 + len(Rc)] = hit
        normals[s0 : s0 + len(Rc)] = n_cam.reshape(len(Rc), -1)
        offset[s0 : s0 + len(Rc)] = off
        if progress is not None:
            progress(len(Rc))
    return TemplateBank(R, mask, normals, offset, float(f), float(z0), int(size))


def rectify(
    mask_roi: torch.Tensor,
    normals_roi: torch.Tensor,
    roi_xyxy: np.ndarray,
    K: np.ndarray,
    t_mm: np.ndarray,
    bank: TemplateBank,
    scales=DEFAULT_SCALES,
) -> tuple[torch.Tensor, torch.Tensor]:
    """One crop's ROI maps in the template camera, one copy per scale, centred on the mask centroid.

    Args:
        mask_roi (R, R) mask probability and normals_roi (R, R, 3) camera-frame normals over the ROI
        square roi_xyxy (4,) (pixel-centre convention, ``eval.results.roi_sample_grid``); K (3, 3) the
        frame's intrinsics; t_mm (3,) the input translation (its direction and length).

    Returns:
        P (n_s, S*S) mask, PN (n_s, 3*S*S) mask x allocentric normals (pixel-major), float32.
    """
    S, c = bank.size, (bank.size - 1) / 2
    t = np.asarray(t_mm, np.float64)
    Rv = view_rotation(torch.from_numpy(t)).numpy()
    x0, y0, x1, y1 = (float(a) for a in roi_xyxy)
    H = np.asarray(K, np.float64) @ Rv  # template ray (camera of the rectified view) -> image pixel
    vv, uu = np.meshgrid(np.arange(S, dtype=np.float64), np.arange(S, dtype=np.float64), indexing="ij")
    P_in = mask_roi.float()[None, None]
    N_in = normals_roi.float().permute(2, 0, 1)[None]

    def sample(img, f_v, du, dv):
        ray = np.stack([(uu + du - c) / f_v, (vv + dv - c) / f_v, np.ones_like(uu)], -1)
        pix = ray @ H.T
        gx = (pix[..., 0] / pix[..., 2] - x0) / (x1 - x0) * 2 - 1  # grid_sample's [-1, 1], pixel edges
        gy = (pix[..., 1] / pix[..., 2] - y0) / (y1 - y0) * 2 - 1
        grid = torch.from_numpy(np.stack([gx, gy], -1)).float()[None]
        return F.grid_sample(img, grid, mode="bilinear", padding_mode="zeros", align_corners=False)[0]

    Ps, PNs = [], []
    for sigma in scales:
        f_v = bank.f_px * float(np.linalg.norm(t)) / bank.z0_mm * float(sigma)
        P = sample(P_in, f_v, 0.0, 0.0)[0]
        area = P.sum()
        if float(area) > 1e-6:  # recentre on the centroid, as the templates are
            du = float((P * torch.from_numpy(uu).float()).sum() / area) - c
            dv = float((P * torch.from_numpy(vv).float()).sum() / area) - c
            P = sample(P_in, f_v, du, dv)[0]
            N = sample(N_in, f_v, du, dv)
        else:
            N = sample(N_in, f_v, 0.0, 0.0)
        N = (torch.from_numpy(Rv.T).float() @ N.reshape(3, -1)).reshape(3, S, S)  # allocentric frame
        N = F.normalize(N, dim=0, eps=1e-6)
        Ps.append(P.reshape(-1))
        PNs.append((P[None] * N).permute(1, 2, 0).reshape(-1))
    return torch.stack(Ps), torch.stack(PNs)


def match_rotations(
    bank: TemplateBank,
    mask_roi,
    normals_roi,
    roi_xyxy,
    K,
    t_mm,
    scales=DEFAULT_SCALES,
) -> tuple[np.ndarray, np.ndarray]:
    """Best template per crop: its allocentric rotation and score (``match_candidates`` with k = 1).

    R_cam_obj = R_view(t) R_allo (``training.pose.allo_to_ego``) for whichever translation t the
    caller keeps.

    Shape: mask_roi (B, R, R), normals_roi (B, R, R, 3), roi_xyxy (B, 4), K (B, 3, 3), t_mm (B, 3)
    -> R_allo (B, 3, 3) float64, score (B,) float64 in [-1, 1].
    """
    R_allo, score = match_candidates(bank, mask_roi, normals_roi, roi_xyxy, K, t_mm, 1, 0.0, scales)
    return R_allo[:, 0], score[:, 0]


def match_candidates(
    bank: TemplateBank,
    mask_roi,
    normals_roi,
    roi_xyxy,
    K,
    t_mm,
    k: int,
    min_sep_deg: float,
    scales=DEFAULT_SCALES,
) -> tuple[np.ndarray, np.ndarray]:
    """The k best-scoring templates per crop that are pairwise at least ``min_sep_deg`` apart (greedy
    non-maximum suppression in SO(3), best first), for a second stage to choose among: where the maps
    cannot tell turns about an axis apart (the cup without its handle), the k candidates are those turns.

    Shape: as ``match_rotations``, -> R_allo (B, k, 3, 3) float64, score (B, k) float64 (descending; a
    crop with fewer than k separated templates repeats its last one).
    """
    M = torch.from_numpy(bank.mask)  # (N, P), no copy
    NM = torch.from_numpy(bank.normals)  # (N, 3P)
    B, n_s = len(roi_xyxy), len(scales)
    if B == 0:
        return np.zeros((0, k, 3, 3)), np.zeros((0, k))
    mask_roi, normals_roi = torch.as_tensor(mask_roi), torch.as_tensor(normals_roi)
    crops = [rectify(mask_roi[i], normals_roi[i], roi_xyxy[i], K[i], t_mm[i], bank, scales) for i in range(B)]
    P = torch.cat([p for p, _ in crops])  # (B n_s, P)
    PN = torch.cat([pn for _, pn in crops])  # (B n_s, 3P)
    # one product per batch: the bank (hundreds of MB) is read once, not once per crop
    inter = M @ P.T  # (N, B n_s)
    score = (NM @ PN.T) / (M.sum(1, keepdim=True) + P.sum(1)[None] - inter).clamp_min(1.0)
    score = score.reshape(len(M), B, n_s).amax(2).T.double().numpy()  # (B, N): best over scales
    cos_sep = math.cos(math.radians(min_sep_deg))
    flat = bank.R_allo.reshape(len(M), 9)
    idx = np.zeros((B, k), np.int64)
    for b in range(B):
        order = np.argsort(-score[b], kind="stable")
        alive = np.ones(len(order), bool)
        n = 0
        while n < k and alive.any():
            j = order[np.argmax(alive)]  # the best template not suppressed yet
            idx[b, n] = j
            n += 1
            # cos of the geodesic angle to j: (trace(R_j^T R) - 1) / 2
            alive &= (flat[order] @ flat[j] - 1.0) / 2.0 < cos_sep
        idx[b, n:] = idx[b, n - 1]
    return bank.R_allo[idx], np.take_along_axis(score, idx, 1)
