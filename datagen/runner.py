"""Generate a dataset from a scene config: plan, render in workers (or Ray tasks), resume, assemble.

Order of work (nothing is written before everything is validated):

1. check the options (``GenerateOptions``); load + validate the config, then ``preflight`` it (mesh
   files, memory) once, here; check the sensor model and the output folder (a dataset of another
   config hash is refused) and plan the frames (``plan.py``: those whose record exists and whose
   files' sha256 verify are kept, the rest redone);
2. prepare the objects (meshes), write a run-state file with the config hash, then ``models/``
   (deterministic bytes);
3. each worker (``worker.py``, run by an ``executors.py`` executor) samples, renders, validates and
   writes its frames (record last, so a killed worker leaves no frame that looks complete);
4. assemble ``scene_camera/gt/gt_info.json`` per scene, ``camera.json`` and, last, ``dataset.json``
   (``manifest.py``).

Every frame is a pure function of (resolved config, split, scene, im): the same config and seed
give byte-identical files whatever the number of workers, the executor or interruptions (the
renderer's box filter makes Mitsuba's LLVM output independent of the thread count; measured).
"""

from __future__ import annotations

import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

from . import layout
from .executors import Executor, make_executor
from .manifest import assemble, package_versions, write_models
from .options import VALIDATE_CHOICES, GenerateError, GenerateOptions, default_parallelism
from .plan import RUN_STATE, FramePlan, plan_run, remove_temp_files
from .worker import Job
from .writer import STATUS_OK

__all__ = [
    "RUN_STATE",
    "VALIDATE_CHOICES",
    "GenerateError",
    "GenerateOptions",
    "GenerateResult",
    "default_parallelism",
    "generate",
    "package_versions",
    "remove_temp_files",
]


@dataclass
class GenerateResult:
    """What a ``generate`` run did (frame counts of this run and of the dataset on disk)."""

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
        frames, workers, seed, executor, ray_address, render_threads, validate, min_agreement,
            fail_below, progress: the run's ``GenerateOptions`` (see there).

    Raises:
        GenerateError: bad config / options / output folder (nothing written), or flagged frames
            with ``fail_below``.
    """
    t0 = time.perf_counter()
    opts = GenerateOptions(
        frames=frames, workers=workers, seed=seed, executor=executor, ray_address=ray_address,
        render_threads=render_threads, validate=validate, min_agreement=min_agreement,
        fail_below=fail_below, progress=progress,
    )  # fmt: skip
    cfg, cfg_hash = _load(config_path, opts.seed)
    resolved = cfg.resolved()
    sensor = _sensor_camera_dict(cfg)
    root = Path(out_dir)
    plan = plan_run(cfg, root, cfg_hash, opts.frames)
    n_workers, n_threads = opts.parallelism(len(plan.todo))
    # started before the objects are prepared: a local pool's imports overlap that work
    backend = make_executor(opts.executor, n_workers, n_threads, opts.ray_address) if plan.todo else None
    objects, objects_info = _start_dataset(root, config_path, cfg, cfg_hash, resolved, plan, backend)
    job = Job(str(root), cfg, objects, objects_info, sensor, n_threads, opts.validate)
    n_failed, low = _render(backend, job, plan, opts, root)
    n_failed += plan.n_failed_kept
    assemble(root, resolved, cfg_hash, plan.planned, sensor)
    result = GenerateResult(
        root, cfg_hash, len(plan.planned), len(plan.selected), len(plan.todo), plan.n_resumed, n_failed,
        len(plan.stale), time.perf_counter() - t0, low,
    )  # fmt: skip
    if low and opts.fail_below:
        raise GenerateError(
            f"{len(low)} frame(s) below the AoLP agreement threshold {opts.min_agreement}: "
            + ", ".join(f"{s}/{sc}/{im} ({a:.3f})" for s, sc, im, a in low[:10])
        )
    return result


def _load(config_path, seed):
    """(validated SceneConfig, its hash): the config with ``seed`` applied, preflighted on this machine."""
    from .config import ConfigError, config_hash, load_config
    from .preflight import preflight

    try:
        cfg = load_config(config_path)
        if seed is not None:
            cfg = cfg.with_seed(int(seed))
        preflight(cfg)
    except ConfigError as e:
        raise GenerateError(e.reason, e.key_path) from e
    return cfg, config_hash(cfg)


def _sensor_camera_dict(cfg) -> dict | None:
    """The config's polarisation camera model (a CameraModel dict) when raw/ is wanted, else None."""
    if cfg.sensor is None or not cfg.sensor.raw:
        return None
    return cfg.sensor_camera_dict()


def _start_dataset(
    root: Path, config_path, cfg, cfg_hash: str, resolved: dict, plan: FramePlan, backend: Executor | None
) -> tuple[dict, dict]:
    """Prepare the objects, then write the run state and ``models/`` and drop stale records
    -> (objects, objects_info). A run that fails here stops ``backend`` and leaves nothing behind in
    a folder it found empty."""
    from .config import ConfigError
    from .sampling import prepare_objects

    existed = root.exists()
    fresh = not existed or not any(root.iterdir())
    try:
        try:
            objects = prepare_objects(cfg)  # validates meshes: still nothing written
        except (ConfigError, FileNotFoundError, ValueError) as e:
            raise GenerateError(str(e), str(config_path)) from e
        root.mkdir(parents=True, exist_ok=True)
        layout.write_json(root / RUN_STATE, {"config_hash": cfg_hash, "config": resolved})
        remove_temp_files([root / layout.MODELS_DIR, *plan.scene_dirs(root)])
        objects_info = write_models(root, cfg, objects)
        plan.drop_stale()
    except BaseException:
        if backend is not None:
            backend.terminate()
        if fresh and root.exists():
            for p in root.iterdir() if existed else [root]:
                shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink()
        raise
    return objects, objects_info


def _render(
    backend: Executor | None, job: Job, plan: FramePlan, opts: GenerateOptions, root: Path
) -> tuple[int, list[tuple[str, int, int, float]]]:
    """Run the plan's to-do frames with a progress bar -> (frames failed, frames below min_agreement).
    An interrupted run stops the workers and removes their half-written files."""
    low: list[tuple[str, int, int, float]] = []
    n_failed = 0
    bar = _progress(len(plan.selected), plan.n_resumed, opts.progress)
    try:
        for rec in backend.run(job, plan.todo) if backend is not None else ():
            n_failed += rec["status"] != STATUS_OK
            a = _agreement(rec)
            if opts.min_agreement is not None and a is not None and a < opts.min_agreement:
                low.append((rec["split"], rec["scene_id"], rec["im_id"], a))
                bar.write(
                    f"warning: frame {rec['split']}/{rec['scene_id']}/{rec['im_id']}: AoLP agreement "
                    f"{a:.3f} < {opts.min_agreement}"
                )
            bar.update(1)
    except BaseException:
        bar.close()
        if backend is not None:
            backend.terminate()
        remove_temp_files([root / layout.MODELS_DIR, *plan.scene_dirs(root)])
        raise
    bar.close()
    return n_failed, low


def _agreement(rec: dict) -> float | None:
    v = rec.get("validation") or {}
    a = v.get("aolp_agree_fraction")
    return None if a is None else float(a)


def _progress(total: int, initial: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(
        total=total, initial=initial, unit="frame", desc="generate", disable=not enabled, dynamic_ncols=True
    )
