"""Bad input through the console script, in-process (``polar6d.cli.main``), as a new user would give it.

Every case must keep the CLI's promise: exit 2, exactly one stderr line naming the file or key, no
traceback, nothing written (the output path does not appear, ``$TMPDIR`` stays empty) and nothing
deleted (a folder that was there is byte-identical afterwards). The dataset is the Mitsuba-free
tiny one of the training tests, written once for the module.
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
import yaml

from polar6d.cli import main
from tests.datagen.generate_fixtures import TINY, tree_hashes
from tests.training.fixtures import make_tiny_dataset

SCENE0 = Path("train") / "000000"
# a 50 mm tetrahedron with a Latin-1 byte in a comment: valid OBJ, not valid UTF-8
TET_OBJ = (
    b"# tetra\xe8dre de test\nv 0 0 0\nv 50 0 0\nv 0 50 0\nv 0 0 50\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"
)


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return make_tiny_dataset(tmp_path_factory.mktemp("bad_input") / "ds", n_frames=2, width=32, height=24)


@pytest.fixture
def clean_tmpdir(tmp_path, monkeypatch) -> Path:
    """A fresh, empty $TMPDIR (and tempfile's cached default) for one test."""
    d = tmp_path / "TMPDIR"
    d.mkdir()
    monkeypatch.setenv("TMPDIR", str(d))
    monkeypatch.setattr(tempfile, "tempdir", str(d))
    return d


def refused(capfd, argv, name: str) -> str:
    """Run ``polar6d ARGV``; assert exit 2 and one stderr line containing ``name``; return the line."""
    code = main([str(a) for a in argv])
    out, err = capfd.readouterr()
    assert code == 2, (code, out, err)
    assert "Traceback" not in err and "\x1b" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert name in lines[0], lines[0]
    assert "Warning" not in out, out  # a C library's lines must not leak onto stdout either
    return lines[0]


def copy_dataset(data: Path, tmp_path: Path) -> Path:
    root = tmp_path / "ds"
    shutil.copytree(data, root)
    return root


def truncate(path: Path, n: int) -> None:
    path.write_bytes(path.read_bytes()[:n])


# ------------------------------------------------------------------------------ scene configs


def _config(tmp: Path, name: str, text: str | bytes | None = None, **sections) -> Path:
    p = tmp / name
    if text is None:
        text = yaml.safe_dump({**TINY, **sections}, sort_keys=False)
    p.write_bytes(text if isinstance(text, bytes) else text.encode())
    return p


def _mesh_config(tmp: Path, mesh: Path) -> Path:
    o = {"obj_id": 3, "mesh": str(mesh), "material": {"preset": "ceramic"}, "prior_eta": 1.5}
    return _config(tmp, "mesh.yaml", objects=[*TINY["objects"], o])


def _not_a_mesh(tmp: Path) -> Path:
    (tmp / "model.ply").write_bytes(os.urandom(2000))
    return _mesh_config(tmp, tmp / "model.ply")


CONFIGS = {
    # name: (build(tmp) -> config path, expected in the message)
    "tab": (lambda t: _config(t, "tab.yaml", "dataset:\n\tname: x\n"), "tab.yaml:2:1: not valid YAML"),
    "unclosed-bracket": (
        lambda t: _config(t, "br.yaml", "dataset: {name: x, seed: [1, 2\nobjects: []\n"),
        "br.yaml:2:8: not valid YAML",
    ),
    "duplicate-key": (
        lambda t: _config(t, "dup.yaml", yaml.safe_dump(TINY, sort_keys=False) + "render: {spp: 8}\n"),
        "duplicate key 'render'",
    ),
    "latin-1": (lambda t: _config(t, "l1.yaml", b"dataset:\n  name: caf\xe9\n"), "l1.yaml: not a UTF-8"),
    "empty": (lambda t: _config(t, "empty.yaml", ""), "empty.yaml: empty config"),
    "unknown-key": (lambda t: _config(t, "k.yaml", lightning={}), "lightning: unknown key"),
    "negative-count": (
        lambda t: _config(
            t,
            "n.yaml",
            dataset={**TINY["dataset"], "splits": {"train": {"scenes": -1, "frames_per_scene": 2}}},
        ),
        "dataset.splits.train.scenes",
    ),
    "wrong-type": (
        lambda t: _config(t, "s.yaml", dataset={**TINY["dataset"], "seed": "abc"}),
        "dataset.seed",
    ),
    "missing-mesh": (lambda t: _mesh_config(t, t / "gone.ply"), "objects[2].mesh: mesh file not found"),
    "not-a-mesh": (_not_a_mesh, "model.ply"),
}


@pytest.mark.parametrize("case", sorted(CONFIGS))
def test_bad_scene_config(case, tmp_path, capfd):
    build, expected = CONFIGS[case]
    cfg = build(tmp_path)
    refused(capfd, ["generate", cfg, "--out", tmp_path / "out", "--workers", "0", "--no-progress"], expected)
    assert not (tmp_path / "out").exists()


def test_obj_with_a_non_utf8_comment_loads_as_a_user_mesh(tmp_path):
    from datagen.config import load_config

    (tmp_path / "tet.obj").write_bytes(TET_OBJ)
    cfg = load_config(_mesh_config(tmp_path, Path("tet.obj")))  # relative: resolved against the YAML
    assert cfg.objects[2].mesh == str((tmp_path / "tet.obj").resolve())
    from datagen.assets import load_mesh_file

    mesh = load_mesh_file(tmp_path / "tet.obj", "mm")
    assert len(mesh.vertices) == 4 and len(mesh.faces) == 4


# ------------------------------------------------------------------------------ generate options


def test_generate_refuses_a_folder_of_unrelated_files(tmp_path, capfd):
    out = tmp_path / "out"
    (out / "sub").mkdir(parents=True)
    (out / "thesis.tex").write_text("months of work")
    (out / "sub" / "figure.png").write_bytes(b"\x89PNG fake")
    before = tree_hashes(out)
    cfg = _config(tmp_path, "tiny.yaml")
    refused(capfd, ["generate", cfg, "--out", out, "--workers", "0", "--no-progress"], str(out))
    assert tree_hashes(out) == before


@pytest.mark.parametrize(
    "args, expected",
    [
        (["--frames", "0"], "--frames"),
        (["--seed=-1"], "--seed"),
        (["--seed", "abc"], "--seed"),
        (["--workers=-2"], "--workers"),
    ],
)
def test_generate_bad_option_is_one_line(args, expected, tmp_path, capfd):
    cfg = _config(tmp_path, "tiny.yaml")
    line = refused(capfd, ["generate", cfg, "--out", tmp_path / "out", *args], expected)
    assert line.startswith("polar6d generate: error:") and "--help" in line
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("where", ["file", "under-a-file"])
def test_generate_out_blocked_by_a_file(where, tmp_path, capfd):
    blocker = tmp_path / "blocker"
    blocker.write_text("keep me")
    out = blocker if where == "file" else blocker / "out"
    refused(capfd, ["generate", _config(tmp_path, "tiny.yaml"), "--out", out, "--no-progress"], str(out))
    assert blocker.read_text() == "keep me"


# ------------------------------------------------------------------------------ damaged datasets


def test_preview_of_a_truncated_exr_leaves_nothing(data, tmp_path, capfd, clean_tmpdir):
    root = copy_dataset(data, tmp_path)
    bad = root / SCENE0 / "pol" / "000001.exr"  # the second frame: the first one's sheet would be written
    truncate(bad, 2000)
    line = refused(capfd, ["preview", root, "--no-progress"], str(bad))
    assert "not a readable EXR" in line
    assert not (root / "preview").exists()
    assert list(clean_tmpdir.iterdir()) == []


def test_preview_failure_keeps_earlier_previews_untouched(data, tmp_path, capfd):
    root = copy_dataset(data, tmp_path)
    out = tmp_path / "pv"
    assert main(["preview", str(root), "--out", str(out), "--no-progress"]) == 0
    capfd.readouterr()
    before = tree_hashes(out)
    assert len(before) == 2
    truncate(root / SCENE0 / "pol" / "000001.exr", 2000)
    refused(capfd, ["preview", root, "--out", out, "--no-progress"], "000001.exr")
    assert tree_hashes(out) == before


def _scene_gt_list(root):
    (root / SCENE0 / "scene_gt.json").write_text("[1, 2]")
    return "scene_gt.json"


def _scene_gt_corrupt(root):
    (root / SCENE0 / "scene_gt.json").write_text('{"0": [')
    return "scene_gt.json"


def _mask_truncated(root):
    truncate(root / SCENE0 / "mask_visib" / "000001_000000.png", 60)
    return "000001_000000.png"


def _no_scene_camera(root):
    (root / SCENE0 / "scene_camera.json").unlink()
    return "scene_camera.json"


@pytest.mark.parametrize("damage", [_scene_gt_list, _scene_gt_corrupt, _mask_truncated, _no_scene_camera])
def test_preview_of_a_damaged_dataset(damage, data, tmp_path, capfd):
    root = copy_dataset(data, tmp_path)
    name = damage(root)
    refused(capfd, ["preview", root, "--no-progress"], name)
    assert not (root / "preview").exists()


def test_preview_of_a_folder_without_frames(tmp_path, capfd):
    (tmp_path / "x").mkdir()
    refused(capfd, ["preview", tmp_path / "x", "--out", tmp_path / "out", "--no-progress"], "no frames")
    assert not (tmp_path / "out").exists()


def test_pretrain_on_a_truncated_exr_leaves_no_run(data, tmp_path, capfd):
    root = copy_dataset(data, tmp_path)
    for p in (root / SCENE0 / "pol").glob("*.exr"):
        truncate(p, 2000)
    out = tmp_path / "runs" / "run"
    args = ["pretrain", "--data", root, "--preset", "tiny", "--out", out, "--max-steps", "1", "--no-progress"]
    refused(capfd, args + ["--batch-size", "2", "--device", "cpu"], "not a readable EXR")
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize(
    "extra, expected",
    [
        (["--set", "nokey=1"], "nokey"),
        (["--set", "model.stages=x"], "model.stages"),
        (["--sensor", "0.5"], "train.sensor"),  # no camera to simulate
        (["--sensor", "1.5"], "train.sensor"),
        (["--sensor", "0.5", "--sensor-camera", "{data}"], "dataset.json"),  # it has no sensor camera
        (["--set", 'train.sensor_camera={"pattern": 3}'], "train.sensor_camera"),
    ],
)
def test_pretrain_bad_training_config(extra, expected, data, tmp_path, capfd):
    out = tmp_path / "run"
    refused(
        capfd,
        [
            "pretrain",
            "--data",
            data,
            "--preset",
            "tiny",
            "--out",
            out,
            "--no-progress",
            *(a.replace("{data}", str(data)) for a in extra),
        ],  # fmt: skip
        expected,
    )
    assert not out.exists()


def test_pretrain_refuses_a_folder_of_unrelated_files(data, tmp_path, capfd):
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    before = tree_hashes(out)
    refused(capfd, ["pretrain", "--data", data, "--preset", "tiny", "--out", out, "--no-progress"], str(out))
    assert tree_hashes(out) == before


# ------------------------------------------------------------------------------ results CSVs


def _gt_csv(data: Path) -> list[str]:
    gt = json.loads((data / SCENE0 / "scene_gt.json").read_text())
    lines = ["scene_id,im_id,obj_id,score,R,t,time"]
    for im, insts in gt.items():
        for g in insts:
            R = " ".join(repr(float(x)) for x in g["cam_R_m2c"])
            t = " ".join(repr(float(x)) for x in g["cam_t_m2c"])
            lines.append(f"0,{im},{g['obj_id']},0.9,{R},{t},-1")
    return lines


def _set_R(lines, row, fn):
    f = lines[row].split(",")
    R = np.array([float(x) for x in f[4].split()]).reshape(3, 3)
    f[4] = " ".join(repr(float(x)) for x in fn(R).reshape(9))
    lines[row] = ",".join(f)
    return lines


def _set_field(lines, row, k, value):
    f = lines[row].split(",")
    f[k] = value
    lines[row] = ",".join(f)
    return lines


CSVS = {
    "reflection": (
        lambda L: _set_R(L, 2, lambda R: R @ np.diag([1.0, 1.0, -1.0])),
        ":3: R is not a rotation (det -1",
    ),
    "scaled": (
        lambda L: _set_R(L, 2, lambda R: 1.5 * R),
        ":3: R is not a rotation (det 3.375, max|R^T R - I| 1.25",
    ),
    "missing-column": (lambda L: [",".join(x.split(",")[:6]) for x in L], ":1: expected 7 comma-separated"),
    "bad-score": (lambda L: _set_field(L, 1, 3, "high"), ":2: score"),
    "nan-score": (lambda L: _set_field(L, 1, 3, "nan"), ":2: score is NaN"),
    "unknown-obj-id": (lambda L: _set_field(L, 1, 2, "77"), ":2: obj_id 77"),
    "empty": (lambda L: [], ": empty file"),
}


@pytest.mark.parametrize("case", sorted(CSVS))
def test_bad_results_csv_writes_nothing(case, data, tmp_path, capfd):
    edit, expected = CSVS[case]
    csv = tmp_path / "RESULTS.csv"
    lines = edit(_gt_csv(data))
    csv.write_text("\n".join(lines) + ("\n" if lines else ""))
    js, plots = tmp_path / "scores.json", tmp_path / "plots"
    args = ["evaluate", "--data", data, "--split", "train", "--results", csv, "--json", js, "--plots", plots]
    refused(capfd, [*args, "--no-progress"], f"RESULTS.csv{expected}")
    assert not js.exists() and not plots.exists()


def test_rounded_rotations_are_still_scored(data, tmp_path, capfd):
    """4-decimal R (what a spreadsheet keeps) is within the 1e-3 tolerance: scored, exit 0."""
    lines = _gt_csv(data)
    for row in range(1, len(lines)):
        _set_R(lines, row, lambda R: np.round(R, 4))
    csv = tmp_path / "rounded.csv"
    csv.write_text("\n".join(lines) + "\n")
    js = tmp_path / "scores.json"
    args = ["evaluate", "--data", data, "--split", "train", "--results", csv, "--json", js, "--no-progress"]
    assert main([str(a) for a in args]) == 0
    assert js.is_file()


# ------------------------------------------------------------------------------ checkpoints


class _Payload:
    """Unpickling this calls open(marker, "w"): the marker file proves that code ran."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _ckpt_random(p: Path, marker: Path) -> None:
    p.write_bytes(np.random.default_rng(0).bytes(4096))


def _ckpt_code(p: Path, marker: Path) -> None:
    import torch

    torch.save({"format": "polar6d-teacher-v1", "x": _Payload(marker)}, p)


def _ckpt_code_legacy(p: Path, marker: Path) -> None:
    import torch

    torch.save({"x": _Payload(marker)}, p, _use_new_zipfile_serialization=False)


def _ckpt_truncated(p: Path, marker: Path) -> None:
    import torch

    torch.save({"format": "polar6d-teacher-v1", "w": torch.zeros(1000)}, p)
    truncate(p, 1500)


def _ckpt_empty(p: Path, marker: Path) -> None:
    p.write_bytes(b"")


def _ckpt_wrong_kind(p: Path, marker: Path) -> None:
    import torch

    torch.save({"conv.weight": torch.zeros(3)}, p)


def _ckpt_npz(p: Path, marker: Path) -> None:
    with open(p, "wb") as f:
        np.savez(f, a=np.zeros(3))


def _ckpt_bad_config(p: Path, marker: Path) -> None:
    from training.checkpoint import save_checkpoint

    save_checkpoint(p, {"config": {"model": 5}, "model": {}, "step": 0})


@pytest.mark.parametrize(
    "make, expected",
    [
        (_ckpt_random, "not a torch file"),
        (_ckpt_code, "could run code"),
        (_ckpt_code_legacy, "could run code"),
        (_ckpt_truncated, "not a torch file"),
        (_ckpt_empty, "not a torch file"),
        (_ckpt_wrong_kind, "not a polar6d teacher checkpoint"),
        (_ckpt_npz, "not one that torch.save wrote"),
        (_ckpt_bad_config, "checkpoint config"),
    ],
)
def test_bad_checkpoint(make, expected, data, tmp_path, capfd):
    ckpt, marker = tmp_path / "CKPT.pt", tmp_path / "payload-ran"
    make(ckpt, marker)
    out = tmp_path / "res" / "results.csv"
    args = ["predict", "--checkpoint", ckpt, "--data", data, "--split", "train", "--out", out, "--gt-boxes"]
    line = refused(capfd, [*args, "--no-progress"], "CKPT.pt: ")
    assert expected in line
    assert "weights_only" not in line  # never torch's advice to load it unsafely
    assert not marker.exists(), "the checkpoint's pickle ran code"
    assert not out.parent.exists()


def test_payload_is_a_real_one(tmp_path):
    """The payload does run code when unpickled without weights_only (so the test above can fail)."""
    marker = tmp_path / "ran"
    pickle.loads(pickle.dumps(_Payload(marker))).close()
    assert marker.exists()


def test_evaluate_with_a_truncated_model_names_the_ply(data, tmp_path, capfd):
    root = copy_dataset(data, tmp_path)
    csv = tmp_path / "RESULTS.csv"
    csv.write_text("\n".join(_gt_csv(root)) + "\n")
    ply = sorted((root / "models").glob("obj_*.ply"))[0]
    truncate(ply, ply.stat().st_size // 2)
    js = tmp_path / "scores.json"
    args = ["evaluate", "--data", root, "--split", "train", "--results", csv, "--json", js, "--no-progress"]
    line = refused(capfd, args, ply.name)
    assert "not a readable PLY model" in line and not js.exists()


def test_pretrained_path_of_random_bytes_gives_no_unsafe_advice(data, tmp_path, capfd):
    weights = tmp_path / "W.pth"
    weights.write_bytes(os.urandom(4096))
    out = tmp_path / "run"
    args = ["pretrain", "--data", data, "--preset", "tiny", "--out", out, "--no-progress"]
    args += ["--batch-size", "2"]
    line = refused(capfd, [*args, "--set", f"model.pretrained_path={weights}"], "W.pth")
    assert "model.pretrained_path" in line and "not a readable state_dict" in line
    assert "weights_only" not in line and not out.exists()
