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
import time
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from functools import cache, partial
from pathlib import Path
from typing import Any

from umibridge.config import ConfigError

EXECUTORS = ("local", "slurm", "ray")
PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


class OutputLocked(RuntimeError):
    """Another run (or a worker process left by one) still writes into this output."""


class WorkerDied(RuntimeError):
    """A worker process of a local run died before its task finished (e.g. SIGKILLed by the OOM killer).

    The run stops; the tasks that completed keep their completion markers, so running the same
    command again resumes with the others.

    Attributes:
        ranks: the tasks whose worker died under them (none: only an idle worker died).
        causes: per rank, how its worker ended (``killed by SIGKILL``, ``exit code 3``...).
        idle: how each worker that died between two tasks ended.
    """

    def __init__(self, causes: dict[int, str], idle: list[str], tasks: int, completed: int,
                 logging_dir: str) -> None:
        self.ranks = sorted(causes)
        self.causes = dict(sorted(causes.items()))
        self.idle = list(idle)
        died = [f"task {rank} of {tasks}: {cause}" for rank, cause in self.causes.items()]
        died += [f"an idle worker: {cause}" for cause in self.idle]
        text = "; ".join(died)
        oom = " (SIGKILL is what the kernel's out-of-memory killer sends: see `dmesg`)" if "SIGKILL" in text else ""
        super().__init__(f"a worker process of the run died ({text}){oom}; {completed} of {tasks} tasks are "
                         f"complete in {logging_dir}: run the same command again to resume the rest")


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


def output_lock_path(out: str | Path) -> Path:
    """The lock file of the output ``out`` itself (``.<name>.lock`` beside it), for :func:`output_lock`.

    Every run that writes ``out`` takes it, whatever staging folder it uses: ``convert egodex --out
    D/egodex`` (staging ``D/.egodex.staging``) and ``convert all --out D`` (staging ``D.staging/egodex``)
    locked only their own staging folders, so both wrote ``D/egodex.partial`` at once and left
    ``D/egodex`` with only its build record (3 of 4 races). Beside ``out``, not in it, so that a lock
    never makes an empty output folder look used.
    """
    out = Path(out)
    return out.with_name(f".{out.name}.lock")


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


def _worker(conn: Any, payload: bytes) -> None:
    """A local run's worker process: run each rank the parent sends (None: stop), send back ``(ok, value)``.

    Every task unpickles its own copy of the executor and its pipeline, as from datatrove's pool (the
    steps keep per-task stats and state).
    """
    from multiprocess.pool import ExceptionWithTraceback, MaybeEncodingError
    from multiprocess.reduction import ForkingPickler

    while True:
        try:
            rank = conn.recv()
        except EOFError:  # the parent is gone
            return
        if rank is None:
            return
        try:
            result = (True, ForkingPickler.loads(payload)(rank))
        except Exception as e:  # the parent re-raises it, with this traceback as its cause
            result = (False, ExceptionWithTraceback(e, e.__traceback__))
        try:
            conn.send(result)
        except Exception as e:  # a value that does not pickle
            conn.send((False, MaybeEncodingError(e, result[1])))


def _how_it_ended(exitcode: int | None) -> str:
    if exitcode is not None and exitcode < 0:
        try:
            return f"killed by {signal.Signals(-exitcode).name}"
        except ValueError:
            return f"killed by signal {-exitcode}"
    return f"exit code {exitcode}"


