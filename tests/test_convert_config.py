"""The convert stage's one config: ``convert <source>`` and ``convert all`` parse into ConvertConfig (no conversion)."""

from __future__ import annotations

import pytest

from umibridge import converters
from umibridge.config import ConfigError
from umibridge.converters import RAW_FOLDERS, ConvertConfig, make_config
from umibridge.converters.cli import _parse
from umibridge.converters.marvin.config_marvin import MarvinConfig


def test_convert_all_parses_into_convert_config_with_its_defaults(tmp_path):
    cfg = _parse("all", ["--src", str(tmp_path), "--out", str(tmp_path / "ds")])
    assert type(cfg) is ConvertConfig and cfg.sources == list(RAW_FOLDERS)
    assert (cfg.vcodec, cfg.executor.workers) == ("h264", 2)  # `convert all`'s defaults
    mine = _parse("all", ["--src", str(tmp_path), "--sources", "[marvin]", "--vcodec", "libsvtav1",
                          "--executor.workers", "3"])
    assert (mine.sources, mine.vcodec, mine.executor.workers) == (["marvin"], "libsvtav1", 3)


def test_a_nested_executor_flag_keeps_the_conversion_defaults(tmp_path):
    cfg = _parse("marvin", ["--src", str(tmp_path), "--executor.kind", "slurm", "--executor.partition", "cpu"])
    assert type(cfg) is MarvinConfig
    assert (cfg.executor.kind, cfg.executor.partition) == ("slurm", "cpu")
    assert (cfg.executor.cpus_per_task, cfg.executor.mem_per_cpu, cfg.executor.time) == (4, "1950M", "08:00:00")


def test_sources_are_checked():
    with pytest.raises(ConfigError, match="unknown source 'egodx'.*did you mean 'egodex'"):
        ConvertConfig(sources=["egodx"])
    with pytest.raises(ConfigError, match="MarvinConfig converts marvin"):
        MarvinConfig(sources=["marvin"])
    with pytest.raises(ConfigError, match="repo_id names one dataset"):
        ConvertConfig(sources=["marvin"], repo_id="me/x")
    with pytest.raises(ConfigError, match="set sources"):
        converters.run(ConvertConfig())


def test_run_fields_never_change_the_content_hash(tmp_path):
    a = make_config("egodex", tmp_path, tmp_path / "a")
    b = make_config("egodex", tmp_path / "x", tmp_path / "b", tasks=3, overwrite=True, keep_units=True,
                    executor=converters.ConvertExecutorConfig(kind="slurm", workers=9))
    assert a.content_fields() == b.content_fields() == {"fps": 30, "resolution": [224, 224], "vcodec": "libsvtav1",
                                                        "repo_id": None, "fingertips": False, "source_fps": 30.0}
