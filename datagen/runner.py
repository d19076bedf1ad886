"""Generate a dataset from a scene config: plan, render in worker processes (or Ray tasks), resume, assemble.

Order of work (nothing is written before everything is validated):

1. load + validate the config, the objects (meshes) and the sensor model; check the output folder
   (a dataset of another config hash is refused);
2. write a run-state file with the config hash, then ``models/`` (deterministic bytes);
3. plan the frames; keep those whose record exists and whose files' sha256 verify, redo the rest;
4. each worker samples, renders, validates and writes its frames (record last, so a killed worker
   leaves no frame that looks complete);
5. assemble ``scene_camera/gt/gt_info.json`` per scene, ``camera.json`` and, last, ``dataset.json``.

Every frame is a pure function of (resolved config, split, scene, im): the same config and seed
give byte-identical files whatever the number of workers, the executor or interruptions (the
renderer's box filter makes Mitsuba's LLVM output independent of the thread count; measured).
Hidden files owned here: ``RUN_STATE`` at the dataset root.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import sys
import tempfile
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from . import layout
from .writer import STATUS_OK, failed_record, load_record, save_record, verify_record

RUN_STATE = ".polar6d-generate.json"
FORMAT_NAME = "polar6d-dataset"
FORMAT_VERSION = 1
FRAMES_PER_WORKER_PROCESS = 32  # recycle worker processes (Mitsuba grows with every load_dict)
VALIDATE_CHOICES = ("all", "sample", "off")
VALIDATE_SAMPLE_EVERY = 10  # "sample": frames with im_id % 10 == 0 (deterministic, part of the record)
PACKAGES = (
    "mitsuba",
    "drjit",
    "numpy",
    "scipy",
    "torch",
    "trimesh",
    "OpenEXR",
    "opencv-contrib-python-headless",
    "colour-science",
    "polar6d",
)


class GenerateError(ValueError):
    """A problem with the generate request (config, output folder, options), reported before writing."""


@dataclass
class GenerateResult:
    root: Path
    config_hash: str
    n_planned: int  # frames the config plans
    n_selected: int  # frames asked for this run (--frames)
    n_rendered: int  # rendered in this run
    n_resumed: int  # already on disk and verified
    n_failed: int  # frames that could not be sampled (status "failed" in dataset.json)
    n_redone: int  # records whose files were missing or corrupt, rendered again
    seconds: float
    low_agreement: list[tuple[str, int, int, float]] = field(default_factory=list)


def default_parallelism(n_frames: int, cpus: int | None = None) -> tuple[int, int]:
    """(workers, render threads per worker): one single-threaded worker per core (measured fastest on
    2 cores: sampling, ray-cast ground truth and file writing are serial Python per frame)."""
    cpus = max(1, cpus or len(os.sched_getaffinity(0)))
    workers = max(1, min(cpus, n_frames))
    return workers, max(1, cpus // workers)


def package_versions() -> dict[str, str | None]:
    from importlib.metadata import PackageNotFoundError, version

    out: dict[str, str | None] = {}
    for name in PACKAGES:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    out["python"] = ".".join(map(str, sys.version_info[:3]))
    return out


# ------------------------------------------------------------------------------------- preparation


@dataclass
class _Job:
    """Everything a worker needs, picklable (sent once per worker process / Ray task)."""

    root: str
    resolved_config: dict
    objects: dict  # {obj_id: ObjectModel}
    objects_info: dict  # {obj_id: objects.json entry}
    sensor_camera: dict | None
    render_threads: int
    validate: str
    min_agreement: float | None


def _load(config_path, seed):
    from .config import ConfigError, config_hash, load_config

    try:
        cfg = load_config(config_path)
        if seed is not None:
            cfg = cfg.with_seed(int(seed))
    except ConfigError as e:
        raise GenerateError(str(e)) from e
    return cfg, config_hash(cfg)


def _sensor_camera_dict(cfg) -> dict | None:
    """The config's polarisation camera model (a CameraModel dict) when raw/ is wanted, else None."""
    if cfg.sensor is None or not cfg.sensor.raw:
        return None
    from polarimetry.sensor import CameraModel

    d = cfg.sensor_camera_dict()
    try:
        return CameraModel.from_dict(d).to_dict()
    except (TypeError, ValueError, KeyError) as e:
        raise GenerateError(f"sensor: {e}") from e


