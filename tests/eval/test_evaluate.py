"""eval.evaluate / polar6d evaluate end to end on tiny BOP datasets written inside the tests."""

from __future__ import annotations

import json
import math
import re
import subprocess

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from datagen.layout import frame_path, instance_path, model_path, read_model_points_mm, scene_dir, write_json
from eval import metrics
from eval.evaluate import evaluate_poses, match_greedy
from eval.results import PoseEstimate, write_bop_results, write_roi_npz
from polar6d.cli import main

I3 = np.eye(3)


def brute_diameter(v: np.ndarray) -> float:
    return float(np.max(np.linalg.norm(v[:, None] - v[None], axis=-1)))


def make_models(
    root, meshes: dict[int, trimesh.Trimesh], extra_info: dict[int, dict] | None = None, names=None
):
    """PLY (mm) + models_info.json (+ objects.json); diameters from the vertices unless given."""
    info = {}
    for obj_id, mesh in meshes.items():
        p = model_path(root, obj_id)
        p.parent.mkdir(parents=True, exist_ok=True)
        mesh.export(p)
        v = read_model_points_mm(root, obj_id)
        lo, hi = v.min(0), v.max(0)
        entry = {"diameter": brute_diameter(v)}
        entry.update({f"min_{a}": float(lo[i]) for i, a in enumerate("xyz")})
        entry.update({f"size_{a}": float(hi[i] - lo[i]) for i, a in enumerate("xyz")})
        entry.update((extra_info or {}).get(obj_id, {}))
        info[str(obj_id)] = entry
    write_json(root / "models" / "models_info.json", info)
    if names:
        write_json(root / "models" / "objects.json", {str(k): {"name": n} for k, n in names.items()})
    return info


def write_scene_gt(root, split, scene_id, frames: dict[int, list[tuple[int, np.ndarray, np.ndarray]]]):
    gt = {
        str(im): [
            {"obj_id": o, "cam_R_m2c": R.reshape(-1).tolist(), "cam_t_m2c": list(map(float, t))}
            for o, R, t in insts
        ]
        for im, insts in frames.items()
    }
    write_json(scene_dir(root, split, scene_id) / "scene_gt.json", gt)


def est(scene, im, obj, score, R, t):
    return PoseEstimate(scene, im, obj, score, np.asarray(R, float), np.asarray(t, float))


