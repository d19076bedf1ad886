"""Patch-PnP refit (``train.head_refit_steps``): the stage learns, resumes exactly, and best.pt follows
the val score; the masked head's checkpoint predicts through ``load_model``."""

import pytest
import torch

from training.checkpoint import CheckpointError, check_compatible, load_checkpoint
from training.config import ConfigError, from_dict, resolve, to_dict
from training.head_refit import head_inputs, new_head
from training.losses import supervised_losses, total_loss
from training.modalities import assemble_inputs
from training.models.heads import BOX_FEATURES, batch_box_features, roi_box_features
from training.models.teacher import pnp_input
from training.predict import load_model
from training.trainer import Trainer

from .fixtures import make_tiny_dataset

MAIN_STEPS, REFIT_STEPS = 4, 40


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = make_tiny_dataset(tmp_path_factory.mktemp("tiny"), n_frames=4)
    make_tiny_dataset(root, n_frames=2, seed=5, split="val")
    return root


def _cfg(**ov):
    base = {
        "train.batch_size": 2, "train.device": "cpu", "train.threads": 1, "model.modality": "polrgb",
        "train.max_steps": MAIN_STEPS, "train.head_refit_steps": REFIT_STEPS, "train.head_refit_batch": 4,
        "train.head_refit_draws": 2, "train.ckpt_every": 7,
    }  # fmt: skip
    return resolve("tiny", {**base, **ov})


@pytest.fixture(scope="module")
def full_run(data, tmp_path_factory):
    run = tmp_path_factory.mktemp("full") / "run"
    Trainer(_cfg(), data, run, progress=False).fit()
    return run


def _head_params(state: dict) -> torch.Tensor:
    head = [v.flatten() for k, v in state.items() if k.startswith("pnp.") and v.is_floating_point()]
    return torch.cat(head)


def test_refit_lowers_the_pose_loss_on_its_cached_maps(full_run):
    ck = full_run / "checkpoints"
    maps = torch.load(ck / "refit_maps.pt", weights_only=True)
    assert int(maps.pop("from_step")) == load_checkpoint(ck / "refit.pt")["refit_from_step"]
    assert int(maps.pop("draws")) == 2
    n_train = len(maps["obj_id"]) // 2  # two DZI draws of each crop, of different ROIs
    assert not torch.equal(maps["coords2d"][:n_train], maps["coords2d"][n_train:])
    refit = load_checkpoint(ck / "refit.pt")
    cfg = from_dict(refit["config"])
    x = head_inputs(maps, "pred_masked", cfg.model.use_normals)
    assert x.shape[1] == 3 + 2 + 3 + 1  # xyz, coords2d, normals, mask

    box = batch_box_features(maps)

    def loss_of(head):
        with torch.no_grad():
            rot6d, site = head.eval()(x, maps["obj_index"], box)
        terms = supervised_losses({"rot6d": rot6d, "site": site}, maps, use_normals=False)
        return float(total_loss(terms, cfg.loss)[0])

    fresh = new_head(cfg.model, x.shape[1], refit["model"]["pnp.site_mean"], cfg.train.seed, BOX_FEATURES)
    trained = new_head(cfg.model, x.shape[1], refit["model"]["pnp.site_mean"], cfg.train.seed, BOX_FEATURES)
    trained.load_state_dict({k[4:]: v for k, v in refit["model"].items() if k.startswith("pnp.")})
    before, after = loss_of(fresh), loss_of(trained)
    assert after < 0.85 * before, (before, after)  # 40 steps x 4 crops: 0.86 -> 0.68 measured


def test_refitted_checkpoint_is_masked_and_predicts(full_run, data):
    ck = full_run / "checkpoints"
    refit = load_checkpoint(ck / "refit.pt")
    assert refit["config"]["model"]["pnp_masked"] is True
    assert 1 <= refit["refit_from_step"] <= MAIN_STEPS  # the step of the best.pt it refitted
    assert load_checkpoint(ck / "last.pt")["config"]["model"]["pnp_masked"] is False  # the schedule's state
    model, cfg, _ = load_model(ck / "refit.pt", torch.device("cpu"))
    assert model.pnp.convs[0].in_channels == 9  # xyz, coords2d, normals, mask
    from training.data import PoseDataset, collate

    m = cfg.model
    ds = PoseDataset(data, "val", modality=m.modality, input_res=m.input_size, output_res=m.output_size)
    b = assemble_inputs(collate([ds[0], ds[1]]), m.modality)
    with torch.no_grad():
        out = model(b, b["coords2d"], b["obj_index"], b["extent_m"])
    assert out["rot6d"].shape == (2, 6) and torch.isfinite(out["site"]).all()
    assert cfg.model.pnp_box and model.pnp.box_features == BOX_FEATURES
    # the head reads the mask and the box: changing either changes the pose
    with torch.no_grad():
        x = pnp_input(out["nocs"], b["extent_m"], b["coords2d"], out["normals"], out["mask"])
        box = roi_box_features(b["box_xywh"], b["roi_center_px"], b["roi_size_px"])
        rot6d, site = model.pnp(x, b["obj_index"], box)
        torch.testing.assert_close(rot6d, out["rot6d"])  # what forward fed it
        assert not torch.allclose(model.pnp(x * 0, b["obj_index"], box)[0], rot6d)
        assert not torch.allclose(model.pnp(x, b["obj_index"], box * 1.1)[1], site)
    with pytest.raises(ValueError, match="6 box features"):
        model.pnp(x, b["obj_index"])


