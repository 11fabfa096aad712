"""umibridge.lerobot_compat refuses a LeRobot other than the one whose internals it uses, by name."""

from __future__ import annotations

import subprocess
import sys

import pytest

from umibridge.lerobot_compat import EXPECTED_LEROBOT_VERSION, LeRobotVersionError, require_lerobot_version


def test_another_version_is_refused_naming_both():
    with pytest.raises(LeRobotVersionError, match=rf"lerobot=={EXPECTED_LEROBOT_VERSION} \(found lerobot 0\.5\.0\)"):
        require_lerobot_version("0.5.0")
    with pytest.raises(LeRobotVersionError, match="LeRobot is not installed"):
        require_lerobot_version(None)
    require_lerobot_version(EXPECTED_LEROBOT_VERSION)  # the installed one passes


def test_the_check_runs_at_import():
    """A fresh interpreter whose distribution metadata says 0.5.0 cannot import the module (nor the writer)."""
    code = ("import importlib.metadata as m\n"
            "real = m.version\n"
            "m.version = lambda name: '0.5.0' if name == 'lerobot' else real(name)\n"
            "import umibridge.converters.writer\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode != 0
    assert "LeRobotVersionError" in done.stderr and "found lerobot 0.5.0" in done.stderr
    assert f"lerobot=={EXPECTED_LEROBOT_VERSION}" in done.stderr
