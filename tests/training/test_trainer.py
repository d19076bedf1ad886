"""Teacher training loop: loss goes down, exact resume, checkpoint format and errors, logs, the CLI."""

import json

import numpy as np
import pytest
import torch

from polar6d.cli import main as cli_main
from training.checkpoint import CheckpointError, load_checkpoint
from training.config import FinetuneConfig, resolve
from training.modalities import assemble_inputs
from training.predict import load_model
from training.trainer import Trainer, lr_at
from training.weight_average import AVERAGE

from .fixtures import make_tiny_dataset, record_states_after_each_step


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = make_tiny_dataset(tmp_path_factory.mktemp("tiny"), n_frames=4)  # 8 instances, 7-8 visible enough
    make_tiny_dataset(root, n_frames=2, seed=5, split="val")
    return root


def _cfg(**ov):
    base = {"train.batch_size": 2, "train.device": "cpu", "train.threads": 1, "model.modality": "polrgb+phyn"}
    return resolve("tiny", {**base, **ov})


def _params(model):
    return torch.cat([p.detach().flatten() for p in model.state_dict().values() if p.is_floating_point()])


def test_training_steps_reduce_the_loss_on_a_batch(data, tmp_path):
    tr = Trainer(_cfg(**{"train.max_steps": 100}), data, tmp_path / "run", progress=False)
    raw = next(iter(tr._loader(0, 0)))
    batch = assemble_inputs(raw, "polrgb+phyn", "cpu")

    def loss_now():
        tr.model.train()
        with torch.no_grad():
            out = tr.model(batch, batch["coords2d"], batch["obj_index"], batch["extent_m"])
        from training.losses import supervised_losses, total_loss

        return float(total_loss(supervised_losses(out, batch, True), tr.cfg.loss)[0])

    before = loss_now()
    for _ in range(4):
        tr.train_step(batch)
    after = loss_now()
    assert after < 0.9 * before, (before, after)


def test_schedule_warmup_cosine_and_step():
    cfg = resolve("cpu-small").optim
    assert lr_at(0, 1000, cfg) == pytest.approx(cfg.lr * 0.01)
    assert lr_at(cfg.warmup_steps, 1000, cfg) == pytest.approx(cfg.lr)
    assert lr_at(1000, 1000, cfg) == pytest.approx(0.0, abs=1e-12)
    mid = cfg.warmup_steps + (1000 - cfg.warmup_steps) // 2
    assert lr_at(mid, 1000, cfg) == pytest.approx(cfg.lr * 0.5, rel=1e-2)
    paper = resolve("paper").optim
    assert lr_at(10_000, 40_000, paper) == pytest.approx(paper.lr * 0.5)  # 1/4 of the run: first halving
    assert lr_at(39_999, 40_000, paper) == pytest.approx(paper.lr * 0.125)
    ft = FinetuneConfig()  # the fine-tuning's: warm-up 20 steps, then constant (or cosine)
    assert ft.schedule == "constant" and lr_at(0, 600, ft) == pytest.approx(ft.lr * 0.01)
    assert lr_at(20, 600, ft) == lr_at(599, 600, ft) == pytest.approx(ft.lr)
    cos = ft.model_copy(update={"schedule": "cosine"})
    assert lr_at(310, 600, cos) == pytest.approx(ft.lr * 0.5, rel=1e-2) and lr_at(600, 600, cos) == 0.0


def test_interrupted_and_resumed_equals_uninterrupted(data, tmp_path):
    cfg = _cfg(**{"train.max_steps": 6})
    full = Trainer(cfg, data, tmp_path / "full", progress=False)
    full.fit()
    assert full.steps_per_epoch < 6  # the run crosses an epoch boundary
    part = Trainer(_cfg(**{"train.max_steps": 6}), data, tmp_path / "part", stop_after=3, progress=False)
    part.fit()
    assert part.step == 3 and part.epoch_step == 3 % part.steps_per_epoch
    with pytest.raises(CheckpointError, match="--resume"):
        Trainer(_cfg(**{"train.max_steps": 6}), data, tmp_path / "part", progress=False)
    resumed = Trainer(_cfg(**{"train.max_steps": 6}), data, tmp_path / "part", resume=True, progress=False)
    assert resumed.step == 3
    resumed.fit()
    assert resumed.step == 6
    diff = (_params(full.model) - _params(resumed.model)).abs().max().item()
    assert diff <= 1e-6, diff
    # and a model that skipped the resume differs: the comparison can fail
    assert (_params(full.model) - _params(part.model)).abs().max().item() > 1e-4
    a = load_checkpoint(tmp_path / "full" / "checkpoints" / "last.pt")
    b = load_checkpoint(tmp_path / "part" / "checkpoints" / "last.pt")
    for k in a["optimizer"]["state"]:
        torch.testing.assert_close(
            a["optimizer"]["state"][k]["exp_avg"], b["optimizer"]["state"][k]["exp_avg"]
        )
    lines = [json.loads(x) for x in (tmp_path / "full" / "metrics.jsonl").read_text().splitlines()]
    train = [r for r in lines if "loss" in r]
    assert [r["step"] for r in train] == list(range(1, 7))
    for key in (
        "lr",
        "epoch",
        "samples_per_s",
        "time_data",
        "time_inputs",
        "time_compute",
        "loss_rot",
        "loss_normal",
    ):
        assert key in train[0]
    assert abs(train[0]["time_data"] + train[0]["time_inputs"] + train[0]["time_compute"] - 1) < 1e-6
    assert any("val_add_s_recall" in r for r in lines)  # the val split was scored each epoch
    assert (tmp_path / "full" / "checkpoints" / "best.pt").is_file()
    assert json.loads((tmp_path / "full" / "config.json").read_text())["model"]["num_classes"] == 2
    assert any((tmp_path / "full" / "tb").iterdir())


