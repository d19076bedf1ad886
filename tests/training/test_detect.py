"""polar6d detect: COCO AP50 against hand-computed values, targets and flips, training (loss, resume),
the BOP detections JSON that ``polar6d predict --detections`` reads, and one-line errors."""

import json
import math
import shutil

import numpy as np
import pytest
import torch

from datagen.reader import DatasetReader
from polar6d.cli import main as cli_main
from training.config import resolve as resolve_teacher
from training.data import read_detections
from training.detect.ap import ap_per_object, average_precision, box_iou_xywh
from training.detect.data import DetectionDataset, xywh_to_xyxy, xyxy_to_xywh
from training.detect.model import DetectorConfig, build_detector, detector_input
from training.detect.train import DetectTrainer, load_detector_state, resolve
from training.trainer import Trainer

from .fixtures import make_tiny_dataset

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny_det")
    make_tiny_dataset(root, n_frames=4, split="train", seed=0, with_raw=True)
    make_tiny_dataset(root, n_frames=2, split="val", seed=1, with_raw=True)
    return root


def _trained_cfg(tiny):
    # half the frames on a procedural background and half through the sensor camera: the resume
    # test below covers their draws too
    camera = DatasetReader(tiny).sensor_camera().to_dict()
    return resolve("tiny", {"pretrained": None, "background": 0.5, "sensor": 0.5, "sensor_camera": camera})


@pytest.fixture(scope="module")
def trained(tiny, tmp_path_factory):
    run = tmp_path_factory.mktemp("det_run")
    DetectTrainer(_trained_cfg(tiny), tiny, run, progress=False).fit()
    return run


# ---------------------------------------------------------------------------------------------- AP


def _gt(*boxes, ignore=()):
    return [{"obj_id": 1, "bbox": list(b), "ignore": k in ignore} for k, b in enumerate(boxes)]


def _det(box, score, obj_id=1):
    return {"obj_id": obj_id, "bbox": list(box), "score": score}


def test_box_iou_by_hand():
    iou = box_iou_xywh([[0, 0, 10, 10], [5, 0, 10, 10]], [[0, 0, 10, 10], [20, 20, 1, 1]])
    np.testing.assert_allclose(iou, [[1, 0], [50 / 150, 0]])
    assert box_iou_xywh([[0, 0, 0, 0]], [[0, 0, 0, 0]])[0, 0] == 0.0  # empty union: 0, not NaN


def test_ap50_hand_computed_with_a_false_positive_and_an_ignored_instance():
    # frame A: two counted GTs; frame B: one counted, one ignored (visib_fract < 0.1)
    gt = {
        (0, 0): _gt((0, 0, 10, 10), (50, 50, 10, 10)),
        (0, 1): _gt((0, 0, 10, 10), (30, 30, 10, 10), ignore=(1,)),
    }
    dets = {
        (0, 0): [_det((0, 0, 10, 10), 0.9), _det((80, 80, 10, 10), 0.8)],  # TP, FP
        (0, 1): [_det((1, 0, 10, 10), 0.7), _det((30, 30, 10, 10), 0.6)],  # TP (IoU 0.82), ignored
        (9, 9): [_det((0, 0, 5, 5), 1.0)],  # a frame that is not scored
    }
    # ranks TP FP TP of 3 GTs: recall 1/3 1/3 2/3, precision 1 1/2 2/3 -> envelope 1 2/3 2/3;
    # thresholds 0..0.33 (34) -> 1, 0.34..0.66 (33) -> 2/3, 0.67..1 -> 0
    ap = ap_per_object(dets, gt, [1])[1]
    assert ap == pytest.approx((34 + 33 * 2 / 3) / 101, abs=1e-12)


