"""Hardening: the local executor's parent notices a worker process that died under its task (the OOM
killer's SIGKILL), and the bench contract's finer interleaving and `make bench` running every bench.

datatrove's pool replaces a killed worker, but the task it held never completes: the run used to wait
forever at ``N-1/N tasks completed``. Each such run here is a subprocess with a timeout, so a regression
fails instead of hanging the suite.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
linux_only = pytest.mark.skipif(sys.platform != "linux", reason="worker processes and signals as on Linux")

RUN_TIMEOUT_S = 120  # a run here takes ~1-3 s on 2 busy cores; a hang reaches this

# The ranks each attempt ran go to ran/<attempt>-<rank>. Rank 1 of the first attempt ends its own
# worker process (a signal or an exit); rank 0 is still running then and finishes after it (the parent
# lets the tasks in progress complete); the second attempt dies nowhere.
SCRIPT = textwrap.dedent("""
    import os, signal, sys, time
    from pathlib import Path
    from umibridge.executors import ExecutorConfig, WorkerDied, make_executor

    tmp, attempt, start_method, death = Path(sys.argv[1]), sys.argv[2], sys.argv[3], sys.argv[4]
    (tmp / "ran").mkdir(exist_ok=True)

    def step(data, rank, world_size, tmp=tmp, attempt=attempt, death=death):  # defaults: pickled with it
        import os, signal, time  # a forkserver worker has none of this script's globals
        if attempt == "first" and rank == 1:
            (tmp / "dying").touch()
            if death == "exit":
                os._exit(3)
            os.kill(os.getpid(), getattr(signal, death))
        if attempt == "first" and rank == 0:
            deadline = time.monotonic() + 30
            while not (tmp / "dying").exists() and time.monotonic() < deadline:
                time.sleep(0.01)
            time.sleep(0.3)
        (tmp / "ran" / f"{attempt}-{rank}").touch()

    executor = make_executor(ExecutorConfig(workers=2), [step], tasks=4, logging_dir=tmp / "logs",
                             start_method=start_method)
    try:
        executor.run()
    except WorkerDied as e:
        print(f"WorkerDied: {e}", file=sys.stderr)
        print("ranks", *e.ranks, file=sys.stderr)
        sys.exit(1)
""")


def run_attempt(tmp: Path, attempt: str, start_method: str, death: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", SCRIPT, str(tmp), attempt, start_method, death],
                          capture_output=True, text=True, timeout=RUN_TIMEOUT_S)


def ran(tmp: Path, attempt: str) -> set[int]:
    return {int(p.name.split("-")[1]) for p in (tmp / "ran").glob(f"{attempt}-*")}


def completed(tmp: Path) -> set[int]:
    return {int(p.name) for p in (tmp / "logs" / "completions").glob("*")}


@linux_only
@pytest.mark.parametrize(("start_method", "death", "cause"), [
    ("fork", "SIGKILL", "killed by SIGKILL"),
    ("forkserver", "SIGKILL", "killed by SIGKILL"),
    ("fork", "exit", "exit code 3"),
])
def test_a_worker_that_dies_under_its_task_fails_the_run_and_a_rerun_resumes(tmp_path, start_method, death,
                                                                            cause):
    first = run_attempt(tmp_path, "first", start_method, death)
    assert first.returncode == 1, first.stderr[-3000:]
    message = next(line for line in first.stderr.splitlines() if line.startswith("WorkerDied: "))
    assert "task 1 " in message and cause in message, message
    assert "ranks 1" in first.stderr.splitlines()
    done = completed(tmp_path)
    assert 1 not in done and 0 in done, done  # the task in progress beside the dead one finished
    assert done == ran(tmp_path, "first")  # a completion marker for every task that ran through, no other

    second = run_attempt(tmp_path, "second", start_method, death)
    assert second.returncode == 0, second.stderr[-3000:]
    assert ran(tmp_path, "second") == {0, 1, 2, 3} - done  # the completed ranks are skipped
    assert completed(tmp_path) == {0, 1, 2, 3}


@linux_only
def test_a_worker_killed_after_its_work_is_done_does_not_fail_the_run(tmp_path):
    """Rank 0 kills rank 1's worker once rank 1 has completed: nothing is lost, so the run succeeds."""
    script = textwrap.dedent("""
        import sys
        from pathlib import Path
        from umibridge.executors import ExecutorConfig, make_executor

        tmp = Path(sys.argv[1])

        def step(data, rank, world_size, tmp=tmp):
            import os, signal, time
            if rank == 1:
                (tmp / "pid1").write_text(str(os.getpid()))
                return
            deadline = time.monotonic() + 30
            while not (tmp / "logs/completions/00001").exists() and time.monotonic() < deadline:
                time.sleep(0.01)
            time.sleep(0.1)  # rank 1's worker has sent its result: it waits, idle, for a task
            os.kill(int((tmp / "pid1").read_text()), signal.SIGKILL)
            time.sleep(0.3)

        make_executor(ExecutorConfig(workers=2), [step], tasks=2, logging_dir=tmp / "logs",
                      start_method="fork").run()
    """)
    got = subprocess.run([sys.executable, "-c", script, str(tmp_path)], capture_output=True, text=True,
                         timeout=RUN_TIMEOUT_S)
    assert got.returncode == 0, got.stderr[-3000:]
    assert "killed by SIGKILL" in got.stderr  # logged, not raised
    assert completed(tmp_path) == {0, 1}


