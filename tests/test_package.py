"""The package stands alone: vendor config and card templates ship inside it, and no import circles."""

from __future__ import annotations

import hashlib
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

import umibridge
from umibridge.cards import load_template
from umibridge.config import ConfigError
from umibridge.converters import convert_all, make_config
from umibridge.robots.marvin.kinematics import (
    KINEMATICS_CONFIG_ENV,
    KinematicsConfigError,
    MarvinKinematics,
    default_kinematics_config,
    packaged_kinematics_config,
)

PACKAGE = Path(umibridge.__file__).resolve().parent
REPO = PACKAGE.parent
CCS_M6_SHA256 = "9be5841f68019d2734209a423961b29783d092cc7580d6677d6a62e25b295888"  # the vendor's file, unmodified
VENDOR_FILES = ("ccs_m6.MvKDCfg", "LICENSE", "NOTICE")
CARD_KINDS = ("egodex", "hifi_umi", "marvin_teleop", "feature_shards", "ego_umi_pairs")


def test_packaged_kinematics_config_is_found_from_a_bare_clone(monkeypatch, tmp_path):
    """No override and a HOME with nothing in it: the config inside the package is used, and it loads."""
    monkeypatch.delenv(KINEMATICS_CONFIG_ENV, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.chdir(tmp_path)
    path = default_kinematics_config()
    assert path == packaged_kinematics_config()
    assert path.resolve().is_relative_to(PACKAGE)
    assert hashlib.sha256(path.read_bytes()).hexdigest() == CCS_M6_SHA256
    for name in VENDOR_FILES:  # the Apache-2.0 LICENSE and NOTICE travel beside the vendor's file
        assert (path.parent / name).is_file()
    kin = MarvinKinematics(path)
    assert kin.fk("left", [0.0] * 7).shape == (4, 4)


def test_kinematics_config_override(monkeypatch, tmp_path):
    copy = tmp_path / "mine.MvKDCfg"
    shutil.copy(packaged_kinematics_config(), copy)
    monkeypatch.setenv(KINEMATICS_CONFIG_ENV, str(copy))
    assert default_kinematics_config() == copy
    monkeypatch.setenv(KINEMATICS_CONFIG_ENV, str(tmp_path / "absent.MvKDCfg"))
    with pytest.raises(KinematicsConfigError, match="absent.MvKDCfg is not a file"):
        default_kinematics_config()


def test_card_templates_are_packaged():
    for kind in CARD_KINDS:
        assert "{{" in load_template(kind)


def test_wheel_carries_the_package_data(tmp_path):
    """setuptools' own build of a copy of the source tree holds the vendor config and every card template."""
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, src / name)
    shutil.copytree(PACKAGE, src / "umibridge", ignore=shutil.ignore_patterns("__pycache__"))
    build = "from setuptools import build_meta; print(build_meta.build_wheel('dist'))"
    done = subprocess.run([sys.executable, "-c", build], cwd=src, capture_output=True, text=True, check=True)
    wheel = src / "dist" / done.stdout.strip().splitlines()[-1]
    names = set(zipfile.ZipFile(wheel).namelist())
    expected = {f"umibridge/robots/marvin/vendor/{n}" for n in VENDOR_FILES}
    expected |= {f"umibridge/dataset_cards/{k}.md" for k in CARD_KINDS}
    assert expected <= names, sorted(expected - names)


def test_an_unknown_convert_option_is_named(tmp_path):
    with pytest.raises(ConfigError, match=r"unknown egodex config option\(s\) \['resolutoin'\]; valid: .*'resolution'"):
        make_config("egodex", tmp_path, tmp_path / "out", resolutoin="64x64")
    with pytest.raises(ConfigError, match=r"unknown convert option\(s\) \['resolutoin'\]"):
        convert_all(tmp_path, tmp_path / "out", resolutoin="64x64")
    assert not (tmp_path / "out").exists()
    marvin_only = make_config("marvin", tmp_path, tmp_path / "out", kinematics_config=packaged_kinematics_config())
    assert marvin_only.kinematics_config == packaged_kinematics_config()
