"""eval.metrics / eval.symmetry against independent brute-force implementations and closed forms."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from eval import metrics
from eval.symmetry import axis_angle_matrix, is_symmetric, symmetry_transforms


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def random_meshes(rng):
    """A few trimesh primitives with randomly perturbed vertices (mm)."""
    meshes = [
        trimesh.creation.icosphere(subdivisions=1, radius=40.0),
        trimesh.creation.box(extents=(30.0, 50.0, 90.0)),
        trimesh.creation.capsule(height=60.0, radius=15.0, count=[8, 8]),
    ]
    return [m.vertices + rng.normal(scale=3.0, size=m.vertices.shape) for m in meshes]


# independent reference implementations: explicit loops, brute-force nearest neighbours
def ref_add(R_e, t_e, R_g, t_g, pts):
    total = 0.0
    for p in pts:
        d2 = 0.0
        for k in range(3):
            pe = sum(R_e[k][m] * p[m] for m in range(3)) + t_e[k]
            pg = sum(R_g[k][m] * p[m] for m in range(3)) + t_g[k]
            d2 += (pe - pg) ** 2
        total += math.sqrt(d2)
    return total / len(pts)


def ref_adi(R_e, t_e, R_g, t_g, pts):
    pe = [[sum(R_e[k][m] * p[m] for m in range(3)) + t_e[k] for k in range(3)] for p in pts]
    pg = [[sum(R_g[k][m] * p[m] for m in range(3)) + t_g[k] for k in range(3)] for p in pts]
    total = 0.0
    for g in pg:
        total += min(math.dist(g, e) for e in pe)
    return total / len(pts)


def test_add_adds_match_bruteforce_on_random_poses_and_meshes():
    rng = np.random.default_rng(0)
    for pts in random_meshes(rng):
        for _ in range(3):
            R_e, R_g = random_rotation(rng), random_rotation(rng)
            t_e, t_g = rng.normal(scale=50, size=3), rng.normal(scale=50, size=3) + [0, 0, 500]
            assert metrics.add(R_e, t_e, R_g, t_g, pts) == pytest.approx(
                ref_add(R_e, t_e, R_g, t_g, pts), abs=1e-6
            )
            assert metrics.adds(R_e, t_e, R_g, t_g, pts) == pytest.approx(
                ref_adi(R_e, t_e, R_g, t_g, pts), abs=1e-6
            )
            # t given as a BOP (3, 1) column gives the same
            assert metrics.add(R_e, t_e.reshape(3, 1), R_g, t_g, pts) == pytest.approx(
                metrics.add(R_e, t_e, R_g, t_g, pts), abs=1e-12
            )


def test_adds_is_not_symmetric_in_its_arguments_like_bop_adi():
    # GT points query the tree over the estimate points: swapping est and GT changes the value in general
    rng = np.random.default_rng(1)
    pts = rng.normal(scale=30, size=(40, 3))
    pts[0] = [200.0, 0, 0]  # an outlier vertex makes the two directions differ
    R_e, R_g = random_rotation(rng), np.eye(3)
    t = np.zeros(3)
    a, b = metrics.adds(R_e, t, R_g, t, pts), metrics.adds(R_g, t, R_e, t, pts)
    assert a == pytest.approx(ref_adi(R_e, t, R_g, t, pts), abs=1e-9)
    assert b == pytest.approx(ref_adi(R_g, t, R_e, t, pts), abs=1e-9)


def test_symmetric_rotation_gives_adds_zero_but_add_positive():
    # box corners: a rotation by 180 deg about z maps the vertex set onto itself
    pts = trimesh.creation.box(extents=(30.0, 50.0, 90.0)).vertices
    info = {"diameter": 110.0, "symmetries_discrete": [[-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]]}
    sym_R, sym_t = symmetry_transforms(info)
    R_g, t_g = random_rotation(np.random.default_rng(2)), np.array([10.0, -5.0, 600.0])
    R_e, t_e = R_g @ sym_R[1], t_g + R_g @ sym_t[1]
    assert is_symmetric(info)
    assert metrics.adds(R_e, t_e, R_g, t_g, pts) < 1e-9
    assert metrics.add(R_e, t_e, R_g, t_g, pts) > 20.0
    assert metrics.ad(R_e, t_e, R_g, t_g, pts, symmetric=True) < 1e-9
    assert metrics.ad(R_e, t_e, R_g, t_g, pts, symmetric=False) == metrics.add(R_e, t_e, R_g, t_g, pts)
    # symmetry-aware re/te pick the symmetric GT pose: zero error; plain re sees 180 deg
    assert metrics.re(R_e, R_g) == pytest.approx(180.0, abs=1e-6)
    re_s, te_s = metrics.re_te_sym(R_e, t_e, R_g, t_g, sym_R, sym_t)
    assert re_s == pytest.approx(0.0, abs=1e-5) and te_s == pytest.approx(0.0, abs=1e-9)


def test_re_te_closed_forms():
    rng = np.random.default_rng(3)
    for theta in (0.0, 1e-3, 5.0, 45.0, 90.0, 179.0):
        axis = rng.normal(size=3)
        R_g = random_rotation(rng)
        R_e = R_g @ Rotation.from_rotvec(np.radians(theta) * axis / np.linalg.norm(axis)).as_matrix()
        assert metrics.re(R_e, R_g) == pytest.approx(theta, abs=1e-4)
        assert metrics.re(R_g, R_e) == pytest.approx(theta, abs=1e-4)
    v = np.array([3.0, -4.0, 12.0])
    assert metrics.te(v + [1, 2, 3], [1, 2, 3]) == pytest.approx(13.0, abs=1e-12)
    # numerically non-orthonormal (cos slightly > 1) is clipped, not NaN
    assert metrics.re(np.eye(3) * (1 + 1e-12), np.eye(3)) == 0.0
    assert math.isnan(metrics.re(np.full((3, 3), np.nan), np.eye(3)))
    with pytest.raises(ValueError, match="shape"):
        metrics.re(np.eye(2), np.eye(3))


def test_recall_strict_and_nan_is_a_miss():
    e = np.array([0.0, 0.05, 0.1, 0.2, np.nan, np.inf])
    assert metrics.recall(e, 0.1) == pytest.approx(2 / 6)  # 0.1 itself is not < 0.1
    assert metrics.recall(e, np.nextafter(0.1, 1)) == pytest.approx(3 / 6)
    np.testing.assert_allclose(
        metrics.recall(e, [0.0, 0.1, 1.0, np.inf, np.nan]), [0, 2 / 6, 4 / 6, 4 / 6, 0]
    )
    assert metrics.recall([], 0.1) == 0.0
    rng = np.random.default_rng(4)
    x = rng.uniform(size=200)
    th = rng.uniform(size=7)
    np.testing.assert_allclose(metrics.recall(x, th), [(x < t).mean() for t in th])


def test_recall_boundary_exactly_at_a_tenth_of_the_diameter_with_a_pure_translation():
    # planar model in z = 0: a pure z translation gives every vertex exactly the same error
    pts = np.array([[-10, -10, 0], [10, -10, 0], [10, 10, 0], [-10, 10, 0]], dtype=np.float64)
    I3, zero = np.eye(3), np.zeros(3)
    # diameter 100: error 10 = 0.1 d exactly -> not correct (strict <); a hair less -> correct
    e = metrics.add(I3, [0, 0, 10.0], I3, zero, pts)
    assert e == 10.0
    assert metrics.recall([e / 100.0], 0.1) == 0.0
    assert metrics.recall([metrics.add(I3, [0, 0, np.nextafter(10.0, 0)], I3, zero, pts) / 100.0], 0.1) == 1.0
    # bop_toolkit normalises first (error / diameter < th). With d = 43, e = 4.3: 4.3 / 43 rounds below
    # 0.1 (correct) while 4.3 < 0.1 * 43 is False; the normalised test is the one to use
    e = metrics.add(I3, [0, 0, 4.3], I3, zero, pts)
    assert e == 4.3 and (4.3 < 0.1 * 43) is False
    assert metrics.recall([e / 43.0], 0.1) == 1.0


def test_auc_exact_and_trapezoid():
    rng = np.random.default_rng(5)
    e = np.concatenate([rng.uniform(0, 150, size=300), [np.inf, np.nan]])
    exact = metrics.auc(e, 100.0)
    # independent: midpoint Riemann sum of recall(t) over a fine grid
    t = (np.arange(20000) + 0.5) / 20000 * 100.0
    riemann = np.mean([(e[~np.isnan(e)] < ti).sum() / e.size for ti in t[::10]])
    assert exact == pytest.approx(riemann, abs=1e-3)
    assert exact == pytest.approx(np.mean(np.where(np.isfinite(e), np.clip(1 - e / 100, 0, 1), 0)), abs=1e-12)
    for steps in (10, 100, 1000):
        assert abs(metrics.auc(e, 100.0, steps=steps) - exact) <= 1.0 / steps
    assert metrics.auc([0.0, 0.0], 1.0) == 1.0 and metrics.auc([5.0], 1.0) == 0.0
    assert metrics.auc([0.5], 1.0) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="max_threshold"):
        metrics.auc([1.0], 0.0)


def test_normal_angle_metrics_constructed():
    H, W = 8, 10
    n_gt = np.zeros((H, W, 3))
    n_gt[..., 2] = -1.0
    rot10 = Rotation.from_rotvec(np.radians(10.0) * np.array([1.0, 0, 0])).as_matrix()
    rot25 = Rotation.from_rotvec(np.radians(25.0) * np.array([0.6, 0.8, 0])).as_matrix()
    n_pred = n_gt @ rot10.T
    mask = np.ones((H, W), dtype=bool)
    m = metrics.normal_angle_metrics(n_pred, n_gt, mask)
    assert m["mean"] == pytest.approx(10.0, abs=1e-9) and m["median"] == pytest.approx(10.0, abs=1e-9)
    assert (m["pct_11_25"], m["pct_22_5"], m["pct_30"], m["n_px"]) == (100.0, 100.0, 100.0, H * W)
    # half the pixels at 25 deg (and scaled: the length of the prediction does not matter)
    n_pred[:, : W // 2] = 3.0 * (n_gt[:, : W // 2] @ rot25.T)
    m = metrics.normal_angle_metrics(n_pred, n_gt, mask)
    assert m["mean"] == pytest.approx(17.5, abs=1e-9)
    assert (m["pct_11_25"], m["pct_22_5"], m["pct_30"]) == (50.0, 50.0, 100.0)
    # outside the mask nothing counts; a zero prediction inside is 180 deg; zero GT is no ground truth
    mask[:, : W // 2] = False
    n_pred[0, -1] = 0.0
    n_gt[1, -1] = 0.0
    m = metrics.normal_angle_metrics(n_pred, n_gt, mask)
    assert m["n_px"] == H * W // 2 - 1
    assert m["mean"] == pytest.approx((10.0 * (m["n_px"] - 1) + 180.0) / m["n_px"], abs=1e-9)
    empty = metrics.normal_angle_metrics(n_pred, n_gt, np.zeros((H, W), bool))
    assert empty["n_px"] == 0 and math.isnan(empty["mean"])


def test_normal_thresholds_are_strict():
    m = metrics.summarise_angles([11.25, 22.5, 30.0, 0.0])
    assert (m["pct_11_25"], m["pct_22_5"], m["pct_30"]) == (25.0, 50.0, 75.0)
    assert m["mean"] == pytest.approx(63.75 / 4) and m["median"] == pytest.approx(16.875)


def test_normal_angles_accurate_near_zero():
    a = np.array([[0.0, 0.0, 1.0]])
    b = np.array([[math.sin(1e-7), 0.0, math.cos(1e-7)]])
    assert metrics.normal_angles_deg(a, b)[0] == pytest.approx(math.degrees(1e-7), rel=1e-6)


def test_mask_iou():
    a = np.zeros((4, 5), bool)
    b = np.zeros((4, 5), bool)
    a[:2] = True  # 10 px
    b[1:3] = True  # 10 px, overlap 5
    assert metrics.mask_iou(a, b) == pytest.approx(5 / 15)
    assert metrics.mask_iou(a.astype(np.float32) * 0.7, b) == pytest.approx(5 / 15)
    assert metrics.mask_iou(a.astype(np.float32) * 0.3, b) == pytest.approx(0.0)
    assert math.isnan(metrics.mask_iou(np.zeros((2, 2), bool), np.zeros((2, 2), bool)))
    with pytest.raises(ValueError, match="shapes"):
        metrics.mask_iou(a, b[:2])


def test_continuous_symmetry_discretisation():
    info = {"diameter": 80.0, "symmetries_continuous": [{"axis": [0, 0, 2.0], "offset": [5.0, -3.0, 0.0]}]}
    sym_R, sym_t = symmetry_transforms(info, max_sym_disc_step=0.01)
    n = math.ceil(math.pi / 0.01)
    assert sym_R.shape == (n, 3, 3) and sym_t.shape == (n, 3)
    np.testing.assert_allclose(sym_R[0], np.eye(3), atol=1e-15)
    np.testing.assert_allclose(
        sym_R @ sym_R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), sym_R.shape), atol=1e-12
    )
    # angles are i * 2 pi / n about +z, against scipy's independent rotation
    for i in (1, 17, n - 1):
        ref = Rotation.from_rotvec([0, 0, i * 2 * math.pi / n]).as_matrix()
        np.testing.assert_allclose(sym_R[i], ref, atol=1e-12)
    # points on the axis (through the offset) are fixed
    on_axis = np.array([5.0, -3.0, 17.0])
    np.testing.assert_allclose(sym_R @ on_axis + sym_t, np.broadcast_to(on_axis, (n, 3)), atol=1e-9)
    # a point half a diameter from the axis moves at most 0.01 diameters between neighbouring steps
    p = on_axis + [40.0, 0, 0]
    q = sym_R @ p + sym_t
    assert np.max(np.linalg.norm(np.diff(q, axis=0), axis=1)) <= 0.01 * 80.0
    # discrete x continuous composition: (1 + 1) * n transforms, each maps the axis point consistently
    info["symmetries_discrete"] = [np.diag([1.0, 1.0, 1.0, 1.0]).reshape(-1).tolist()]
    assert symmetry_transforms(info)[0].shape == (2 * n, 3, 3)


def test_symmetry_input_errors_and_flags():
    assert not is_symmetric({"diameter": 1.0})
    assert not is_symmetric({"diameter": 1.0, "symmetries_discrete": []})
    assert is_symmetric({"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]})
    with pytest.raises(ValueError, match=r"symmetries_discrete\[0\]"):
        symmetry_transforms({"symmetries_discrete": [[1, 0, 0]]})
    with pytest.raises(ValueError, match=r"symmetries_continuous\[0\]"):
        symmetry_transforms({"symmetries_continuous": [{"axis": [0, 0, 1]}]})
    with pytest.raises(ValueError, match="axis"):
        axis_angle_matrix([0, 0, 0], 1.0)