def _check_out_dir(root: Path, config_hash: str) -> bool:
    """Raise if ``root`` holds something else; return True if it already holds this config's dataset."""
    if root.exists() and not root.is_dir():
        raise GenerateError(f"{root}: output path exists and is not a folder")
    if not root.exists() or not any(root.iterdir()):
        return False
    for name in (RUN_STATE, layout.MANIFEST):
        p = root / name
        if p.is_file():
            try:
                other = layout.read_json(p).get("config_hash")
            except (ValueError, AttributeError) as e:
                raise GenerateError(
                    f"{p}: unreadable ({e}); remove the folder or choose another --out"
                ) from e
            if other != config_hash:
                raise GenerateError(
                    f"{root}: holds a dataset of config hash {other}, this config's hash is {config_hash}; "
                    "choose another --out"
                )
            return True
    raise GenerateError(f"{root}: folder is not empty and holds no polar6d dataset; choose another --out")


def remove_temp_files(dirs: Iterable[Path]) -> int:
    """Remove leftovers of interrupted atomic writes (``.{name}.XXXXXXXX{suffix}``) under ``dirs``."""
    n = 0
    for d in dirs:
        if not d.is_dir():
            continue
        for dirpath, _, names in os.walk(d):
            for name in names:
                if name.startswith(".") and name != RUN_STATE and name.count(".") >= 2:
                    os.unlink(os.path.join(dirpath, name))
                    n += 1
    return n


# ----------------------------------------------------------------------------------------- workers

_JOB: _Job | None = None
_CFG = None
_JOB_FILE: str | None = None


def _init_process(render_threads: int, ignore_sigint: bool = True) -> None:
    """Per-process set-up, before any job exists: signals, heavy imports, Dr.Jit threads.

    Runs while the parent still prepares the objects, so imports overlap with that work. The
    process dies with its parent (no orphan keeps writing after a SIGKILL).
    """
    if ignore_sigint:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and terminates us
        signal.signal(signal.SIGTERM, _raise_exit)  # unwinds atomic writes, removing their temporaries
        _die_with_parent()
    import drjit as dr

    from polarimetry.spectral import srgb_to_camera_matrix

    from . import render, sampling, writer  # noqa: F401  (import cost paid here, not per frame)
    from .mitsuba_scene import require_variant
    from .spec import RenderSpec

    dr.set_thread_count(render_threads)
    require_variant(RenderSpec().variant)
    srgb_to_camera_matrix()  # the renderer's colour fit (imports colour-science): cached per process


def _use_job(job: _Job) -> None:
    global _JOB, _CFG
    from .config import load_config

    _JOB, _CFG = job, load_config(job.resolved_config)


def _init_worker(job: _Job, ignore_sigint: bool = True) -> None:
    """Process set-up and job in one go (in-process runs, Ray tasks)."""
    _init_process(job.render_threads, ignore_sigint)
    _use_job(job)


def _run_task(task: tuple[str, tuple[str, int, int]]) -> dict:
    """A pool task: (job pickle path, frame); the job is loaded once per worker process."""
    global _JOB_FILE, _BUSY
    job_file, frame = task
    if job_file != _JOB_FILE:
        import pickle

        with open(job_file, "rb") as f:
            _use_job(pickle.load(f))
        _JOB_FILE = job_file
    _BUSY = True
    try:
        return _run_frame(frame)
    finally:
        _BUSY = False


_BUSY = False  # a worker is inside a frame (its atomic writes must unwind on SIGTERM)


def _raise_exit(signum, frame):
    if not _BUSY:
        os._exit(128 + signum)  # idle: nothing to clean up, skip Mitsuba's slow interpreter teardown
    raise SystemExit(128 + signum)


def _die_with_parent(poll_s: float = 0.5) -> None:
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


def _validate_due(job: _Job, im_id: int) -> bool:
    return job.validate == "all" or (job.validate == "sample" and im_id % VALIDATE_SAMPLE_EVERY == 0)


def _run_frame(frame: tuple[str, int, int]) -> dict:
    """Sample, render, validate and write one frame in this worker; return its record."""
    from .render import render_frame, validate_render
    from .sampling import SamplingError, sample_frame
    from .writer import write_frame

    job = _JOB
    split, scene_id, im_id = frame
    models_dir = Path(job.root) / layout.MODELS_DIR
    try:
        spec = sample_frame(_CFG, job.objects, models_dir, split, scene_id, im_id)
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


_BSDF_ADAPTERS = ("twosided", "mask", "bumpmap", "normalmap")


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


def _run_chunk(job: _Job, frames: list[tuple[str, int, int]]) -> list[dict]:
    """A Ray task: set up this process, then run its frames in order."""
    _init_worker(job, ignore_sigint=False)
    return [_run_frame(f) for f in frames]


