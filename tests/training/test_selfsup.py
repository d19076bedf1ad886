"""S2P3 loss terms against closed forms: point matching, IoU and lambda_1, DoP / AoLP residuals of the
inverted physical model, and the pasting of other detections' masks into a crop."""

import math

import numpy as np
import pytest
import torch

from polarimetry import inverse_model
from training import selfsup
from training.finetune import _paste_into
from training.pose import rot6d_to_matrix


def _axis_angle(axis, deg):
    a = torch.tensor(axis, dtype=torch.float64)
    a = a / a.norm()
    K = torch.tensor([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]], dtype=torch.float64)
    t = math.radians(deg)
    return torch.eye(3, dtype=torch.float64) + math.sin(t) * K + (1 - math.cos(t)) * K @ K


def test_pose_point_matching_closed_forms():
    g = torch.Generator().manual_seed(0)
    pts = torch.randn(2, 50, 3, generator=g, dtype=torch.float64) * 0.05
    R = rot6d_to_matrix(torch.randn(2, 6, generator=g, dtype=torch.float64))
    t = torch.tensor([[0.0, 0.0, 0.5], [0.1, 0.0, 0.7]], dtype=torch.float64)
    diam = torch.tensor([0.1, 0.2], dtype=torch.float64)
    eye = torch.eye(3, dtype=torch.float64).expand(2, 1, 3, 3)
    one = torch.ones(2, dtype=torch.long)
    same = selfsup.pose_point_matching(R, t, R, t, pts, diam, eye, one)
    torch.testing.assert_close(same, torch.zeros(2, dtype=torch.float64))
    # a pure translation offset d: L1 |d|_1 / diameter for every point
    d = torch.tensor([0.003, -0.004, 0.01], dtype=torch.float64)
    shifted = selfsup.pose_point_matching(R, t + d, R, t, pts, diam, eye, one)
    torch.testing.assert_close(shifted, d.abs().sum() / diam)
    # a pose that differs by a listed symmetry costs nothing; with the symmetry unlisted it does
    S = _axis_angle([0, 0, 1], 90.0)
    syms = torch.stack([torch.eye(3, dtype=torch.float64), S]).expand(2, 2, 3, 3)
    two = torch.full((2,), 2)
    sym = selfsup.pose_point_matching(R @ S, t, R, t, pts, diam, syms, two)
    torch.testing.assert_close(sym, torch.zeros(2, dtype=torch.float64), atol=1e-12, rtol=0)
    assert (selfsup.pose_point_matching(R @ S, t, R, t, pts, diam, syms, one) > 0.05).all()


def test_pose_disentangled_closed_forms():
    """Zero at the student's own decoded pose; a pure depth change by a factor k costs |ln k| (SITE's
    log-depth), a rotation about the symmetry axis its rotation point matching unless the symmetry
    is listed."""
    from training.losses import point_matching_loss
    from training.pose import ego_to_allo
    from training.predict import decode_pose

    g = torch.Generator().manual_seed(1)
    B = 3
    pts = torch.randn(B, 40, 3, generator=g) * 0.04
    out = {"rot6d": torch.randn(B, 6, generator=g), "site": torch.randn(B, 3, generator=g) * 0.1}
    K = torch.tensor([[500.0, 0, 160], [0, 500.0, 128], [0, 0, 1]]).expand(B, 3, 3)
    batch = {
        "K": K,
        "roi_center_px": torch.tensor([[150.0, 120], [200, 90], [100, 160]]),
        "roi_size_px": torch.tensor([80.0, 120, 60]),
        "diameter_m": torch.tensor([0.1, 0.15, 0.08]),
        "extent_m": torch.tensor([[0.08, 0.06, 0.05], [0.1, 0.1, 0.12], [0.05, 0.04, 0.06]]),
        "model_points_m": pts,
        "sym_R": torch.eye(3).expand(B, 1, 3, 3),
        "sym_count": torch.ones(B, dtype=torch.long),
    }
    R, t = (x.float() for x in decode_pose(out, batch))
    torch.testing.assert_close(selfsup.pose_disentangled(out, batch, R, t), torch.zeros(B), atol=2e-5, rtol=0)
    k = torch.tensor([1.1, 0.8, 1.5])
    # t scaled along its own ray: same image centre and allocentric rotation, SITE z changes by ln k
    far = selfsup.pose_disentangled(out, batch, _allo_keep(R, t, t * k[:, None]), t * k[:, None])
    torch.testing.assert_close(far, k.log().abs(), atol=2e-5, rtol=0)
    # a reference that differs by a listed symmetry (R_ref S = R): free; unlisted: the rotation PM
    S = _axis_angle([0, 0, 1], 90.0).float()
    R_allo = ego_to_allo(R, t)
    R_ref = _allo_keep(R_allo @ S.T, t, t, from_allo=True)
    unlisted = selfsup.pose_disentangled(out, batch, R_ref, t)
    expect = point_matching_loss(R_allo, R_allo @ S.T, pts, batch["extent_m"])
    assert (expect > 0.1).all()
    torch.testing.assert_close(unlisted, expect, atol=2e-5, rtol=1e-4)
    sym_R = torch.stack([torch.eye(3), S]).expand(B, 2, 3, 3)
    sym = {**batch, "sym_R": sym_R, "sym_count": torch.full((B,), 2)}
    free = selfsup.pose_disentangled(out, sym, R_ref, t)
    torch.testing.assert_close(free, torch.zeros(B), atol=2e-5, rtol=0)


