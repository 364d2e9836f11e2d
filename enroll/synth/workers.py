"""Running shard jobs: in this process, in local worker processes (`workers`), or on a Dask
cluster (`scheduler`), with the workers' progress reports passed back through a queue."""

from __future__ import annotations

import os
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Callable, Union

from enroll.errors import MissingExtraError
from enroll.synth.shard_jobs import Report, SceneJob, ShardJob, write_job
from enroll.synth.writer import ShardInfo

Job = Union[ShardJob, SceneJob]

_QUEUE = None  # in a worker process: the queue its progress reports go to (`_init_worker`)


def _init_worker(queue) -> None:
    """In each worker process: where progress goes; OpenCV on one thread (the workers already
    use every core: its own threads would only contend, measured 10-30 % more CPU per sample)."""
    global _QUEUE
    import cv2

    cv2.setNumThreads(1)
    _QUEUE = queue


def _write_any(job: Job, report: Report | None = None) -> ShardInfo:
    if report is None and _QUEUE is not None:
        q, file = _QUEUE, job.path.name
        report = lambda done: q.put((file, done))  # noqa: E731
    return write_job(job, report)


def _drain(queue, moved) -> None:
    import queue as queue_mod

    while True:
        try:
            file, done = queue.get_nowait()
        except queue_mod.Empty:
            return
        moved(file, done)


def run_jobs(
    jobs: list[Job],
    workers: int,
    scheduler: str | None,
    done: Callable[[ShardInfo], None],
    moved: Callable[[str, int], None] | None = None,
) -> list[ShardInfo]:
    """Write every job's shard on `workers` local processes (0: one per core) or on the Dask
    scheduler at `scheduler`; done(info) as each finishes, moved(file, samples made) while
    they are written."""
    if not jobs:
        return []
    if scheduler is not None:
        return _run_dask(jobs, scheduler, done)
    workers = workers or os.cpu_count() or 1
    workers = max(1, min(workers, len(jobs)))
    if workers == 1:
        out = []
        for j in jobs:
            file = j.path.name
            report = (lambda n, f=file: moved(f, n)) if moved is not None else None
            out.append(_write_any(j, report))
            done(out[-1])
        return out
    import multiprocessing as mp

    # spawn: the parent has open3d and h5py loaded, which do not survive a fork reliably
    ctx = mp.get_context("spawn")
    queue = ctx.Queue() if moved is not None else None
    with ProcessPoolExecutor(
        workers, mp_context=ctx, initializer=_init_worker, initargs=(queue,)
    ) as ex:
        pending = {ex.submit(_write_any, j) for j in jobs}
        out = []
        try:
            while pending:
                timeout = 0.1 if queue is not None else None
                finished, pending = wait(pending, timeout, return_when=FIRST_COMPLETED)
                if queue is not None:
                    _drain(queue, moved)
                for f in finished:
                    out.append(f.result())
                    done(out[-1])
        except BaseException:
            for f in pending:
                f.cancel()
            raise
    if queue is not None:  # the workers have exited: their last reports are in the queue
        _drain(queue, moved)
        queue.close()
    return out


def _run_dask(jobs: list[Job], address: str, done: Callable[[ShardInfo], None]) -> list[ShardInfo]:
    try:
        from distributed import Client, as_completed
    except ImportError as e:
        raise MissingExtraError("distributed", "dask") from e
    with Client(address) as client:
        futures = client.map(_write_any, jobs, pure=False)
        out = []
        for f in as_completed(futures):
            out.append(f.result())
            done(out[-1])
        return out