def z(dz, base=(0.0, 0.0, 0.0)):
    return np.asarray(base, float) + [0.0, 0.0, dz]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """Three objects, one scene, estimates with known errors (see the comments per image)."""
    root = tmp_path_factory.mktemp("bop")
    square = trimesh.Trimesh(
        vertices=[[-10, -10, 0], [10, -10, 0], [10, 10, 0], [-10, 10, 0]],
        faces=[[0, 1, 2], [0, 2, 3]],
        process=False,
    )
    meshes = {
        1: trimesh.creation.box(extents=(36.0, 48.0, 80.0)),  # diameter exactly 100, integer vertices
        2: trimesh.creation.cylinder(radius=30.0, height=100.0, sections=32),
        3: square,
    }
    sym = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
    info = make_models(root, meshes, {2: sym, 3: {"diameter": 43.0}}, names={1: "box", 2: "cyl"})
    assert info["1"]["diameter"] == 100.0
    d2 = info["2"]["diameter"]
    R0 = Rotation.from_rotvec([0.3, -0.5, 0.2]).as_matrix()
    Rz = Rotation.from_rotvec([0, 0, 3 * 2 * math.pi / 32]).as_matrix()  # maps the 32-gon onto itself
    t_cyl = np.array([200.0, 0.0, 800.0])
    gt = {
        0: [(1, I3, z(0)), (2, R0, t_cyl)],
        1: [(1, I3, z(0)), (2, I3, z(700, (-150, 0, 0))), (2, I3, z(700, (150, 0, 0)))],
        2: [(1, I3, z(0))],
        3: [(1, I3, z(0))],
        4: [(1, I3, z(0))],
        5: [(1, I3, z(0))],
        6: [(1, I3, z(0))],
        7: [(2, I3, z(700)), (2, I3, z(710))],
        8: [(2, I3, z(700)), (2, I3, z(730))],
        9: [(3, I3, z(0))],
        10: [(3, I3, z(0))],
    }
    write_scene_gt(root, "test", 0, gt)
    ests = [
        est(0, 0, 1, 0.9, I3, z(5)),  # obj1 5 mm = 0.05 d: hit
        est(0, 0, 2, 0.9, R0 @ Rz, t_cyl),  # obj2 rotated by a symmetry: ADD-S ~ 0 (hit), ADD large (miss)
        est(0, 1, 1, 0.9, I3, z(15)),  # 0.15 d: miss
        est(0, 1, 2, 0.9, I3, z(702, (150, 0, 0))),  # near instance B: 2 mm
        est(0, 1, 2, 0.8, I3, z(703, (-150, 0, 0))),  # near instance A: 3 mm
        est(0, 1, 2, 0.1, I3, z(700, (-150, 0, 0))),  # perfect but third of two: ignored
        # im 2: no estimate for obj1 -> miss
        est(0, 3, 1, 0.9, I3, z(20)),  # highest score counts: 0.2 d miss ...
        est(0, 3, 1, 0.5, I3, z(1)),  # ... this better, lower-scored extra estimate is ignored
        est(0, 4, 2, 0.9, I3, z(0)),  # wrong object for im 4 (only obj1 there): ignored, obj1 missed
        est(0, 5, 1, 0.9, I3, z(10)),  # exactly 0.1 d: not < 0.1 -> miss
        est(0, 6, 1, 0.9, I3, z(9.999)),  # just below: hit
        # im 7: e1 errors A 6, B 4 -> takes B (smallest); e2 errors A 7, B 17 -> takes A: both hit
        est(0, 7, 2, 0.9, I3, z(706)),
        est(0, 7, 2, 0.8, I3, z(693)),
        # im 8: e1 errors A 45, B 15 (both >= 0.1 d): matches nothing (bop_toolkit), e2: B 2 -> 1 of 2
        est(0, 8, 2, 0.9, I3, z(745)),
        est(0, 8, 2, 0.8, I3, z(728)),
        est(0, 9, 3, 0.9, I3, z(4.3)),  # 4.3 / 43 < 0.1 in floating point (4.3 < 0.1 * 43 is not): hit
        est(0, 10, 3, 0.9, I3, z(4.4)),  # miss
        est(0, 99, 1, 0.9, I3, z(0)),  # image without GT: ignored
    ]
    csv = root / "res.csv"
    write_bop_results(csv, ests)
    pts2 = read_model_points_mm(root, 2)
    return {
        "root": root,
        "csv": csv,
        "ests": ests,
        "d2": d2,
        "add_rot": metrics.add(R0 @ Rz, t_cyl, R0, t_cyl, pts2),
    }


def test_preconditions_of_the_constructed_errors(dataset):
    # the symmetric estimate: ADD-S ~ 0 but ADD above the threshold
    assert dataset["add_rot"] > 0.1 * dataset["d2"]
    assert 0.1 * dataset["d2"] < 15.0  # im 8: e1's smaller error (15) is above the threshold


