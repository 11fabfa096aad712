"""What a conversion must never do: lose a dataset already written, or differ after a resume."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from test_convert_world import CONVERT_RES as RES  # noqa: I001 - sibling test helpers

from umibridge import converters
from umibridge.converters import ConvertExecutorConfig, make_config
from umibridge.converters.cli import main as convert_main
from umibridge.converters.validate import validate_dataset
from umibridge.io import read_json


def _tree_bytes(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture
def egodex_dataset(converted_world, tmp_path) -> dict:
    """A private copy of the world's EgoDex raw tree and its converted dataset."""
    raw, out = tmp_path / "raw", tmp_path / "ds" / "egodex"
    shutil.copytree(converted_world["raw"] / "egodex", raw)
    converters.run(make_config("egodex", raw, out, resolution=RES, vcodec="h264"))
    return {"raw": raw, "out": out, "bytes": _tree_bytes(out)}


def test_a_missing_or_empty_src_is_an_error_that_touches_nothing(egodex_dataset, tmp_path, capsys):
    out = egodex_dataset["out"]
    empty = tmp_path / "empty"
    (empty / "part1").mkdir(parents=True)
    (empty / "part1" / "notes.txt").write_text("no episode here")
    for src in (tmp_path / "no" / "such" / "dir", empty):
        code = convert_main(["egodex", "--src", str(src), "--out", str(out), "--resolution", RES, "--vcodec", "h264"])
        assert code != 0
        err = capsys.readouterr().err
        assert str(src) in err and "Traceback" not in err
        assert _tree_bytes(out) == egodex_dataset["bytes"]


def test_convert_all_of_a_missing_or_foreign_raw_folder_is_an_error(tmp_path, capsys):
    (tmp_path / "photos").mkdir()
    for raw in (tmp_path / "no_such_raw", tmp_path):
        assert convert_main(["all", "--src", str(raw), "--out", str(tmp_path / "datasets")]) == 1
        assert str(raw) in capsys.readouterr().err
    assert not (tmp_path / "datasets").exists()


def test_a_run_that_would_shrink_a_dataset_is_refused_without_overwrite(egodex_dataset, capsys):
    raw, out = egodex_dataset["raw"], egodex_dataset["out"]
    n = read_json(out / "meta/info.json")["total_episodes"]
    for p in sorted((raw / "part1/pick_place").glob("1.*")):
        p.unlink()  # one episode fewer: a partial copy of the raw tree, say
    args = ["egodex", "--src", str(raw), "--out", str(out), "--resolution", RES, "--vcodec", "h264"]
    assert convert_main(args) != 0
    err = capsys.readouterr().err
    assert f"{n} to {n - 1}" in err and "--overwrite" in err
    assert _tree_bytes(out) == egodex_dataset["bytes"]
    assert convert_main([*args, "--overwrite"]) == 0
    assert read_json(out / "meta/info.json")["total_episodes"] == n - 1
    assert validate_dataset(out) == []


def test_a_resume_with_fewer_units_left_encodes_them_as_the_first_run_did(converted_world, tmp_path, monkeypatch):
    """Two workers: a resumed run with one unit left to build must give it the encoder settings of the
    uninterrupted run. The thread count changes the bitstream (libx264 at 224x224, 1 against 4 threads:
    decoded frames differ by up to 149 levels), so it is part of every unit's config hash."""
    from umibridge.converters import pipeline

    raw, out = converted_world["raw"] / "egodex", tmp_path / "egodex"
    threads = []
    real_executor = pipeline._executor

    def executor(cfg, steps, *args, **kwargs):
        threads.append(steps[0].cfg.encoder_threads)
        return real_executor(cfg, steps, *args, **kwargs)

    monkeypatch.setattr(pipeline, "_executor", executor)
    converters.run(make_config("egodex", raw, out, resolution=RES, vcodec="h264",
                               executor=ConvertExecutorConfig(workers=2)))
    units = sorted((tmp_path / ".egodex.staging" / "units").iterdir())
    hashes = {u.name: read_json(u / "manifest.json")["config_hash"] for u in units}
    shutil.rmtree(units[0])  # as a kill leaves it: every unit but one committed
    converters.run(make_config("egodex", raw, out, resolution=RES, vcodec="h264",
                               executor=ConvertExecutorConfig(workers=2)))
    assert threads[0] == threads[1]
    assert {u.name: read_json(u / "manifest.json")["config_hash"] for u in units} == hashes


