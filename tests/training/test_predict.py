"""polar6d predict: BOP CSV + ROI npz that eval reads, GT-box and detection modes, pose decoding."""

import json

import numpy as np
import pytest
import torch

from datagen import layout
from eval.metrics import re
from eval.results import check_roi_alignment, read_bop_results, read_roi_npz, roi_npz_path
from polar6d.cli import main as cli_main
from training.checkpoint import load_checkpoint, save_checkpoint
from training.config import resolve
from training.data import PoseDataset, build_loader
from training.predict import decode_pose, pose_errors, predict
from training.trainer import Trainer

from .fixtures import OBJ_CYL, gt_detections, make_tiny_dataset


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = make_tiny_dataset(tmp_path_factory.mktemp("tiny"), n_frames=2)
    run = tmp_path_factory.mktemp("run")
    cfg = resolve(
        "tiny", {"train.batch_size": 2, "train.max_steps": 1, "train.device": "cpu", "train.threads": 1}
    )
    Trainer(cfg, root, run, progress=False).fit()
    return root, run / "checkpoints" / "last.pt"


def test_decode_of_the_gt_encoding_recovers_the_gt_pose(trained):
    root, _ = trained
    ds = PoseDataset(root, "train", input_res=32, output_res=8, train=True, seed=3)  # DZI: off-centre ROIs
    batch = next(iter(build_loader(ds, 4, shuffle=False, seed=0, epoch=0)))
    R, t_m = decode_pose({"rot6d": batch["rot6d_allo"], "site": batch["site"]}, batch)
    torch.testing.assert_close(R, batch["R_cam_obj"].double(), atol=1e-5, rtol=0)
    torch.testing.assert_close(t_m, batch["t_cam_obj_m"].double(), atol=1e-6, rtol=1e-5)
    assert np.all(pose_errors(R, t_m, batch) < 1e-5)
    wrong = pose_errors(R, t_m + torch.tensor([0.01, 0, 0], dtype=torch.float64), batch)
    np.testing.assert_allclose(wrong[batch["sym_count"].numpy() == 1], 0.01, rtol=1e-4)


def test_predict_gt_boxes_writes_csv_and_roi_that_eval_reads(trained, tmp_path):
    root, ckpt = trained
    out = tmp_path / "res" / "teacher.csv"
    args = ["predict", "--checkpoint", str(ckpt), "--data", str(root), "--split", "train", "--no-progress"]
    assert cli_main(args + ["--out", str(out), "--gt-boxes"]) == 0
    est = read_bop_results(out)
    roi = read_roi_npz(roi_npz_path(out))
    check_roi_alignment(roi, est, roi_npz_path(out), out)
    gt = layout.read_scene_gt_info(root, "train", 0)
    n_visible = sum(
        1 for im in gt.values() for g in im if g["visib_fract"] >= 0.1 and g["px_count_visib"] > 0
    )
    assert len(est) == n_visible > 0
    for e in est:
        np.testing.assert_allclose(e.R @ e.R.T, np.eye(3), atol=1e-6)
        assert np.linalg.det(e.R) == pytest.approx(1.0, abs=1e-6) and e.score == 1.0
        assert np.all(np.isfinite(e.t_mm))
    assert roi.normals.shape == (len(est), 64, 64, 3) and roi.mask.shape == (len(est), 64, 64)
    np.testing.assert_allclose(np.linalg.norm(roi.normals.astype(np.float32), axis=-1), 1.0, atol=2e-3)
    assert np.all((roi.mask >= 0) & (roi.mask <= 1))
    w = roi.roi_xyxy[:, 2] - roi.roi_xyxy[:, 0]
    np.testing.assert_allclose(w, roi.roi_xyxy[:, 3] - roi.roi_xyxy[:, 1], rtol=1e-5)  # square ROIs
    # the evaluator accepts both files
    assert (
        cli_main(
            [
                "evaluate",
                "--data",
                str(root),
                "--split",
                "train",
                "--results",
                str(out),
                "--roi",
                "--no-progress",
            ]
        )
        == 0
    )