def _allo_keep(R, t_old, t_new, from_allo=False):
    """The egocentric rotation at t_new with the allocentric rotation of (R, t_old) (or R itself
    allocentric)."""
    from training.pose import allo_to_ego, ego_to_allo

    return allo_to_ego(R if from_allo else ego_to_allo(R, t_old), t_new)


def test_masked_iou_and_self_consistency_weight():
    a = torch.zeros(1, 4, 4, dtype=torch.bool)
    b = torch.zeros_like(a)
    a[0, :2, :] = True  # 8 px
    b[0, 1:3, :] = True  # 8 px, 4 shared
    keep = torch.ones_like(a)
    assert selfsup.masked_iou(a, b, keep).item() == pytest.approx(4 / 12)
    keep[0, 2:, :] = False  # b's row 2 no longer counts: inter 4, union 8
    assert selfsup.masked_iou(a, b, keep).item() == pytest.approx(4 / 8)
    assert selfsup.masked_iou(a & False, b & False, keep).item() == 0.0  # empty union
    w = selfsup.self_consistency_weight(torch.tensor([0.2, 0.5, 0.7, 0.9, 1.0]), 0.5, 0.9)
    torch.testing.assert_close(w, torch.tensor([0.0, 0.0, 0.5, 1.0, 1.0]))
    with pytest.raises(ValueError, match="lo < hi"):
        selfsup.self_consistency_weight(w, 0.9, 0.5)


