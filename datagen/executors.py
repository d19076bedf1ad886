"""Where ``generate``'s frames run: in this process, in a local pool of spawned processes, or as Ray tasks.

All three are an ``Executor``: ``run(job, todo)`` yields one record per frame of ``todo`` (in any
order) and ``terminate()`` stops what is still running. Each frame is a pure function of the job
and the frame, so the executor never changes a dataset's bytes.
"""

from __future__ import annotations

import math
import os
import shutil
import tempfile
from collections.abc import Iterator
from typing import Protocol

from .worker import FRAMES_PER_WORKER_PROCESS, Job, init_process, init_worker, run_chunk, run_frame, run_task
from .writer import Frame


class Executor(Protocol):
    def run(self, job: Job, todo: list[Frame]) -> Iterator[dict]:
        """Render every frame of ``todo``; yield each record once the frame is on disk."""
        ...

    def terminate(self) -> None:
        """Stop the work still running (an interrupted or failed run); safe to call more than once."""
        ...


def make_executor(kind: str, workers: int, render_threads: int, ray_address: str | None = None) -> Executor:
    """The executor of ``kind``: ``"local"`` (``workers`` processes; 0 = this process) or ``"ray"``
    (``workers`` tasks at once).

    A local pool starts its processes now, so their imports overlap the parent's remaining set-up.
    """
    if kind == "ray":
        return RayExecutor(max(1, workers), ray_address)
    return LocalPool(workers, render_threads) if workers > 0 else InProcess()


class InProcess:
    """The frames one after the other in this process (no signal handlers are installed)."""

    def run(self, job: Job, todo: list[Frame]) -> Iterator[dict]:
        init_worker(job, ignore_sigint=False)
        for f in todo:
            yield run_frame(f)

    def terminate(self) -> None:
        pass


class LocalPool:
    """Spawned worker processes, started before the job is ready (their imports overlap the parent's
    object preparation); the job travels as a pickle file, frames as tasks."""

    def __init__(self, workers: int, render_threads: int):
        import multiprocessing as mp

        self.workers = workers
        self.pool = mp.get_context("spawn").Pool(
            workers,
            initializer=init_process,
            initargs=(render_threads,),
            maxtasksperchild=FRAMES_PER_WORKER_PROCESS,
        )

    def run(self, job: Job, todo: list[Frame]) -> Iterator[dict]:
        import pickle

        tmp = tempfile.mkdtemp(prefix="polar6d-job-")
        job_file = os.path.join(tmp, "job.pkl")
        try:
            with open(job_file, "wb") as f:
                pickle.dump(job, f, protocol=pickle.HIGHEST_PROTOCOL)
            yield from self.pool.imap_unordered(run_task, [(job_file, fr) for fr in todo], chunksize=1)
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


class RayExecutor:
    """Chunks of at most FRAMES_PER_WORKER_PROCESS frames as Ray tasks, ``workers`` of them at once on a
    local Ray (started and shut down here) or on the cluster at ``address``."""

    def __init__(self, workers: int, address: str | None = None):
        self.workers, self.address = workers, address

    def run(self, job: Job, todo: list[Frame]) -> Iterator[dict]:
        import ray

        started = not ray.is_initialized()
        if started:
            kwargs = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
            if self.address is None:  # a local Ray with room for `workers` tasks of `render_threads` CPUs
                kwargs["num_cpus"] = self.workers * job.render_threads
            ray.init(address=self.address, **kwargs)
        refs = []
        try:
            task = ray.remote(num_cpus=job.render_threads, max_calls=1)(run_chunk)
            job_ref = ray.put(job)
            n_chunks = max(1, min(len(todo), self.workers * 4))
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

    def terminate(self) -> None:
        pass  # run() cancels its tasks when it is interrupted