def test_predict_with_detections_and_bad_inputs(trained, tmp_path, capsys):
    root, ckpt = trained
    dets = gt_detections(root, score=0.7)
    det_path = tmp_path / "dets.json"
    det_path.write_text(json.dumps(dets))
    out = tmp_path / "det.csv"
    base = ["predict", "--checkpoint", str(ckpt), "--data", str(root), "--split", "train", "--no-progress"]
    assert cli_main(base + ["--out", str(out), "--detections", str(det_path)]) == 0
    est = read_bop_results(out)
    assert len(est) == len(dets) and all(e.score == pytest.approx(0.7) for e in est)
    # a duplicate of every detection at a lower score: --best-per-object keeps one each, --min-score none
    dup = det_path.with_name("dup.json")
    dup.write_text(json.dumps(dets + [{**d, "score": 0.2} for d in dets]))
    args = base + ["--out", str(tmp_path / "dup.csv"), "--detections", str(dup)]
    assert cli_main(args + ["--best-per-object"]) == 0
    assert len(read_bop_results(tmp_path / "dup.csv")) == len(dets)
    assert cli_main(args + ["--min-score", "0.8"]) == 0
    assert read_bop_results(tmp_path / "dup.csv") == []
    capsys.readouterr()
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps([{**dets[0], "category_id": 99}]))
    assert cli_main(base + ["--out", str(tmp_path / "bad.csv"), "--detections", str(bad)]) == 2
    assert "99" in capsys.readouterr().err
    assert not (tmp_path / "bad.csv").exists() and not roi_npz_path(tmp_path / "bad.csv").exists()
    broken = tmp_path / "broken.pt"
    broken.write_bytes(ckpt.read_bytes()[:1000])
    assert cli_main(base + ["--out", str(tmp_path / "b.csv"), "--gt-boxes", "--checkpoint", str(broken)]) == 2
    assert "broken.pt" in capsys.readouterr().err and not (tmp_path / "b.csv").exists()


def test_predict_with_a_checkpoint_of_some_objects(trained, tmp_path, capsys):
    root, _ = trained
    run = tmp_path / "cyl"
    cfg = resolve(
        "tiny",
        {
            "train.batch_size": 1,
            "train.max_steps": 1,
            "train.device": "cpu",
            "train.threads": 1,
            "train.objects": [OBJ_CYL],
        },
    )
    Trainer(cfg, root, run, progress=False).fit()
    ckpt = run / "checkpoints" / "last.pt"
    out = tmp_path / "cyl.csv"
    base = ["predict", "--checkpoint", str(ckpt), "--data", str(root), "--split", "train", "--no-progress"]
    assert cli_main(base + ["--out", str(out), "--gt-boxes"]) == 0
    est = read_bop_results(out)
    gt = layout.read_scene_gt_info(root, "train", 0)
    gts = layout.read_scene_gt(root, "train", 0)
    n_cyl = sum(
        1
        for im, lst in gt.items()
        for k, g in enumerate(lst)
        if gts[im][k]["obj_id"] == OBJ_CYL and g["visib_fract"] >= 0.1 and g["px_count_visib"] > 0
    )
    assert len(est) == n_cyl > 0 and {e.obj_id for e in est} == {OBJ_CYL}
    # detections of the other object are skipped, not an error; an unknown object still is
    dets = gt_detections(root, score=1)
    det_path = tmp_path / "dets.json"
    det_path.write_text(json.dumps(dets))
    assert cli_main(base + ["--out", str(tmp_path / "d.csv"), "--detections", str(det_path)]) == 0
    est = read_bop_results(tmp_path / "d.csv")
    assert len(est) == sum(d["category_id"] == OBJ_CYL for d in dets) and {e.obj_id for e in est} == {OBJ_CYL}
    # a checkpoint of an object the dataset does not have
    state = load_checkpoint(ckpt)
    state["obj_ids"] = [9]
    other = tmp_path / "other.pt"
    save_checkpoint(other, {k: v for k, v in state.items() if k != "format"})
    capsys.readouterr()
    assert (
        cli_main(base[:2] + [str(other)] + base[3:] + ["--out", str(tmp_path / "o.csv"), "--gt-boxes"]) == 2
    )
    err = capsys.readouterr().err
    assert "[9]" in err and not (tmp_path / "o.csv").exists()


def test_checkpoint_from_before_the_new_site_target_is_rejected(trained, tmp_path, capsys):
    root, ckpt = trained
    state = load_checkpoint(ckpt)
    old = {k: v for k, v in state.items() if k not in ("format", "obj_ids")}
    old["model"] = {k: v for k, v in state["model"].items() if k != "pnp.site_mean"}
    path = tmp_path / "old.pt"
    save_checkpoint(path, old)
    args = ["predict", "--checkpoint", str(path), "--data", str(root), "--split", "train", "--no-progress"]
    capsys.readouterr()
    assert cli_main(args + ["--out", str(tmp_path / "r.csv"), "--gt-boxes"]) == 2
    err = capsys.readouterr().err.strip()
    assert str(path) in err and "SITE statistics" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "r.csv").exists()


