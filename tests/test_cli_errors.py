"""Bad command-line input ends in ONE line on stderr that names the value and what was expected.

No traceback: that is for bugs (``umibridge --debug <command>`` or ``UMIBRIDGE_DEBUG=1`` shows it).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from umibridge import cli

ROOT = Path(__file__).resolve().parents[1]


def run_cli(argv: list[str], capsys) -> tuple[int, str]:
    try:
        rc = cli.main(argv)
    except SystemExit as e:  # parse_config exits 2 after printing
        rc = e.code
    return rc, capsys.readouterr().err


def assert_one_line_error(rc: int, err: str, *named: str) -> None:
    assert rc not in (0, None), err
    assert "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    for text in named:
        assert text in lines[0], lines[0]


@pytest.fixture(autouse=True)
def _no_debug(monkeypatch):
    monkeypatch.delenv("UMIBRIDGE_DEBUG", raising=False)


def test_features_on_a_folder_without_datasets_is_an_error(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    rc, err = run_cli(["features", "--datasets", str(tmp_path / "empty"), "--out", str(tmp_path / "f"),
                       "--model", "tiny"], capsys)
    assert_one_line_error(rc, err, str(tmp_path / "empty"), "meta/info.json")
    assert not (tmp_path / "f").exists()


@pytest.mark.parametrize("flag", ["--datasets", "--dataset"])
def test_features_on_a_missing_folder_is_an_error(tmp_path, capsys, flag):
    rc, err = run_cli(["features", flag, str(tmp_path / "no_such"), "--out", str(tmp_path / "f"), "--model", "tiny"],
                      capsys)
    assert_one_line_error(rc, err, str(tmp_path / "no_such"), flag)


def test_keep_fps_that_does_not_divide_the_fps_is_an_error(tiny_datasets, tmp_path, capsys):
    rc, err = run_cli(["features", "--dataset", str(tiny_datasets["datasets"] / "egodex"), "--out",
                       str(tmp_path / "f"), "--model", "tiny", "--keep_fps", "7"], capsys)
    assert_one_line_error(rc, err, "keep_fps 7", "30")


def test_missing_config_file_is_an_error(tmp_path, capsys):
    rc, err = run_cli(["features", "--config_path", str(tmp_path / "nope.yaml")], capsys)
    assert_one_line_error(rc, err, str(tmp_path / "nope.yaml"), "--config_path")


def test_a_python_tag_in_a_preset_is_refused_and_never_runs(tmp_path, capsys):
    marker = tmp_path / "ran"
    preset = tmp_path / "evil.yaml"
    preset.write_text(f'out: !!python/object/apply:os.system ["touch {marker}"]\n')
    rc, err = run_cli(["features", "--config_path", str(preset), "--dataset", str(tmp_path)], capsys)
    assert_one_line_error(rc, err, str(preset), "python/object/apply")
    assert not marker.exists()


def test_deploy_without_its_dataset_is_an_error(tmp_path, capsys):
    rc, err = run_cli(["deploy", "--policy", f"replay:{tmp_path / 'no_such'}#0", "--dry_run"], capsys)
    assert_one_line_error(rc, err, str(tmp_path / "no_such"), "meta/info.json")


def test_pair_without_its_feature_cache_names_the_folder(tmp_path, capsys):
    rc, err = run_cli(["pair", "--datasets", str(tmp_path), "--features", str(tmp_path / "no_features"),
                       "--out", str(tmp_path / "o")], capsys)
    assert_one_line_error(rc, err, str(tmp_path / "no_features"), "umibridge features")
    assert "Repo id" not in err


def test_pair_without_its_datasets_names_the_folder(tmp_path, capsys):
    (tmp_path / "features").mkdir()
    rc, err = run_cli(["pair", "--datasets", str(tmp_path / "no_datasets"), "--features", str(tmp_path / "features"),
                       "--out", str(tmp_path / "o")], capsys)
    assert_one_line_error(rc, err, str(tmp_path / "no_datasets"))


def test_debug_shows_the_traceback(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    argv = [sys.executable, "-m", "umibridge.cli", "features", "--dataset", str(tmp_path / "no_such")]
    plain = subprocess.run(argv, capture_output=True, text=True, env=env, timeout=120)
    assert plain.returncode == 2 and "Traceback" not in plain.stderr
    debug = subprocess.run([argv[0], "-m", "umibridge.cli", "--debug", *argv[3:]], capture_output=True, text=True,
                           env=env, timeout=120)
    assert debug.returncode != 0 and "Traceback" in debug.stderr and str(tmp_path / "no_such") in debug.stderr
