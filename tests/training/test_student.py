"""The lightweight student: config checks, outputs, it learns, the run folder and checkpoint of a teacher,
predict writes the CSV only, and evaluate --roi then names the missing ROI file."""

import json

import numpy as np
import pytest
import torch

from eval.results import read_bop_results, roi_npz_path
from polar6d.cli import main as cli_main
from training.checkpoint import load_checkpoint
from training.config import ConfigError, resolve
from training.losses import supervised_losses, total_loss
from training.modalities import assemble_inputs
from training.models import PoseStudent, build_model
from training.trainer import Trainer

from .fixtures import make_tiny_dataset

pytestmark = pytest.mark.usefixtures("one_torch_thread")

STUDENT = {
    "model.kind": "student",
    "model.use_normals": False,
    "model.student_channels": [8, 16],
    "train.batch_size": 2,
    "train.device": "cpu",
    "train.threads": 1,
}


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return make_tiny_dataset(tmp_path_factory.mktemp("tiny"), n_frames=3)


def test_student_config_is_checked():
    assert resolve("student-cpu").model.kind == "student"
    with pytest.raises(ConfigError, match=r"model\.use_normals: a student has no normals head"):
        resolve("tiny", {"model.kind": "student"})
    with pytest.raises(ConfigError, match=r"model\.student_channels: 6 levels need input_size divisible"):
        resolve("tiny", {**STUDENT, "model.student_channels": [4] * 6})
    with pytest.raises(ConfigError, match=r"model\.kind: must be one of \('teacher', 'student'\)"):
        resolve("tiny", {"model.kind": "pupil"})


@pytest.mark.parametrize("modality", ["rgb", "polrgb", "polrgb+phyn"])
def test_student_outputs_pose_only_for_every_modality(data, tmp_path, modality):
    cfg = resolve("tiny", {**STUDENT, "model.modality": modality})
    tr = Trainer(cfg, data, tmp_path / "run", progress=False)
    assert isinstance(tr.model, PoseStudent)
    batch = assemble_inputs(next(iter(tr._loader(0, 0))), modality, "cpu")
    out = tr.model(batch, batch["coords2d"], batch["obj_index"], batch["extent_m"])
    assert set(out) == {"rot6d", "site"}
    assert out["rot6d"].shape == (2, 6) and out["site"].shape == (2, 3)
    # the pose terms only, and the per-class SITE offset is the training set's mean target
    assert set(supervised_losses(out, batch, use_normals=False)) == {"rot", "center", "z"}
    mean = torch.from_numpy(tr.train_set.site_statistics()).float()
    torch.testing.assert_close(tr.model.head.site_mean, mean)


def test_student_is_much_smaller_than_the_teacher_at_the_same_roi():
    teacher = build_model(resolve("cpu-small").model)
    student = build_model(resolve("student-cpu").model)
    n = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    assert n(student) < n(teacher) / 2, (n(student), n(teacher))


def test_student_training_reduces_the_loss_on_a_batch(data, tmp_path):
    tr = Trainer(resolve("tiny", {**STUDENT, "train.max_steps": 50}), data, tmp_path / "run", progress=False)
    batch = assemble_inputs(next(iter(tr._loader(0, 0))), tr.cfg.model.modality, "cpu")

    def loss_now():
        tr.model.train()
        with torch.no_grad():
            out = tr.model(batch, batch["coords2d"], batch["obj_index"], batch["extent_m"])
        return float(total_loss(supervised_losses(out, batch, False), tr.cfg.loss)[0])

    before = loss_now()
    for _ in range(15):
        tr.train_step(batch)
    assert loss_now() < 0.7 * before


def test_student_pretrain_predict_and_evaluate(data, tmp_path, capsys):
    run = tmp_path / "student"
    sets = [
        a for k, v in {**STUDENT, "train.max_steps": 2}.items() for a in ("--set", f"{k}={json.dumps(v)}")
    ]
    args = ["pretrain", "--preset", "tiny", "--data", str(data), "--out", str(run), "--no-progress"]
    assert cli_main(args + sets) == 0
    ckpt = load_checkpoint(run / "checkpoints" / "best.pt")
    assert ckpt["config"]["model"]["kind"] == "student"
    assert (run / "metrics.jsonl").is_file() and (run / "config.json").is_file()

    out = tmp_path / "res" / "student.csv"
    pred = ["predict", "--checkpoint", str(run / "checkpoints" / "best.pt"), "--data", str(data)]
    assert cli_main(pred + ["--split", "train", "--gt-boxes", "--out", str(out), "--no-progress"]) == 0
    est = read_bop_results(out)
    assert est and not roi_npz_path(out).exists()  # a student predicts no maps
    for e in est:
        np.testing.assert_allclose(e.R @ e.R.T, np.eye(3), atol=1e-6)
        assert np.all(np.isfinite(e.t_mm))
    capsys.readouterr()
    ev = ["evaluate", "--data", str(data), "--split", "train", "--results", str(out), "--no-progress"]
    assert cli_main(ev) == 0
    assert cli_main(ev + ["--roi"]) == 2
    assert str(roi_npz_path(out)) in capsys.readouterr().err


def test_student_with_pnp_box_reads_the_input_box(data, tmp_path):
    cfg = resolve("tiny", {**STUDENT, "model.modality": "polrgb", "model.pnp_box": True})
    tr = Trainer(cfg, data, tmp_path / "run", progress=False)
    batch = assemble_inputs(next(iter(tr._loader(0, 0))), "polrgb", "cpu")
    tr.model.eval()
    out = tr.model(batch, batch["coords2d"], batch["obj_index"], batch["extent_m"])
    wider = {**batch, "box_xywh": batch["box_xywh"] * torch.tensor([1.0, 1.0, 1.3, 1.3])}
    out_w = tr.model(wider, wider["coords2d"], wider["obj_index"], wider["extent_m"])
    assert (out["site"] - out_w["site"]).abs().max() > 1e-4  # the box reaches the pose
    plain = Trainer(
        resolve("tiny", {**STUDENT, "model.modality": "polrgb"}), data, tmp_path / "p", progress=False
    )
    assert tr.model.head.rot_fc[1].in_features == plain.model.head.rot_fc[1].in_features + 6
    out_p = plain.model.eval()(wider, wider["coords2d"], wider["obj_index"], wider["extent_m"])
    torch.testing.assert_close(
        out_p["site"], plain.model(batch, batch["coords2d"], batch["obj_index"], batch["extent_m"])["site"]
    )