@pytest.mark.parametrize(
    ("dets", "expected"),
    [
        ([], 0.0),  # nothing detected
        ([_det((0, 0, 10, 10), 0.5)], 1.0),  # perfect
        ([_det((0, 0, 10, 10), 0.9), _det((0, 0, 10, 10), 0.8)], 1.0),  # the duplicate ranks after the TP
        ([_det((0, 0, 10, 10), 0.5), _det((0, 0, 10, 10), 0.9)], 1.0),
        ([_det((40, 0, 10, 10), 0.9), _det((0, 0, 10, 10), 0.5)], 0.5),  # FP first: precision 1/2 everywhere
        ([_det((5, 0, 10, 10), 0.9)], 0.0),  # IoU 1/3 < 0.5
        ([_det((0, 0, 10, 10), 0.9, obj_id=2)], 0.0),  # another object's detection does not count
    ],
)
def test_ap50_edge_cases_one_gt(dets, expected):
    assert ap_per_object({(0, 0): dets}, {(0, 0): _gt((0, 0, 10, 10))}, [1])[1] == pytest.approx(expected)


def test_ap50_iou_exactly_half_matches_and_counted_gt_wins_over_ignored():
    # IoU(det, gt) = 50 / 100... a 10x10 box shifted by 10/3 px has IoU 0.5 exactly
    s = 10 / 3
    assert box_iou_xywh([[s, 0, 10, 10]], [[0, 0, 10, 10]])[0, 0] == pytest.approx(0.5)
    ap = ap_per_object({(0, 0): [_det((0, 0, 10, 10), 0.9)]}, {(0, 0): _gt((0, 0, 10, 10))}, [1])
    assert ap[1] == 1.0
    # the detection overlaps an ignored GT perfectly and a counted one at IoU 0.68: it is the counted one's TP
    gt = {(0, 0): _gt((0, 0, 10, 10), (1, 1, 10, 10), ignore=(1,))}
    assert ap_per_object({(0, 0): [_det((1, 1, 10, 10), 0.9)]}, gt, [1])[1] == 1.0
    assert math.isnan(ap_per_object({}, {(0, 0): _gt((0, 0, 1, 1), ignore=(0,))}, [1])[1])  # no counted GT
    assert math.isnan(average_precision([], [], 0))


# ------------------------------------------------------------------------------------------- data


def test_boxes_round_trip_and_targets_follow_bbox_visib(tiny):
    b = np.array([[3.0, 4.0, 10.0, 7.0]])
    np.testing.assert_array_equal(xyxy_to_xywh(xywh_to_xyxy(b)), b)
    ds = DetectionDataset(tiny, "train")
    it = ds[0]
    g = [x for x in ds.reader.gt("train", 0, 0) if x["visib_fract"] >= 0.1 and x["px_count_visib"] > 0]
    assert it["image"].shape == (3, 48, 64) and it["labels"].tolist() == [ds.label_of[x["obj_id"]] for x in g]
    np.testing.assert_allclose(it["boxes"].numpy(), xywh_to_xyxy([x["bbox_visib"] for x in g]), atol=1e-5)
    # the last tiny frame hides the cylinder: below visib_fract 0.1 it is not a target
    last = ds.reader.gt("train", 0, 3)
    assert len(ds.targets(0, 3)[1]) == sum(x["visib_fract"] >= 0.1 for x in last)


def test_flip_mirrors_boxes_and_negates_s2(tiny):
    ds = DetectionDataset(tiny, "train", train=True, seed=0)
    ds.augment = type(ds.augment)(p_colour=0, p_tone=0, p_blur=0, p_noise=0)
    plain = DetectionDataset(tiny, "train")
    flipped = [i for i in range(len(ds)) if np.random.default_rng([0, 0, i]).random() < 0.5]
    assert flipped
    i = flipped[0]
    a, b = ds[i], plain[i]
    torch.testing.assert_close(a["image"], b["image"].flip(-1))
    W = b["image"].shape[-1]
    ref = torch.stack(
        [W - 1 - b["boxes"][:, 2], b["boxes"][:, 1], W - 1 - b["boxes"][:, 0], b["boxes"][:, 3]], 1
    )
    torch.testing.assert_close(a["boxes"], ref)
    S = torch.rand(3, 3, 5, 6) + torch.tensor([2.0, 0, 0]).view(3, 1, 1, 1)
    x, xm = (
        detector_input(S, "rgb+pol"),
        detector_input(S.flip(-1) * torch.tensor([1.0, 1, -1]).view(3, 1, 1, 1), "rgb+pol"),
    )
    torch.testing.assert_close(xm[:5], x[:5].flip(-1) * torch.tensor([1.0, 1, 1, 1, 1]).view(5, 1, 1))
    torch.testing.assert_close(xm[5], -x[5].flip(-1))  # sin 2 AoLP changes sign, DoLP and cos 2 AoLP do not


