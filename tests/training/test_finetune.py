"""polar6d finetune end to end on a tiny dataset whose label files are deleted: it trains, resumes, writes
a student checkpoint predict reads, and refuses bad inputs with one line and nothing written."""

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch
from torch.nn import functional as F

from eval.results import read_bop_results, roi_npz_path
from polar6d.cli import main as cli_main
from training import selfsup
from training.checkpoint import load_checkpoint
from training.config import FinetuneConfig, resolve
from training.data import PoseDataset, build_loader
from training.finetune import AVERAGE, BOX_SEARCH, Finetuner
from training.modalities import assemble_inputs
from training.predict import predict
from training.trainer import Trainer

from .fixtures import gt_detections, make_tiny_dataset, record_states_after_each_step

pytestmark = pytest.mark.usefixtures("one_torch_thread")

LABELS = ("scene_gt.json", "scene_gt_info.json", "mask", "mask_visib", "depth", "normal", "nocs")
STUDENT = {"model.kind": "student", "model.use_normals": False, "model.student_channels": [8, 16]}
BASE = {"train.batch_size": 2, "train.max_steps": 2, "train.device": "cpu", "train.threads": 1}


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """(captures without labels, detections JSON, teacher ckpt, student ckpt)."""
    tmp = tmp_path_factory.mktemp("ft")
    root = make_tiny_dataset(tmp / "data", n_frames=3)
    Trainer(resolve("tiny", BASE), root, tmp / "teacher", progress=False).fit()
    Trainer(resolve("tiny", {**BASE, **STUDENT}), root, tmp / "student", progress=False).fit()
    dets = tmp / "dets.json"
    dets.write_text(json.dumps(gt_detections(root, "train", score=0.9)))
    captures = tmp / "captures"
    shutil.copytree(root, captures)
    for scene in (captures / "train").iterdir():
        for name in LABELS:
            p = scene / name
            shutil.rmtree(p) if p.is_dir() else p.unlink()
    return captures, dets, tmp / "teacher/checkpoints/best.pt", tmp / "student/checkpoints/best.pt"


def _args(setup, out, *extra):
    captures, dets, teacher, student = setup
    return [
        "finetune", "--teacher", str(teacher), "--student", str(student), "--data", str(captures),
        "--split", "train", "--detections", str(dets), "--out", str(out), "--no-progress", *extra,
    ]  # fmt: skip


def test_finetune_on_captures_without_labels_trains_resumes_and_predicts(setup, tmp_path):
    captures, dets, teacher, student = setup
    out = tmp_path / "ft"
    assert cli_main(_args(setup, out, "--steps", "2", "--set", "finetune.batch_size=2")) == 0
    ckpt = load_checkpoint(out / "checkpoints" / "best.pt")
    assert ckpt["step"] == 2 and ckpt["config"]["model"]["kind"] == "student"
    assert ckpt["finetune"]["steps"] == 2
    recs = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    last = recs[-1]
    for term in ("loss_pseudo", "loss_mask", "loss_physics"):
        assert np.isfinite(last[term]), last
    assert 0.0 <= recs[0]["lambda1_mean"] <= 1.0
    assert (out / "pseudo_labels.pt").is_file() and (out / "tb").is_dir()
    # resume continues the step count with the run's settings
    assert cli_main(_args(setup, out, "--steps", "3", "--resume")) == 0
    assert load_checkpoint(out / "checkpoints" / "last.pt")["step"] == 3
    # the fine-tuned student predicts on the label-free captures (CSV only)
    res = tmp_path / "res.csv"
    pred = ["predict", "--checkpoint", str(out / "checkpoints" / "best.pt"), "--data", str(captures)]
    assert (
        cli_main(pred + ["--split", "train", "--detections", str(dets), "--out", str(res), "--no-progress"])
        == 0
    )
    assert len(read_bop_results(res)) == len(json.loads(dets.read_text()))
    assert not roi_npz_path(res).exists()


