"""The cluster executors end to end: Slurm through datatrove's real submission code on a FAKE Slurm (no
cluster here), Ray on a local Ray cluster where ``ray`` is installed (``pip install .[ray]``; skipped otherwise)."""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

import pytest
from fake_slurm import install_fake_slurm, submitted_jobs  # noqa: I001 - sibling test helpers
from test_convert_faults import _content
from test_convert_world import CONVERT_RES as RES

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