class _LocalPool:
    """Spawned worker processes, started before the job is ready (their imports overlap the parent's
    object preparation); the job travels as a pickle file, frames as tasks."""

    def __init__(self, workers: int, render_threads: int):
        import multiprocessing as mp

        self.workers = workers
        self.pool = mp.get_context("spawn").Pool(
            workers,
            initializer=_init_process,
            initargs=(render_threads,),
            maxtasksperchild=FRAMES_PER_WORKER_PROCESS,
        )

    def run(self, job: _Job, todo: list) -> Iterator[dict]:
        import pickle

        tmp = tempfile.mkdtemp(prefix="polar6d-job-")
        job_file = os.path.join(tmp, "job.pkl")
        try:
            with open(job_file, "wb") as f:
                pickle.dump(job, f, protocol=pickle.HIGHEST_PROTOCOL)
            yield from self.pool.imap_unordered(_run_task, [(job_file, fr) for fr in todo], chunksize=1)
            # every record is in: a normal close. terminate() here could hang for good in
            # Pool._help_stuff_finish (seen after 216 frames with recycled workers).
            self.pool.close()
            self.pool.join()
        except BaseException:
            self.terminate()
            raise
        finally:
            shutil.rmtree(tmp, ignore_errors=True)

    def terminate(self, timeout_s: float = 10.0) -> None:
        """Pool.terminate, bounded: it can block for good on the task queue's lock when a worker died
        holding it (seen after Ctrl-C), so after ``timeout_s`` the workers are killed and we move on."""
        import threading

        t = threading.Thread(target=self.pool.terminate, daemon=True)
        t.start()
        t.join(timeout_s)
        if t.is_alive():
            for p in list(getattr(self.pool, "_pool", [])):
                p.kill()
            return
        self.pool.join()


def _iter_in_process(job: _Job, todo: list) -> Iterator[dict]:
    _init_worker(job, ignore_sigint=False)
    for f in todo:
        yield _run_frame(f)


def _iter_ray(job: _Job, todo: list, workers: int, address: str | None) -> Iterator[dict]:
    import ray

    started = not ray.is_initialized()
    if started:
        kwargs = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
        if address is None:  # a local Ray with room for `workers` tasks of `render_threads` CPUs
            kwargs["num_cpus"] = max(1, workers) * job.render_threads
        ray.init(address=address, **kwargs)
    refs = []
    try:
        task = ray.remote(num_cpus=job.render_threads, max_calls=1)(_run_chunk)
        job_ref = ray.put(job)
        n_chunks = max(1, min(len(todo), workers * 4))
        size = max(1, min(FRAMES_PER_WORKER_PROCESS, math.ceil(len(todo) / n_chunks)))
        refs = [task.remote(job_ref, todo[i : i + size]) for i in range(0, len(todo), size)]
        while refs:
            done, refs = ray.wait(refs, num_returns=1)
            yield from ray.get(done[0])
    except BaseException:
        for r in refs:
            ray.cancel(r, force=True)
        raise
    finally:
        if started:
            ray.shutdown()


# ---------------------------------------------------------------------------------------- assembly


def _assemble(root: Path, cfg_resolved: dict, cfg_hash: str, plan: list, sensor: dict | None) -> dict:
    """Scene JSONs, camera.json and dataset.json (last) from the records of every planned frame on disk."""
    records = []
    for split, scene_id, im_id in plan:
        rec = load_record(root, split, scene_id, im_id)
        if rec is not None:
            records.append(rec)
    scenes: dict[tuple[str, int], list[dict]] = {}
    for rec in records:
        if rec["status"] == STATUS_OK:
            scenes.setdefault((rec["split"], rec["scene_id"]), []).append(rec)
    files: dict[str, str] = {}
    for (split, scene_id), recs in sorted(scenes.items()):
        d = layout.scene_dir(root, split, scene_id)
        content = {
            "scene_camera.json": {str(r["im_id"]): r["camera"] for r in recs},
            "scene_gt.json": {str(r["im_id"]): r["gt"] for r in recs},
            "scene_gt_info.json": {str(r["im_id"]): r["gt_info"] for r in recs},
        }
        for name, obj in content.items():
            layout.write_json(d / name, obj)
            files[(d / name).relative_to(root).as_posix()] = layout.sha256_file(d / name)
    ok = [r for r in records if r["status"] == STATUS_OK]
    if ok:
        c = ok[0]["camera"]
        K = c["cam_K"]
        bop_cam = {
            "cx": K[2],
            "cy": K[5],
            "fx": K[0],
            "fy": K[4],
            "width": c["width"],
            "height": c["height"],
            "depth_scale": c["depth_scale"],
        }
        layout.write_json(root / layout.CAMERA, bop_cam)
        files[layout.CAMERA] = layout.sha256_file(root / layout.CAMERA)
    for p in sorted((root / layout.MODELS_DIR).iterdir()):
        if p.is_file() and not p.name.startswith("."):
            files[p.relative_to(root).as_posix()] = layout.sha256_file(p)
    from polar6d import __version__

    manifest = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "generator": {"name": "polar6d", "version": __version__},
        "config": cfg_resolved,
        "config_hash": cfg_hash,
        "packages": package_versions(),
        "sensor_camera": sensor,
        "frames_planned": len(plan),
        "frames": [
            {
                "split": r["split"],
                "scene_id": r["scene_id"],
                "im_id": r["im_id"],
                "seed": r["seed"],
                "status": r["status"],
                **({"error": r["error"]} if "error" in r else {}),
                "files": r["files"],
                "validation": r.get("validation"),
            }
            for r in records
        ],
        "files": files,
    }
    layout.write_json(root / layout.MANIFEST, manifest)
    return manifest