def test_pseudo_labels_and_the_physics_term_points_to_the_true_pose(setup, tmp_path):
    """Pseudo labels have their documented shapes and ranges; on the tiny dataset (DoLP = the diffuse
    DoP of the true normals, exactly) L_physics of normals rendered at the true pose is lower than at
    the pose turned by 5 degrees or moved by 10 mm, for every instance."""
    captures, dets, teacher, student = setup
    cfg = FinetuneConfig(steps=1, batch_size=2, device="cpu")
    ft = Finetuner(teacher, student, captures, "train", dets, tmp_path / "r", cfg, progress=False)
    assert len(ft.ds) == len(json.loads(dets.read_text()))
    assert all(r.gt_id == -1 for r in ft.ds.samples)  # no label was read to match them
    pl = ft.pseudo_labels()
    N, r = len(ft.ds), ft.res
    assert pl["R"].shape == (N, 3, 3) and pl["mask"].shape == (N, r, r) and pl["keep"].dtype == torch.bool
    assert torch.all((pl["lambda1"] >= 0) & (pl["lambda1"] <= 1))

    labelled = PoseDataset(captures.parent / "data", "train", input_res=r, output_res=r // 4, train=False)
    batch = assemble_inputs(next(iter(build_loader(labelled, len(labelled), shuffle=False, seed=0, epoch=0))),
                            "polrgb+phyn", "cpu")  # fmt: skip
    R, t = batch["R_cam_obj"].double(), batch["t_cam_obj_m"].double()
    turn = torch.tensor(
        [[1, 0, 0], [0, np.cos(0.0873), -np.sin(0.0873)], [0, np.sin(0.0873), np.cos(0.0873)]]
    )

    def physics(R_, t_):
        _, normals, interior = ft._render(R_, t_, batch["K_crop"], batch["obj_id"], seed=0)
        visible = F.interpolate(batch["mask_visib"], size=(r, r), mode="nearest")[:, 0] > 0
        use = interior & visible & (batch["valid_in"][:, 0] > 0)
        return selfsup.physics_dop(batch["dolp"][:, 0], normals, batch["K_crop"], batch["prior_eta"], use)

    at_gt = physics(R, t)
    assert torch.all(at_gt < 0.02), at_gt
    for R_, t_ in ((R @ turn.double(), t), (R, t + torch.tensor([0.0, 0.01, 0.0], dtype=torch.float64))):
        assert torch.all(physics(R_, t_) > at_gt)


@pytest.mark.parametrize("rotation", ["net", "aolp"])
def test_box_pseudo_translation_is_predicts_and_rebuilds_the_cache(setup, tmp_path, rotation):
    """finetune.pseudo_translation=box (with pseudo_rotation net or aolp): the pseudo poses are predict
    --translation box --rotation ROT's on the same crops, and a cache made with another setting is not
    reused."""
    captures, dets, teacher, student = setup
    run = tmp_path / "r"
    cfg = FinetuneConfig(steps=1, batch_size=2, device="cpu", pseudo_box_search=False)  # predict's crops
    site = Finetuner(teacher, student, captures, "train", dets, run, cfg, progress=False).pseudo_labels()
    update = {"pseudo_translation": "box", "pseudo_rotation": rotation, "pseudo_template_min_score": -1.0}
    cfg_box = cfg.model_copy(update=update)  # -1: every crop's rotation a candidate's (tiny teacher)
    ft = Finetuner(teacher, student, captures, "train", dets, run, cfg_box, progress=False)
    box = ft.pseudo_labels()
    assert not torch.allclose(site["t_m"], box["t_m"])  # the site cache was not taken
    out, report = tmp_path / "p.csv", {}
    predict(teacher, captures, "train", out, detections=dets, labels=False, translation="box", progress=False,
            rotation=rotation, min_score=cfg.min_score, best_per_object=cfg.best_per_object,
            template_min_score=-1.0, report=report)  # fmt: skip
    if rotation == "aolp":
        assert report["rotation"]["template"] > 0  # some pseudo rotations are the bank's views
    by_key = {(e.scene_id, e.im_id, e.obj_id): e for e in read_bop_results(out)}
    assert len(by_key) == len(ft.ds)
    for i, ref in enumerate(ft.ds.samples):
        e = by_key[(ref.scene_id, ref.im_id, ref.obj_id)]
        np.testing.assert_allclose(box["t_m"][i].double().numpy() * 1e3, e.t_mm, atol=1e-3)
        np.testing.assert_allclose(box["R"][i].double().numpy(), e.R, atol=1e-5)


def test_box_search_keeps_the_pose_of_the_most_self_consistent_crop(setup, tmp_path):
    """finetune.pseudo_box_search: each pseudo pose is predict's pose on one of the seven moved boxes
    (scaled 0.85 / 1.15, shifted +-10 % of w or h; predict the independent reference), the one whose
    self-consistency IoU is highest; the mask and normal targets stay the detection crop's, and a
    cache made without the search is rebuilt."""
    captures, dets, teacher, student = setup
    run = tmp_path / "r"
    cfg = FinetuneConfig(steps=1, batch_size=2, device="cpu", pseudo_box_search=False)
    own = Finetuner(teacher, student, captures, "train", dets, run, cfg, progress=False).pseudo_labels()
    search = cfg.model_copy(update={"pseudo_box_search": True})
    ft = Finetuner(teacher, student, captures, "train", dets, run, search, progress=False)
    found = ft.pseudo_labels()
    torch.testing.assert_close(found["mask"], own["mask"])
    torch.testing.assert_close(found["normals"], own["normals"])
    assert torch.all(found["iou"] >= own["iou"])  # the detection's own crop is one of the seven

    per_crop = []  # (N, 3, 3) rotations predict writes for the boxes moved by each BOX_SEARCH entry
    for k, (scale, sx, sy) in enumerate(BOX_SEARCH):
        moved = []
        for d in json.loads(dets.read_text()):
            xy, wh = np.array(d["bbox"][:2]), np.array(d["bbox"][2:])
            c = xy + wh * 0.5 + wh * [sx, sy]
            wh = wh * scale
            moved.append({**d, "bbox": [*(c - wh / 2).tolist(), *wh.tolist()]})
        (tmp_path / f"d{k}.json").write_text(json.dumps(moved))
        predict(teacher, captures, "train", tmp_path / f"p{k}.csv", detections=tmp_path / f"d{k}.json",
                labels=False, progress=False, min_score=cfg.min_score,
                best_per_object=cfg.best_per_object)  # fmt: skip
        by_key = {(e.scene_id, e.im_id, e.obj_id): e for e in read_bop_results(tmp_path / f"p{k}.csv")}
        per_crop.append([by_key[(r.scene_id, r.im_id, r.obj_id)] for r in ft.ds.samples])
    chosen = []
    for i in range(len(ft.ds)):
        dists = [np.abs(found["R"][i].double().numpy() - crop[i].R).max() for crop in per_crop]
        k = int(np.argmin(dists))
        assert dists[k] < 1e-5, dists  # the pose is predict's at one of the crops
        np.testing.assert_allclose(found["t_m"][i].double().numpy() * 1e3, per_crop[k][i].t_mm, atol=1e-3)
        chosen.append(k)
        if k != 0:  # chosen over the detection's crop only for a strictly higher IoU
            assert found["iou"][i] > own["iou"][i]
    assert any(k != 0 for k in chosen)  # on this fixture a moved crop explains the teacher's mask better


def test_cached_pseudo_labels_take_lambda1_from_this_runs_mapping(setup, tmp_path):
    """The cache keeps the self-consistency IoU; lambda_1 is mapped again with the reading run's
    iou_lo / iou_hi, so a changed mapping never trains on the old weights."""
    captures, dets, teacher, student = setup
    run = tmp_path / "r"
    cfg = FinetuneConfig(steps=1, batch_size=2, device="cpu")
    first = Finetuner(teacher, student, captures, "train", dets, run, cfg, progress=False).pseudo_labels()
    soft = cfg.model_copy(update={"iou_lo": 0.0, "iou_hi": 0.01})
    again = Finetuner(teacher, student, captures, "train", dets, run, soft, progress=False).pseudo_labels()
    torch.testing.assert_close(again["iou"], first["iou"])  # the cache was read, not rebuilt
    expect = ((first["iou"] - 0.0) / 0.01).clamp(0, 1)
    torch.testing.assert_close(again["lambda1"], expect)
    assert (first["iou"] > 0.01).any() and not torch.equal(again["lambda1"], first["lambda1"])


@pytest.mark.parametrize(
    "case", ["student_is_teacher", "bad_detections", "raw_without_sensor", "no_mesh", "teacher_other_objects"]
)
def test_finetune_bad_inputs_one_line_exit_2_nothing_written(setup, tmp_path, capsys, case):
    captures, dets, teacher, student = setup
    out = tmp_path / "out"
    args = _args(setup, out)
    named = None
    if case == "student_is_teacher":
        args[args.index("--student") + 1] = str(teacher)
        named = str(teacher)
    elif case == "bad_detections":
        bad = tmp_path / "bad.json"
        bad.write_text(json.dumps([{"scene_id": 7, "image_id": 0, "category_id": 1, "bbox": [1, 1, 5, 5]}]))
        args[args.index("--detections") + 1] = str(bad)
        named = str(bad)
    elif case == "raw_without_sensor":
        args += ["--source", "raw"]
        named = "sensor camera"
    elif case in ("no_mesh", "teacher_other_objects"):
        copy = tmp_path / "caps"
        shutil.copytree(captures, copy)
        args[args.index("--data") + 1] = str(copy)
        if case == "no_mesh":
            (copy / "models" / "obj_000002.ply").unlink()
            named = "obj_000002.ply"
        else:  # captures of objects 1 and 3 only: the teacher also knows 2
            info_path = copy / "models" / "models_info.json"
            info = json.loads(info_path.read_text())
            del info["2"]
            info_path.write_text(json.dumps(info))
            named = str(teacher)
    capsys.readouterr()
    assert cli_main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and named in err[0], err
    assert not out.exists()


def test_ema_teacher_targets_and_update(setup, tmp_path):
    """With an EMA teacher the pseudo-pose targets are the averaged student's poses: at the first step
    it equals the student, so L_pseudo is 0; after it, EMA = d * before + (1 - d) * student."""
    captures, dets, teacher, student = setup
    cfg = FinetuneConfig(steps=1, batch_size=2, ema_decay=0.5, w_physics=0.0, device="cpu")  # mask moves it
    ft = Finetuner(teacher, student, captures, "train", dets, tmp_path / "r", cfg, progress=False)
    before = {k: v.clone() for k, v in ft.ema.state_dict().items()}
    summary = ft.fit()
    assert summary["last"]["loss_pseudo"] == pytest.approx(0.0, abs=1e-9)
    after, now = ft.ema.state_dict(), ft.student.state_dict()
    moved = 0
    for k, v in after.items():
        if v.is_floating_point():
            torch.testing.assert_close(v, 0.5 * before[k] + 0.5 * now[k])
            moved += int(not torch.equal(v, before[k]))
    assert moved > 0
    assert "ema" in load_checkpoint(tmp_path / "r" / "checkpoints" / "last.pt")


def test_mask_coverage_by_hand():
    keep = torch.ones(2, 4, 4, dtype=torch.bool)
    rendered = torch.zeros(2, 4, 4, dtype=torch.bool)
    rendered[0, :2] = True  # 8 pixels
    teacher = torch.zeros(2, 4, 4, dtype=torch.bool)
    teacher[0, 0, :2] = teacher[1, 0, 0] = True  # 2 of them; sample 1 renders nothing
    np.testing.assert_allclose(selfsup.mask_coverage(teacher, rendered, keep).numpy(), [0.25, 0.0])
    keep[0, 1] = False  # only the first row counts: 2 / 4
    assert float(selfsup.mask_coverage(teacher, rendered, keep)[0]) == 0.5


def test_mask_term_skips_a_sample_whose_teacher_mask_is_empty(setup, tmp_path):
    """A teacher mask that misses its own pose's silhouette (here: emptied) is no mask target under
    finetune.geo_min_cover, while the other samples keep theirs; with geo_min_cover = 0 it counts and
    pulls the student's silhouette towards nothing."""
    captures, dets, teacher, student = setup
    cfg = FinetuneConfig(steps=1, batch_size=2, device="cpu", w_physics=0.0, w_pseudo=0.0)
    ft = Finetuner(teacher, student, captures, "train", dets, tmp_path / "r", cfg, progress=False)
    pl_all = ft.pseudo_labels()
    assert pl_all["cover"].shape == (len(ft.ds),)
    raw = next(iter(build_loader(ft.ds, len(ft.ds), shuffle=False, seed=0, epoch=0)))
    batch = assemble_inputs(raw, ft.scfg.model.modality, "cpu")
    pl = {k: v[batch["index"].long()] for k, v in pl_all.items()}
    pl["mask"] = pl["mask"].clone()
    pl["mask"][0] = 0.0
    pl["cover"] = torch.ones(len(pl["mask"]))
    pl["cover"][0] = 0.0  # an empty teacher mask covers nothing (test_mask_coverage_by_hand)
    guarded = ft.losses(batch, pl, seed=0)["mask"].detach()
    assert guarded[0].item() == 0.0 and torch.all(guarded[1:] > 0)
    ft.cfg = cfg.model_copy(update={"geo_min_cover": 0.0})
    assert ft.losses(batch, pl, seed=0)["mask"][0].item() > 0.0


@pytest.mark.parametrize("policy", [None, "ACTIVE"])
def test_finetune_makes_torchs_openmp_workers_passive_unless_told(tmp_path, policy):
    """`polar6d finetune` starts torch with OMP_WAIT_POLICY=PASSIVE (spinning OpenMP workers starve
    Dr.Jit's pool when another process shares the cores) and keeps a policy the caller set. libgomp
    prints the policy it took (OMP_DISPLAY_ENV) when torch loads it; the run then stops at the missing
    teacher, writing nothing."""
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    env.update({"OMP_DISPLAY_ENV": "TRUE", **({"OMP_WAIT_POLICY": policy} if policy else {})})
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "polar6d", "finetune", "--teacher", str(tmp_path / "none.pt"),
           "--student", str(tmp_path / "s.pt"), "--data", str(tmp_path),
           "--detections", str(tmp_path / "d.json"), "--out", str(out)]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 2 and "--teacher file not found" in proc.stderr, proc.stderr
    assert f"OMP_WAIT_POLICY = '{policy or 'PASSIVE'}'" in proc.stderr, proc.stderr
    assert not out.exists()