class CountingStep:
    """A pipeline step that counts its runs: a task must get its own copy, as from datatrove's pool."""

    def __init__(self, out: Path) -> None:
        self.out, self.runs = out, 0

    def __call__(self, data, rank, world_size):
        import os

        self.runs += 1
        (self.out / f"rank{rank}").write_text(f"{self.runs} {os.getpid()}")


@linux_only
def test_each_task_runs_a_fresh_copy_of_the_pipeline_and_workers_1_runs_in_process(tmp_path):
    import os

    from umibridge.executors import ExecutorConfig, cpu_start_method, make_executor

    for workers in (2, 1):
        out = tmp_path / f"w{workers}"
        out.mkdir()
        make_executor(ExecutorConfig(workers=workers), [CountingStep(out)], tasks=4, logging_dir=out / "logs",
                      start_method=cpu_start_method()).run()
        runs = {p.name: p.read_text().split() for p in out.glob("rank*")}
        assert sorted(runs) == ["rank0", "rank1", "rank2", "rank3"]
        assert {n for n, _ in runs.values()} == {"1"}  # no task saw another's state
        pids = {int(pid) for _, pid in runs.values()}
        assert (pids == {os.getpid()}) == (workers == 1), pids  # two workers: other processes


@linux_only
def test_a_task_that_raises_fails_the_run_with_its_own_exception(tmp_path):
    from umibridge.executors import ExecutorConfig, cpu_start_method, make_executor

    def step(data, rank, world_size):
        if rank == 1:
            raise KeyError("episode 7")

    with pytest.raises(KeyError, match="episode 7"):
        make_executor(ExecutorConfig(workers=2), [step], tasks=3, logging_dir=tmp_path / "logs",
                      start_method=cpu_start_method()).run()
    assert "00001" not in {p.name for p in (tmp_path / "logs" / "completions").glob("*")}


