"""``polar6d generate`` / ``polar6d preview`` through subprocesses: exit codes, SIGKILL and Ctrl-C mid-run.

A run killed with SIGKILL (whole process group) after its first frames, then rerun, gives the
same bytes as an uninterrupted run; Ctrl-C (SIGINT to the group, as a terminal sends) stops the
workers, keeps finished frames, leaves no temporary files, and the rerun resumes.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from datagen import layout
from polarimetry.io import read_png

from .generate_fixtures import POLAR6D, REPO, run_cli, shared_dataset, tiny_config, tree_hashes


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    return shared_dataset(tmp_path_factory)


def _records(root: Path) -> list[Path]:
    return sorted(root.glob("train/*/.records/*.json"))


def _temporaries(root: Path) -> list[Path]:
    return [p for p in root.rglob(".*.*") if p.is_file() and p.parent.name != ".records" and p.parent != root]


def _start(cfg: Path, out: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [*POLAR6D, "generate", str(cfg), "--out", str(out), "--workers", "1", "--no-progress"],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,  # its own process group: signals reach the workers too
        # a suite started in the background (`cmd &`) inherits SIGINT ignored, and Python then installs
        # no KeyboardInterrupt handler: give the child the default disposition, as a terminal would
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )


def _wait_for_records(proc: subprocess.Popen, out: Path, n: int = 1, timeout: float = 240) -> None:
    t0 = time.time()
    while len(_records(out)) < n:
        if proc.poll() is not None:
            raise AssertionError(f"generate ended early: {proc.communicate()}")
        if time.time() - t0 > timeout:
            os.killpg(proc.pid, signal.SIGKILL)
            raise AssertionError("no frame finished in time")
        time.sleep(0.05)


def _interrupt_after_first_frame(cfg: Path, out: Path, sig: int) -> subprocess.Popen:
    """``generate --workers 1`` into ``out``, sent ``sig`` (to its process group) once a frame is done."""
    proc = _start(cfg, out)
    _wait_for_records(proc, out)
    os.killpg(proc.pid, sig)
    return proc


def test_help_lists_options():
    r = run_cli("generate", "--help")
    assert r.returncode == 0
    for opt in ("--out", "--frames", "--workers", "--seed", "--executor", "--address", "--render-threads"):
        assert opt in r.stdout


def test_bad_config_exit_2_no_output(tmp_path):
    cfg = tiny_config(tmp_path, render={"spp": -3})
    r = run_cli("generate", str(cfg), "--out", str(tmp_path / "ds"))
    assert r.returncode == 2, r.stderr
    assert "render.spp" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "ds").exists()
    r = run_cli("generate", str(tmp_path / "nope.yaml"), "--out", str(tmp_path / "ds"))
    assert r.returncode == 2 and "nope.yaml" in r.stderr
    r = run_cli("generate", str(cfg), "--out", str(tmp_path / "ds"), "--workers", "many")
    assert r.returncode == 2 and "--workers" in r.stderr
    assert not (tmp_path / "ds").exists()


def test_other_config_refused(reference, tmp_path):
    cfg, root = reference
    other = tiny_config(tmp_path, render={"spp": 2, "max_depth": 4})
    before = tree_hashes(root)
    r = run_cli("generate", str(other), "--out", str(root))
    assert r.returncode == 2
    assert str(root) in r.stderr and layout.read_json(root / "dataset.json")["config_hash"] in r.stderr
    assert tree_hashes(root) == before


def test_sigkill_then_rerun_identical(reference, tmp_path):
    cfg, root = reference
    out = tmp_path / "ds"
    _interrupt_after_first_frame(cfg, out, signal.SIGKILL).wait(30)
    assert not (out / "dataset.json").exists() and len(_records(out)) < 4  # really interrupted
    r = run_cli("generate", str(cfg), "--out", str(out), "--workers", "1")
    assert r.returncode == 0, r.stderr
    assert "kept from earlier runs" in r.stdout
    assert "frame/s" in r.stderr or "s/frame" in r.stderr  # the tqdm bar
    assert tree_hashes(out) == tree_hashes(root)


def test_ctrl_c_keeps_finished_frames(reference, tmp_path):
    cfg, root = reference
    out = tmp_path / "ds"
    proc = _interrupt_after_first_frame(cfg, out, signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    kept = _records(out)
    assert 1 <= len(kept) < 4
    assert not _temporaries(out)
    r = run_cli("generate", str(cfg), "--out", str(out), "--workers", "2", "--no-progress")
    assert r.returncode == 0, r.stderr
    assert f"{4 - len(kept)} frame(s) rendered, {len(kept)} kept" in r.stdout
    assert tree_hashes(out) == tree_hashes(root)


def test_preview(reference, tmp_path):
    _, root = reference
    r = run_cli("preview", str(root), "--out", str(tmp_path / "pv"), "--max", "3")
    assert r.returncode == 0, r.stderr
    sheets = sorted((tmp_path / "pv").glob("*.png"))
    assert [p.name for p in sheets] == [
        "train_000000_000000.png",
        "train_000000_000001.png",
        "train_000001_000000.png",
    ]
    img = read_png(sheets[0])
    assert img.ndim == 3 and img.shape[0] > 3 * 40 and img.shape[1] > 4 * 48  # 11 tiles on a 4-column grid
    r = run_cli("preview", str(tmp_path / "none"))
    assert r.returncode == 2 and "none" in r.stderr


def test_preview_without_ground_truth(reference, tmp_path):
    """An ingested capture has pol/ and scene_camera.json only: the sheet shows polarisation and priors."""
    import shutil

    from datagen.preview import write_previews

    _, root = reference
    cap = tmp_path / "cap"
    shutil.copytree(root, cap)
    for name in ("scene_gt.json", "scene_gt_info.json"):
        for p in cap.glob(f"train/*/{name}"):
            p.unlink()
    for kind in ("mask", "mask_visib", "normal", "nocs", "depth"):
        for p in cap.glob(f"train/*/{kind}"):
            shutil.rmtree(p)
    full = read_png(write_previews(root, out=tmp_path / "a", max_frames=1, progress=False)[0])
    bare = read_png(write_previews(cap, out=tmp_path / "b", max_frames=1, progress=False)[0])
    assert bare.shape[1] == full.shape[1] and bare.shape[0] < full.shape[0]  # 8 tiles instead of 11
