"""The worker side of ``generate``: process set-up, signals, and rendering one frame or a chunk of frames.

A worker gets a ``Job`` (the parent's validated config and prepared objects, picklable) and never
validates the config again: every machine-dependent check ran once, in the parent. Each frame
samples, renders, validates and writes its files, its record last (a killed worker leaves no frame
that looks complete).
"""

from __future__ import annotations

import json
import math
import os
import signal
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from . import layout
from .writer import Frame, failed_record, save_record

if TYPE_CHECKING:
    from .config import SceneConfig

FRAMES_PER_WORKER_PROCESS = 32  # recycle worker processes (Mitsuba grows with every load_dict)
VALIDATE_SAMPLE_EVERY = 10  # "sample": frames with im_id % 10 == 0 (deterministic, part of the record)
_BSDF_ADAPTERS = ("twosided", "mask", "bumpmap", "normalmap")


@dataclass
class Job:
    """Everything a worker needs, picklable (sent once per worker process / Ray task)."""

    root: str
    config: SceneConfig  # validated in the parent
    objects: dict  # {obj_id: ObjectModel}
    objects_info: dict  # {obj_id: objects.json entry}
    sensor_camera: dict | None  # a CameraModel dict when raw/ is written
    render_threads: int
    validate: str  # GenerateOptions.validate


_JOB: Job | None = None
_JOB_FILE: str | None = None
_BUSY = False  # a worker is inside a frame (its atomic writes must unwind on SIGTERM)


def init_process(render_threads: int, ignore_sigint: bool = True) -> None:
    """Per-process set-up, before any job exists: signals, heavy imports, Dr.Jit threads.

    Runs while the parent still prepares the objects, so imports overlap with that work. The
    process dies with its parent (no orphan keeps writing after a SIGKILL).
    """
    if ignore_sigint:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and terminates us
        signal.signal(signal.SIGTERM, _raise_exit)  # unwinds atomic writes, removing their temporaries
        die_with_parent()
    import drjit as dr

    from polarimetry.spectral import srgb_to_camera_matrix

    from . import render, sampling, writer  # noqa: F401  (import cost paid here, not per frame)
    from .mitsuba_scene import require_variant
    from .spec import RenderSpec

    dr.set_thread_count(render_threads)
    require_variant(RenderSpec().variant)
    srgb_to_camera_matrix()  # the renderer's colour fit (imports colour-science): cached per process


def init_worker(job: Job, ignore_sigint: bool = True) -> None:
    """Process set-up and job in one go (in-process runs, Ray tasks)."""
    global _JOB
    init_process(job.render_threads, ignore_sigint)
    _JOB = job


def run_task(task: tuple[str, Frame]) -> dict:
    """A pool task: (job pickle path, frame); the job is loaded once per worker process."""
    global _JOB, _JOB_FILE, _BUSY
    job_file, frame = task
    if job_file != _JOB_FILE:
        import pickle

        with open(job_file, "rb") as f:
            _JOB = pickle.load(f)
        _JOB_FILE = job_file
    _BUSY = True
    try:
        return run_frame(frame)
    finally:
        _BUSY = False


def run_chunk(job: Job, frames: list[Frame]) -> list[dict]:
    """A Ray task: set up this process, then run its frames in order."""
    init_worker(job, ignore_sigint=False)
    return [run_frame(f) for f in frames]


def _raise_exit(signum, frame):
    if not _BUSY:
        os._exit(128 + signum)  # idle: nothing to clean up, skip Mitsuba's slow interpreter teardown
    raise SystemExit(128 + signum)


def die_with_parent(poll_s: float = 0.5) -> None:
    """Exit when the parent process dies (no orphan keeps writing after a SIGKILL of ``generate``).

    A watchdog thread, not prctl(PR_SET_PDEATHSIG): Linux sends that signal when the parent *thread*
    exits, and the pool's replacement workers are started by its worker-handler thread, which ends at
    pool.close() - they were killed inside the task queue's lock, and the pool's finaliser then waited
    for that lock for good (generate hung after its last frame).
    """
    import threading

    parent = os.getppid()

    def watch():
        while os.getppid() == parent:
            time.sleep(poll_s)
        os._exit(128 + signal.SIGKILL)

    threading.Thread(target=watch, name="polar6d-parent-watch", daemon=True).start()


def run_frame(frame: Frame) -> dict:
    """Sample, render, validate and write one frame of this process's job; return its record."""
    from .render import render_frame, validate_render
    from .sampling import SamplingError, sample_frame
    from .writer import write_frame

    job = _JOB
    split, scene_id, im_id = frame
    models_dir = Path(job.root) / layout.MODELS_DIR
    try:
        spec = sample_frame(job.config, job.objects, models_dir, split, scene_id, im_id)
    except SamplingError as e:
        rec = failed_record(split, scene_id, im_id, None, f"SamplingError: {e}")
        save_record(job.root, rec)
        return rec
    render = render_frame(spec, threads=job.render_threads)
    stats = None
    if _validate_due(job, im_id):
        etas = [float(job.objects_info[int(i.obj_id)]["prior_eta"]) for i in spec.instances]
        kinds = [_bsdf_kind(i.bsdf) for i in spec.instances]
        stats = _json_stats(validate_render(render, spec, etas, kinds))
    sensor = None
    if job.sensor_camera is not None:
        from polarimetry.sensor import CameraModel

        sensor = CameraModel.from_dict(job.sensor_camera)
    return write_frame(job.root, split, spec, render, job.objects_info, sensor, validation=stats)


def _validate_due(job: Job, im_id: int) -> bool:
    return job.validate == "all" or (job.validate == "sample" and im_id % VALIDATE_SAMPLE_EVERY == 0)


def _bsdf_kind(bsdf: dict) -> str:
    """The polarising BSDF type under adapters (twosided, mask, ...)."""
    while bsdf.get("type") in _BSDF_ADAPTERS:
        nested = [v for v in bsdf.values() if isinstance(v, dict) and "type" in v]
        if not nested:
            break
        bsdf = nested[0]
    return str(bsdf.get("type"))


def _json_stats(stats: dict) -> dict:
    """validate_render's result as strict JSON: NaN (no pixel checked) -> None, keys -> str."""

    def clean(v):
        if isinstance(v, dict):
            return {str(k): clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        if isinstance(v, float) and not math.isfinite(v):
            return None
        return v

    return json.loads(layout.to_json_bytes(clean(stats)))