# -------------------------------------------------------------------------------------------- main


def generate(
    config_path: str | Path | dict,
    out_dir: str | Path,
    frames: int | None = None,
    workers: int | None = None,
    seed: int | None = None,
    executor: str = "local",
    ray_address: str | None = None,
    render_threads: int | None = None,
    *,
    validate: str = "all",
    min_agreement: float | None = None,
    fail_below: bool = False,
    progress: bool = True,
) -> GenerateResult:
    """Render (or resume) the dataset of ``config_path`` into ``out_dir``.

    Args:
        config_path: scene config (YAML path, or a dict for ``load_config``).
        out_dir: dataset folder; created, or resumed when it holds a dataset of the same config hash.
        frames: render at most this many frames of the plan (the first ones); None = all.
        workers: worker processes (Ray: concurrent tasks); 0 = in this process; None = one per core.
        seed: overrides the config's dataset seed (changes the config hash).
        executor: ``"local"`` (multiprocessing, spawn) or ``"ray"``.
        ray_address: Ray cluster address (the output folder must be shared); None = a local Ray.
        render_threads: Dr.Jit threads per worker; None = cores / workers.
        validate: run ``render.validate_render`` on ``"all"`` frames, a deterministic ``"sample"``, or
            ``"off"``; its statistics go into the records and dataset.json.
        min_agreement: flag frames whose AoLP agreement (fraction in [0, 1]) is below this.
        fail_below: raise (after writing what was done) instead of warning for flagged frames.
        progress: show a tqdm bar (frames/s and ETA).

    Raises:
        GenerateError: bad config / options / output folder (nothing written), or flagged frames
            with ``fail_below``.
    """
    t0 = time.perf_counter()
    if executor not in ("local", "ray"):
        raise GenerateError(f"executor: expected 'local' or 'ray', got {executor!r}")
    if validate not in VALIDATE_CHOICES:
        raise GenerateError(f"validate: expected one of {VALIDATE_CHOICES}, got {validate!r}")
    for name, v in (("frames", frames), ("workers", workers), ("render_threads", render_threads)):
        if v is not None and (not isinstance(v, int) or v < (0 if name == "workers" else 1)):
            raise GenerateError(f"{name}: expected an integer >= {0 if name == 'workers' else 1}, got {v!r}")
    if min_agreement is not None and not 0.0 <= float(min_agreement) <= 1.0:
        raise GenerateError(f"min_agreement: expected a fraction in [0, 1], got {min_agreement!r}")

    cfg, cfg_hash = _load(config_path, seed)
    from .config import ConfigError
    from .sampling import plan_frames, prepare_objects

    plan = [(str(s), int(sc), int(im)) for s, sc, im in plan_frames(cfg)]
    sensor = _sensor_camera_dict(cfg)
    selected = plan if frames is None else plan[:frames]
    root = Path(out_dir)
    resuming = _check_out_dir(root, cfg_hash)

    # frames to do: no record, or a record whose files are missing / differ (read-only so far)
    todo, stale, n_resumed = [], [], 0
    for split, scene_id, im_id in selected:
        rec = load_record(root, split, scene_id, im_id) if resuming else None
        if rec is not None and not verify_record(root, rec):
            n_resumed += 1
            continue
        if rec is not None:
            stale.append(_record_file(root, split, scene_id, im_id))
        todo.append((split, scene_id, im_id))
    n_workers, n_threads = _parallelism(len(todo), workers, render_threads)

    pool = _LocalPool(n_workers, n_threads) if todo and executor == "local" and n_workers > 0 else None
    existed = root.exists()
    fresh = not existed or not any(root.iterdir())
    scene_dirs = sorted({layout.scene_dir(root, s, sc) for s, sc, _ in selected})
    try:
        try:
            objects = prepare_objects(cfg)  # validates meshes: still nothing written
        except (ConfigError, FileNotFoundError, ValueError) as e:
            raise GenerateError(f"{config_path}: {e}") from e
        root.mkdir(parents=True, exist_ok=True)
        resolved = cfg.resolved()
        layout.write_json(root / RUN_STATE, {"config_hash": cfg_hash, "config": resolved})
        remove_temp_files([root / layout.MODELS_DIR, *scene_dirs])
        objects_info = _write_models(root, cfg, objects)
        for p in stale:
            p.unlink()
    except BaseException:
        if pool is not None:
            pool.terminate()
        if fresh and root.exists():  # leave nothing behind from a run that could not start
            for p in root.iterdir() if existed else [root]:
                shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink()
        raise
    job = _Job(str(root), resolved, objects, objects_info, sensor, n_threads, validate, min_agreement)

    low: list[tuple[str, int, int, float]] = []
    n_failed = 0
    bar = _progress(len(selected), n_resumed, progress)
    try:
        if todo:
            if executor == "ray":
                it = _iter_ray(job, todo, max(1, n_workers), ray_address)
            else:
                it = pool.run(job, todo) if pool is not None else _iter_in_process(job, todo)
            for rec in it:
                n_failed += rec["status"] != STATUS_OK
                a = _agreement(rec)
                if min_agreement is not None and a is not None and a < min_agreement:
                    low.append((rec["split"], rec["scene_id"], rec["im_id"], a))
                    bar.write(
                        f"warning: frame {rec['split']}/{rec['scene_id']}/{rec['im_id']}: AoLP agreement "
                        f"{a:.3f} < {min_agreement}"
                    )
                bar.update(1)
    except BaseException:
        bar.close()
        if pool is not None:
            pool.terminate()
        remove_temp_files([root / layout.MODELS_DIR, *scene_dirs])
        raise
    bar.close()
    todo_set = set(todo)
    for split, scene_id, im_id in selected:  # earlier runs' failed frames count too
        if (split, scene_id, im_id) not in todo_set:
            rec = load_record(root, split, scene_id, im_id)
            n_failed += rec is not None and rec["status"] != STATUS_OK
    _assemble(root, resolved, cfg_hash, plan, sensor)
    result = GenerateResult(
        root, cfg_hash, len(plan), len(selected), len(todo), n_resumed, n_failed, len(stale),
        time.perf_counter() - t0, low,
    )  # fmt: skip
    if low and fail_below:
        raise GenerateError(
            f"{len(low)} frame(s) below the AoLP agreement threshold {min_agreement}: "
            + ", ".join(f"{s}/{sc}/{im} ({a:.3f})" for s, sc, im, a in low[:10])
        )
    return result


def _parallelism(n_todo: int, workers: int | None, render_threads: int | None) -> tuple[int, int]:
    """(workers, render threads): the defaults, or what was asked (threads default to cores / workers)."""
    n_workers, n_threads = default_parallelism(n_todo)
    if workers is not None:
        n_workers = workers
        n_threads = max(1, len(os.sched_getaffinity(0)) // max(1, workers))
    if render_threads is not None:
        n_threads = render_threads
    return n_workers, n_threads


def _record_file(root, split, scene_id, im_id) -> Path:
    from .writer import record_path

    return record_path(root, split, scene_id, im_id)


def _agreement(rec: dict) -> float | None:
    v = rec.get("validation") or {}
    a = v.get("aolp_agree_fraction")
    return None if a is None else float(a)


def _write_models(root: Path, cfg, objects: dict) -> dict:
    """models/ (PLY, models_info.json, objects.json) -> {obj_id: objects.json entry}."""
    from .assets import write_models
    from .sampling import object_materials

    write_models(root, objects, object_materials(cfg, objects))
    return layout.read_objects(root)


def _progress(total: int, initial: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(
        total=total, initial=initial, unit="frame", desc="generate", disable=not enabled, dynamic_ncols=True
    )
