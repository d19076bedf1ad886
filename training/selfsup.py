"""Self-supervision (S2P3) loss terms: the student against the teacher's pseudo labels and against the
measured polarisation, through silhouettes and normals rendered at the student's pose
(``training.diffrender``). Every term is per sample, shape (B,), so ``finetune`` weights and masks
them per sample.

* L_pseudo = lambda_1 * L_pose(student pose, teacher pose), symmetry-aware, in one of two forms
  (``finetune.pseudo_loss``): ``points``, the point matching (ADD / ADD-S form, L1, in units of the
  object's diameter) of the full poses (``pose_point_matching``); ``disentangled``, the pose terms the
  student was pretrained with (``losses.supervised_losses``: rotation-only point matching of the
  allocentric rotations + L1 of SITE's centre offset and log-depth), with the teacher's pose as the
  target (``pose_disentangled``);
* lambda_1 from the teacher's self-consistency: the IoU of its predicted mask with the silhouette
  rendered at its own predicted pose (``self_consistency_weight``);
* L_mask = mean |rendered silhouette - teacher mask| over the pixels the comparison may use, for the
  samples whose teacher mask covers at least ``geo_min_cover`` of the silhouette rendered at the
  teacher's own pose (``mask_coverage``; the same samples carry L_normal);
* L_normal = mean (1 - cos) of rendered vs teacher normals (optional);
* L_physics = mean of min(|rho - rho_d|, |rho - rho_s|) (``physics_dop``);
* L_aolp = DoLP-weighted mean of min over (phi_d, phi_s) of the pi-periodic AoLP distance (optional).

Occlusion: the rendered silhouette is amodal, the teacher mask and the measured DoLP see only what is
visible. The pixels a comparison may use (``keep``) are those no other instance of the frame covers
according to the teacher (``finetune`` pastes the other detections' teacher masks into each crop);
L_physics, L_normal and L_aolp further use only rendered-interior pixels the teacher sees as this
object (rendered ∩ teacher-visible).
"""

from __future__ import annotations

import math

import torch

from polarimetry import dolp, inverse_model

from .losses import supervised_losses, symmetric_point_distance
from .pose import ego_to_allo, matrix_to_rot6d, site_encode


def pose_point_matching(
    R_pred: torch.Tensor,
    t_pred_m: torch.Tensor,
    R_ref: torch.Tensor,
    t_ref_m: torch.Tensor,
    points_m: torch.Tensor,
    diameter_m: torch.Tensor,
    sym_R: torch.Tensor,
    sym_count: torch.Tensor,
) -> torch.Tensor:
    """min_k mean_x ||(R_ref S_k x + t_ref) - (R_pred x + t_pred)||_1 / diameter, per sample: the full
    pose's point matching against a reference pose, symmetry-aware (S_k: the object's symmetry
    rotations, identity first, the first sym_count[b] real; ``losses.symmetric_point_distance``).

    Shape: R_pred, R_ref (B, 3, 3), t_pred_m, t_ref_m (B, 3), points_m (B, P, 3), diameter_m (B,),
    sym_R (B, S, 3, 3), sym_count (B,) -> (B,).
    """
    d = symmetric_point_distance(R_pred, R_ref, points_m, sym_R, sym_count, t_pred_m, t_ref_m)
    return d / diameter_m.to(R_pred.dtype)


def pose_disentangled(out: dict, batch: dict, R_ref: torch.Tensor, t_ref_m: torch.Tensor) -> torch.Tensor:
    """L_rot + L_center + L_z of the student's outputs against a reference pose, per sample: the
    supervised pose terms (``losses.supervised_losses``) with (R_ref, t_ref) encoded as their targets
    (allocentric rot6d; SITE in the crop's ROI). Each term keeps its own scale, as in pretraining:
    the rotation in object extents, the centre in ROI sides, the depth as a log ratio (the full
    poses' point matching puts rotation and translation errors both in diameters).

    Shape: out rot6d (B, 6), site (B, 3); batch K (B, 3, 3), roi_center_px (B, 2), roi_size_px (B,),
    diameter_m (B,), extent_m (B, 3), model_points_m (B, P, 3), sym_R, sym_count; R_ref (B, 3, 3),
    t_ref_m (B, 3) -> (B,).
    """
    f32 = torch.float32
    R_ref, t_ref_m = R_ref.to(f32), t_ref_m.to(f32)
    site_ref = site_encode(
        t_ref_m, batch["K"].to(f32), batch["roi_center_px"].to(f32), batch["roi_size_px"].to(f32),
        batch["diameter_m"].to(f32),
    )  # fmt: skip
    targets = {**batch, "rot6d_allo": matrix_to_rot6d(ego_to_allo(R_ref, t_ref_m)), "site": site_ref}
    terms = supervised_losses(out, targets, use_normals=False)
    return terms["rot"] + terms["center"] + terms["z"]


