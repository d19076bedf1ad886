"""datagen.executors: the executor interface, through the in-process executor (no processes started)."""

from __future__ import annotations

import pickle

from datagen.config import load_config
from datagen.executors import InProcess, RayExecutor, make_executor
from datagen.manifest import write_models
from datagen.sampling import prepare_objects
from datagen.worker import Job
from datagen.writer import load_record, verify_record

from .generate_fixtures import TINY, tiny_config


def _job(tmp_path, **changes) -> Job:
    """A job over TINY (with ``changes``) whose models/ are written, as generate prepares it."""
    cfg = load_config(tiny_config(tmp_path, **changes))
    root = tmp_path / "ds"
    objects = prepare_objects(cfg)
    return Job(str(root), cfg, objects, write_models(root, cfg, objects), None, 1, "off")


def test_make_executor_kinds():
    assert isinstance(make_executor("local", 0, 1), InProcess)
    ray = make_executor("ray", 0, 1, "ray://head:10001")  # nothing starts before run()
    assert isinstance(ray, RayExecutor) and (ray.workers, ray.address) == (1, "ray://head:10001")


def test_job_pickles_with_the_validated_config(tmp_path):
    """Workers get the parent's config as it is (pickled), not a path to load and validate again."""
    job = _job(tmp_path)
    again = pickle.loads(pickle.dumps(job, protocol=pickle.HIGHEST_PROTOCOL))
    assert again.config == job.config and again.config.resolved() == job.config.resolved()


def test_in_process_executor_yields_one_record_per_frame(tmp_path):
    job = _job(tmp_path)
    frames = [("train", 1, 0), ("train", 0, 1)]
    executor = InProcess()
    records = list(executor.run(job, frames))
    executor.terminate()
    executor.terminate()  # a no-op, however often
    assert [(r["split"], r["scene_id"], r["im_id"]) for r in records] == frames
    for rec, frame in zip(records, frames):
        assert rec["status"] == "ok" and rec["files"] and rec["validation"] is None  # validate "off"
        assert load_record(job.root, *frame)["files"] == rec["files"]  # the record is on disk, last
        assert verify_record(job.root, rec) == []


def test_in_process_executor_records_a_failed_frame(tmp_path):
    job = _job(tmp_path, camera={**TINY["camera"], "min_object_px": 1000.0, "max_tries": 2})
    (rec,) = InProcess().run(job, [("train", 0, 0)])
    assert rec["status"] == "failed" and "SamplingError" in rec["error"] and rec["files"] == {}
    assert load_record(job.root, "train", 0, 0) == rec
