"""Choose among candidate rotations of a crop by the measured angle of linear polarisation (AoLP).

Why: the teacher's predicted mask and normals lose the few pixels that show a cup's or a teapot's
turn about its axis (handle, spout), so template matching on them (``training.templates``) returns
one of many turns that fit equally well. The measured AoLP still sees those pixels: at the
ground-truth axis and translation, the candidate turn with the lowest AoLP term is the right one for
98-100 % of the cup and teapot test crops of ``make teacher-cpu``; at SITE's translation for 12-13 %,
at the translation fitted to the box at each candidate's rotation (what ``predict --rotation aolp``
passes) for 70-85 % (README, "Teacher protocol").

Cost of a candidate: ``training.selfsup.physics_aolp`` -- the same term fine-tuning can use -- of the
normals rendered at (R_cam_obj candidate, t) in the crop's own camera (``training.diffrender``), on
the pixels inside the candidate's own rendered silhouette (so a candidate is charged for where it
puts the object, handle included), weighted by the measured DoLP. The candidate with the lowest cost
wins. No labels and no training: it runs on captures as on synthetic data. The candidates themselves
are ranked with the measured AoLP too (``training.templates.match_candidates``' ``polar``), which puts
a view within 20 deg of the truth among 24 for 87 % / 56 % of those cup / teapot crops (39 / 7 %
by the maps alone).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from eval.symmetry import axis_angle_matrix

from .diffrender import DiffRenderer
from .selfsup import measured_aolp, measured_dolp, physics_aolp

__all__ = ["aolp_costs", "refine_locally", "AOLP_SPP"]

AOLP_SPP = 1  # the cost reads the pixel-centre normals and the interior only: no coverage noise to average


def aolp_costs(
    renderer: DiffRenderer,
    R_cam_obj: torch.Tensor,
    t_mm: torch.Tensor,
    batch: dict,
    i: int,
) -> torch.Tensor:
    """AoLP term of each candidate pose of crop ``i`` of an ``assemble_inputs`` batch.

    Shape: R_cam_obj (k, 3, 3), t_mm (k, 3) candidate poses of the crop's object (camera frame, mm);
    batch aolp (B, 2, R, R), stokes (B, 3, C, R, R), K_crop (B, 3, 3), valid_in (B, 1, R, R),
    prior_eta (B,) -> (k,) float32 costs in [0, 1] (1 also where a candidate covers no valid pixel).
    """
    k = R_cam_obj.shape[0]
    res = batch["aolp"].shape[-1]
    K = batch["K_crop"][i : i + 1].float().cpu().expand(k, 3, 3)
    with torch.no_grad():
        out = renderer.render(R_cam_obj.float().cpu(), t_mm.float().cpu(), K, (res, res), seed=0)
        phi = measured_aolp(batch["aolp"][i : i + 1].float().cpu())[0].expand(k, res, res)
        rho = measured_dolp(batch["stokes"][i : i + 1].float().cpu())[0].expand(k, res, res)
        use = out.interior & (batch["valid_in"][i, 0].cpu() > 0)
        cost = physics_aolp(phi, rho, out.normals_cam, K, float(batch["prior_eta"][i]), use)
    return torch.where(use.flatten(1).any(1), cost, torch.ones_like(cost))


def refine_locally(
    cost_of, R_allo: np.ndarray, cost: np.ndarray, top: int, steps_deg
) -> tuple[np.ndarray, float, int]:
    """Coordinate descent in SO(3) from the ``top`` lowest-cost candidates: at each step size d, each
    start moves to the best of its six turns by +-d about the object's x, y and z axes (R S(axis, d))
    if that lowers its cost; the lowest-cost result wins.

    Why: the candidates are views of a template grid about 10-12 deg apart, and a handle's few pixels
    judge a rotation that is off by half a grid step nearly as harshly as a wrong turn, so a near-miss
    of the right view can lose to a wrong view; refined, it wins more often and is closer (README,
    "Teacher protocol").

    Args:
        cost_of: callable (n, 3, 3) allocentric rotations -> (n,) costs.
        R_allo (k, 3, 3), cost (k,): the candidates and their costs.

    Returns: the best rotation (3, 3), its cost, and the index of the candidate it started from.
    """
    starts = [(float(cost[j]), R_allo[j], int(j)) for j in np.argsort(cost, kind="stable")[:top]]
    for d in steps_deg:  # one step size after the other
        turns = [
            axis_angle_matrix(axis, sign * math.radians(d)) for axis in np.eye(3) for sign in (1.0, -1.0)
        ]
        # every start's six turns in one call: a render call costs more than its few extra views
        trial = np.stack([[R0 @ S for S in turns] for _, R0, _ in starts])  # (starts, 6, 3, 3)
        c = np.asarray(cost_of(trial.reshape(-1, 3, 3)), dtype=np.float64).reshape(len(starts), len(turns))
        moved = []
        for (c0, R0, j0), c_k, T_k in zip(starts, c, trial, strict=True):
            j = int(np.argmin(c_k))
            moved.append((float(c_k[j]), T_k[j], j0) if c_k[j] < c0 else (c0, R0, j0))
        starts = moved
    c_best, R_best, j_best = min(starts, key=lambda x: x[0])
    return R_best, c_best, j_best
