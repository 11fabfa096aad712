"""An output folder is never lost: not one that is not ours, not to a race, not to a kill mid-swap."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from test_convert_world import CONVERT_RES as RES  # noqa: I001 - sibling test helpers

from umibridge import converters
from umibridge.cli import main as umibridge_main
from umibridge.converters import make_config
from umibridge.converters.cli import main as convert_main
from umibridge.converters.validate import validate_dataset
from umibridge.executors import output_lock_path
from umibridge.io import dataset_folders


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _marvin_args(world: dict, out: Path, *extra: str) -> list[str]:
    return ["marvin", "--src", str(world["raw"] / "marvin"), "--out", str(out), "--resolution", RES,
            "--vcodec", "h264", *extra]


@pytest.mark.parametrize("flags", [[], ["--overwrite"]], ids=["plain", "overwrite"])
def test_an_out_folder_that_is_not_our_dataset_is_refused_whatever_the_flags(converted_world, tmp_path, capsys,
                                                                            flags):
    out = tmp_path / "P"
    (out / "thesis").mkdir(parents=True)
    (out / "thesis" / "ch1.tex").write_text("x")
    before = _tree(out)
    assert convert_main(_marvin_args(converted_world, out, *flags)) == 1
    err = capsys.readouterr().err
    assert "OutputNotOurs" in err and str(out) in err and "Traceback" not in err
    assert _tree(out) == before and sorted(p.name for p in out.iterdir()) == ["thesis"]


def test_a_file_or_another_tools_dataset_as_out_is_refused(converted_world, tmp_path, capsys):
    as_file = tmp_path / "notes.txt"
    as_file.write_text("keep me")
    foreign = tmp_path / "someone_elses"
    shutil.copytree(converted_world["datasets"] / "marvin" / "meta", foreign / "meta")
    shutil.rmtree(foreign / "meta" / "umibridge")  # a LeRobot dataset, but not one we built
    before = _tree(foreign)
    for out in (as_file, foreign):
        assert convert_main(_marvin_args(converted_world, out)) == 1
        assert "OutputNotOurs" in capsys.readouterr().err
    assert as_file.read_text() == "keep me" and _tree(foreign) == before


def test_an_empty_out_folder_and_our_own_dataset_are_written(converted_world, tmp_path):
    out = tmp_path / "empty"
    out.mkdir()
    assert convert_main(_marvin_args(converted_world, out)) == 0
    assert validate_dataset(out) == []
    assert convert_main(_marvin_args(converted_world, out)) == 0  # our dataset: resumed in place


def test_convert_all_refuses_a_foreign_source_folder_inside_out(converted_world, tmp_path, capsys):
    out = tmp_path / "D"
    (out / "marvin").mkdir(parents=True)
    (out / "marvin" / "mine.txt").write_text("x")
    (out / "thesis").mkdir()  # beside the datasets: not ours to touch, and not in the way
    args = ["all", "--src", str(converted_world["raw"]), "--out", str(out), "--resolution", RES,
            "--sources", "[marvin]"]
    assert convert_main(args) == 1
    assert "OutputNotOurs" in capsys.readouterr().err
    assert (out / "marvin" / "mine.txt").read_text() == "x" and (out / "thesis").is_dir()


def _hold(lock: Path) -> subprocess.Popen:
    holder = subprocess.Popen(
        [sys.executable, "-c", "import time\nfrom umibridge.executors import output_lock\n"
         f"with output_lock({str(lock)!r}):\n    print('held', flush=True); time.sleep(600)\n"],
        stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "held"
    return holder


def test_one_source_and_convert_all_into_the_same_output_take_the_same_lock(converted_world, tmp_path, capsys):
    """`convert egodex --out D/egodex` and `convert all --out D` use different staging folders, one output."""
    out = tmp_path / "D"
    one = ["egodex", "--src", str(converted_world["raw"] / "egodex"), "--out", str(out / "egodex"),
           "--resolution", RES, "--vcodec", "h264"]
    every = ["all", "--src", str(converted_world["raw"]), "--out", str(out), "--resolution", RES,
             "--sources", "[egodex]"]
    # the lock a run of `one` holds while it converts (held here by another process, as a running one does)
    holder = _hold(output_lock_path(make_config("egodex", "src", out / "egodex").out))
    try:
        for args in (every, one):
            assert convert_main(args) == 1
            err = capsys.readouterr().err
            assert "OutputLocked" in err and "Traceback" not in err
        assert not (out / "egodex").exists() and not (out / "egodex.partial").exists()
    finally:
        holder.kill()
        holder.wait()
    assert convert_main(every) == 0
    assert validate_dataset(out / "egodex") == []


def test_a_replaced_leftover_is_never_read_as_a_dataset(converted_world, tmp_path):
    """A kill during the swap leaves ``X.replaced``: readers skip it, the next convert of X cleans it."""
    from umibridge.features.config_features import FeatureConfig
    from umibridge.features.extract import dataset_roots

    datasets = tmp_path / "datasets"
    shutil.copytree(converted_world["datasets"] / "marvin", datasets / "marvin")
    shutil.copytree(converted_world["datasets"] / "marvin", datasets / "marvin.replaced")
    shutil.copytree(converted_world["datasets"] / "marvin", datasets / "egodex.partial")
    assert [p.name for p in dataset_folders(datasets)] == ["marvin"]
    assert [p.name for p in dataset_roots(FeatureConfig(datasets=datasets, model="tiny"))] == ["marvin"]
    assert convert_main(_marvin_args(converted_world, datasets / "marvin")) == 0
    assert not (datasets / "marvin.replaced").exists()


def test_a_replaced_leftover_alone_is_not_a_dataset_to_extract(converted_world, tmp_path):
    from umibridge.config import ConfigError
    from umibridge.features.config_features import FeatureConfig

    datasets = tmp_path / "datasets"
    shutil.copytree(converted_world["datasets"] / "marvin", datasets / "marvin.replaced")
    with pytest.raises(ConfigError, match="holds no LeRobot dataset"):
        FeatureConfig(datasets=datasets, model="tiny")


@pytest.mark.parametrize("content", ["{not json", "", '{"total_episodes": "many"}'], ids=["torn", "empty", "bad"])
def test_a_corrupt_info_json_in_the_output_is_a_named_error(converted_world, tmp_path, capsys, content):
    out = tmp_path / "marvin"
    converters.run(make_config("marvin", converted_world["raw"] / "marvin", out, resolution=RES, vcodec="h264"))
    (out / "meta" / "info.json").write_text(content)
    before = _tree(out)
    assert convert_main(_marvin_args(converted_world, out)) == 1
    err = capsys.readouterr().err
    assert "OutputCorrupt" in err and "info.json" in err and "Traceback" not in err
    assert _tree(out) == before
    assert convert_main(_marvin_args(converted_world, out, "--overwrite")) == 0  # replaced on request
    assert validate_dataset(out) == []
    assert json.loads((out / "meta" / "info.json").read_text())["total_episodes"] > 0


@pytest.mark.parametrize("value", ["nan", "inf", "-1"])
def test_features_keep_fps_that_is_not_a_positive_number_is_one_line(converted_world, tmp_path, capsys, value):
    args = ["features", "--datasets", str(converted_world["datasets"]), "--model", "tiny",
            "--out", str(tmp_path / "f"), "--keep_fps", value]
    with pytest.raises(SystemExit) as e:
        umibridge_main(args)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "keep_fps" in err and value in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
