"""One factory for the datatrove executors every sharded stage runs on (local, Slurm, Ray).

Stages are pure functions over a shard of episodes wrapped in a datatrove step; which
executor runs the shards is configuration, never stage code (no home-made
scheduler: docs/engineering.md, "Executors"). A fixed ``logging_dir`` per (tasks, config) is what makes datatrove's
completion markers skip finished ranks (docs/engineering.md, "Executors").
"""

from __future__ import annotations

import contextlib
import ctypes
import fcntl
import os
import signal
import sys
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from umibridge.config import ConfigError

EXECUTORS = ("local", "slurm", "ray")
PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


class OutputLocked(RuntimeError):
    """Another run (or a worker process left by one) still writes into this output."""


# resolved at import, in the parent: a dlopen in a forked child can deadlock on a loader lock that
# another thread of the parent held at the fork
_prctl = ctypes.CDLL(None, use_errno=True).prctl if sys.platform == "linux" else None


def die_with_parent(parent: int | None = None) -> None:
    """Linux: have the kernel SIGKILL this process when the thread that started it exits.

    A SIGKILLed launcher cannot stop its workers; without this they were re-parented to init and
    kept running (460 MB each, alive 95 minutes later). Exits at once if ``parent`` (the pid that
    forked this process) is already gone: it died between the fork and this call. No-op elsewhere.
    """
    if _prctl is None:
        return
    _prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    if parent is not None and os.getppid() != parent:
        os._exit(1)


_fork_guard = {"active": 0, "from_main_thread": False, "parent": 0}


def _before_fork() -> None:
    _fork_guard["from_main_thread"] = threading.current_thread() is threading.main_thread()
    _fork_guard["parent"] = os.getpid()


def _after_fork_in_child() -> None:
    # PDEATHSIG fires when the forking THREAD exits: only a fork from the main thread ties the
    # child to the whole parent process (a pool's helper thread may end while its children live)
    if _fork_guard["active"] and _fork_guard["from_main_thread"]:
        _fork_guard["active"] = 0  # the child's own forks are not tied to it unless it asks
        die_with_parent(_fork_guard["parent"])


os.register_at_fork(before=_before_fork, after_in_child=_after_fork_in_child)


@contextlib.contextmanager
def children_die_with_this_process() -> Iterator[None]:
    """Every process forked from the main thread inside this block dies when this process does.

    See :func:`die_with_parent`; it covers datatrove's pool workers and its multiprocess manager.
    """
    _fork_guard["active"] += 1
    try:
        yield
    finally:
        _fork_guard["active"] -= 1


