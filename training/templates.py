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

Measured AoLP (``match_candidates``' ``polar``, used by ``predict --rotation aolp``): the crop's AoLP
is resampled on the same grids (``rectify_aolp``) and correlated with the diffuse AoLP each template's
normals imply (``bank_aolp``); the agreement is added to the score before the candidates are ranked.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch
from torch.nn import functional as F

from .pose import view_rotation

__all__ = ["TemplateBank", "fibonacci_sphere", "view_rotations", "render_bank", "rectify", "match_rotations"]
__all__ += ["match_candidates", "RectifyGrids", "rectify_grids", "rectify_aolp", "BankAoLP", "bank_aolp"]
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


class RectifyGrids(NamedTuple):
    """Where a crop's template-camera pixels fall in its ROI square: one grid_sample grid (1, S, S, 2)
    per scale, and the rotation R_view(t) (3, 3) from the allocentric frame to the camera's."""

    grids: list
    R_view: np.ndarray


def rectify_grids(mask_roi: torch.Tensor, roi_xyxy, K, t_mm, bank: TemplateBank, scales) -> RectifyGrids:
    """The resampling of ``rectify`` (module docstring): per scale, the rotation-only homography into
    the template camera, recentred on the resampled mask's centroid. The grids address the ROI square
    in grid_sample's [-1, 1] (pixel edges), so they resample any map over that square at any
    resolution (the ROI maps, the input crop)."""
    S, c = bank.size, (bank.size - 1) / 2
    t = np.asarray(t_mm, np.float64)
    Rv = view_rotation(torch.from_numpy(t)).numpy()
    x0, y0, x1, y1 = (float(a) for a in roi_xyxy)
    H = np.asarray(K, np.float64) @ Rv  # template ray (camera of the rectified view) -> image pixel
    vv, uu = np.meshgrid(np.arange(S, dtype=np.float64), np.arange(S, dtype=np.float64), indexing="ij")
    P_in = mask_roi.float()[None, None]

    def grid(f_v, du, dv):
        ray = np.stack([(uu + du - c) / f_v, (vv + dv - c) / f_v, np.ones_like(uu)], -1)
        pix = ray @ H.T
        gx = (pix[..., 0] / pix[..., 2] - x0) / (x1 - x0) * 2 - 1
        gy = (pix[..., 1] / pix[..., 2] - y0) / (y1 - y0) * 2 - 1
        return torch.from_numpy(np.stack([gx, gy], -1)).float()[None]

    grids = []
    for sigma in scales:
        f_v = bank.f_px * float(np.linalg.norm(t)) / bank.z0_mm * float(sigma)
        g = grid(f_v, 0.0, 0.0)
        P = _sample(P_in, g)[0]
        area = P.sum()
        if float(area) > 1e-6:  # recentre on the centroid, as the templates are
            du = float((P * torch.from_numpy(uu).float()).sum() / area) - c
            dv = float((P * torch.from_numpy(vv).float()).sum() / area) - c
            g = grid(f_v, du, dv)
        grids.append(g)
    return RectifyGrids(grids, Rv)


def _sample(img: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """Bilinear resampling, zeros outside. Shape: img (1, C, h, w), grid (1, S, S, 2) -> (C, S, S)."""
    return F.grid_sample(img, grid, mode="bilinear", padding_mode="zeros", align_corners=False)[0]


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
    return _rectify_maps(mask_roi, normals_roi, rectify_grids(mask_roi, roi_xyxy, K, t_mm, bank, scales))


def _rectify_maps(mask_roi, normals_roi, g: RectifyGrids) -> tuple[torch.Tensor, torch.Tensor]:
    P_in = mask_roi.float()[None, None]
    N_in = normals_roi.float().permute(2, 0, 1)[None]
    Ps, PNs = [], []
    for grid in g.grids:
        P = _sample(P_in, grid)[0]
        N = _sample(N_in, grid)
        S = P.shape[-1]
        N = (torch.from_numpy(g.R_view.T).float() @ N.reshape(3, -1)).reshape(3, S, S)  # allocentric frame
        N = F.normalize(N, dim=0, eps=1e-6)
        Ps.append(P.reshape(-1))
        PNs.append((P[None] * N).permute(1, 2, 0).reshape(-1))
    return torch.stack(Ps), torch.stack(PNs)


def rectify_aolp(
    aolp_cos_sin: torch.Tensor, weight: torch.Tensor, g: RectifyGrids
) -> tuple[torch.Tensor, torch.Tensor]:
    """A crop's measured AoLP in the template camera on the grids of its maps (``rectify_grids``), as
    the features ``match_candidates`` correlates with ``BankAoLP``: w cos 4 phi, w sin 4 phi and w.

    The AoLP phi is an angle in the image plane; it is carried into the template camera as the
    direction (cos phi, sin phi, 0) turned by R_view(t)^T (the ray frame is taken as the camera frame:
    at the templates' 8 diameters the rays are within a few degrees of the axis). Why 4 phi: the
    diffuse and specular AoLP differ by pi / 2 and AoLP is pi-periodic, so cos 4 (phi - phi_d) scores
    both reflections alike, and it is bilinear in (cos 4 phi, sin 4 phi).

    Shape: aolp_cos_sin (2, r, r) (cos 2 phi, sin 2 phi) and weight (r, r) (measured DoLP x valid)
    over the ROI square -> A (n_s, 2 S*S) [w cos 4 phi | w sin 4 phi], W (n_s, S*S), float32.
    """
    img = torch.cat([aolp_cos_sin.float(), weight.float()[None]])[None]
    As, Ws = [], []
    for grid in g.grids:
        z = _sample(img, grid)
        phi = 0.5 * torch.atan2(z[1], z[0]).reshape(-1)
        d = torch.stack([torch.cos(phi), torch.sin(phi), torch.zeros_like(phi)])
        d = torch.from_numpy(g.R_view.T).float() @ d
        phi_t = torch.atan2(d[1], d[0])
        w = z[2].reshape(-1).clamp_min(0.0)
        As.append(torch.cat([w * torch.cos(4 * phi_t), w * torch.sin(4 * phi_t)]))
        Ws.append(w)
    return torch.stack(As), torch.stack(Ws)


class BankAoLP(NamedTuple):
    """The diffuse AoLP phi_d that each template's normals imply (``polarimetry.inverse_model``, in
    each view's own ray frames), as the features ``rectify_aolp`` is correlated with.

    cos4: (N, S*S) float32, M cos 4 phi_d; sin4: the same with sin; M the template's mask (0 where the
    model flags a pixel invalid).
    """

    cos4: torch.Tensor
    sin4: torch.Tensor


def bank_aolp(bank: TemplateBank, chunk: int = 1024) -> BankAoLP:
    """``BankAoLP`` of a bank (a few seconds for 10 800 views at 32 px; compute once per bank)."""
    from polarimetry import inverse_model

    S, c, N = bank.size, (bank.size - 1) / 2, len(bank.mask)
    cos4, sin4 = torch.zeros(N, S * S), torch.zeros(N, S * S)
    for a in range(0, N, chunk):
        b = min(a + chunk, N)
        K = torch.zeros(b - a, 3, 3, dtype=torch.float64)  # pixel u looks along (u + offset - c) / f
        K[:, 0, 0] = K[:, 1, 1] = bank.f_px
        K[:, :2, 2] = torch.from_numpy(c - bank.offset_px[a:b])
        K[:, 2, 2] = 1.0
        n = torch.from_numpy(bank.normals[a:b]).double().reshape(-1, S, S, 3)
        pred, ok = inverse_model(n, 1.5, K=K, return_valid=True)  # phi_d does not depend on eta
        w = torch.from_numpy(bank.mask[a:b]).double() * ok.reshape(b - a, -1)
        phi = pred.aolp_d.reshape(b - a, -1)
        cos4[a:b], sin4[a:b] = (w * torch.cos(4 * phi)).float(), (w * torch.sin(4 * phi)).float()
    return BankAoLP(cos4, sin4)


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
    polar: tuple | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The k best-scoring templates per crop that are pairwise at least ``min_sep_deg`` apart (greedy
    non-maximum suppression in SO(3), best first), for a second stage to choose among: where the maps
    cannot tell turns about an axis apart (the cup without its handle), the k candidates are those turns.

    ``polar`` = (``bank_aolp(bank)``, aolp_cos_sin (B, 2, r, r), weight (B, r, r)): add to each
    template's score the measured AoLP's agreement with the one its normals imply, the weighted mean of
    cos 4 (phi - phi_d) over the template's pixels (``rectify_aolp``; in [-1, 1], weight = measured DoLP
    x valid). The teacher's maps lose the handle or spout that sets a cup's or teapot's turn, the
    measured AoLP does not: with it, a candidate within 20 deg of the truth is among the 24 for 87 % of
    the cup and 56 % of the teapot test crops of ``make teacher-cpu``, against 39 % and 7 % without.

    Shape: as ``match_rotations``, -> R_allo (B, k, 3, 3) float64, score (B, k) float64, best first (a
    crop with fewer than k separated templates repeats its last one). The score returned is the maps'
    alone (in [-1, 1]) even with ``polar``, so that a gate on it means the same either way; with
    ``polar`` the candidates are ranked by the sum, so their map scores need not descend.
    """
    M = torch.from_numpy(bank.mask)  # (N, P), no copy
    NM = torch.from_numpy(bank.normals)  # (N, 3P)
    B, n_s = len(roi_xyxy), len(scales)
    if B == 0:
        return np.zeros((0, k, 3, 3)), np.zeros((0, k))
    mask_roi, normals_roi = torch.as_tensor(mask_roi), torch.as_tensor(normals_roi)
    grids = [rectify_grids(mask_roi[i], roi_xyxy[i], K[i], t_mm[i], bank, scales) for i in range(B)]
    crops = [_rectify_maps(mask_roi[i], normals_roi[i], grids[i]) for i in range(B)]
    P = torch.cat([p for p, _ in crops])  # (B n_s, P)
    PN = torch.cat([pn for _, pn in crops])  # (B n_s, 3P)
    # one product per batch: the bank (hundreds of MB) is read once, not once per crop
    inter = M @ P.T  # (N, B n_s)
    maps = (NM @ PN.T) / (M.sum(1, keepdim=True) + P.sum(1)[None] - inter).clamp_min(1.0)
    rank = maps
    if polar is not None:
        feats, aolp_cs, weight = polar
        meas = [rectify_aolp(aolp_cs[i], weight[i], grids[i]) for i in range(B)]
        A = torch.cat([a for a, _ in meas])  # (B n_s, 2P)
        W = torch.cat([w for _, w in meas])  # (B n_s, P)
        n_px = M.shape[1]
        agree = feats.cos4 @ A[:, :n_px].T + feats.sin4 @ A[:, n_px:].T
        rank = maps + agree / (M @ W.T).clamp_min(1e-3)
    maps, rank = maps.reshape(len(M), B, n_s), rank.reshape(len(M), B, n_s)
    best_s = rank.argmax(2, keepdim=True)  # each template's best scale
    score = maps.gather(2, best_s)[..., 0].T.double().numpy()  # (B, N)
    rank = rank.gather(2, best_s)[..., 0].T.double().numpy()
    cos_sep = math.cos(math.radians(min_sep_deg))
    flat = bank.R_allo.reshape(len(M), 9)
    idx = np.zeros((B, k), np.int64)
    for b in range(B):
        order = np.argsort(-rank[b], kind="stable")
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