def test_input_is_normalised_s0_and_raw_source_reads_the_mosaic(tmp_path):
    S = torch.rand(3, 3, 8, 8)
    x = detector_input(S)
    assert x.shape == (3, 8, 8) and x.mean(0).mean() == pytest.approx(1.0, rel=1e-5)
    root = make_tiny_dataset(tmp_path / "raw", n_frames=1, width=64, height=48, with_raw=True)
    ds = DetectionDataset(root, "train", source="raw")
    assert ds[0]["image"].shape == (3, 48, 64) and torch.isfinite(ds[0]["image"]).all()
    with pytest.raises(ValueError, match="sensor camera"):
        DetectionDataset(make_tiny_dataset(tmp_path / "pol", n_frames=1), "train", source="raw")


def test_cpu_presets_feed_polarisation_and_an_override_wins():
    """The measured presets use S0 + DoLP + AoLP (fork / knife AP50 over 0.8 only with them)."""
    for preset in ("cpu", "cpu-scratch"):
        cfg = resolve(preset, {"pretrained": None})
        assert cfg.model["inputs"] == "rgb+pol"
        net = build_detector(DetectorConfig.from_dict({**cfg.model, "num_classes": 2}), seed=0)
        first = next(m for m in net.modules() if isinstance(m, torch.nn.Conv2d))
        assert first.in_channels == 6
    assert resolve("cpu", {"model": {"inputs": "rgb"}}).model["inputs"] == "rgb"
    assert resolve("tiny").model.get("inputs", "rgb") == "rgb"


# --------------------------------------------------------------------------------------- training


def test_loss_decreases_on_a_fixed_batch(tiny):
    torch.manual_seed(0)
    cfg = DetectorConfig.from_dict({**resolve("tiny").model, "num_classes": 2})
    model = build_detector(cfg, seed=0).train()
    ds = DetectionDataset(tiny, "train")
    items = [ds[0], ds[1]]
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3)
    losses = []
    for _ in range(25):
        terms = model(
            [it["image"] for it in items], [{"boxes": it["boxes"], "labels": it["labels"]} for it in items]
        )
        loss = sum(terms.values())
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert np.mean(losses[-5:]) < 0.6 * np.mean(losses[:3]), losses


def test_run_folder_checkpoints_and_resume_equals_uninterrupted(tiny, trained, tmp_path):
    assert {p.name for p in trained.iterdir()} >= {"config.json", "metrics.jsonl", "tb", "checkpoints"}
    lines = [json.loads(x) for x in (trained / "metrics.jsonl").read_text().splitlines()]
    assert any("val_ap50" in x for x in lines) and any("loss_classifier" in x for x in lines)
    full = torch.load(trained / "checkpoints" / "last.pt", weights_only=True)
    assert full["step"] == 4 and torch.load(trained / "checkpoints" / "best.pt", weights_only=True)[
        "step"
    ] in (2, 4)
    run = tmp_path / "run"
    DetectTrainer(_trained_cfg(tiny), tiny, run, stop_after=2, progress=False).fit()
    assert load_detector_state(run / "checkpoints" / "last.pt")["step"] == 2
    DetectTrainer(None, tiny, run, resume=True, progress=False).fit()
    resumed = load_detector_state(run / "checkpoints" / "last.pt")
    assert resumed["step"] == 4 and resumed["config"]["background"] == 0.5
    assert resumed["config"]["sensor"] == 0.5 and resumed["config"]["sensor_camera"]["pattern"] == "IMX250MYR"
    for k, v in full["model"].items():
        torch.testing.assert_close(resumed["model"][k], v, msg=k)


