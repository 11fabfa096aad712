"""The executors end to end: Slurm through datatrove's real submission code on a FAKE Slurm (no
cluster here), Ray on a local Ray cluster where ``ray`` is installed (``pip install .[ray]``; skipped otherwise),
and the local executor losing one of its worker processes."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from fake_slurm import install_fake_slurm, submitted_jobs  # noqa: I001 - sibling test helpers
from test_convert_faults import _committed, _content
from test_convert_world import CONVERT_RES as RES
from test_convert_world import write_umi_session

from umibridge import converters
from umibridge.converters import RAW_FOLDERS, ConvertConfig, ConvertExecutorConfig, make_config
from umibridge.converters.validate import validate_dataset


def same_content_but_encoder_threads(out: Path, reference: Path) -> bool:
    """The datasets are equal except for the config hash, which holds the encoder's thread count
    (a Slurm or Ray rank gets ``executor.cpus_per_task`` threads, the local one-worker run the codec's
    default; the frames are equal on these tiny images)."""
    a, b = _content(out), _content(reference)
    for c in (a, b):
        c["identity"] = [{k: v for k, v in r.items() if k != "config_hash"} for r in c["identity"]]
    return a == b


def test_slurm_jobs_convert_the_shards_then_assemble_what_a_local_run_does(converted_world, tmp_path, monkeypatch):
    slurm = tmp_path / "slurm"
    bin_dir = install_fake_slurm(slurm)
    # the jobs find datatrove's launch_pickled_pipeline / merge_stats beside this interpreter, as in a venv
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}")
    raw = tmp_path / "raw"  # every source of a raw tree holding only the HiFi-UMI source
    shutil.copytree(converted_world["raw"] / "hifi_umi", raw / "hifi_umi")
    slurm_run = ConvertConfig(src=raw, out=tmp_path / "ds", sources=list(RAW_FOLDERS), resolution=RES, vcodec="h264",
                              tasks=2, executor=ConvertExecutorConfig(kind="slurm", workers=2, cpus_per_task=2,
                                                                      partition="cpu"))
    got = converters.run(slurm_run)
    out = tmp_path / "ds" / "hifi_umi"
    local = converted_world["figures"]["sources"]["hifi_umi"]
    assert got["submitted"] is True
    assert got["sources"]["hifi_umi"]["episodes_planned"] == local["episodes"] + local["rejections"]
    jobs = submitted_jobs(slurm)
    convert, assemble = (next(j for j in jobs if j["directives"]["job-name"] == f"{kind}-hifi_umi")
                         for kind in ("convert", "assemble"))
    assert convert["directives"]["array"] == "0-1%2" and convert["directives"]["cpus-per-task"] == "2"
    assert convert["directives"]["partition"] == "cpu" and convert["returncodes"] == [0, 0]
    assert f"--dependency=afterok:{convert['job_id']}" in assemble["opts"] and assemble["returncodes"] == [0]
    assert not any(j["failed"] for j in jobs), jobs
    assert validate_dataset(out) == []
    assert same_content_but_encoder_threads(out, converted_world["datasets"] / "hifi_umi")
    # a re-launch finds every shard done: nothing to submit, the launcher assembles (no-op) itself
    again = converters.run(slurm_run)
    assert again["sources"]["hifi_umi"]["episodes"] == local["episodes"]
    assert len(submitted_jobs(slurm)) == len(jobs)


def test_ray_runs_the_shards_and_the_assembly_on_a_local_ray_cluster(converted_world, tmp_path):
    ray = pytest.importorskip("ray", reason="--executor ray needs `pip install .[ray]`")
    ray.init(num_cpus=2, include_dashboard=False, ignore_reinit_error=True)
    try:
        out = tmp_path / "ds" / "hifi_umi"
        got = converters.run(make_config("hifi_umi", converted_world["raw"] / "hifi_umi", out, resolution=RES,
                                         vcodec="h264", tasks=2,
                                         executor=ConvertExecutorConfig(kind="ray", workers=2, cpus_per_task=1)))
    finally:
        ray.shutdown()
    assert got["episodes"] == converted_world["figures"]["sources"]["hifi_umi"]["episodes"]
    assert validate_dataset(out) == []
    assert same_content_but_encoder_threads(out, converted_world["datasets"] / "hifi_umi")


def _children(pid: int) -> list[int]:
    """Live (not zombie) processes whose parent is ``pid``, oldest first.

    By start time, not by pid: pids wrap around (``pid_max`` 32768 on the CI box), and once a CI run
    killed datatrove's manager instead of the newest worker, which hung the run.
    """
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if fields[0] != "Z" and int(fields[1]) == pid:
            found.append((int(fields[19]), int(stat.parent.name)))  # starttime: field 22 of proc(5)
    return [p for _, p in sorted(found)]


@pytest.mark.skipif(sys.platform != "linux", reason="worker processes and signals as on Linux")
def test_a_local_worker_killed_mid_conversion_fails_the_run_and_a_rerun_completes_it(tmp_path):
    """One worker SIGKILLed (the OOM killer's way) used to hang the run at ``N-1/N tasks completed``."""
    raw = tmp_path / "raw"
    write_umi_session(raw / "wipe/s001", (24, 30, 20, 26))
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "umibridge.cli", "convert", "hifi-umi", "--src", str(raw), "--out", str(out),
           "--resolution", RES, "--vcodec", "h264", "--executor.workers", "2"]
    units = out.with_name(".killed.staging") / "units"
    with open(tmp_path / "stderr", "w+") as err:  # a file: datatrove's logs would fill a pipe and block the run
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, cwd=tmp_path)
        deadline = time.monotonic() + 120
        while proc.poll() is None and _committed(units) < 1 and time.monotonic() < deadline:
            time.sleep(0.01)
        children = _children(proc.pid)  # datatrove's manager process, then the two workers
        assert proc.poll() is None and len(children) == 3, (children, proc.poll())
        os.kill(children[-1], signal.SIGKILL)  # 3 of the 4 episodes are still to convert or in progress
        try:
            proc.wait(timeout=120)
        finally:
            proc.kill()
        err.seek(0)
        stderr = err.read()
    assert proc.returncode != 0
    assert "WorkerDied" in stderr and "killed by SIGKILL" in stderr, stderr[-3000:]
    got = converters.run(make_config("hifi_umi", raw, out, resolution=RES, vcodec="h264",
                                     executor=ConvertExecutorConfig(workers=2)))
    assert got["episodes"] == 4 and got["rejections"] == 0
    assert validate_dataset(out) == []