def test_evaluate_expected_recall(dataset):
    res = evaluate_poses(dataset["root"], "test", dataset["ests"], threshold=0.1, auc_max_mm=100.0)
    s = res.summary["objects"]
    assert s["1"]["add"] == s["1"]["adds"] == s["1"]["ad"] == pytest.approx(100 * 2 / 7, rel=1e-12)
    assert s["2"]["add"] == pytest.approx(100 * 5 / 7, rel=1e-12)
    assert s["2"]["adds"] == s["2"]["ad"] == pytest.approx(100 * 6 / 7, rel=1e-12)
    assert s["3"]["add"] == s["3"]["ad"] == 50.0
    assert (s["1"]["n_gt"], s["2"]["n_gt"], s["3"]["n_gt"]) == (7, 7, 2)
    assert (s["1"]["n_est"], s["2"]["n_est"], s["3"]["n_est"]) == (6, 9, 2)
    assert res.n_est_ignored == 1
    assert (s["1"]["symmetric"], s["2"]["symmetric"], s["1"]["name"], s["3"]["name"]) == (
        False,
        True,
        "box",
        "3",
    )
    assert res.summary["mean"]["ad"] == pytest.approx((200 / 7 + 600 / 7 + 50) / 3, rel=1e-12)
    # per-instance errors (threshold-free greedy matching): te over matched instances
    assert s["1"]["te_mm_mean"] == pytest.approx((5 + 15 + 20 + 10 + 9.999) / 5, abs=1e-9)
    assert s["1"]["re_deg_mean"] == pytest.approx(0.0, abs=1e-6)
    assert s["1"]["n_matched"] == 5
    # obj2: im0 0 (symmetry), im1 2, 3; im7 4, 7; im8 without threshold e1 -> B (15), e2 -> A (28)
    assert s["2"]["te_mm_mean"] == pytest.approx((0 + 2 + 3 + 4 + 7 + 15 + 28) / 7, abs=1e-6)
    # symmetry-aware rotation error: the estimate is within half a discretisation step of a symmetry
    assert s["2"]["re_deg_mean"] <= 0.5 * 360 / math.ceil(math.pi / 0.01) / 7 + 1e-9
    e1 = np.array([5, 15, np.inf, 20, np.inf, 10, 9.999])
    assert s["1"]["auc_ad"] == pytest.approx(100 * np.mean(np.clip(1 - e1 / 100, 0, 1)), rel=1e-12)


def test_ad_gt_t_on_the_fixture(dataset):
    # every estimate has an exact (or symmetry-equivalent) rotation: ad_gt_t counts each matched
    # instance however far its translation is; obj1 im 2 (no estimate) and im 4 (wrong object) stay misses
    s = evaluate_poses(dataset["root"], "test", dataset["ests"]).summary
    assert s["objects"]["1"]["ad_gt_t"] == pytest.approx(100 * 5 / 7, rel=1e-12)
    assert s["objects"]["2"]["ad_gt_t"] == s["objects"]["3"]["ad_gt_t"] == 100.0
    assert s["mean"]["ad_gt_t"] == pytest.approx((500 / 7 + 200) / 3, rel=1e-12)
    assert s["objects"]["1"]["te_mm_median"] == pytest.approx(10.0, abs=1e-9)  # of 5, 9.999, 10, 15, 20
    assert s["settings"]["min_visib"] == 0.0 and s["settings"]["n_gt_excluded"] == 0


