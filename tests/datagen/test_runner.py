"""datagen.runner.generate: determinism across workers / executors / interruptions, resume, refusals.

Every comparison is over the sha256 of *all* files of the dataset folder (hidden records included).
The reference is TINY generated once with 2 local workers x 1 render thread.
"""

from __future__ import annotations

import dataclasses
import json
import pickle
import shutil
import time
from pathlib import Path

import pytest

from datagen import layout
from datagen.runner import (
    RUN_STATE,
    GenerateError,
    GenerateOptions,
    default_parallelism,
    generate,
    remove_temp_files,
)
from datagen.writer import record_path
from polar6d.errors import Polar6dError

from .generate_fixtures import TINY, shared_dataset, tiny_config, tree_hashes, write_config


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    return shared_dataset(tmp_path_factory)


def test_reference_complete(reference):
    cfg, root = reference
    man = layout.read_json(root / layout.MANIFEST)
    assert [(f["scene_id"], f["im_id"]) for f in man["frames"]] == [(0, 0), (0, 1), (1, 0), (1, 1)]
    assert all(f["status"] == "ok" for f in man["frames"])
    assert man["frames_planned"] == 4 and len(man["config_hash"]) == 64
    assert man["sensor_camera"]["pattern"] == "IMX250MYR"
    assert {"mitsuba", "drjit", "numpy", "torch"} <= set(man["packages"])
    assert all(f["validation"]["finite"] for f in man["frames"])  # validate_render ran on every frame


def test_sensor_camera_of_a_scene_config_is_its_datasets(reference, tmp_path):
    """--sensor-camera takes the scene config as well as the dataset it renders: the same camera, so a
    teacher can be trained through the captures' camera before they exist; a config without a sensor
    section is refused naming it."""
    from polar6d.cli import UserError
    from training.cli_detect import sensor_camera_dict

    cfg, root = reference
    written = layout.read_json(root / layout.MANIFEST)["sensor_camera"]
    assert sensor_camera_dict(cfg) == sensor_camera_dict(root) == written
    bare = write_config(tmp_path / "bare.yaml", {k: v for k, v in TINY.items() if k != "sensor"})
    with pytest.raises(UserError, match="no sensor section") as e:
        sensor_camera_dict(bare)
    assert "bare.yaml" in str(e.value)


def test_one_worker_two_threads_identical(reference, tmp_path):
    cfg, root = reference
    res = generate(cfg, tmp_path / "ds", workers=1, render_threads=2, progress=False)
    assert res.n_rendered == 4
    assert tree_hashes(tmp_path / "ds") == tree_hashes(root)


def test_ray_executor_identical(reference, tmp_path):
    pytest.importorskip("ray")
    cfg, root = reference
    res = generate(cfg, tmp_path / "ds", workers=2, render_threads=1, executor="ray", progress=False)
    assert res.n_rendered == 4
    assert tree_hashes(tmp_path / "ds") == tree_hashes(root)


def test_resume_and_repair(reference, tmp_path):
    """A partial run (--frames 2) resumed; then a corrupted and a deleted file are found and redone."""
    cfg, root = reference
    out = tmp_path / "ds"
    res = generate(cfg, out, frames=2, workers=0, progress=False)
    assert (res.n_rendered, res.n_selected) == (2, 2)
    assert len(layout.read_json(out / layout.MANIFEST)["frames"]) == 2
    res = generate(cfg, out, workers=0, progress=False)
    assert (res.n_resumed, res.n_rendered) == (2, 2)
    assert tree_hashes(out) == tree_hashes(root)

    pol = layout.frame_path(out, "train", 1, "pol", 0)
    data = bytearray(pol.read_bytes())
    data[100:120] = b"\0" * 20  # same size, different bytes
    pol.write_bytes(bytes(data))
    layout.instance_path(out, "train", 0, "mask_visib", 1, 0).unlink()
    (out / "train/000000/rgb/.000001.png.abcd1234.png").write_bytes(b"half-written")  # a killed write
    res = generate(cfg, out, workers=0, progress=False)
    assert (res.n_resumed, res.n_rendered, res.n_redone) == (2, 2, 2)
    assert tree_hashes(out) == tree_hashes(root)


def test_refuses_other_config(reference, tmp_path):
    cfg, root = reference
    out = tmp_path / "ds"
    shutil.copytree(root, out)
    before = tree_hashes(out)
    other = tiny_config(tmp_path, render={"spp": 2, "max_depth": 4})
    with pytest.raises(GenerateError, match="config hash") as e:
        generate(other, out, workers=0, progress=False)
    theirs = layout.read_json(out / layout.MANIFEST)["config_hash"]
    assert str(out) in str(e.value) and theirs in str(e.value)
    with pytest.raises(GenerateError, match="config hash"):  # --seed changes the hash too
        generate(cfg, out, seed=8, workers=0, progress=False)
    assert tree_hashes(out) == before


