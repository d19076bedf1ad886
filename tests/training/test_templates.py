"""training.templates: the view grid, and rotations recovered from maps rendered by the second,
independent renderer (``training.diffrender``: the mesh is moved, the rays fixed; the bank moves the
rays instead) for an asymmetric object placed off the optical axis, from a translation that is off by
a few per cent as SITE's is.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

pytest.importorskip("mitsuba")
trimesh = pytest.importorskip("trimesh")

from eval.metrics import re  # noqa: E402
from eval.results import ROI_SIZE  # noqa: E402
from training.crops import crop_intrinsics, roi_fixed  # noqa: E402
from training.diffrender import DiffRenderer  # noqa: E402
from training.pose import view_rotation  # noqa: E402
from training.templates import match_rotations, render_bank, view_rotations  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread")

K = np.array([[455.0, 0.0, 160.0], [0.0, 455.0, 128.0], [0.0, 0.0, 1.0]])
N_VIEWS, N_INPLANE = 120, 16


def _mug():
    """A cylinder (r 30, h 80 mm) with a box handle on +x, above the middle: only the handle shows its
    turn about z and which end is up."""
    body = trimesh.creation.cylinder(radius=30.0, height=80.0, sections=32)
    handle = trimesh.creation.box(extents=(24.0, 8.0, 50.0))
    handle.apply_translation((40.0, 0.0, 12.0))  # off-centre in z: upside down differs
    m = trimesh.util.concatenate([body, handle])
    diameter = float(np.linalg.norm(m.extents))  # the box diagonal: an upper bound, enough for the scale
    return np.asarray(m.vertices), np.asarray(m.faces), np.asarray(m.vertex_normals), diameter


@pytest.fixture(scope="module")
def mug_bank():
    v, f, n, diameter = _mug()
    return (v, f, n), render_bank(v, f, n, diameter, n_views=N_VIEWS, n_inplane=N_INPLANE)


def test_view_rotations_are_rotations_and_cover_so3():
    R = view_rotations(50, 12)
    assert R.shape == (600, 3, 3)
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    # every rotation is near a grid member: the view directions are ~29 deg apart on the sphere
    # (4 pi / 50 sr each) and the in-plane angles 30 deg, so no rotation is more than ~35 deg away
    rng = np.random.default_rng(0)
    q = rng.normal(size=(200, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    Rq = np.stack(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    ).transpose(2, 0, 1)
    cos = (np.einsum("aij,bij->ab", Rq, R) - 1) / 2
    nearest_deg = np.degrees(np.arccos(np.clip(cos.max(1), -1, 1)))
    assert nearest_deg.max() < 35.0


def _render_roi_maps(mesh, R_cam_obj, t_mm):
    """Hit mask and normals of the object over its ROI (1.5 x the box, as the test-time crops)."""
    v, f, n = mesh
    p = (v @ R_cam_obj.T + t_mm) @ K.T
    uv = p[:, :2] / p[:, 2:]
    box = (*uv.min(0), *(uv.max(0) - uv.min(0)))
    center, size = roi_fixed(box, 1.5, (256, 320))
    K_crop = crop_intrinsics(K, center, size, ROI_SIZE)
    out = DiffRenderer(v, f, n, spp=1).render(
        *(torch.tensor(np.asarray(a)[None], dtype=torch.float32) for a in (R_cam_obj, t_mm, K_crop)),
        (ROI_SIZE, ROI_SIZE),
        seed=0,
    )
    roi = np.array([center[0] - size / 2, center[1] - size / 2, center[0] + size / 2, center[1] + size / 2])
    return out.hit.float()[0], out.normals_cam[0].detach(), roi


def _handle_in_view(R_allo) -> bool:
    """The handle (+x) to the side, not hidden behind the body or pointing at the camera, and the
    axis (z) tilted: the views whose turn about the axis the maps determine."""
    return abs(R_allo[2, 0]) < 0.3 and abs(R_allo[2, 2]) < 0.8


@pytest.mark.parametrize("k", [0, 1, 2])
def test_bank_view_is_recovered_off_axis_from_a_perturbed_translation(mug_bank, k):
    mesh, bank = mug_bank
    t_mm = np.array([70.0, -45.0, 560.0])
    R_allo = bank.R_allo[[j for j in range(0, len(bank.R_allo), 97) if _handle_in_view(bank.R_allo[j])][k]]
    R_cam_obj = view_rotation(torch.from_numpy(t_mm)).numpy() @ R_allo
    mask, normals, roi = _render_roi_maps(mesh, R_cam_obj, t_mm)
    # SITE-like input: depth 4 % too far, the centre ~2 px off
    t_in = t_mm * 1.04 + np.array([4.0, -3.0, 0.0])
    R_est, score = match_rotations(bank, mask[None], normals[None], roi[None], K[None], t_in[None])
    R_est_cam = view_rotation(torch.from_numpy(t_mm)).numpy() @ R_est[0]
    assert re(R_est_cam, R_cam_obj) < 12.0  # the grid is 16-20 deg apart: the true view or a neighbour
    assert score[0] > 0.75


def test_an_off_grid_rotation_lands_on_a_neighbour_and_the_handle_decides(mug_bank):
    mesh, bank = mug_bank
    t_mm = np.array([-50.0, 30.0, 600.0])
    rng = np.random.default_rng(3)
    errs, turned = [], []
    while len(errs) < 4:
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        R_allo = trimesh.transformations.rotation_matrix(rng.uniform(0, 2 * math.pi), axis)[:3, :3]
        if not _handle_in_view(R_allo):
            continue
        R_cam_obj = view_rotation(torch.from_numpy(t_mm)).numpy() @ R_allo
        mask, normals, roi = _render_roi_maps(mesh, R_cam_obj, t_mm)
        R_est, _ = match_rotations(bank, mask[None], normals[None], roi[None], K[None], t_mm[None])
        errs.append(re(R_est[0], R_allo))
        # the same maps with the mug turned 180 deg about its axis score lower: the handle is seen
        flip = R_allo @ np.diag([-1.0, -1.0, 1.0])
        turned.append(re(R_est[0], flip))
    assert max(errs) < 25.0
    assert min(turned) > 90.0


def test_candidates_are_separated_best_first_and_hold_the_handle_less_turns(mug_bank):
    """match_candidates: k templates pairwise >= min_sep apart, scores descending, the first one
    match_rotations' answer, and the true view among them."""
    from training.templates import match_candidates

    mesh, bank = mug_bank
    t_mm = np.array([30.0, 20.0, 580.0])
    R_allo = bank.R_allo[next(j for j in range(0, len(bank.R_allo), 13) if _handle_in_view(bank.R_allo[j]))]
    R_cam = view_rotation(torch.from_numpy(t_mm)).numpy() @ R_allo
    mask, normals, roi = _render_roi_maps(mesh, R_cam, t_mm)
    args = (mask[None], normals[None], roi[None], K[None], t_mm[None])
    R_c, s = match_candidates(bank, *args, 12, 20.0)
    R_1, s_1 = match_rotations(bank, *args)
    assert R_c.shape == (1, 12, 3, 3) and s.shape == (1, 12)
    assert np.all(np.diff(s[0]) <= 1e-12) and s[0, 0] == pytest.approx(s_1[0])
    np.testing.assert_allclose(R_c[0, 0], R_1[0])
    ang = np.array([[re(a, b) for b in R_c[0]] for a in R_c[0]])
    assert ang[~np.eye(12, dtype=bool)].min() >= 20.0 - 1e-6
    # the true rotation is among the candidates (grid neighbours ~16-20 deg apart)
    assert min(re(R, R_allo) for R in R_c[0]) < 12.0