def test_predict_rotation_template_keeps_the_translation_and_picks_bank_views(trained, tmp_path):
    from training.pose import view_rotation
    from training.templates import view_rotations

    root, ckpt = trained
    net, tpl = tmp_path / "net.csv", tmp_path / "tpl.csv"
    predict(ckpt, root, "train", net, progress=False)
    opts = {"progress": False, "rotation": "template", "template_views": (40, 8)}
    report: dict = {}
    predict(ckpt, root, "train", tpl, template_min_score=-1.0, report=report, **opts)  # every crop
    a, b = read_bop_results(net), read_bop_results(tpl)
    assert len(a) == len(b) > 0
    assert report["rotation"] == {"template": len(a), "net": 0}
    bank = view_rotations(40, 8)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_allclose(y.t_mm, x.t_mm, atol=1e-9)  # SITE's translation stays
        R_allo = view_rotation(torch.from_numpy(y.t_mm)).numpy().T @ y.R
        assert np.abs(bank - R_allo).max(axis=(1, 2)).min() < 1e-5  # one of the bank's views
    # a score no match reaches keeps the network's rotation everywhere
    predict(ckpt, root, "train", tpl, template_min_score=2.0, report=report, **opts)
    assert report["rotation"] == {"template": 0, "net": len(a)}
    for x, y in zip(a, read_bop_results(tpl), strict=True):
        np.testing.assert_allclose(y.R, x.R, atol=1e-6)
    with pytest.raises(ValueError, match="rotation: must be one of"):
        predict(ckpt, root, "train", tmp_path / "y.csv", rotation="pnp", progress=False)
    assert not (tmp_path / "y.csv").exists()


def test_predict_rotation_aolp_picks_the_candidate_the_aolp_explains_best(trained, tmp_path):
    """Every crop's rotation is the network's or one of the bank's views, whichever has the lowest AoLP
    term (training.aolp_refine) at the translation fitted to the box at its rotation, refined by a few
    degrees; SITE's translation stays in the output; a score no match reaches keeps the network's
    rotation."""
    from training.aolp_refine import aolp_costs
    from training.boxfit import fit_translation_to_box, model_hulls_m
    from training.data import PoseDataset, build_loader
    from training.diffrender import DiffRenderer
    from training.finetune import load_render_mesh
    from training.modalities import assemble_inputs
    from training.pose import view_rotation
    from training.templates import view_rotations

    root, ckpt = trained
    net, aolp = tmp_path / "net.csv", tmp_path / "aolp.csv"
    predict(ckpt, root, "train", net, progress=False)
    report: dict = {}
    opts = {"progress": False, "rotation": "aolp", "template_views": (40, 8), "report": report}
    predict(ckpt, root, "train", aolp, template_min_score=-1.0, **opts)
    a, b = read_bop_results(net), read_bop_results(aolp)
    assert len(a) == len(b) > 0 and sum(report["rotation"].values()) == len(a)
    assert report["rotation"]["template"] > 0  # an untrained network's rotation rarely wins
    ds = PoseDataset(root, "train", input_res=64, output_res=64, train=False, boxes="gt")
    batch = assemble_inputs(
        next(iter(build_loader(ds, len(ds), shuffle=False, seed=0, epoch=0))), "polrgb", "cpu"
    )
    bank = view_rotations(40, 8)
    hulls = model_hulls_m(ds.reader, sorted({e.obj_id for e in b}))
    renderers = {}
    for i, (x, y) in enumerate(zip(a, b, strict=True)):
        assert (int(batch["scene_id"][i]), int(batch["im_id"][i]), int(batch["obj_id"][i])) == (
            y.scene_id,
            y.im_id,
            y.obj_id,
        )
        np.testing.assert_allclose(y.t_mm, x.t_mm, atol=1e-9)  # SITE's translation stays
        Rv = view_rotation(torch.from_numpy(y.t_mm)).numpy()
        # a bank view or the network's rotation, refined by at most a 5, a 2.5 and a 1.25 deg turn
        near_bank = min(re(B, Rv.T @ y.R) for B in bank) < 8.75 + 1e-3
        assert near_bank or re(y.R, x.R) < 8.75 + 1e-3
        if re(y.R, x.R) > 1e-6:  # the chosen rotation explains the AoLP at least as well as the network's,
            # each scored at the translation fitted to the input box at its own rotation
            if y.obj_id not in renderers:
                renderers[y.obj_id] = DiffRenderer(*load_render_mesh(root, y.obj_id), spp=1)
            R_cam, t_fit = [], []
            for R in (y.R, x.R):
                R_allo = Rv.T @ R
                t, _ = fit_translation_to_box(
                    R_allo, y.t_mm / 1e3, batch["box_xywh"][i].tolist(), hulls[y.obj_id],
                    batch["K"][i].double().numpy(), image_wh=tuple(int(v) for v in batch["image_wh"][i]),
                )  # fmt: skip
                t_fit.append(t * 1e3)
                R_cam.append(view_rotation(torch.from_numpy(t)).numpy() @ R_allo)
            R_c, t_c = torch.from_numpy(np.stack(R_cam)), torch.from_numpy(np.stack(t_fit))
            cost = aolp_costs(renderers[y.obj_id], R_c, t_c, batch, i)
            assert float(cost[0]) <= float(cost[1]) + 1e-6
    predict(ckpt, root, "train", aolp, template_min_score=2.0, **opts)
    assert report["rotation"] == {"template": 0, "net": len(a)}
    for x, y in zip(a, read_bop_results(aolp), strict=True):
        np.testing.assert_allclose(y.R, x.R, atol=1e-6)