def _sphere_normals(H=24, f=40.0, r=0.05, z=0.4):
    """Camera-frame unit normals of a sphere at (0, 0, z) seen through K (exact ray casting)."""
    K = torch.tensor([[f, 0, (H - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]], dtype=torch.float64)
    v, u = torch.meshgrid(
        torch.arange(H, dtype=torch.float64), torch.arange(H, dtype=torch.float64), indexing="ij"
    )
    d = torch.stack([(u - K[0, 2]) / f, (v - K[1, 2]) / f, torch.ones_like(u)], -1)
    d = d / d.norm(dim=-1, keepdim=True)
    c = torch.tensor([0.0, 0.0, z], dtype=torch.float64)
    b = (d * c).sum(-1)
    disc = b * b - (c @ c - r * r)
    hit = disc > 0
    s = b - torch.sqrt(disc.clamp_min(0))
    p = d * s[..., None]
    n = (p - c) / r * hit[..., None]
    return n[None], K[None], hit[None]


def test_physics_terms_vanish_on_the_model_and_grow_off_it():
    n, K, hit = _sphere_normals()
    eta = torch.tensor([1.5], dtype=torch.float64)
    pred = inverse_model(n, 1.5, K=K)
    use = hit.clone()
    # measured DoLP = the diffuse prediction: zero; the specular one: zero too (min over both)
    assert selfsup.physics_dop(pred.rho_d, n, K, eta, use).item() == pytest.approx(0.0, abs=1e-12)
    assert selfsup.physics_dop(pred.rho_s, n, K, eta, use).item() == pytest.approx(0.0, abs=1e-12)
    off = selfsup.physics_dop(pred.rho_d + 0.3, n, K, eta, use).item()
    assert off > 0.05
    # AoLP: zero at phi_d or phi_s, periodic in pi, and a 45 degree offset costs 1/2 (units of pi/2)
    rho = torch.full_like(pred.rho_d, 0.2)
    for phi in (pred.aolp_d, pred.aolp_s, pred.aolp_d + math.pi):
        assert selfsup.physics_aolp(phi, rho, n, K, eta, use).item() == pytest.approx(0.0, abs=1e-9)
    shifted = selfsup.physics_aolp(pred.aolp_d + math.pi / 4, rho, n, K, eta, use).item()
    assert shifted == pytest.approx(0.5, abs=1e-9)
    # one shared prediction (finetune computes it once for both terms) gives the same values
    shared = selfsup.predicted_polarisation(n, K, eta)
    rho_m = pred.rho_d + 0.3
    assert selfsup.physics_dop(rho_m, n, K, eta, use, predicted=shared).item() == off
    phi = pred.aolp_d + math.pi / 4
    assert selfsup.physics_aolp(phi, rho, n, K, eta, use, predicted=shared).item() == shifted
    assert selfsup.aolp_distance(torch.tensor(0.1), torch.tensor(math.pi - 0.1)).item() == pytest.approx(0.2)


def test_measured_aolp_decodes_the_assembled_aolp_map():
    # the network input's (cos 2phi, sin 2phi) against polarimetry.aolp of the same grey Stokes
    from polarimetry import aolp
    from training.modalities import assemble_inputs

    g = torch.Generator().manual_seed(0)
    S0 = torch.rand(2, 1, 3, 5, 5, generator=g) + 0.5
    S12 = (torch.rand(2, 2, 3, 5, 5, generator=g) * 2 - 1) * 0.4 * S0
    stokes = torch.cat([S0, S12], 1)  # (B, 3, C, R, R), DoLP < 0.6
    b = assemble_inputs({"stokes": stokes}, "polrgb", "cpu")
    phi = selfsup.measured_aolp(b["aolp"])
    ref = aolp(stokes.mean(2), axis=1)
    assert phi.shape == (2, 5, 5)
    assert selfsup.aolp_distance(phi, ref).max().item() < 1e-5


def test_physics_dop_has_gradients_towards_the_normals():
    n, K, hit = _sphere_normals()
    eta = torch.tensor([1.5], dtype=torch.float64)
    rho = inverse_model(n, 1.5, K=K).rho_d
    tilted = (n + 0.2 * torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)) * hit[..., None]
    tilted.requires_grad_(True)
    loss = selfsup.physics_dop(rho, tilted, K, eta, hit).sum()
    loss.backward()
    assert torch.isfinite(tilted.grad).all() and tilted.grad[hit].abs().sum() > 0


def test_paste_into_resamples_between_rois():
    m = torch.zeros(8, 8)
    m[:, :4] = 1.0  # left half of ROI j
    same = _paste_into(m, (np.array([50.0, 50.0]), 16.0), (np.array([50.0, 50.0]), 16.0), 8)
    torch.testing.assert_close(same, m)
    # crop i is ROI j shifted right by half its side: j's left half is outside i entirely
    right = _paste_into(m, (np.array([50.0, 50.0]), 16.0), (np.array([58.0, 50.0]), 16.0), 8)
    assert right.abs().max().item() == 0.0
    left = _paste_into(m, (np.array([50.0, 50.0]), 16.0), (np.array([42.0, 50.0]), 16.0), 8)
    torch.testing.assert_close(left[:, 4:], torch.ones(8, 4))  # j's left half = i's right half
    torch.testing.assert_close(left[:, :4], torch.zeros(8, 4))