def test_finetune_threads_limit_torch_and_the_renderer(setup, tmp_path):
    """finetune.threads sets the thread count of both pools a step uses: torch's and Dr.Jit's."""
    import drjit as dr

    captures, dets, teacher, student = setup
    before = torch.get_num_threads(), dr.thread_count()
    n = max(before) + 1  # neither pool's count now
    try:
        cfg = FinetuneConfig(steps=1, batch_size=2, device="cpu", threads=n)
        Finetuner(teacher, student, captures, "train", dets, tmp_path / "r", cfg, progress=False)
        assert torch.get_num_threads() == n and dr.thread_count() == n
    finally:
        torch.set_num_threads(before[0])
        dr.set_thread_count(before[1])


def test_average_last_is_the_mean_of_the_final_students_and_survives_a_resume(setup, tmp_path):
    """finetune.average_last: average.pt holds the uniform mean of the students after the run's final
    steps (recorded here after each real step), best.pt and last.pt the last student; a run interrupted
    inside the averaged steps and resumed writes the same average.pt as the run without the
    interruption; average_last = 0 writes none."""
    captures, dets, teacher, student = setup
    cfg = FinetuneConfig(steps=4, batch_size=2, average_last=0.5, device="cpu")
    ft = Finetuner(teacher, student, captures, "train", dets, tmp_path / "a", cfg, progress=False)
    after = record_states_after_each_step(ft, ft.student)
    ft.fit()
    assert len(after) == 4 and ft.average.n == 2
    average = load_checkpoint(tmp_path / "a" / "checkpoints" / AVERAGE)["model"]
    moved = 0
    for name in ("best.pt", "last.pt"):
        last = load_checkpoint(tmp_path / "a" / "checkpoints" / name)["model"]
        for n, v in average.items():
            torch.testing.assert_close(last[n], after[3][n], rtol=0, atol=0)
            if v.is_floating_point():
                torch.testing.assert_close(v, (after[2][n] + after[3][n]) / 2)
                moved += int(not torch.equal(v, last[n]))
    assert moved > 0  # the mean is not the last student

    # interrupted after step 3 (the first averaged one), then resumed
    ft = Finetuner(teacher, student, captures, "train", dets, tmp_path / "b", cfg, progress=False)
    step = ft.train_step

    def interrupted(*a, **k):
        out = step(*a, **k)
        if ft.step == 3:
            raise KeyboardInterrupt
        return out

    ft.train_step = interrupted
    with pytest.raises(KeyboardInterrupt):
        ft.fit()
    assert load_checkpoint(tmp_path / "b" / "checkpoints" / "last.pt")["n_averaged"] == 1
    summary = Finetuner(teacher, student, captures, "train", dets, tmp_path / "b", resume=True,
                        progress=False).fit()  # fmt: skip
    assert summary["average"] == tmp_path / "b" / "checkpoints" / AVERAGE
    resumed = load_checkpoint(summary["average"])["model"]
    for n, v in average.items():
        torch.testing.assert_close(resumed[n], v)

    cfg = cfg.model_copy(update={"average_last": 0.0, "steps": 1})
    Finetuner(teacher, student, captures, "train", dets, tmp_path / "c", cfg, progress=False).fit()
    assert not (tmp_path / "c" / "checkpoints" / AVERAGE).exists()
