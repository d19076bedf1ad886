"""training.aolp_refine: on a frame whose Stokes come from an independent ray cast (trimesh, the tiny
fixture) and the diffuse polarisation model, the AoLP term of normals rendered by Mitsuba at the true
pose is the lowest among turns of the object, and near zero."""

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
    return batch, renderer, T


def test_true_pose_has_the_lowest_aolp_cost_among_turns(box_crop):
    batch, renderer, T = box_crop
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
    batch, renderer, T = box_crop
    t_far = torch.tensor([[5000.0, 0.0, 220.0]], dtype=torch.float64)  # far off to the side
    cost = aolp_costs(renderer, torch.tensor(T[None, :3, :3]), t_far, batch, 0)
    assert float(cost[0]) == 1.0