def test_refuses_foreign_folder(reference, tmp_path):
    cfg, _ = reference
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    with pytest.raises(GenerateError, match="not empty"):
        generate(cfg, tmp_path / "mine", workers=0, progress=False)
    (tmp_path / "file").write_text("x")
    with pytest.raises(GenerateError, match="not a folder"):
        generate(cfg, tmp_path / "file", workers=0, progress=False)


@pytest.mark.parametrize(
    "change, match",
    [
        ({"render": {"spp": 0}}, r"render\.spp"),
        ({"objects": [{"obj_id": 1, "name": "mug"}]}, r"objects\[0\]\.name"),
        ({"objects": [{"obj_id": 1, "mesh": "no.ply", "material": {"preset": "steel"}, "prior_eta": 2.0}]},
         r"objects\[0\]\.mesh"),
    ],
)  # fmt: skip
def test_bad_config_writes_nothing(tmp_path, change, match):
    cfg = tiny_config(tmp_path, **change)
    with pytest.raises(GenerateError, match=match):
        generate(cfg, tmp_path / "out" / "ds", workers=0, progress=False)
    assert not (tmp_path / "out").exists()


def test_bad_options(reference, tmp_path):
    cfg, _ = reference
    for kw, match in [
        ({"executor": "slurm"}, "executor"),
        ({"frames": 0}, "frames"),
        ({"workers": -1}, "workers"),
        ({"render_threads": 0}, "render_threads"),
        ({"validate": "some"}, "validate"),
        ({"min_agreement": 1.5}, "min_agreement"),
    ]:
        with pytest.raises(GenerateError, match=match):
            generate(cfg, tmp_path / "ds", progress=False, **kw)
    assert not (tmp_path / "ds").exists()


def test_options_checked_once_naming_the_option(tmp_path):
    """GenerateOptions refuses a bad value when it is made (before the config is read), naming it."""
    with pytest.raises(GenerateError) as e:
        GenerateOptions(workers=-1)
    assert (str(e.value), e.value.key_path) == ("workers: expected an integer >= 0, got -1", "workers")
    assert isinstance(e.value, Polar6dError)
    again = pickle.loads(pickle.dumps(e.value))  # crosses process boundaries intact
    assert type(again) is GenerateError and (again.reason, again.key_path) == (e.value.reason, "workers")
    with pytest.raises(
        GenerateError, match=r"^validate: expected one of \('all', 'sample', 'off'\), got 'x'$"
    ):
        generate(tmp_path / "missing.yaml", tmp_path / "ds", validate="x")  # before the config is read
    opts = GenerateOptions(workers=2, render_threads=3)
    assert opts.parallelism(10) == (2, 3)
    with pytest.raises(dataclasses.FrozenInstanceError):  # no way around the check
        opts.workers = -1  # type: ignore[misc]
    assert not (tmp_path / "ds").exists()


def test_failed_sampling_is_recorded(tmp_path):
    """A frame whose camera cannot see the objects is recorded as failed (deterministic), others proceed."""
    cam = {**TINY["camera"], "min_object_px": 1000.0, "max_tries": 2}
    cfg = write_config(tmp_path / "c.yaml", {**TINY, "camera": cam})
    res = generate(cfg, tmp_path / "ds", frames=1, workers=0, progress=False)
    assert res.n_failed == 1
    man = layout.read_json(tmp_path / "ds" / layout.MANIFEST)
    assert man["frames"][0]["status"] == "failed" and "SamplingError" in man["frames"][0]["error"]
    assert not (tmp_path / "ds/train/000000/scene_gt.json").exists()
    res = generate(cfg, tmp_path / "ds", frames=1, workers=0, progress=False)  # kept, not retried
    assert (res.n_resumed, res.n_rendered, res.n_failed) == (1, 0, 1)


def test_low_agreement_flag(reference, tmp_path):
    cfg, root = reference
    out = tmp_path / "ds"
    shutil.copytree(root, out)
    rec = json.loads(record_path(out, "train", 0, 0).read_text())
    record_path(out, "train", 0, 0).unlink()  # redo one frame, with an impossible threshold
    with pytest.raises(GenerateError, match="below the AoLP agreement threshold"):
        generate(cfg, out, workers=0, min_agreement=1.0, fail_below=True, progress=False)
    assert json.loads(record_path(out, "train", 0, 0).read_text()) == rec  # the frame itself was kept


def test_remove_temp_files(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / ".x.png.k2j3h4g5.png").write_text("t")
    (tmp_path / "a" / "x.png").write_text("keep")
    (tmp_path / RUN_STATE).write_text("{}")
    assert remove_temp_files([tmp_path]) == 1
    assert sorted(p.name for p in tmp_path.rglob("*")) == sorted([RUN_STATE, "a", "x.png"])


def test_default_parallelism():
    assert default_parallelism(100, cpus=2) == (2, 1)
    assert default_parallelism(1, cpus=2) == (1, 2)
    assert default_parallelism(10, cpus=1) == (1, 1)


