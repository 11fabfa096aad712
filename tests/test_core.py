"""The console entry point, crash-safe IO primitives and the demo report."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from umibridge import cli, io, report


def test_cli_lists_every_command(capsys):
    assert cli.main(["--help"]) == 0
    out = capsys.readouterr().out
    for name in ("synth", "convert", "features", "pair", "filter", "train-lam", "eval-lam", "train-policy",
                 "deploy", "publish", "validate", "demo"):
        assert name in out


def test_cli_unknown_command_suggests(capsys):
    assert cli.main(["synht"]) == 2
    assert "did you mean 'synth'" in capsys.readouterr().err


def test_console_script_runs():
    out = subprocess.run([sys.executable, "-m", "umibridge.cli", "--help"], capture_output=True, text=True, check=True)
    assert "usage: umibridge" in out.stdout


def test_atomic_write_leaves_old_file_on_failure(tmp_path):
    p = tmp_path / "a.json"
    io.atomic_write_json(p, {"v": 1})
    with pytest.raises(RuntimeError):
        with io.atomic_path(p) as tmp:
            tmp.write_text("half")
            raise RuntimeError("crash")
    assert io.read_json(p) == {"v": 1}
    assert not (tmp_path / "a.json.partial").exists()


def test_atomic_path_replaces_folder(tmp_path):
    d = tmp_path / "ds"
    for v in (1, 2):
        with io.atomic_path(d) as tmp:
            tmp.mkdir()
            (tmp / "f").write_text(str(v))
    assert (d / "f").read_text() == "2"


class Killed(BaseException):
    """Stands for a SIGKILL: nothing after it runs (no cleanup handler may rely on it)."""


def _folder(d: Path, version: int, n_files: int = 3) -> None:
    d.mkdir()
    for i in range(n_files):
        (d / f"f{i}").write_text(str(version))


def _whole(d: Path) -> int:
    """The one version every file of ``d`` holds (fails on a half-deleted or mixed folder)."""
    versions = {p.read_text() for p in d.iterdir()}
    assert len(list(d.iterdir())) == 3 and len(versions) == 1, sorted(p.name for p in d.iterdir())
    return int(versions.pop())


@pytest.mark.parametrize("kill_at", ["delete", "swap"])
def test_a_folder_replaced_then_killed_is_whole_after_recovery(tmp_path, monkeypatch, kill_at):
    """Killed while the old folder is deleted, or between the two renames: the next writer (or
    ``recover_replaced``) finds the old folder or the new one whole, never a half-deleted one."""
    d = tmp_path / "ds"
    _folder(d, 1)
    real_rmtree, real_replace = io.shutil.rmtree, io.os.replace
    renames = []

    def rmtree_then_die(path, *args, **kwargs):
        if Path(path).name.startswith("ds") and not Path(path).name.endswith(io.PARTIAL_SUFFIX):
            next(Path(path).iterdir()).unlink()  # some files of the old folder already gone
            raise Killed
        return real_rmtree(path, *args, **kwargs)

    def replace_then_die(src, dst):
        renames.append(dst)
        if len(renames) == 2:
            raise Killed
        return real_replace(src, dst)

    if kill_at == "delete":
        monkeypatch.setattr(io.shutil, "rmtree", rmtree_then_die)
    else:
        monkeypatch.setattr(io.os, "replace", replace_then_die)
    partial = io.PartialPath(d)
    _folder(partial.tmp, 2)
    with pytest.raises(Killed):
        partial.commit()
    monkeypatch.undo()
    io.recover_replaced(d)
    assert _whole(d) == (2 if kill_at == "delete" else 1)
    assert [p.name for p in tmp_path.iterdir()] == ["ds"] or kill_at == "swap"
    with io.atomic_path(d) as tmp:  # the next writer works as usual and leaves no aside folder
        _folder(tmp, 3)
    assert _whole(d) == 3 and [p.name for p in tmp_path.iterdir()] == ["ds"]


def test_jsonl_ignores_torn_last_line(tmp_path):
    p = tmp_path / "x.jsonl"
    io.append_jsonl(p, {"a": 1})
    with open(p, "a") as f:
        f.write('{"a": 2')  # a crash mid-append
    assert io.read_jsonl(p) == [{"a": 1}]


def test_hashes_and_orphans(tmp_path):
    (tmp_path / "f").write_bytes(b"x")
    import hashlib

    assert io.sha256_file(tmp_path / "f") == hashlib.sha256(b"x").hexdigest()
    (tmp_path / "g").write_bytes(b"y")
    assert io.sha256_tree([tmp_path / "f", tmp_path / "g"]) == io.sha256_tree([tmp_path / "g", tmp_path / "f"])
    assert io.config_hash({"a": 1, "b": 2}) == io.config_hash({"b": 2, "a": 1})
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "y.partial").write_text("")
    assert io.remove_orphan_partials(tmp_path) == 1


def test_report_json_and_markdown(tmp_path):
    p = tmp_path / "report.json"
    report.update_report(p, "synth", {"episodes": 3, "seconds": 1.25, "contact_sheet": str(tmp_path / "contact.png")})
    report.update_report(p, "convert", {"per_source": {"egodex": 2}})
    data = json.loads(p.read_text())
    assert set(data) == {"synth", "convert"}
    md = (tmp_path / "report.md").read_text()
    assert "## synth" in md and "![contact_sheet](contact.png)" in md and '"egodex": 2' in md
    report.update_report(None, "x", {})  # no-op


def test_flags_accept_dashes_and_bare_booleans():
    from dataclasses import dataclass

    from umibridge.config import normalise_flags, parse_config

    @dataclass
    class Cfg:
        dry_run: bool = False
        overwrite: bool = False
        name: str = "x"

    assert normalise_flags(Cfg, ["--dry-run", "--name", "a-b"]) == ["--dry_run=true", "--name", "a-b"]
    cfg = parse_config(Cfg, ["--overwrite", "--dry-run=false", "--name=y"], prog="t")
    assert cfg.overwrite and not cfg.dry_run and cfg.name == "y"


@pytest.mark.parametrize("name", sorted(cli.COMMANDS))
def test_every_command_has_help(name, capsys):
    """`umibridge <cmd> --help` works for every registered stage (or says it is not implemented)."""
    import importlib

    module_name = cli.COMMANDS[name][0]
    try:
        importlib.import_module(module_name)
    except ModuleNotFoundError:
        assert cli.main([name, "--help"]) == 3  # "not implemented yet", never a traceback
        return
    try:
        rc = cli.main([name, "--help"])
    except SystemExit as exc:  # argparse/draccus exit after printing help
        rc = exc.code
    assert rc == 0
    assert "umibridge" in capsys.readouterr().out


PIPELINES = Path(__file__).resolve().parents[1] / "pipelines"


@pytest.mark.parametrize("preset", sorted(p.name for p in PIPELINES.glob("demo_*.yaml")))
def test_demo_presets_parse(preset):
    """Every named demo preset in pipelines/ is valid data for DemoConfig (no code runs from presets)."""
    from umibridge.config import parse_config
    from umibridge.demo import SCALES, DemoConfig

    cfg = parse_config(DemoConfig, ["--config_path", str(PIPELINES / preset)], prog="t")
    assert cfg.scale in SCALES and cfg.workers >= 1


def test_make_executor_local_runs_every_rank_once(tmp_path):
    from umibridge.config import ConfigError
    from umibridge.executors import ExecutorConfig, make_executor

    def step(data, rank, world_size):
        (tmp_path / f"rank{rank}of{world_size}").write_text("done")

    make_executor(ExecutorConfig(workers=1), [step], tasks=3, logging_dir=tmp_path / "logs").run()
    assert sorted(p.name for p in tmp_path.glob("rank*")) == ["rank0of3", "rank1of3", "rank2of3"]
    with pytest.raises(ConfigError, match="unknown executor"):
        ExecutorConfig(kind="kubernetes")


@pytest.mark.skipif(sys.platform != "linux", reason="fork is only chosen on Linux")
def test_cpu_start_method_forks_only_without_foreign_threads(tmp_path):
    import threading

    import numpy as np
    import zarr
    from tqdm import tqdm

    from umibridge.executors import ExecutorConfig, cpu_start_method, make_executor

    zarr.save_array(str(tmp_path / "a.zarr"), np.arange(4))  # starts zarr's I/O threads, which are stopped first
    with open(os.devnull, "w") as sink:
        for _ in tqdm(range(2), file=sink):  # a finished progress bar leaves tqdm's monitor thread running
            pass
    assert cpu_start_method() == "fork", [t.name for t in threading.enumerate()]
    assert zarr.open_array(str(tmp_path / "a.zarr"), mode="r")[:].tolist() == [0, 1, 2, 3]  # zarr restarts them

    def step(data, rank, world_size):
        (tmp_path / f"rank{rank}").write_text("done")

    make_executor(ExecutorConfig(workers=2), [step], tasks=2, logging_dir=tmp_path / "logs",
                  start_method=cpu_start_method()).run()
    assert sorted(p.name for p in tmp_path.glob("rank*")) == ["rank0", "rank1"]

    stop = threading.Event()
    other = threading.Thread(target=stop.wait, name="someone-elses-thread", daemon=True)
    other.start()
    try:
        assert cpu_start_method() == "forkserver"
    finally:
        stop.set()
        other.join()


def test_children_forked_inside_the_guard_die_with_their_parent(tmp_path):
    """A SIGKILLed parent cannot stop its children; the kernel kills them (PR_SET_PDEATHSIG)."""
    import signal
    import time

    script = (
        "import os, sys, time\n"
        "from umibridge.executors import children_die_with_this_process\n"
        "with children_die_with_this_process():\n"
        "    tied = os.fork()\n"
        "    if tied == 0:\n"
        "        time.sleep(600); os._exit(0)\n"
        "free = os.fork()\n"  # outside the guard: nothing changes for other forks
        "if free == 0:\n"
        "    time.sleep(600); os._exit(0)\n"
        "print(tied, free, flush=True)\n"
        "time.sleep(600)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    tied, free = map(int, proc.stdout.readline().split())
    proc.kill()
    proc.wait()
    deadline = time.monotonic() + 30  # a bound so a leak fails instead of hanging

    def running(pid):
        try:
            return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
        except OSError:
            return False

    while running(tied) and time.monotonic() < deadline:
        time.sleep(0.05)
    try:
        assert not running(tied) and running(free)
    finally:
        os.kill(free, signal.SIGKILL)


def test_output_lock_refuses_a_second_holder_and_breaks_with_its_holder(tmp_path):
    from umibridge.executors import OutputLocked, output_lock

    lock = tmp_path / "staging" / "run.lock"
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time\nfrom umibridge.executors import output_lock\n"
         f"with output_lock({str(lock)!r}):\n    print('held', flush=True); time.sleep(600)\n"],
        stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "held"
    with pytest.raises(OutputLocked, match=str(holder.pid)):
        with output_lock(lock):
            pass
    holder.kill()  # a killed holder leaves the file; its lock goes with it
    holder.wait()
    with output_lock(lock):
        assert lock.read_text().strip() == str(os.getpid())