@cache
def _local_executor_class() -> type:
    """:class:`LocalExecutor`, defined on first use: importing datatrove takes 0.5 s (measured), which
    the modules that only read :func:`available_cores` should not pay.
    """
    import multiprocess
    from datatrove.executor import LocalPipelineExecutor
    from datatrove.utils.logging import logger
    from datatrove.utils.stats import PipelineStats
    from multiprocess.connection import wait
    from multiprocess.reduction import ForkingPickler

    class LocalExecutor(LocalPipelineExecutor):
        """datatrove's local executor whose parent notices a worker process that died under its task.

        With ``workers > 1`` datatrove runs the ranks on a ``multiprocess`` pool, which replaces a dead
        worker but never completes the task that worker held: a SIGKILLed worker (the OOM killer's way)
        hung the run at ``N-1/N tasks completed``. Watching that pool needs its private worker list, and
        a worker killed while it holds one of the pool's shared queue locks (an idle worker holds the
        read lock while it waits) blocks the other workers and the pool's own ``terminate``. So the ranks
        run here on worker processes of the same start method, each with a pipe of its own (no lock
        is shared), and the parent waits on those pipes and on the processes: when a worker dies, no
        other task starts, the tasks in progress finish (their work is kept), and :class:`WorkerDied`
        is raised. Ranks, completion markers, logs and stats stay datatrove's (``_launch_run_for_rank``).
        A task that raises fails the run at once, as in datatrove; ``workers = 1`` runs the ranks
        in-process, as datatrove does (a kill there ends the run itself).
        """

        def run(self):  # noqa: D102 - datatrove's LocalPipelineExecutor.run (0.9-0.10), its pool replaced
            if self.workers == 1:
                return super().run()
            if self.depends:
                if not self.depends._launched:
                    logger.info(f'Launching dependency job "{self.depends}"')
                    self.depends.run()
                while (incomplete := len(self.depends.get_incomplete_ranks(skip_completed=True))) > 0:
                    logger.info(f"Dependency job still has {incomplete}/{self.depends.world_size} tasks. Waiting...")
                    time.sleep(2 * 60)
            self._launched = True
            if all(map(self.is_rank_completed, self._local_ranks())):
                logger.info(f"Not doing anything as all {self.local_tasks} tasks have already been completed.")
                return None
            self.save_executor_as_json()
            mg = multiprocess.Manager()
            try:
                ranks_q = mg.Queue()
                for i in range(self.workers):
                    ranks_q.put(i)
                ranks_to_run = self.get_incomplete_ranks(self._local_ranks())
                if (skipped := self.local_tasks - len(ranks_to_run)) > 0:
                    logger.info(f"Skipping {skipped} already completed tasks")
                task = partial(self._launch_run_for_rank, ranks_q=ranks_q, completed=mg.Value("i", skipped),
                               completed_lock=mg.Lock())
                stats = sum(self._run_workers(task, ranks_to_run), start=PipelineStats())
                with self.logging_dir.open("stats.json", "wt") as statsfile:
                    stats.save_to_disk(statsfile)
                logger.success(stats.get_repr(f"All {self.local_tasks} tasks"))
                return stats
            finally:
                mg.shutdown()

        def _local_ranks(self) -> range:
            return range(self.local_rank_offset, self.local_rank_offset + self.local_tasks)

        def _run_workers(self, task: Any, ranks: list[int]) -> list:
            """``task(rank)`` for every rank, one at a time per worker process; the stats of each.

            Raises:
                WorkerDied: a worker process ended before its task did (or, idle, before the last
                    task started).
            """
            ctx = multiprocess.get_context(self.start_method)
            payload = bytes(ForkingPickler.dumps(task))  # pickled once, not once per task
            conns: dict[Any, Any] = {}  # worker process -> the parent's end of its pipe
            ok = False
            try:
                # started from this thread: inside children_die_with_this_process they die with it
                for i in range(min(self.workers, len(ranks))):
                    ours, theirs = ctx.Pipe()
                    proc = ctx.Process(target=_worker, args=(theirs, payload), name=f"umibridge-worker-{i}",
                                       daemon=True)
                    proc.start()
                    theirs.close()
                    conns[proc] = ours
                todo, stats = deque(ranks), []
                idle, busy = list(conns), {}  # busy: worker -> its rank
                lost: dict[int, str] = {}  # rank -> how its worker ended
                idle_deaths: list[str] = []
                while busy or (todo and idle and not (lost or idle_deaths)):
                    while todo and idle and not (lost or idle_deaths):
                        proc, rank = idle.pop(), todo.popleft()
                        try:
                            conns[proc].send(rank)
                        except OSError:  # it died idle, after the last wait
                            todo.appendleft(rank)
                            proc.join()
                            idle_deaths.append(_how_it_ended(proc.exitcode))
                            continue
                        busy[proc] = rank
                    if not (busy or idle):
                        break
                    ready = set(wait([conns[p] for p in busy] + [p.sentinel for p in (*idle, *busy)]))
                    for proc in [*busy, *idle]:
                        if proc in busy and conns[proc] in ready:
                            try:
                                done, value = conns[proc].recv()
                            except EOFError:  # it died: its sentinel says how
                                pass
                            else:
                                del busy[proc]
                                if not done:
                                    raise value  # the task's own exception, as from datatrove's pool
                                stats.append(value)
                                idle.append(proc)
                        # a dead worker's last result is in its pipe by now, which this wait saw too
                        if proc.sentinel in ready:
                            # its pipes close before the kernel lets it be reaped: poll saw no status yet
                            proc.join(timeout=10)
                            cause = _how_it_ended(proc.exitcode)
                            if proc in busy:
                                rank = busy.pop(proc)
                                logger.error(f"task {rank}: its worker process (pid {proc.pid}) {cause}; no "
                                             f"other task starts, {len(busy)} in progress finish first")
                                lost[rank] = cause
                            else:
                                logger.error(f"an idle worker process (pid {proc.pid}) {cause}; no other task "
                                             f"starts, {len(busy)} in progress finish first")
                                idle.remove(proc)
                                idle_deaths.append(cause)
                incomplete = self.get_incomplete_ranks(self._local_ranks())
                if incomplete and (lost or idle_deaths):
                    raise WorkerDied(lost, idle_deaths, self.world_size, self.local_tasks - len(incomplete),
                                     str(self.logging_dir.path))
                ok = True
                return stats
            finally:
                self._stop(conns, graceful=ok)

        @staticmethod
        def _stop(conns: dict[Any, Any], graceful: bool) -> None:
            """End the worker processes: asked to (a finished run) or terminated (a failed one), then joined."""
            for proc, conn in conns.items():
                if graceful and proc.is_alive():
                    with contextlib.suppress(OSError):
                        conn.send(None)
                elif proc.is_alive():
                    proc.terminate()
            for proc, conn in conns.items():
                proc.join(timeout=10)
                if proc.is_alive():
                    proc.kill()
                    proc.join()
                conn.close()

    LocalExecutor.__module__, LocalExecutor.__qualname__ = __name__, "LocalExecutor"
    return LocalExecutor


def __getattr__(name: str) -> Any:
    # `LocalExecutor` is importable (pickle finds the executor's class by this name in a worker)
    if name == "LocalExecutor":
        return _local_executor_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


@dataclass
class ExecutorConfig:
    """Where a sharded stage's tasks run: one block every stage shares (``--executor.kind slurm`` ...)."""

    kind: str = "local"
    """one of :data:`EXECUTORS` (datatrove's local, Slurm or Ray executor)."""
    workers: int = 1
    """concurrent tasks (local: processes, capped at the task count; Slurm: array jobs at once; Ray: actors)."""
    partition: str | None = None
    """Slurm partition (None: the cluster's default)."""
    time: str = "08:00:00"
    """Slurm time limit per task."""
    cpus_per_task: int = 1
    """CPUs per Slurm or Ray task."""
    mem_per_cpu: str | None = None
    """Slurm ``--mem-per-cpu`` (None: the cluster's default)."""
    gpus_per_task: int | None = None
    """GPUs per Slurm or Ray task (None: none asked for)."""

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
        return _local_executor_class()(pipeline=pipeline, tasks=tasks, workers=min(cfg.workers, tasks),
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