DEMO = Path(__file__).resolve().parents[2] / "scenes" / "demo.yaml"


@pytest.mark.slow
def test_demo_bytes_independent_of_workers_and_executor(tmp_path):
    """The demo scene (glossy S3 values near 1e-38 once differed in their last bits between 1 and 2
    workers: Dr.Jit's pool flushes subnormals, the calling thread did not)."""
    runs = {
        "1 worker x 2 threads": dict(workers=1, render_threads=2),
        "2 workers x 1 thread": dict(workers=2, render_threads=1),
    }
    try:
        import ray  # noqa: F401

        runs["ray, 2 tasks x 1 thread"] = dict(workers=2, render_threads=1, executor="ray")
    except ImportError:
        pass
    hashes = {}
    for i, (name, kw) in enumerate(runs.items()):
        res = generate(DEMO, tmp_path / f"ds{i}", frames=3, seed=7, progress=False, **kw)
        assert res.n_rendered == 3 and res.n_failed == 0, name
        hashes[name] = tree_hashes(tmp_path / f"ds{i}")
    first = next(iter(hashes.values()))
    for name, h in hashes.items():
        assert h == first, f"{name}: {sorted(k for k in first if h.get(k) != first[k])}"


def test_flush_subnormals_matches_drjit_pool():
    """One Dr.Jit thread computes on the caller: inside flush_subnormals it flushes like the pool does."""
    import drjit as dr
    import numpy as np
    from drjit.llvm import Float

    from datagen.fpmode import flush_subnormals, subnormals_flushed

    if subnormals_flushed() is None:
        pytest.skip("floating-point mode not readable on this platform")
    prev = dr.thread_count()
    try:
        x = np.full(4096, 1e-38, np.float32)
        dr.set_thread_count(2)
        pool = np.array(Float(x) * Float(0.01))
        dr.set_thread_count(1)
        caller = np.array(Float(x) * Float(0.01))
        assert subnormals_flushed() is False
        with flush_subnormals():
            assert subnormals_flushed() is True
            flushed = np.array(Float(x) * Float(0.01))
        assert subnormals_flushed() is False  # restored
    finally:
        dr.set_thread_count(prev)
    assert np.all(pool == 0) and np.all(flushed == 0)
    assert np.all(caller > 0)  # the mismatch the context manager removes


def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _survive_then_touch(path: str) -> None:
    from datagen.worker import die_with_parent

    die_with_parent()
    Path(path + ".ready").write_text("")
    time.sleep(1.5)  # outlives the thread that started it
    Path(path).write_text("alive")


def test_worker_started_by_a_thread_survives_that_thread(tmp_path):
    """The pool's replacement workers are started by its handler thread, which ends at pool.close().
    With prctl(PR_SET_PDEATHSIG) (signalled when the parent *thread* exits) they were killed then,
    inside the task queue's lock, and generate hung in the pool's finaliser after its last frame."""
    import multiprocessing as mp
    import threading

    marker = tmp_path / "alive"
    procs = []

    def start():
        p = mp.get_context("spawn").Process(target=_survive_then_touch, args=(str(marker),))
        p.start()
        procs.append(p)
        t0 = time.time()
        while not Path(str(marker) + ".ready").exists() and time.time() - t0 < 120:
            time.sleep(0.05)  # the thread ends only once the child is set up, as the pool's does

    t = threading.Thread(target=start)
    t.start()
    t.join()  # the starting thread is gone; the parent process lives on
    procs[0].join(120)
    assert procs[0].exitcode == 0 and marker.read_text() == "alive"


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs /proc")
def test_workers_exit_when_generate_is_killed(tmp_path):
    """SIGKILL of the generate process alone (not its group): its workers notice and exit."""
    import signal
    import subprocess
    import sys

    cfg = tiny_config(
        tmp_path, dataset={"name": "t", "seed": 1, "splits": {"train": {"scenes": 8, "frames_per_scene": 4}}}
    )
    proc = subprocess.Popen(
        [sys.executable, "-m", "polar6d", "generate", str(cfg), "--out", str(tmp_path / "ds"), "--workers=2"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=Path(__file__).resolve().parents[2],
    )  # fmt: skip
    try:
        t0 = time.time()
        while not (workers := [c for c in _children(proc.pid) if "spawn_main" in _cmdline(c)]):
            assert proc.poll() is None and time.time() - t0 < 120, "no worker started"
            time.sleep(0.1)
        time.sleep(2.0)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    t0 = time.time()
    # the watchdog needs the GIL, which a worker inside a long C call (scene build, mesh boolean) holds
    # for seconds on a loaded machine: a generous bound, since an orphan would never exit at all
    while any(Path(f"/proc/{w}").exists() and _state(w) != "Z" for w in workers):
        assert time.time() - t0 < 60, f"workers {workers} outlived their parent"
        time.sleep(0.2)


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def _state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return "Z"