@linux_only
def test_the_workers_of_a_killed_run_die_with_it(tmp_path):
    """PR_SET_PDEATHSIG still reaches the local executor's workers (executors.children_die_with_this_process)."""
    import os
    import signal
    import time

    script = textwrap.dedent("""
        import os, sys, time
        from pathlib import Path
        from umibridge.executors import ExecutorConfig, children_die_with_this_process, make_executor

        tmp = Path(sys.argv[1])

        def step(data, rank, world_size, tmp=tmp):
            import os, time
            (tmp / f"pid{rank}").write_text(str(os.getpid()))
            time.sleep(600)

        with children_die_with_this_process():
            make_executor(ExecutorConfig(workers=2), [step], tasks=2, logging_dir=tmp / "logs",
                          start_method="fork").run()
    """)
    proc = subprocess.Popen([sys.executable, "-c", script, str(tmp_path)])
    deadline = time.monotonic() + RUN_TIMEOUT_S
    while len(list(tmp_path.glob("pid*"))) < 2 and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    pids = [int(p.read_text()) for p in tmp_path.glob("pid*")]
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert len(pids) == 2

    def running(pid):
        try:
            return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
        except OSError:
            return False

    deadline = time.monotonic() + 30
    while any(map(running, pids)) and time.monotonic() < deadline:
        time.sleep(0.05)
    alive = [p for p in pids if running(p)]
    for pid in alive:
        os.kill(pid, signal.SIGKILL)
    assert not alive, "workers outlived their killed parent"


def test_compare_alternates_the_arms_within_each_round():
    sys.path.insert(0, str(REPO / "benchmarks"))
    from timing import compare

    calls = []
    timed = compare(ours=lambda: calls.append("o") or 1, baseline=lambda: calls.append("b") or 1, repeats=2,
                    min_seconds=0.0, calls=2, slices=2)
    assert "".join(calls) == "boob" * 2  # ABBA in each round: a drift within a round hits both arms alike
    assert timed["slices"] == 2 and len(timed["ratios"]) == 2
    calls.clear()
    compare(ours=lambda: calls.append("o") or 1, baseline=lambda: calls.append("b") or 1, repeats=2,
            min_seconds=0.0, calls=2)
    assert "".join(calls) == "bboo" * 2  # one slice: each arm's calls of a round in one block, as before


def test_median_standard_error_ignores_one_outlier():
    sys.path.insert(0, str(REPO / "benchmarks"))
    from timing import median_standard_error

    assert median_standard_error([1.0, 1.0, 1.0, 1.0, 9.0]) == 0.0
    assert median_standard_error([0.9, 1.0, 1.1]) == pytest.approx(1.2533 * 1.4826 * 0.1 / 3**0.5)


@pytest.mark.skipif(shutil.which("make") is None, reason="needs make")
def test_make_bench_runs_every_bench_then_fails_naming_the_failed_ones(tmp_path):
    """The Makefile's own bench recipe, on stand-in benches (a venv of this interpreter, its stamp up to date)."""
    for dep in ("pyproject.toml", "plugins/lerobot_robot_marvin/pyproject.toml",
                "plugins/lerobot_policy_umibridge/pyproject.toml", "requirements.lock"):
        (tmp_path / dep).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / dep).touch()
    (tmp_path / "venv" / "bin").mkdir(parents=True)
    (tmp_path / "venv" / "bin" / "python").symlink_to(sys.executable)
    (tmp_path / "venv" / ".installed").touch()  # newer than its prerequisites: nothing to install
    benches = tmp_path / "benchmarks"
    benches.mkdir()
    (benches / "bench_a.py").write_text("print('a: ratio=1 (x over y)')\n")
    (benches / "bench_b.py").write_text("raise SystemExit('impossible ratio 1.2 (allowed [None, 1.05])')\n")
    (benches / "bench_c.py").write_text("print('c: ratio=2 (x over y)')\n")
    (benches / "bench_d.py").write_text("import sys; sys.exit(3)\n")
    make = ["make", "-f", str(REPO / "Makefile"), "bench", "VENV=venv"]
    got = subprocess.run(make, cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert got.returncode != 0
    assert "a: ratio=1" in got.stdout and "c: ratio=2" in got.stdout  # the benches after a failure ran
    assert "failed: bench_b bench_d" in got.stderr, got.stderr
    (benches / "bench_b.py").unlink()
    (benches / "bench_d.py").unlink()
    assert subprocess.run(make, cwd=tmp_path, capture_output=True, timeout=60).returncode == 0
