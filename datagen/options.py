"""The options of one ``generate`` run, checked once when they are made, and the generate request's error."""

from __future__ import annotations

import os
from dataclasses import dataclass

from polar6d.errors import Polar6dError

EXECUTORS = ("local", "ray")
VALIDATE_CHOICES = ("all", "sample", "off")


class GenerateError(Polar6dError):
    """A problem with the generate request (config, output folder, options), reported before writing."""


@dataclass(frozen=True)
class GenerateOptions:
    """How to run ``generate`` (all but the config and the output folder); a bad value raises at creation.

    Attributes:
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
    """

    frames: int | None = None
    workers: int | None = None
    seed: int | None = None
    executor: str = "local"
    ray_address: str | None = None
    render_threads: int | None = None
    validate: str = "all"
    min_agreement: float | None = None
    fail_below: bool = False
    progress: bool = True

    def __post_init__(self) -> None:
        if self.executor not in EXECUTORS:
            raise GenerateError(f"expected 'local' or 'ray', got {self.executor!r}", "executor")
        if self.validate not in VALIDATE_CHOICES:
            raise GenerateError(f"expected one of {VALIDATE_CHOICES}, got {self.validate!r}", "validate")
        for name, minimum in (("frames", 1), ("workers", 0), ("render_threads", 1)):
            v = getattr(self, name)
            if v is not None and (not isinstance(v, int) or v < minimum):
                raise GenerateError(f"expected an integer >= {minimum}, got {v!r}", name)
        if self.min_agreement is not None and not 0.0 <= float(self.min_agreement) <= 1.0:
            raise GenerateError(f"expected a fraction in [0, 1], got {self.min_agreement!r}", "min_agreement")

    def parallelism(self, n_todo: int) -> tuple[int, int]:
        """(workers, render threads) for ``n_todo`` frames: the defaults, or what was asked (threads
        default to cores / workers)."""
        cpus = max(1, len(os.sched_getaffinity(0)))
        n_workers = default_parallelism(n_todo, cpus)[0] if self.workers is None else self.workers
        n_threads = self.render_threads or max(1, cpus // max(1, n_workers))  # 0 workers: this process
        return n_workers, n_threads


def default_parallelism(n_frames: int, cpus: int | None = None) -> tuple[int, int]:
    """(workers, render threads per worker): one single-threaded worker per core (measured fastest on
    2 cores: sampling, ray-cast ground truth and file writing are serial Python per frame)."""
    cpus = max(1, cpus or len(os.sched_getaffinity(0)))
    workers = max(1, min(cpus, n_frames))
    return workers, max(1, cpus // workers)
