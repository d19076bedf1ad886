"""Consistent targets for symmetric objects: the closed-form canonical symmetry, identical targets for
views that differ by a symmetry, and the constant-prediction floor of L_xyz that this lowers."""

import numpy as np
import pytest
import torch
import trimesh

from eval.symmetry import axis_angle_matrix, symmetry_transforms
from training.data import PoseDataset, canonical_symmetry, collate
from training.losses import xyz_loss

from .fixtures import OBJ_BOX, OBJ_CYL, make_tiny_dataset
from .fixtures import _symmetries as fixture_symmetries


def _geodesic_deg(R: np.ndarray) -> np.ndarray:
    tr = np.trace(R, axis1=-2, axis2=-1)
    return np.degrees(np.arccos(np.clip((tr - 1) / 2, -1, 1)))


def _random_rotations(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.stack([trimesh.transformations.random_rotation_matrix(rng.random(3))[:3, :3] for _ in range(n)])


@pytest.mark.parametrize(
    "info",
    [
        fixture_symmetries(OBJ_BOX),  # discrete only: three 180-degree flips
        fixture_symmetries(OBJ_CYL),  # continuous about z, combined with a flip about x
        {
            "symmetries_continuous": [{"axis": [1.0, 2.0, -0.5], "offset": [3.0, -1.0, 2.0]}]
        },  # oblique, offset
    ],
)
def test_canonical_symmetry_is_the_closest_and_a_function_of_the_view(info):
    dense_R, _ = symmetry_transforms(info, max_sym_disc_step=np.pi / 720)  # 0.25-degree steps
    for R_allo in _random_rotations(25, 0):
        R_s, t_s = canonical_symmetry(R_allo, info)
        # a member of the symmetry set: (R_s, t_s) maps the model onto itself as eval.symmetry composes it
        best = _geodesic_deg(R_allo @ R_s)
        dense = _geodesic_deg(R_allo @ dense_R)
        assert best <= dense.min() + 1e-6  # closed form: at least as close as any 0.25-degree step
        assert best >= dense.min() - 0.25  # ... and within a step of the dense set (it is in the set)
        # every view of the same appearance (R_allo S for any symmetry S) maps to the same target
        for S in dense_R[:: max(1, len(dense_R) // 7)]:
            R2_s, _ = canonical_symmetry(R_allo @ S, info)
            np.testing.assert_allclose(R_allo @ S @ R2_s, R_allo @ R_s, atol=1e-9)
    if not info.get("symmetries_discrete"):  # a pure rotation about the continuous axis
        sym = info["symmetries_continuous"][0]
        a, o = np.asarray(sym["axis"], float), np.asarray(sym["offset"], float)
        R_s, t_s = canonical_symmetry(_random_rotations(1, 3)[0], info)
        # a rotation about the axis through the offset: the offset point stays put
        np.testing.assert_allclose(R_s @ o + t_s, o, atol=1e-9)
        np.testing.assert_allclose(R_s @ a, a, atol=1e-9)
    R_s, t_s = canonical_symmetry(_random_rotations(1, 4)[0], {})
    assert np.array_equal(R_s, np.eye(3)) and np.array_equal(t_s, np.zeros(3))  # no symmetries: identity


def _pose(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def test_views_that_differ_by_a_symmetry_get_identical_targets(tmp_path):
    R_box, R_cyl = _random_rotations(2, 11)
    t_box, t_cyl = [-0.045, 0.004, 0.55], [0.045, -0.006, 0.57]
    S_box = axis_angle_matrix([0, 0, 1], np.pi)  # a listed flip of the box
    # the cylinder's x flip after 45 degrees about its axis (3 of its 24 facets: the mesh maps onto itself)
    S_cyl = axis_angle_matrix([1, 0, 0], np.pi) @ axis_angle_matrix([0, 0, 1], np.pi / 4)
    frames = [
        [(OBJ_BOX, _pose(R_box, t_box)), (OBJ_CYL, _pose(R_cyl, t_cyl))],
        [(OBJ_BOX, _pose(R_box @ S_box, t_box)), (OBJ_CYL, _pose(R_cyl @ S_cyl, t_cyl))],
    ]
    root = make_tiny_dataset(tmp_path / "sym", poses=frames)
    for consistent in (True, False):
        ds = PoseDataset(
            root, "train", input_res=32, output_res=16, train=False, consistent_symmetries=consistent
        )
        by_frame = {(r.im_id, r.obj_id): i for i, r in enumerate(ds.samples)}
        for oid in (OBJ_BOX, OBJ_CYL):
            a, b = ds[by_frame[(0, oid)]], ds[by_frame[(1, oid)]]
            assert np.array_equal(a["mask_visib"], b["mask_visib"]) and a["mask_visib"].sum() > 20
            assert np.allclose(a["normals"], b["normals"], atol=1e-5)  # the images are the same
            same = (
                np.allclose(a["rot6d_allo"], b["rot6d_allo"], atol=1e-5)
                and np.allclose(a["nocs"], b["nocs"], atol=1e-4)
                and np.allclose(a["site"], b["site"], atol=1e-6)
            )
            # consistent targets are identical; as rendered they differ (the test can fail)
            assert same == consistent, (oid, consistent)


def _weighted_median(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    order = torch.argsort(x)
    cum = torch.cumsum(w[order], 0)
    return x[order][torch.searchsorted(cum, 0.5 * cum[-1])]


def _constant_floor(nocs: torch.Tensor, mask: torch.Tensor) -> float:
    """min over input-independent predictions P (one NOCS map, the same for every sample) of
    mean_i L_xyz(P, nocs_i, mask_i): what a geometry branch that ignores its input can reach. L_xyz is
    an L1 sum, so per pixel and channel the minimiser is the median of the samples that cover the
    pixel, weighted by 1 / their mask area; scored by ``xyz_loss`` itself.

    Shape: nocs (N, 3, O, O), mask (N, 1, O, O) -> float.
    """
    w = mask[:, 0] / mask.sum((1, 2, 3)).clamp_min(1)[:, None, None]  # (N, O, O)
    pred = torch.zeros_like(nocs[0])
    for v, u in torch.nonzero(w.sum(0) > 0).tolist():
        cover = w[:, v, u] > 0
        for ch in range(3):
            pred[ch, v, u] = _weighted_median(nocs[cover, ch, v, u], w[cover, v, u])
    return float(xyz_loss(pred.expand_as(nocs), nocs, mask).mean())


def _table_top_poses(n_frames: int, seed: int) -> list[list[tuple[int, np.ndarray]]]:
    """Both objects standing on a table (model z up), any yaw, seen from 25-70 degrees of elevation:
    the views of a table-top dataset, where only the symmetry hides the yaw."""
    rng = np.random.default_rng(seed)
    B = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # level camera: world y forward, world z up = -y
    frames = []
    for _ in range(n_frames):
        elev = np.radians(rng.uniform(25, 70))
        insts = []
        for oid, x in ((OBJ_BOX, -0.045), (OBJ_CYL, 0.045)):
            R = (
                axis_angle_matrix([1, 0, 0], elev)
                @ B
                @ axis_angle_matrix([0, 0, 1], rng.uniform(0, 2 * np.pi))
            )
            insts.append((oid, _pose(R, [x, rng.uniform(-0.01, 0.01), rng.uniform(0.5, 0.6)])))
        frames.append(insts)
    return frames


def test_consistent_targets_lower_the_constant_prediction_floor_of_L_xyz(tmp_path):
    root = make_tiny_dataset(tmp_path / "table", poses=_table_top_poses(12, 3))
    floors = {}
    for consistent in (False, True):
        ds = PoseDataset(
            root, "train", input_res=32, output_res=16, train=False, consistent_symmetries=consistent
        )
        b = collate([ds[i] for i in range(len(ds))])
        for oid in (OBJ_BOX, OBJ_CYL):
            sel = b["obj_id"] == oid
            assert int(sel.sum()) == 12
            floors[(oid, consistent)] = _constant_floor(b["nocs"][sel], b["mask_visib"][sel])
    # measured (seed 3): box 0.616 -> 0.438 (its three flips leave 1/4 of the yaw ambiguity), cylinder
    # 0.540 -> 0.127 (the continuous symmetry hides the yaw entirely)
    assert floors[(OBJ_BOX, True)] < 0.8 * floors[(OBJ_BOX, False)], floors
    assert floors[(OBJ_CYL, True)] < 0.4 * floors[(OBJ_CYL, False)], floors