def test_two_uninterrupted_runs_write_identical_bytes(converted_world, tmp_path):
    """Every file of the dataset and of its staging, byte for byte, from two processes with different
    string-hash seeds (the order of a set of names depends on it). Only datatrove's own logs differ
    (they hold timestamps and the run's timings), and the run lock, which names the run's pid."""
    import os
    import subprocess
    import sys

    out = tmp_path / "egodex"
    cmd = [sys.executable, "-m", "umibridge.cli", "convert", "egodex", "--src", str(converted_world["raw"] / "egodex"),
           "--out", str(out), "--resolution", RES, "--vcodec", "h264"]
    runs = []
    for seed in ("1", "2"):
        subprocess.run(cmd, check=True, capture_output=True, cwd=tmp_path, env={**os.environ, "PYTHONHASHSEED": seed})
        staging = tmp_path / ".egodex.staging"
        runs.append({**_tree_bytes(out), **{f"staging/{k}": v for k, v in _tree_bytes(staging).items()
                                            if not k.startswith("datatrove/") and k != "run.lock"}})
        shutil.rmtree(out)
        shutil.rmtree(staging)
    assert runs[0].keys() == runs[1].keys()
    assert [k for k in runs[0] if runs[0][k] != runs[1][k]] == []


def test_a_touched_input_is_hashed_once_then_trusted_again(egodex_dataset, monkeypatch):
    """Same bytes, new mtime: the next run hashes the input, finds it unchanged and records its new
    size and mtime, so the run after that reads no input at all."""
    import os

    from umibridge.converters import pipeline

    raw, out = egodex_dataset["raw"], egodex_dataset["out"]
    for p in raw.rglob("*.*"):
        os.utime(p, ns=(p.stat().st_atime_ns, p.stat().st_mtime_ns + 10**9))
    pipeline._file_sha256.cache_clear()
    real_hash, hashed = pipeline.input_sha256, []
    monkeypatch.setattr(pipeline, "input_sha256", lambda ref, src: hashed.append(ref) or real_hash(ref, src))
    converters.run(make_config("egodex", raw, out, resolution=RES, vcodec="h264"))
    assert len(hashed) == 2  # each unit's input hashed once (the parent's check trusts the refreshed stat)
    pipeline._file_sha256.cache_clear()
    hashed.clear()
    converters.run(make_config("egodex", raw, out, resolution=RES, vcodec="h264"))
    assert hashed == []
    assert _tree_bytes(out) == egodex_dataset["bytes"]


def test_a_run_refuses_to_write_while_another_process_holds_the_output(converted_world, tmp_path, capsys):
    """A worker left by a killed run (here: any process holding the lock) keeps a resumed run out."""
    import subprocess
    import sys

    out = tmp_path / "egodex"
    lock = tmp_path / ".egodex.staging" / "run.lock"
    holder = subprocess.Popen(
        [sys.executable, "-c", "import time\nfrom umibridge.executors import output_lock\n"
         f"with output_lock({str(lock)!r}):\n    print('held', flush=True); time.sleep(600)\n"],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        args = ["egodex", "--src", str(converted_world["raw"] / "egodex"), "--out", str(out), "--resolution", RES,
                "--vcodec", "h264"]
        assert convert_main(args) == 1
        assert "OutputLocked" in capsys.readouterr().err and not out.exists()
    finally:
        holder.kill()
        holder.wait()
    assert convert_main(args) == 0  # the kernel dropped the dead holder's lock: nothing stale to clean
    assert validate_dataset(out) == []


def test_units_are_pruned_after_a_validated_assembly_unless_kept(egodex_dataset, tmp_path):
    """By default staging keeps only the units' manifests (not a second copy of the dataset); a re-run
    is still a no-op, and a grown source re-converts its pruned units and assembles what a run that
    kept them assembles."""
    from test_convert_faults import _content

    raw, out = egodex_dataset["raw"], egodex_dataset["out"]
    units = out.with_name(".egodex.staging") / "units"
    assert sorted(p.name for u in units.iterdir() for p in u.iterdir()) == ["manifest.json"] * 2
    manifests = {u.name: (u / "manifest.json").read_bytes() for u in units.iterdir()}
    converters.run(make_config("egodex", raw, out, resolution=RES, vcodec="h264"))
    assert {u.name: (u / "manifest.json").read_bytes() for u in units.iterdir()} == manifests
    assert _tree_bytes(out) == egodex_dataset["bytes"]
    src = raw / "part1/pick_place"
    shutil.copy(src / "0.hdf5", src / "9.hdf5")
    shutil.copy(src / "0.mp4", src / "9.mp4")
    converters.run(make_config("egodex", raw, out, resolution=RES, vcodec="h264"))
    assert not list(units.glob("*/dataset"))
    kept = tmp_path / "kept" / "egodex"
    converters.run(make_config("egodex", raw, kept, resolution=RES, vcodec="h264", keep_units=True))
    assert len(list(kept.with_name(".egodex.staging").glob("units/*/dataset"))) == 3
    assert validate_dataset(out) == [] and _content(out) == _content(kept)