# ------------------------------------------------------------------------------- predict and errors


def test_predict_writes_detections_that_polar6d_predict_accepts(tiny, trained, tmp_path, capsys):
    ckpt = trained / "checkpoints" / "best.pt"
    out = tmp_path / "dets.json"
    args = ["--checkpoint", str(ckpt), "--data", str(tiny), "--split", "val", "--no-progress"]
    assert cli_main(["detect", "predict", *args, "--out", str(out)]) == 0
    rows = json.loads(out.read_text())
    assert rows and set(rows[0]) == {"scene_id", "image_id", "category_id", "bbox", "score", "time"}
    dets = read_detections(out)
    assert sum(map(len, dets.values())) == len(rows)
    assert all(d["bbox"][2] > 0 and d["bbox"][3] > 0 for ds in dets.values() for d in ds)
    assert cli_main(["detect", "eval", *args]) == 0
    printed = capsys.readouterr().out.splitlines()[-1]
    assert "AP50 mean" in printed
    assert cli_main(["detect", "eval", "--data", str(tiny), "--split", "val", "--detections", str(out)]) == 0
    assert (
        capsys.readouterr().out.splitlines()[-1] == printed
    )  # the written file scores as the checkpoint's own detections
    # a tiny teacher runs on these detections (no GT boxes involved)
    teacher = tmp_path / "teacher"
    cfg = resolve_teacher(
        "tiny", {"train.batch_size": 2, "train.max_steps": 1, "train.device": "cpu", "train.threads": 1}
    )
    Trainer(cfg, tiny, teacher, progress=False).fit()
    t_ckpt = teacher / "checkpoints" / "last.pt"
    res = tmp_path / "res.csv"
    p_args = ["predict", "--checkpoint", str(t_ckpt), "--data", str(tiny), "--split", "val", "--no-progress"]
    assert cli_main([*p_args, "--out", str(res), "--detections", str(out)]) == 0
    ev = ["evaluate", "--data", str(tiny), "--split", "val", "--results", str(res), "--no-progress"]
    assert cli_main(ev) == 0  # GT instances without an estimate are misses
    # frames without any ground truth (a capture): detect, then estimate poses on the detections
    cap = tmp_path / "capture"
    shutil.copytree(tiny, cap)
    for f in (cap / "val").glob("*/scene_gt*.json"):
        f.unlink()
    cap_dets = tmp_path / "cap_dets.json"
    assert (
        cli_main(
            ["detect", "predict", *args[:2], "--data", str(cap), "--split", "val", "--out", str(cap_dets)]
        )
        == 0
    )
    assert read_detections(cap_dets) == dets
    p_cap = ["predict", "--checkpoint", str(t_ckpt), "--data", str(cap), "--split", "val", "--no-progress"]
    assert cli_main([*p_cap, "--out", str(tmp_path / "cap.csv"), "--detections", str(cap_dets)]) == 0
    # checkpoints of the other kind: one line, exit 2
    capsys.readouterr()
    assert (
        cli_main(
            [
                "detect",
                "predict",
                "--checkpoint",
                str(t_ckpt),
                "--data",
                str(tiny),
                "--out",
                str(out),
                "--split",
                "val",
                "--no-progress",
            ]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert "not a polar6d detector checkpoint" in err and err.count("\n") == 1
    assert cli_main([*p_args, "--out", str(res), "--detections", str(out)][:-2] + ["--gt-boxes"]) == 0
    assert (
        cli_main(
            [
                "predict",
                "--checkpoint",
                str(ckpt),
                "--data",
                str(tiny),
                "--split",
                "val",
                "--out",
                str(res),
                "--gt-boxes",
                "--no-progress",
            ]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert "teacher checkpoint" in err and err.count("\n") == 1


def test_bad_input_is_one_line_exit_2(tiny, trained, tmp_path, capsys):
    ckpt, out = trained / "checkpoints" / "best.pt", tmp_path / "d.json"
    train = f"detect train --data {tiny} --no-progress --out"
    nosensor = make_tiny_dataset(tmp_path / "nosensor", n_frames=1)
    cases = [
        (
            f"detect predict --checkpoint {ckpt} --data {tiny} --split nope --out {out}",
            "split 'nope' not found",
        ),
        (f"detect predict --checkpoint {tmp_path}/none.pt --data {tiny} --split val --out {out}", "none.pt"),
        (f"{train} {tmp_path}/r --preset tiny --pretrained none --batch-size 99", "exceeds"),
        (f"{train} {tmp_path}/r --preset tiny --background 1.5", "background: a share of frames"),
        (f"{train} {tmp_path}/r --preset tiny --sensor 0.5", "needs a sensor camera (--sensor-camera)"),
        (f"{train} {tmp_path}/r --preset tiny --sensor 0.5 --sensor-camera {nosensor}", "dataset.json"),
        (f"{train} {tmp_path}/r --preset tiny --sensor 0.5 --sensor-camera {tmp_path}/nope", "nope"),
        (f"{train} {tmp_path}/r --preset tiny --sensor 1 --sensor-camera {tiny} --source raw", "clean pol/"),
        (f"detect train --data {tmp_path}/missing --out {tmp_path}/r2", "missing"),
        (f"{train} {trained} --preset tiny", "--resume"),  # a finished run is not overwritten
        (f"{train} {tmp_path}/r3 --resume", "nothing to resume"),
        (f"{train} {trained} --resume --steps 9", "--resume continues the run"),
        (f"detect eval --data {tiny} --split val", "either --checkpoint or --detections"),
        (f"{train} {tiny} --preset tiny", "holds no polar6d run"),
        ("detect fly", "invalid choice"),
    ]
    for argv, needle in cases:
        assert cli_main(argv.split()) == 2, argv
        err = capsys.readouterr().err
        assert needle in err and err.count("\n") == 1, (argv, err)
    assert not out.exists() and not (tmp_path / "r").exists()


def test_detect_gt_boxes_score_ap_one_and_predict_as_gt_boxes(tiny, tmp_path, capsys):
    """``detect gt`` writes every visible instance's bbox_visib (score 1), which the AP code scores 1 for
    each object; a split that does not exist is one line, exit 2, no file."""
    out = tmp_path / "gt.json"
    assert cli_main(["detect", "gt", "--data", str(tiny), "--split", "val", "--out", str(out)]) == 0
    rows = json.loads(out.read_text())
    reader = DatasetReader(tiny)
    want = sorted(
        (sid, iid, g["obj_id"], tuple(g["bbox_visib"]))
        for sid, iid in reader.frames("val")
        for g in reader.gt("val", sid, iid)
        if g["px_count_visib"] > 0
    )
    got = sorted((r["scene_id"], r["image_id"], r["category_id"], tuple(r["bbox"])) for r in rows)
    assert got == want and {r["score"] for r in rows} == {1.0}
    capsys.readouterr()
    assert cli_main(["detect", "eval", "--data", str(tiny), "--split", "val", "--detections", str(out)]) == 0
    line = capsys.readouterr().out.splitlines()[-1]
    assert "AP50 mean 1.000" in line and "n/a" not in line
    # a split without labels: one line naming it, exit 2, nothing written
    bad = tmp_path / "nope.json"
    assert cli_main(["detect", "gt", "--data", str(tiny), "--split", "nosuch", "--out", str(bad)]) == 2
    assert not bad.exists()
