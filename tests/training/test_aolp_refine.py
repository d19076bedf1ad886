"""training.aolp_refine and the AoLP ranking of training.templates: on a frame whose Stokes come from an
independent ray cast (trimesh, the tiny fixture) and the diffuse polarisation model, the AoLP term of
normals rendered by Mitsuba at the true pose is the lowest among turns of the object, and near zero;
and the measured AoLP alone ranks a view near the true one first among a bank's templates."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

pytest.importorskip("mitsuba")

from training.aolp_refine import AOLP_SPP, aolp_costs  # noqa: E402
from training.data import PoseDataset, build_loader  # noqa: E402
from training.diffrender import DiffRenderer  # noqa: E402
from training.finetune import load_render_mesh  # noqa: E402
from training.modalities import assemble_inputs  # noqa: E402

from .fixtures import OBJ_BOX, make_tiny_dataset  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _rot(axis, deg):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    t = math.radians(deg)
    return np.eye(3) + math.sin(t) * K + (1 - math.cos(t)) * K @ K


@pytest.fixture(scope="module")
def box_crop(tmp_path_factory):
    T = np.eye(4)
    T[:3, :3] = _rot([1, 1, 0], 40) @ _rot([0, 0, 1], 25)
    T[:3, 3] = (0.01, -0.005, 0.22)
    root = make_tiny_dataset(tmp_path_factory.mktemp("aolp"), width=160, height=128, poses=[[(OBJ_BOX, T)]])
    ds = PoseDataset(root, "train", input_res=64, output_res=64, train=False)
    batch = assemble_inputs(next(iter(build_loader(ds, 1, shuffle=False, seed=0, epoch=0))), "polrgb", "cpu")
    renderer = DiffRenderer(*load_render_mesh(root, OBJ_BOX), spp=AOLP_SPP)
    return batch, renderer, T, root


def test_true_pose_has_the_lowest_aolp_cost_among_turns(box_crop):
    batch, renderer, T, _ = box_crop
    R = T[:3, :3]
    # turns about the box's own axes that change what the camera sees (the box is symmetric under 180 deg)
    turns = [np.eye(3)] + [_rot(ax, d) for ax in ([0, 0, 1], [1, 0, 0], [0, 1, 0]) for d in (20, 45, 70, 110)]
    R_c = torch.tensor(np.stack([R @ S for S in turns]))
    t_c = torch.tensor(T[:3, 3] * 1e3).expand(len(turns), 3)
    cost = aolp_costs(renderer, R_c, t_c, batch, 0)
    assert cost.shape == (len(turns),)
    assert int(torch.argmin(cost)) == 0
    assert float(cost[0]) < 0.05  # the model the Stokes were made with, up to pixel-centre differences
    assert float(cost[1:].min()) > 2 * float(cost[0])


def test_a_candidate_outside_the_crop_costs_one(box_crop):
    batch, renderer, T, _ = box_crop
    t_far = torch.tensor([[5000.0, 0.0, 220.0]], dtype=torch.float64)  # far off to the side
    cost = aolp_costs(renderer, torch.tensor(T[None, :3, :3]), t_far, batch, 0)
    assert float(cost[0]) == 1.0


def test_the_measured_aolp_ranks_a_view_near_the_true_one_first(box_crop):
    """match_candidates with ``polar`` and maps that carry no normals (zeros: the maps' score is 0 for
    every template): the ranking is the AoLP agreement alone, and its best template is the true view up
    to the bank's grid and the box's 180 deg symmetries (an AoLP turned the wrong way round, or
    compared at 2 phi instead of 4 phi, fails it)."""
    from datagen.reader import DatasetReader
    from eval.metrics import re
    from training.pose import view_rotation
    from training.selfsup import measured_dolp
    from training.templates import bank_aolp, match_candidates, render_bank

    batch, _, T, root = box_crop
    v, f, n = load_render_mesh(root, OBJ_BOX)
    diameter = float(DatasetReader(root).models_info()[OBJ_BOX]["diameter"])
    bank = render_bank(v, f, n, diameter, n_views=200, n_inplane=24)
    t_mm = T[:3, 3] * 1e3 * 1.03  # SITE's depth is a few per cent off
    R_allo = view_rotation(torch.from_numpy(T[:3, 3])).numpy().T @ T[:3, :3]
    c, s = batch["roi_center_px"][0].double().numpy(), float(batch["roi_size_px"][0])
    roi = np.concatenate([c - s / 2, c + s / 2])[None]
    mask = batch["mask_visib"][:, 0]
    weight = measured_dolp(batch["stokes"]) * (batch["valid_in"][:, 0] > 0)
    polar = (bank_aolp(bank), batch["aolp"], weight)
    args = (mask, torch.zeros(1, *mask.shape[1:], 3), roi, batch["K"].double().numpy(), t_mm[None])
    R_c, score = match_candidates(bank, *args, 2, 20.0, polar=polar)
    assert np.all(score == 0.0)  # the maps' score, returned apart from the ranking
    symmetries = [np.diag(d) for d in ([1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1])]
    err = min(re(R_c[0, 0] @ S_sym, R_allo) for S_sym in symmetries)
    assert err < 15.0  # the grid: 200 directions ~14 deg apart, in-plane angles 15 deg


def test_refine_locally_descends_towards_the_minimum_and_keeps_a_minimum():
    """refine_locally with a closed-form cost (the geodesic angle to a target rotation): from a start
    4.3 deg off the target it ends closer (each step size moves at most once per start), remembers which
    start it came from, and leaves a start that is already the minimum where it is."""
    from eval.metrics import re
    from training.aolp_refine import refine_locally

    target = _rot([0.3, -0.5, 0.8], 70)
    near = target @ _rot([1, 0, 0], 4.0) @ _rot([0, 0, 1], 1.5)
    far = target @ _rot([0, 1, 0], 90)
    R0 = np.stack([far, near])

    def cost_of(R):
        return np.array([re(r, target) for r in R])

    R, c, j = refine_locally(cost_of, R0, cost_of(R0), 2, (5.0, 2.5))
    assert j == 1 and c == pytest.approx(re(R, target)) and c < 0.5 * re(near, target)
    R1 = np.stack([target, far])
    R, c, j = refine_locally(cost_of, R1, cost_of(R1), 2, (5.0, 2.5))
    np.testing.assert_allclose(R, target)
    assert j == 0 and c == pytest.approx(0.0, abs=1e-6)
    R, c, j = refine_locally(cost_of, R0, cost_of(R0), 2, ())  # no steps: the best candidate as it is
    np.testing.assert_allclose(R, near)