def test_roi_box_features_closed_form():
    centre, side = torch.tensor([[100.0, 50.0]]), torch.tensor([40.0])
    whole = torch.tensor([[80.0, 30.0, 40.0, 40.0]])  # the ROI itself
    torch.testing.assert_close(roi_box_features(whole, centre, side), torch.tensor([[0.0, 0, 1, 1, 0, 0]]))
    half = torch.tensor([[90.0, 40.0, 20.0, 10.0]])  # centred, half as wide, a quarter as high
    ln = torch.log(torch.tensor([0.5, 0.25]))
    want = torch.tensor([[0.25, 0.25, 0.75, 0.5, ln[0], ln[1]]])
    torch.testing.assert_close(roi_box_features(half, centre, side), want)


def test_best_is_the_refit_only_when_val_scores_it_higher(full_run):
    ck = full_run / "checkpoints"
    refit, best, last = (load_checkpoint(ck / f) for f in ("refit.pt", "best.pt", "last.pt"))
    took = list(refit["refit_score"]) > list(last["best"])
    assert best["config"]["model"]["pnp_masked"] is took
    assert best.get("refit_from_step") == (refit["refit_from_step"] if took else None)


def test_without_val_best_is_the_refit(data, tmp_path):
    """Also without a normals head (Table 1's NOCS-only rows): the refitted head reads xyz, coords2d
    and the mask only, and its checkpoint loads and runs."""
    run = tmp_path / "noval"
    ov = {"train.val_split": "none", "train.head_refit_steps": 3, "model.use_normals": False}
    Trainer(_cfg(**ov), data, run, progress=False).fit()
    best = load_checkpoint(run / "checkpoints" / "best.pt")
    assert best["config"]["model"]["pnp_masked"] is True and best["refit_score"] is None
    model, cfg, _ = load_model(run / "checkpoints" / "best.pt", torch.device("cpu"))
    assert model.pnp.convs[0].in_channels == 3 + 2 + 1
    from training.data import PoseDataset, collate

    m = cfg.model
    ds = PoseDataset(data, "val", modality=m.modality, input_res=m.input_size, output_res=m.output_size)
    b = assemble_inputs(collate([ds[0]]), m.modality)
    with torch.no_grad():
        assert torch.isfinite(model(b, b["coords2d"], b["obj_index"], b["extent_m"])["rot6d"]).all()


def test_interrupted_refit_resumes_to_the_same_head(data, full_run, tmp_path):
    run = tmp_path / "part"
    part = Trainer(_cfg(), data, run, stop_after=MAIN_STEPS + 17, progress=False)  # mid-refit
    part.fit()
    ck = run / "checkpoints"
    assert not (ck / "refit.pt").exists()
    assert torch.load(ck / "refit_last.pt", weights_only=True)["step"] == 17
    Trainer(_cfg(), data, run, resume=True, progress=False).fit()
    a = load_checkpoint(full_run / "checkpoints" / "refit.pt")["model"]
    b = load_checkpoint(ck / "refit.pt")["model"]
    assert (_head_params(a) - _head_params(b)).abs().max().item() <= 1e-6
    # the comparison can fail: a refit that restarted its generator would not match
    other = Trainer(_cfg(**{"train.seed": 1}), data, tmp_path / "seed1", progress=False)
    other.fit()
    c = load_checkpoint(tmp_path / "seed1" / "checkpoints" / "refit.pt")["model"]
    assert (_head_params(a) - _head_params(c)).abs().max().item() > 1e-4
    # rerunning a finished run changes nothing
    before = load_checkpoint(ck / "best.pt")["model"]
    Trainer(_cfg(), data, run, resume=True, progress=False).fit()
    after = load_checkpoint(ck / "best.pt")["model"]
    assert all(torch.equal(before[k], after[k]) for k in before)
    # other refit settings refit the schedule's own best.pt (kept as schedule_best.pt), not the refit
    schedule = load_checkpoint(ck / "schedule_best.pt")
    assert schedule["config"]["model"]["pnp_masked"] is False
    Trainer(_cfg(**{"train.head_refit_steps": 5}), data, run, resume=True, progress=False).fit()
    again = load_checkpoint(ck / "refit.pt")
    assert again["refit_settings"][1] == 5 and again["refit_from_step"] == schedule["step"]


def test_refit_needs_a_teacher_and_old_checkpoints_stay_compatible():
    with pytest.raises(ConfigError, match="train.head_refit_steps"):
        resolve("student-cpu", {"train.head_refit_steps": 10})
    cfg = to_dict(resolve("cpu-small"))
    old = {**cfg, "model": {k: v for k, v in cfg["model"].items() if k != "pnp_masked"}}
    check_compatible("old.pt", old, cfg)  # written before the key existed: unmasked
    masked = {**cfg, "model": {**cfg["model"], "pnp_masked": True}}
    with pytest.raises(CheckpointError, match="pnp_masked"):
        check_compatible("new.pt", masked, cfg)