def test_checkpoint_is_weights_only_and_complete(data, tmp_path):
    tr = Trainer(_cfg(**{"train.max_steps": 1}), data, tmp_path / "run", progress=False)
    tr.fit()
    path = tmp_path / "run" / "checkpoints" / "last.pt"
    state = torch.load(path, weights_only=True)
    for key in ("config", "model", "optimizer", "step", "epoch", "epoch_step", "rng", "best"):
        assert key in state
    assert state["step"] == 1 and isinstance(state["rng"]["torch"], torch.Tensor)
    assert state["config"]["model"]["modality"] == "polrgb+phyn"
    assert torch.load(tmp_path / "run" / "checkpoints" / "best.pt", weights_only=True)["step"] == 1


def test_corrupt_and_mismatched_checkpoints(data, tmp_path):
    run = tmp_path / "run"
    Trainer(_cfg(**{"train.max_steps": 1}), data, run, progress=False).fit()
    last = run / "checkpoints" / "last.pt"
    with pytest.raises(CheckpointError, match=r"model\.modality.*'polrgb\+phyn'.*'rgb'"):
        Trainer(
            _cfg(**{"model.modality": "rgb", "train.max_steps": 2}), data, run, resume=True, progress=False
        )
    with pytest.raises(CheckpointError, match="preset"):
        cfg = resolve("cpu-small", {"train.device": "cpu"})
        Trainer(cfg, data, run, resume=True, progress=False)
    data_bytes = last.read_bytes()
    last.write_bytes(data_bytes[: len(data_bytes) // 2])
    with pytest.raises(CheckpointError, match=str(last).replace("\\", "/") + ".*corrupt"):
        load_checkpoint(last)
    torch.save({"model": {}}, last)
    with pytest.raises(CheckpointError, match="not a polar6d teacher checkpoint"):
        load_checkpoint(last)
    with pytest.raises(CheckpointError, match="nothing to resume"):
        Trainer(_cfg(), data, tmp_path / "empty", resume=True, progress=False)


def test_cli_pretrain_runs_resumes_and_rejects_bad_input(data, tmp_path, capsys):
    out = tmp_path / "cli"
    common = ["pretrain", "--data", str(data), "--out", str(out), "--device", "cpu", "--no-progress"]
    args = common + ["--preset", "tiny", "--batch-size", "2", "--max-steps", "2", "--modality", "rgb"]
    assert cli_main(args + ["--no-normals", "--threads", "1"]) == 0
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["model"]["modality"] == "rgb" and cfg["model"]["use_normals"] is False
    # resume with a longer run keeps the run's config (no need to repeat --modality / --no-normals)
    assert cli_main(common + ["--resume", "--max-steps", "3"]) == 0
    assert load_checkpoint(out / "checkpoints" / "last.pt")["step"] == 3
    capsys.readouterr()
    assert cli_main(common + ["--resume", "--modality", "polrgb"]) == 2
    assert "model.modality" in capsys.readouterr().err
    assert (
        cli_main(
            ["pretrain", "--data", str(tmp_path / "nope"), "--out", str(tmp_path / "x"), "--preset", "tiny"]
        )
        == 2
    )
    assert "nope" in capsys.readouterr().err and not (tmp_path / "x").exists()
    assert cli_main(common[:4] + [str(tmp_path / "y"), "--preset", "tiny", "--set", "model.stages=9"]) == 2
    assert "model.stages" in capsys.readouterr().err
    from polar6d.cli import build_parser

    text = build_parser("pretrain")._subparsers._group_actions[0].choices["pretrain"].format_help()
    assert "model.pnp_channels: channels of the Patch-PnP conv stack" in text and "--no-normals" in text


def test_non_finite_input_stops_before_the_update_and_names_the_sample(data, tmp_path):
    from training.losses import NonFiniteLossError

    tr = Trainer(_cfg(**{"train.max_steps": 10}), data, tmp_path / "run", progress=False)
    batch = assemble_inputs(next(iter(tr._loader(0, 0))), "polrgb+phyn", "cpu")
    batch["pol"][1] = float("nan")  # GroupNorm keeps samples apart: only sample 1 goes non-finite
    before = _params(tr.model).clone()
    with pytest.raises(NonFiniteLossError) as e:
        tr.train_step(batch)
    ids = (int(batch["scene_id"][1]), int(batch["im_id"][1]), int(batch["gt_id"][1]))
    assert e.value.step == 1 and e.value.samples == [ids] and e.value.term in str(e.value)
    assert torch.equal(_params(tr.model), before)


def _records(run):
    return [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]


def test_best_checkpoint_is_the_best_validation_score(data, tmp_path):
    run = tmp_path / "val"
    tr = Trainer(_cfg(**{"train.max_steps": 5, "train.val_every": 1}), data, run, progress=False)
    tr.fit()
    val = [r for r in _records(run) if "val_add_s_recall" in r]
    assert [r["step"] for r in val] == [1, 2, 3, 4, 5]
    scores = [(r["val_add_s_recall"], -r["val_add_s_mean_m"]) for r in val]
    assert len(set(scores)) > 1  # the choice is not trivial
    want = val[scores.index(max(scores))]  # first of the best: later ties do not replace it
    best = load_checkpoint(run / "checkpoints" / "best.pt")
    assert best["step"] == want["step"]
    assert best["best"] == pytest.approx([want["val_add_s_recall"], -want["val_add_s_mean_m"]])


def test_best_checkpoint_without_val_is_the_best_running_mean_loss(data, tmp_path):
    run = tmp_path / "noval"
    cfg = _cfg(**{"train.max_steps": 8, "train.val_every": 1, "train.val_split": "none"})
    tr = Trainer(cfg, data, run, progress=False)
    assert tr.val_set is None
    tr.loss_window = 3
    tr.fit()
    losses = [r["loss"] for r in _records(run) if "loss" in r]
    assert len(losses) == 8 and not any("val_add_s_recall" in r for r in _records(run))
    running = [np.mean(losses[max(0, k - 2) : k + 1]) for k in range(8)]  # the last 3 steps
    want = int(np.argmin(running)) + 1
    best = load_checkpoint(run / "checkpoints" / "best.pt")
    assert best["step"] == want and best["best"] == pytest.approx([-running[want - 1]], rel=1e-5)
    # saved and restored with the run, so a resumed run keeps choosing by the same window
    assert load_checkpoint(run / "checkpoints" / "last.pt")["recent_losses"] == pytest.approx(losses[-3:])


def test_objects_subset_and_gradient_norms_are_logged(data, tmp_path, capsys):
    out = tmp_path / "one"
    common = ["pretrain", "--data", str(data), "--out", str(out), "--device", "cpu", "--no-progress"]
    args = common + ["--preset", "tiny", "--batch-size", "2", "--max-steps", "2", "--threads", "1"]
    # end to end, so that the pose terms reach the decoder (tiny, like cpu-small, detaches the PnP input)
    assert cli_main(args + ["--objects", "1", "--set", "model.pnp_input_grad=1.0"]) == 0
    ckpt = load_checkpoint(out / "checkpoints" / "last.pt")
    assert ckpt["obj_ids"] == [1] and ckpt["config"]["model"]["num_classes"] == 1
    assert ckpt["config"]["train"]["objects"] == [1]
    assert ckpt["model"]["pnp.site_mean"].shape == (1, 3)
    rec = [r for r in _records(out) if "loss" in r][-1]
    for k in (
        "grad_pnp_rot",
        "grad_pnp_center",
        "grad_pnp_z",
        "grad_dec_xyz",
        "grad_dec_rot",
        "grad_dec_mask",
    ):
        assert rec[k] > 0, k
    assert "grad_pnp_xyz" not in rec  # L_xyz does not reach Patch-PnP
    detached = tmp_path / "detached"
    assert cli_main([*common[:4], str(detached), *common[5:], *args[len(common) :], "--objects", "1"]) == 0
    rec = [r for r in _records(detached) if "loss" in r][-1]
    assert rec["grad_pnp_rot"] > 0 and rec["grad_dec_xyz"] > 0 and "grad_dec_rot" not in rec
    tr = Trainer(_cfg(**{"train.max_steps": 1, "train.objects": [2]}), data, tmp_path / "two", progress=False)
    assert {s.obj_id for s in tr.train_set.samples} == {2} and tr.obj_ids == [2]
    assert {s.obj_id for s in tr.val_set.samples} == {2}
    # the head's SITE offset starts at the class's mean target (test-time ROIs: DZI is zero-mean)
    from training.data import PoseDataset

    fixed = PoseDataset(data, "train", input_res=32, output_res=8, train=False, obj_ids=[2])
    site = np.stack([fixed[i]["site"] for i in range(len(fixed))])
    np.testing.assert_allclose(tr.model.pnp.site_mean[0].numpy(), site.mean(0), atol=1e-6)
    capsys.readouterr()
    assert cli_main(common[:4] + [str(tmp_path / "bad"), "--preset", "tiny", "--objects", "7"]) == 2
    assert "7" in capsys.readouterr().err and not (tmp_path / "bad" / "checkpoints").exists()
    assert cli_main(common + ["--resume", "--objects", "2"]) == 2
    assert "objects" in capsys.readouterr().err


def test_rerunning_a_finished_run_keeps_its_best_checkpoint(data, tmp_path):
    # val every 2 steps of 5: steps 2, 4 and the final step 5 compete for best.pt
    cfg = _cfg(**{"train.max_steps": 5, "train.val_every": 2})
    Trainer(cfg, data, tmp_path / "run", progress=False).fit()
    ckpts = tmp_path / "run" / "checkpoints"
    best = (ckpts / "best.pt").read_bytes()
    assert load_checkpoint(ckpts / "last.pt")["validated_step"] == 5
    recs = map(json.loads, (tmp_path / "run" / "metrics.jsonl").read_text().splitlines())
    val_steps = [r["step"] for r in recs if "val_add_s_recall" in r]
    assert val_steps == [2, 4, 5], val_steps
    assert load_checkpoint(ckpts / "best.pt")["step"] in (2, 4, 5)
    again = Trainer(_cfg(**{"train.max_steps": 5, "train.val_every": 2}), data, tmp_path / "run", resume=True)
    again.progress = False
    again.fit()
    assert again.step == 5 and (ckpts / "best.pt").read_bytes() == best


def test_average_last_is_the_mean_of_the_final_steps_and_survives_a_resume(data, tmp_path):
    """train.average_last: checkpoints/average.pt holds the uniform mean of the models after the
    final steps (recorded here after each real step) and loads as a model; last.pt stays the last
    step; a run interrupted inside the averaged steps and resumed writes the same average;
    average_last = 0 writes none."""
    cfg = _cfg(**{"train.max_steps": 6, "train.average_last": 0.5})
    tr = Trainer(cfg, data, tmp_path / "a", progress=False)
    after = record_states_after_each_step(tr, tr.model)
    summary = tr.fit()
    assert len(after) == 6 and tr.average.n == 3
    assert summary["average"] == tmp_path / "a" / "checkpoints" / AVERAGE
    average = load_checkpoint(summary["average"])["model"]
    last = load_checkpoint(tmp_path / "a" / "checkpoints" / "last.pt")["model"]
    moved = 0
    for n, v in average.items():
        torch.testing.assert_close(last[n], after[5][n], rtol=0, atol=0)
        if v.is_floating_point():
            torch.testing.assert_close(v, (after[3][n] + after[4][n] + after[5][n]) / 3)
            moved += int(not torch.equal(v, last[n]))
    assert moved > 0  # the mean is not the last step
    model = load_model(summary["average"], torch.device("cpu"))[0]
    torch.testing.assert_close(_params(model), torch.cat([v.flatten() for v in average.values()
                                                          if v.is_floating_point()]))  # fmt: skip

    Trainer(cfg, data, tmp_path / "b", stop_after=4, progress=False).fit()  # one averaged step in
    assert load_checkpoint(tmp_path / "b" / "checkpoints" / "last.pt")["n_averaged"] == 1
    assert not (tmp_path / "b" / "checkpoints" / AVERAGE).exists()  # unfinished: no average yet
    resumed = Trainer(cfg, data, tmp_path / "b", resume=True, progress=False).fit()
    for n, v in load_checkpoint(resumed["average"])["model"].items():
        torch.testing.assert_close(v, average[n], rtol=0, atol=1e-6)

    summary = Trainer(_cfg(**{"train.max_steps": 2}), data, tmp_path / "c", progress=False).fit()
    assert summary["average"] is None and not (tmp_path / "c" / "checkpoints" / AVERAGE).exists()
