"""Running shard jobs: in this process, in local worker processes (`workers`), or on a Dask
cluster (`scheduler`), with the workers' progress reports passed back through a queue.

Local workers die with the run. On Linux each asks the kernel to SIGKILL it when its parent
dies (`prctl(PR_SET_PDEATHSIG)`), so a SIGKILL of `enroll synthesize` leaves no worker writing
or waiting; anywhere, a worker checks before every sample and right before renaming a shard
into place that its parent is the one that started it, so no shard is renamed in once the
parent is gone. Ctrl-C stops the run at once: queued shards are cancelled and the running ones
stop at their next sample (an event every worker checks), their temporary files removed. The
workers ignore SIGINT themselves, from their first instruction (they inherit SIG_IGN), so a
Ctrl-C while they start prints no traceback of theirs.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from collections.abc import Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from contextlib import contextmanager
from typing import Callable, Union

from enroll.errors import MissingExtraError
from enroll.synth.shard_jobs import Report, SceneJob, ShardJob, write_job
from enroll.synth.writer import ShardInfo

Job = Union[ShardJob, SceneJob]

# in a worker process (`_init_worker`): where progress goes, the run's stop event, the parent
_QUEUE = None
_STOP = None
_PARENT: int | None = None

PR_SET_PDEATHSIG = 1  # linux/prctl.h


class _Orphaned(BaseException):
    """The worker's parent is gone: the worker writes nothing more and exits."""


def die_with_parent() -> None:
    """Ask the kernel to SIGKILL this process when its parent dies (Linux; elsewhere nothing)."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
    except (OSError, AttributeError):  # no prctl: the parent check before each rename holds
        pass


def _init_worker(queue, stop, parent: int) -> None:
    """In each worker process: die with the parent, where progress goes, the stop event; OpenCV
    on one thread (the workers already use every core: its own threads would only contend,
    measured 10-30 % more CPU per sample)."""
    global _QUEUE, _STOP, _PARENT
    die_with_parent()
    if os.getppid() != parent:  # the parent died before the prctl: it would never fire
        os._exit(1)
    _QUEUE, _STOP, _PARENT = queue, stop, parent
    import cv2

    cv2.setNumThreads(1)


def _guard() -> None:
    """Before each sample and each rename, in a worker: stop if the run was interrupted, and
    exit if the parent is gone."""
    if _PARENT is not None and os.getppid() != _PARENT:
        raise _Orphaned
    if _STOP is not None and _STOP.is_set():
        raise KeyboardInterrupt


def _write_any(job: Job, report: Report | None = None) -> ShardInfo:
    if report is None and _QUEUE is not None:
        q, file = _QUEUE, job.path.name
        report = lambda done: q.put((file, done))  # noqa: E731
    guard = _guard if _PARENT is not None else None
    try:
        return write_job(job, report, guard)
    except _Orphaned:  # the shard's temporary file is already removed
        os._exit(1)


def _drain(queue, moved) -> None:
    import queue as queue_mod

    while True:
        try:
            file, done = queue.get_nowait()
        except queue_mod.Empty:
            return
        moved(file, done)


@contextmanager
def _sigint_ignored() -> Iterator[None]:
    """SIGINT ignored for the block (processes started in it inherit that through exec);
    only the main thread may change it, elsewhere nothing changes."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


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
    stop = ctx.Event()
    ex = ProcessPoolExecutor(
        workers, mp_context=ctx, initializer=_init_worker, initargs=(queue, stop, os.getpid())
    )
    out = []
    try:
        with _sigint_ignored():  # the workers start (in submit) ignoring SIGINT
            pending = {ex.submit(_write_any, j) for j in jobs}
        while pending:
            timeout = 0.1 if queue is not None else None
            finished, pending = wait(pending, timeout, return_when=FIRST_COMPLETED)
            if queue is not None:
                _drain(queue, moved)
            for f in finished:
                out.append(f.result())
                done(out[-1])
    except BaseException:
        stop.set()  # the running shards stop at their next sample
        ex.shutdown(wait=True, cancel_futures=True)  # the queued ones never start
        raise
    ex.shutdown(wait=True)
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
        try:
            for f in as_completed(futures):
                out.append(f.result())
                done(out[-1])
        except BaseException:
            client.cancel(futures)  # Ctrl-C or a failed shard: the queued tasks never start
            raise
        return out