@contextlib.contextmanager
def output_lock(path: str | Path) -> Iterator[None]:
    """Hold an exclusive ``flock`` on ``path`` (created; it records the holder's pid) for the block.

    The lock is the kernel's: it dies with its holders, so a lock left by a killed run is broken by
    itself, never by guessing from a pid. Forked workers inherit the open file and so hold the lock
    as long as any of them lives: a resumed run refuses to write while a worker of the previous one
    still does.

    Raises:
        OutputLocked: another process holds it.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "?"
            raise OutputLocked(f"{path} is held by another run (pid {holder}, or a worker process it started); "
                               "wait for it to finish or stop it") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        os.close(fd)  # the lock goes with the last open copy (a worker's, if one outlives this block)


def available_cores() -> int:
    """CPUs this process may run on (its affinity mask: what a Slurm or container limit leaves)."""
    return len(os.sched_getaffinity(0))


def cpu_start_method() -> str:
    """How the local executor should start worker processes for a CPU-only stage.

    datatrove's default, ``forkserver``, makes every worker re-import the stage's libraries: ~6 s
    for LeRobot on 2 cores (measured), which made a 2-worker conversion of 4 short episodes 3-4x
    SLOWER than one worker. ``fork`` inherits the parent's imports for free, and is safe when the
    parent runs no other Python thread (no lock can be held across the fork) and has not touched
    CUDA (CPU stages never do). Idle library threads are dealt with first: zarr's I/O loop and
    executor (started by any zarr read, e.g. a UMI zip or the synthetic writer) are stopped with
    zarr's own exit hook, and tqdm's progress monitors (left by any earlier progress bar) with
    ``TMonitor.exit``; both libraries start them again on their next use. fsspec's ``fsspecIO``
    loop (started by HF ``datasets`` reads) is reset in the child by fsspec's own at-fork hook.
    Any other thread keeps ``forkserver``.
    """
    import time

    if sys.platform != "linux":
        return "forkserver"
    if "tqdm._monitor" in sys.modules:
        monitor = sys.modules["tqdm._monitor"].TMonitor
        for thread in threading.enumerate():
            if isinstance(thread, monitor):
                thread.exit()  # sets its stop event and joins it
    if "zarr.core.sync" in sys.modules:
        sys.modules["zarr.core.sync"].cleanup_resources()
        deadline = time.monotonic() + 1.0  # the loop's executor threads exit a few ms after the loop closes
        while len(_fork_unsafe_threads()) > 1 and time.monotonic() < deadline:
            time.sleep(0.01)
    return "fork" if len(_fork_unsafe_threads()) == 1 else "forkserver"


def _fork_unsafe_threads() -> list:
    """Live threads other than those whose library resets them in a forked child (the main thread counts)."""
    return [t for t in threading.enumerate() if t.name != "fsspecIO"]


@dataclass
class ExecutorConfig:
    """Where a sharded stage's tasks run: one block every stage shares (``--executor.kind slurm`` ...).

    Attributes:
        kind: one of :data:`EXECUTORS` (datatrove's local, Slurm or Ray executor).
        workers: concurrent tasks (local: processes, capped at the task count; Slurm: array jobs at
            once; Ray: actors).
        partition: Slurm partition (None: the cluster's default).
        time: Slurm time limit per task.
        cpus_per_task: CPUs per Slurm or Ray task.
        mem_per_cpu: Slurm ``--mem-per-cpu`` (None: the cluster's default).
        gpus_per_task: GPUs per Slurm or Ray task (None: none asked for).
    """

    kind: str = "local"
    workers: int = 1
    partition: str | None = None
    time: str = "08:00:00"
    cpus_per_task: int = 1
    mem_per_cpu: str | None = None
    gpus_per_task: int | None = None

    def __post_init__(self) -> None:
        if self.kind not in EXECUTORS:
            raise ConfigError(f"unknown executor {self.kind!r}; choose one of {list(EXECUTORS)}")
        if self.workers < 1 or self.cpus_per_task < 1:
            raise ConfigError(f"executor workers and cpus_per_task must be >= 1, got {self.workers}, "
                              f"{self.cpus_per_task}")
        if self.gpus_per_task is not None and self.gpus_per_task < 0:
            raise ConfigError(f"executor gpus_per_task must be >= 0, got {self.gpus_per_task}")


def make_executor(
    cfg: ExecutorConfig,
    pipeline: list,
    tasks: int,
    logging_dir: str | Path,
    *,
    depends: Any = None,
    job_name: str = "umibridge",
    start_method: str = "forkserver",
):
    """Build the datatrove executor ``cfg.kind`` for ``pipeline`` over ``tasks`` ranks.

    Args:
        cfg: where and how wide the tasks run.
        pipeline: datatrove steps (or plain callables ``(data, rank, world_size)``).
        tasks: number of ranks (shards).
        logging_dir: datatrove's logging and completion folder; keep it fixed across re-runs.
        depends: an executor that must finish first.
        job_name: Slurm job name.
        start_method: how the local executor starts its worker processes (``forkserver``, datatrove's
            default, or ``fork``: see :func:`cpu_start_method`).
    """
    gpu = {} if cfg.gpus_per_task is None else {"gpus_per_task": cfg.gpus_per_task}
    if cfg.kind == "local":
        from datatrove.executor import LocalPipelineExecutor

        return LocalPipelineExecutor(pipeline=pipeline, tasks=tasks, workers=min(cfg.workers, tasks),
                                     logging_dir=str(logging_dir), depends=depends, start_method=start_method)
    if cfg.kind == "slurm":
        from datatrove.executor import SlurmPipelineExecutor

        sbatch_args = {} if cfg.mem_per_cpu is None else {"mem-per-cpu": cfg.mem_per_cpu}
        return SlurmPipelineExecutor(
            pipeline=pipeline, tasks=tasks, workers=cfg.workers, time=cfg.time, partition=cfg.partition,
            cpus_per_task=cfg.cpus_per_task, sbatch_args=sbatch_args, logging_dir=str(logging_dir),
            depends=depends, job_name=job_name, **gpu,
        )
    from datatrove.executor import RayPipelineExecutor

    return RayPipelineExecutor(pipeline=pipeline, tasks=tasks, workers=cfg.workers, logging_dir=str(logging_dir),
                               depends=depends, cpus_per_task=cfg.cpus_per_task, **gpu)