@pytest.fixture(scope="module")
def rot_dataset(tmp_path_factory):
    """A box (diameter 100) and a symmetric cylinder, one instance each in 8 images, rotations spread."""
    root = tmp_path_factory.mktemp("bop_rot")
    meshes = {
        1: trimesh.creation.box(extents=(36.0, 48.0, 80.0)),
        2: trimesh.creation.cylinder(radius=30.0, height=100.0, sections=32),
    }
    sym = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
    make_models(root, meshes, {2: sym})
    rng = np.random.default_rng(3)
    R_gt = Rotation.random(16, random_state=rng).as_matrix()
    t_gt = [np.array([x, 0.0, 800.0]) for x in (-150.0, 150.0)]
    write_scene_gt(
        root, "test", 0, {im: [(1, R_gt[2 * im], t_gt[0]), (2, R_gt[2 * im + 1], t_gt[1])] for im in range(8)}
    )
    # rotation errors from 0 to 35 degrees about random axes: some within 0.1 d, some not
    angles = np.radians([0.0, 2.0, 5.0, 8.0, 12.0, 18.0, 25.0, 35.0])
    axes = Rotation.random(16, random_state=rng).as_rotvec()
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    dR = [Rotation.from_rotvec(axes[k] * angles[k // 2]).as_matrix() for k in range(16)]
    t_off = [np.array([0.0, 0.0, 30.0 + 40.0 * k]) for k in range(16)]  # 30 .. 630 mm: all misses
    exact_R = [
        est(0, im, o, 0.9, R_gt[2 * im + o - 1], t_gt[o - 1] + t_off[2 * im + o - 1])
        for im in range(8)
        for o in (1, 2)
    ]
    exact_t = [
        est(0, im, o, 0.9, dR[2 * im + o - 1] @ R_gt[2 * im + o - 1], t_gt[o - 1])
        for im in range(8)
        for o in (1, 2)
    ]
    return {"root": root, "exact_R": exact_R, "exact_t": exact_t}


def test_ad_gt_t_is_the_rotation_half(rot_dataset):
    s = evaluate_poses(rot_dataset["root"], "test", rot_dataset["exact_R"]).summary
    for k in ("1", "2"):
        assert s["objects"][k]["ad"] == 0.0  # translations 30 mm and more off
        assert s["objects"][k]["ad_gt_t"] == 100.0
    assert s["mean"]["ad_gt_t"] == 100.0
    s = evaluate_poses(rot_dataset["root"], "test", rot_dataset["exact_t"]).summary
    for k in ("1", "2"):
        r = s["objects"][k]
        assert 0.0 < r["ad"] < 100.0  # the spread of rotation errors makes this test non-trivial
        assert r["ad_gt_t"] == r["ad"]
        assert r["te_mm_median"] == pytest.approx(0.0, abs=1e-9)
    assert s["objects"]["2"]["symmetric"] is True
    assert s["mean"]["ad_gt_t"] == s["mean"]["ad"]


def write_scene_gt_info(root, split, scene_id, visib: dict[int, list[float]]):
    info = {str(im): [{"visib_fract": v} for v in fr] for im, fr in visib.items()}
    write_json(scene_dir(root, split, scene_id) / "scene_gt_info.json", info)


@pytest.fixture()
def visib_dataset(tmp_path):
    """Box (diameter 100, threshold 10 mm) instances with chosen visib_fract; cylinder only hidden."""
    root = tmp_path / "bop_visib"
    meshes = {
        1: trimesh.creation.box(extents=(36.0, 48.0, 80.0)),
        2: trimesh.creation.cylinder(radius=30.0, height=100.0, sections=32),
    }
    make_models(root, meshes, names={1: "box", 2: "cyl"})
    gt = {
        0: [(1, I3, z(700)), (1, I3, z(708))],  # A hidden (0.05), B visible (0.8)
        1: [(1, I3, z(500))],  # hidden (0.05), badly estimated
        2: [(1, I3, z(500))],  # exactly 0.1: counted
        3: [(1, I3, z(500)), (2, I3, z(900, (200, 0, 0)))],  # box 0.5, no estimate; cylinder hidden
    }
    write_scene_gt(root, "test", 0, gt)
    write_scene_gt_info(root, "test", 0, {0: [0.05, 0.8], 1: [0.05], 2: [0.1], 3: [0.5, 0.02]})
    ests = [
        # im 0: the first takes A (1 mm; B would be 7 mm, a hit) and is dropped with A; the second is
        # 17 mm from B: B is a miss — an estimate of a hidden instance is not handed to a visible one
        est(0, 0, 1, 0.9, I3, z(701)),
        est(0, 0, 1, 0.5, I3, z(725)),
        est(0, 1, 1, 0.9, I3, z(560)),  # 60 mm: a miss at visib 0, not counted at 0.1
        est(0, 2, 1, 0.9, I3, z(503)),  # hit
        est(0, 3, 2, 0.9, I3, z(900, (200, 0, 0))),  # the hidden cylinder, exact
    ]
    csv = tmp_path / "visib.csv"
    write_bop_results(csv, ests)
    return {"root": root, "ests": ests, "csv": csv}


def test_min_visib_excludes_instances(visib_dataset):
    root, ests = visib_dataset["root"], visib_dataset["ests"]
    s = evaluate_poses(root, "test", ests).summary  # default: every instance counts
    assert (s["objects"]["1"]["n_gt"], s["objects"]["2"]["n_gt"]) == (5, 1)
    assert s["objects"]["1"]["ad"] == pytest.approx(100 * 2 / 5, rel=1e-12)  # A (1 mm), im 2
    assert s["objects"]["2"]["ad"] == 100.0

    res = evaluate_poses(root, "test", ests, min_visib=0.1)
    s = res.summary
    assert list(s["objects"]) == ["1"]  # the cylinder has no instance left: not in the table or mean
    b = s["objects"]["1"]
    assert (b["n_gt"], b["n_gt_excluded"]) == (3, 2)  # B, im 2, im 3
    assert b["ad"] == pytest.approx(100 / 3, rel=1e-12)  # im 2 only: B's estimate is 17 mm off
    assert b["n_matched"] == 2  # B (by the second estimate, without threshold) and im 2
    assert b["te_mm_mean"] == pytest.approx((17 + 3) / 2, abs=1e-9)
    assert s["settings"]["n_gt_excluded"] == 3 and s["settings"]["n_est_dropped"] == 3
    assert sorted((r.gt.im_id, r.gt.gt_id) for r in res.excluded) == [(0, 0), (1, 0), (3, 1)]
    assert s["mean"]["n_gt"] == 3

    # all instances of visib 0.8 and above: only B remains
    s = evaluate_poses(root, "test", ests, min_visib=0.8).summary
    assert (s["objects"]["1"]["n_gt"], s["objects"]["1"]["ad"]) == (1, 0.0)


def test_min_visib_needs_scene_gt_info(visib_dataset, capsys):
    root, csv = visib_dataset["root"], visib_dataset["csv"]
    path = scene_dir(root, "test", 0) / "scene_gt_info.json"
    write_scene_gt_info(root, "test", 0, {0: [0.05, 0.8], 1: [0.05], 2: [0.1], 3: [0.5]})
    rc, err = _run_err(["--data", str(root), "--results", str(csv), "--min-visib", "0.1"], capsys)
    assert rc == 2 and "scene_gt_info.json: image 3 has 1 entries, scene_gt.json has 2" in err
    path.unlink()
    rc, err = _run_err(["--data", str(root), "--results", str(csv), "--min-visib", "0.1"], capsys)
    assert rc == 2 and "scene_gt_info.json: not found" in err
    rc, err = _run_err(["--data", str(root), "--results", str(csv)], capsys)  # default: not read
    assert rc == 0
    rc, err = _run_err(["--data", str(root), "--results", str(csv), "--min-visib", "1.5"], capsys)
    assert rc == 2 and "--min-visib" in err


def _table_rows(out: str) -> dict[str, dict[str, str]]:
    """The pose table of ``polar6d evaluate``'s output as {first cell: {column: cell}}."""
    lines = out.splitlines()
    i = next(k for k, line in enumerate(lines) if line.startswith("object"))
    header = re.split(r"\s{2,}", lines[i].strip())
    rows = {}
    for line in lines[i + 2 :]:
        if not line.strip() or line.startswith("wrote"):
            break
        if set(line.strip()) == {"-"}:
            continue
        cells = re.split(r"\s{2,}", line.strip())
        rows[cells[0]] = dict(zip(header, cells))
    return rows


def test_cli_table_columns_and_min_visib(dataset, visib_dataset, tmp_path, capsys):
    rc = main(["evaluate", "--data", str(dataset["root"]), "--results", str(dataset["csv"]), "--no-progress"])
    out = capsys.readouterr().out
    assert rc == 0
    rows = _table_rows(out)
    box = rows["box (1)"]
    assert box["gt-t ADD(-S)<0.1d"] == "71.4" and box["ADD(-S)<0.1d"] == "28.6"
    assert box["te med"] == "10.00" and box["re med"] == "0.00"
    assert rows["mean"]["gt-t ADD(-S)<0.1d"] == f"{(500 / 7 + 200) / 3:.1f}"

    out_json = tmp_path / "v.json"
    root, csv = visib_dataset["root"], visib_dataset["csv"]
    args = ["evaluate", "--data", str(root), "--results", str(csv), "--min-visib", "0.1"]
    rc = main(args + ["--json", str(out_json), "--no-progress"])
    out = capsys.readouterr().out
    assert rc == 0
    assert "visib_fract >= 0.1 (3 excluded)" in out
    rows = _table_rows(out)
    assert set(rows) == {"box (1)", "mean"} and rows["box (1)"]["n_gt"] == "3"
    doc = json.loads(out_json.read_text())
    assert doc["objects"]["1"]["n_gt"] == 3 and doc["objects"]["1"]["n_gt_excluded"] == 2
    assert doc["objects"]["1"]["ad_gt_t"] == pytest.approx(200 / 3, rel=1e-12)
    assert doc["settings"]["min_visib"] == 0.1


def test_symmetric_override(dataset):
    res = evaluate_poses(dataset["root"], "test", dataset["ests"], symmetric_ids=set())
    assert res.summary["objects"]["2"]["ad"] == res.summary["objects"]["2"]["add"]
    assert res.summary["objects"]["2"]["symmetric"] is False


def test_match_greedy_as_bop_toolkit():
    E = np.array([[6.0, 4.0], [7.0, 17.0]])
    assert match_greedy(E, 10.0).tolist() == [1, 0]
    # the first estimate has nothing below the threshold and does not take a GT
    assert match_greedy(np.array([[45.0, 15.0], [28.0, 2.0]]), 10.0).tolist() == [-1, 1]
    assert match_greedy(np.array([[45.0, 15.0], [28.0, 2.0]]), np.inf).tolist() == [1, 0]
    # ties go to the lower GT index; NaN never matches
    assert match_greedy(np.array([[3.0, 3.0]]), 10.0).tolist() == [0]
    assert match_greedy(np.array([[np.nan, np.nan]]), np.inf).tolist() == [-1]


def test_cli_end_to_end_json_and_plots(dataset, tmp_path, capsys):
    out_json, plots = tmp_path / "scores.json", tmp_path / "plots"
    args = ["evaluate", "--data", str(dataset["root"]), "--split", "test", "--results", str(dataset["csv"])]
    rc = main(args + ["--json", str(out_json), "--plots", str(plots), "--no-progress"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert "box" in captured.out and "ADD(-S)" in captured.out and "mean" in captured.out
    assert "1 of 18 estimates" in captured.err
    doc = json.loads(out_json.read_text())
    assert doc["objects"]["2"]["adds"] == pytest.approx(600 / 7, rel=1e-12)
    assert doc["objects"]["1"]["add"] == pytest.approx(200 / 7, rel=1e-12)
    assert doc["mean"]["n_gt"] == 16
    assert sorted(p.name for p in plots.iterdir()) == sorted(
        ["error_hist_ad.png", "error_hist_re.png", "error_hist_te.png", "recall.png"]
    )
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in plots.iterdir())
    # threshold option: at 0.2 d obj1 also gets the 0.15 d estimate and the 0.1 d one
    rc = main(args + ["--threshold", "0.2", "--json", str(out_json), "--no-progress"])
    assert rc == 0
    assert json.loads(out_json.read_text())["objects"]["1"]["add"] == pytest.approx(100 * 4 / 7, rel=1e-12)


def _run_err(args, capsys):
    rc = main(["evaluate", *args, "--no-progress"])
    return rc, capsys.readouterr().err


def test_cli_errors(dataset, tmp_path, capsys):
    root = dataset["root"]
    bad = tmp_path / "bad.csv"
    lines = dataset["csv"].read_text().splitlines()
    lines[3] = "0,1,1,0.9,1 0 0 0 1 0 0 0 1,0 0,-1"
    bad.write_text("\n".join(lines))
    out_json = tmp_path / "x.json"
    rc, err = _run_err(["--data", str(root), "--results", str(bad), "--json", str(out_json)], capsys)
    assert rc == 2 and "bad.csv:4" in err and "t must have 3" in err
    assert not out_json.exists()

    unknown = tmp_path / "unknown.csv"
    write_bop_results(unknown, [est(0, 0, 1, 0.9, I3, z(0)), est(0, 0, 77, 0.5, I3, z(0))])
    rc, err = _run_err(["--data", str(root), "--results", str(unknown)], capsys)
    assert rc == 2 and "unknown.csv:3" in err and "obj_id 77" in err and "models_info.json" in err

    rc, err = _run_err(["--data", str(root), "--split", "val", "--results", str(unknown)], capsys)
    assert rc == 2 and "split 'val' not found" in err

    rc, err = _run_err(["--data", str(root), "--results", str(dataset["csv"]), "--threshold", "nan"], capsys)
    assert rc == 2 and "--threshold" in err


def test_cli_missing_scene_gt_and_models_info_entry(tmp_path, capsys):
    root = tmp_path / "ds"
    make_models(root, {1: trimesh.creation.box(extents=(10.0, 20.0, 30.0))})
    write_scene_gt(root, "test", 0, {0: [(1, I3, z(500))]})
    (root / "test" / "000001").mkdir()  # a scene folder without scene_gt.json
    csv = tmp_path / "r.csv"
    write_bop_results(csv, [est(0, 0, 1, 1.0, I3, z(500))])
    rc, err = _run_err(["--data", str(root), "--results", str(csv)], capsys)
    assert rc == 2 and "000001/scene_gt.json" in err
    (root / "test" / "000001").rmdir()
    write_scene_gt(root, "test", 1, {0: [(5, I3, z(500))]})  # obj 5 has no models_info entry
    rc, err = _run_err(["--data", str(root), "--results", str(csv)], capsys)
    assert rc == 2 and "models_info.json: no entry for obj_id 5" in err
    write_scene_gt(root, "test", 1, {0: [(1, I3, z(500))]})
    model_path(root, 1).write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 9\n")  # truncated
    rc, err = _run_err(["--data", str(root), "--results", str(csv)], capsys)
    assert rc == 2 and "obj_000001.ply" in err


def test_cli_roi_normal_metrics(tmp_path, capsys):
    from polarimetry.io import write_png, write_vector_exr

    root = tmp_path / "ds"
    make_models(root, {1: trimesh.creation.box(extents=(36.0, 48.0, 80.0))})
    write_scene_gt(root, "test", 0, {0: [(1, I3, z(500))]})
    H, W = 48, 64
    normals = np.zeros((H, W, 3), np.float32)
    mask = np.zeros((H, W), np.uint8)
    normals[10:30, 20:40] = [0.0, 0.0, -1.0]  # the visible object: rows 10..29, columns 20..39
    mask[10:30, 20:40] = 255
    write_vector_exr(frame_path(root, "test", 0, "normal", 0), normals)
    write_png(instance_path(root, "test", 0, "mask_visib", 0, 0), mask)

    # the ROI covers pixel columns 10..41 and rows 0..31 (edges at half pixels): each source pixel is
    # 2 x 2 ROI pixels, so the GT mask lands exactly on ROI rows / columns 20..59
    box = [9.5, -0.5, 41.5, 31.5]
    rot = Rotation.from_rotvec(np.radians([10.0, 0, 0])).as_matrix()
    wrong = Rotation.from_rotvec(np.radians([90.0, 0, 0])).as_matrix()
    n_pred = np.tile(np.array([0.0, 0.0, -1.0]) @ wrong.T, (64, 64, 1))
    n_pred[20:60, 20:60] = np.array([0.0, 0.0, -1.0]) @ rot.T  # 10 deg off inside, 90 deg outside
    m_pred = np.zeros((64, 64))
    m_pred[20:60, 24:64] = 0.9  # shifted by 4 ROI columns: IoU = 36 / 44
    csv = tmp_path / "pred.csv"
    ests = [est(0, 0, 1, 0.9, I3, z(501)), est(0, 0, 1, 0.1, I3, z(900))]  # the second one is extra
    write_bop_results(csv, ests)

    def write_roi(normals):  # row-aligned with the CSV: the matched estimate, then the extra one
        write_roi_npz(
            tmp_path / "pred_roi.npz",
            scene_id=[0, 0],
            im_id=[0, 0],
            obj_id=[1, 1],
            roi_xyxy=[box, [0, 0, 10, 10]],
            normals=normals,
            mask=np.stack([m_pred, np.zeros((64, 64))]),
        )

    write_roi(np.stack([n_pred, np.tile([1.0, 0, 0], (64, 64, 1))]))
    out_json = tmp_path / "s.json"
    rc = main(
        [
            "evaluate",
            "--data",
            str(root),
            "--results",
            str(csv),
            "--roi",
            "--json",
            str(out_json),
            "--no-progress",
        ]
    )
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    n = json.loads(out_json.read_text())["objects"]["1"]["normals"]
    assert n["n_px"] == 40 * 40 and n["n_roi"] == 1
    assert n["mean"] == pytest.approx(10.0, abs=0.1) and n["median"] == pytest.approx(
        10.0, abs=0.1
    )  # float16
    assert (n["pct_11_25"], n["pct_22_5"], n["pct_30"]) == (100.0, 100.0, 100.0)
    assert n["mask_iou_mean"] == pytest.approx(36 / 44, rel=1e-12)
    assert "normal angles" in captured.out

    # a model without a normals output (predict writes zero normals): no angle statistics, not 180-degree
    # misses; the mask IoU is still scored
    write_roi(np.zeros((2, 64, 64, 3)))
    rc = main(["evaluate", "--data", str(root), "--results", str(csv), "--roi", "--json", str(out_json)])
    assert rc == 0, capsys.readouterr().err
    n = json.loads(out_json.read_text())["objects"]["1"]["normals"]
    assert n["n_px"] == 0 and n["mean"] is None and n["pct_30"] is None
    assert n["mask_iou_mean"] == pytest.approx(36 / 44, rel=1e-12)

    # a missing GT normal map is named
    frame_path(root, "test", 0, "normal", 0).unlink()
    rc, err = _run_err(["--data", str(root), "--results", str(csv), "--roi", "--json", str(out_json)], capsys)
    assert rc == 2 and "normal/000000.exr: not found" in err

    # a ROI file that is not row-aligned with the CSV is refused
    write_bop_results(csv, ests[:1])
    rc, err = _run_err(["--data", str(root), "--results", str(csv), "--roi"], capsys)
    assert rc == 2 and "pred_roi.npz: 2 rows" in err


def test_training_curves_and_no_pyplot(tmp_path):
    import sys

    from eval.plots import plot_training_curves

    log = tmp_path / "metrics.jsonl"
    lines = [json.dumps({"step": k, "epoch": k / 10, "loss": 1.0 / (k + 1), "lr": 1e-3}) for k in range(20)]
    lines.insert(10, json.dumps({"step": 10, "epoch": 1.0, "val/ad": 42.0}))
    log.write_text("\n".join(lines) + "\n\n")
    out = plot_training_curves(log, tmp_path / "curves.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # in a fresh interpreter (other tests' imports may have loaded pyplot into this one)
    code = (
        "import sys; from eval.plots import plot_training_curves; "
        f"plot_training_curves({str(log)!r}, {str(tmp_path / 'curves2.png')!r}); "
        "assert 'matplotlib.pyplot' not in sys.modules, 'pyplot imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True)
    log.write_text(lines[0] + "\n{not json\n")
    with pytest.raises(ValueError, match=r"metrics\.jsonl:2: not valid JSON"):
        plot_training_curves(log, tmp_path / "bad.png")
    log.write_text(json.dumps({"step": 1, "note": "text"}) + "\n")
    with pytest.raises(ValueError, match="no numeric metrics"):
        plot_training_curves(log, tmp_path / "bad.png")
    assert not (tmp_path / "bad.png").exists()