def masked_iou(a: torch.Tensor, b: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
    """IoU of two binary masks over the ``keep`` pixels; 0 where the union is empty.

    Shape: a, b, keep (B, H, W) bool -> (B,).
    """
    return _ratio_or_zero(
        (a & b & keep).flatten(1).sum(1).float(), ((a | b) & keep).flatten(1).sum(1).float()
    )


def _ratio_or_zero(num: torch.Tensor, den: torch.Tensor) -> torch.Tensor:
    """num / den per sample, 0 where den is 0 (pixel counts). Shape: (B,), (B,) -> (B,)."""
    return torch.where(den > 0, num / den.clamp_min(1.0), torch.zeros_like(num))


def mask_coverage(teacher_visible: torch.Tensor, rendered: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
    """|teacher mask| / |silhouette rendered at the teacher's own pose|, both over the ``keep`` pixels;
    0 where the render is empty. A teacher mask far smaller than its own pose's silhouette (a thin
    object it barely segments) is no target for the mask term: matching it would shrink the student's
    silhouette, i.e. push the object away. Shape: (B, H, W) bool x3 -> (B,)."""
    num = (teacher_visible & keep).flatten(1).sum(1).float()
    return _ratio_or_zero(num, (rendered & keep).flatten(1).sum(1).float())


def self_consistency_weight(iou: torch.Tensor, lo: float, hi: float) -> torch.Tensor:
    """lambda_1 from the teacher's self-consistency IoU: 0 at or below ``lo`` (the teacher's pose does
    not explain its own mask), 1 at or above ``hi``, linear between. Shape: (B,) -> (B,)."""
    if not 0 <= lo < hi <= 1:
        raise ValueError(f"self_consistency_weight: need 0 <= lo < hi <= 1, got {lo}, {hi}")
    return ((iou - lo) / (hi - lo)).clamp(0.0, 1.0)


def masked_mean(err: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Per-sample weighted mean over pixels; 0 (attached) where no pixel counts. (B, H, W) x2 -> (B,)."""
    w = w.to(err.dtype)
    return (err * w).flatten(1).sum(1) / w.flatten(1).sum(1).clamp_min(1.0)


def mask_agreement(rendered: torch.Tensor, teacher_mask: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
    """mean |rendered - teacher| over the ``keep`` pixels. Shape: (B, H, W) x3 -> (B,)."""
    return masked_mean((rendered - teacher_mask.to(rendered.dtype)).abs(), keep)


def normal_agreement(n_rendered: torch.Tensor, n_teacher: torch.Tensor, use: torch.Tensor) -> torch.Tensor:
    """mean (1 - cos) of rendered vs teacher normals over ``use``.

    Shape: (B, H, W, 3) x2, (B, H, W) -> (B,)."""
    cos = (n_rendered * n_teacher.to(n_rendered.dtype)).sum(-1)
    return masked_mean(1.0 - cos, use)


def _per_sample(eta, dt, device) -> torch.Tensor:
    """eta as a (B or 1, 1, 1) tensor broadcasting over (B, H, W)."""
    return torch.as_tensor(eta, dtype=dt, device=device).reshape(-1, 1, 1)


def predicted_polarisation(normals_cam: torch.Tensor, K_crop: torch.Tensor, eta):
    """``polarimetry.inverse_model`` of rendered normals in each pixel's ray frame of ``K_crop``: the
    prediction both physics terms compare with, computed once when both are on.

    Shape: normals_cam (B, H, W, 3), K_crop (B, 3, 3), eta scalar or (B,) -> (prediction with rho_d,
    rho_s, aolp_d, aolp_s of (B, H, W), valid (B, H, W) bool).
    """
    dt = normals_cam.dtype
    e = _per_sample(eta, dt, normals_cam.device)
    return inverse_model(normals_cam, e, K=K_crop.to(dt), return_valid=True)


def physics_dop(
    rho: torch.Tensor,
    normals_cam: torch.Tensor,
    K_crop: torch.Tensor,
    eta,
    use: torch.Tensor,
    predicted=None,
) -> torch.Tensor:
    """Per-sample L_physics: mean over ``use`` of min(|rho - rho_d|, |rho - rho_s|), rho_d / rho_s what
    ``polarimetry.inverse_model`` predicts from the (rendered) normals in each pixel's ray frame of
    ``K_crop`` with the object's prior eta; pixels the model flags invalid (no normal, facing away)
    are left out as well. 0 (attached) for a sample without a pixel to use.

    Shape: rho (B, H, W), normals_cam (B, H, W, 3), K_crop (B, 3, 3), eta scalar or (B,),
    use (B, H, W) bool -> (B,). ``predicted``: ``predicted_polarisation`` of the same normals, if
    already computed.
    """
    err, ok = physics_dop_error(rho, normals_cam, K_crop, eta, predicted)
    return masked_mean(err, use & ok)


def physics_dop_error(rho, normals_cam, K_crop, eta, predicted=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Per pixel min(|rho - rho_d|, |rho - rho_s|) and where the model is valid (``physics_dop``).

    Shape: as ``physics_dop`` -> (err (B, H, W), valid (B, H, W) bool).
    """
    pred, ok = predicted if predicted is not None else predicted_polarisation(normals_cam, K_crop, eta)
    rho = rho.to(normals_cam.dtype)
    return torch.minimum((rho - pred.rho_d).abs(), (rho - pred.rho_s).abs()), ok


def measured_dolp(stokes: torch.Tensor, smooth: int = 1) -> torch.Tensor:
    """The measured DoLP of crops from their linear Stokes (colour mean), after averaging the Stokes
    over ``smooth`` x ``smooth`` pixels (1: none). Averaging Stokes, not DoLP, is what lowers the
    upward bias that noise gives sqrt(S1^2 + S2^2) in dim pixels.

    Shape: stokes (B, 3, C, R, R) -> (B, R, R).
    """
    S = stokes.float().mean(2)  # (B, 3, R, R)
    if smooth > 1:
        S = torch.nn.functional.avg_pool2d(S, smooth, stride=1, padding=smooth // 2, count_include_pad=False)
    return dolp(S, axis=1)


def measured_aolp(aolp_cos_sin: torch.Tensor) -> torch.Tensor:
    """The measured AoLP phi (radians) of crops from ``assemble_inputs``' ``aolp`` map (cos 2phi,
    sin 2phi); 0 where that map is 0 (invalid pixels).

    Shape: (B, 2, R, R) -> (B, R, R).
    """
    return 0.5 * torch.atan2(aolp_cos_sin[:, 1], aolp_cos_sin[:, 0])


def aolp_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """pi-periodic angular distance in [0, pi/2] (radians)."""
    d = torch.remainder(a - b, math.pi)
    return torch.minimum(d, math.pi - d)


def physics_aolp(
    phi: torch.Tensor,
    rho: torch.Tensor,
    normals_cam: torch.Tensor,
    K_crop: torch.Tensor,
    eta: torch.Tensor,
    use: torch.Tensor,
    predicted=None,
) -> torch.Tensor:
    """Per-sample L_aolp: the measured-DoLP-weighted mean over ``use`` of min over (phi_d, phi_s) of the
    pi-periodic distance to the measured AoLP ``phi`` (radians), in units of pi/2 (0..1).

    Shape: phi, rho (B, H, W), normals_cam (B, H, W, 3), K_crop (B, 3, 3), eta scalar or (B,),
    use (B, H, W) -> (B,). ``predicted``: as ``physics_dop``.
    """
    dt = normals_cam.dtype
    pred, ok = predicted if predicted is not None else predicted_polarisation(normals_cam, K_crop, eta)
    phi = phi.to(dt)
    err = torch.minimum(aolp_distance(phi, pred.aolp_d), aolp_distance(phi, pred.aolp_s)) / (math.pi / 2)
    w = rho.to(dt).clamp_min(0.0) * (use & ok).to(dt)
    return (err * w).flatten(1).sum(1) / w.flatten(1).sum(1).clamp_min(1e-6)
