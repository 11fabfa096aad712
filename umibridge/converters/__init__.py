"""Raw EgoDex / HiFi-UMI / Marvin teleop data -> LeRobot v3 datasets (crash-safe, resumable, sharded).

The convert stage: one config, one run, one reader::

    from umibridge.converters import ConvertConfig, ConvertExecutorConfig, make_config, open_dataset, run

    figures = run(ConvertConfig(src="outputs/demo/raw", out="outputs/demo/datasets",
                                sources=["egodex", "hifi_umi", "marvin"], executor=ConvertExecutorConfig(workers=2)))
    figures = run(make_config("marvin", "RAW/marvin", "DATASETS/marvin", kinematics_config="ccs_m6.MvKDCfg"))
    ds = open_dataset("outputs/demo/datasets/marvin")

See :mod:`umibridge.converters.pipeline` for the unit/manifest/aggregation design,
:mod:`umibridge.converters.base` for the converter contract and
:mod:`umibridge.converters.validate` for the validate stage.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from umibridge.config import ConfigError
from umibridge.converters.base import RejectedEpisode
from umibridge.converters.config_convert import RAW_FOLDERS, ConvertConfig, ConvertExecutorConfig
from umibridge.converters.pipeline import run
from umibridge.converters.reader import open_dataset
from umibridge.converters.registry import CONVERTERS, get_converter, register_converter

__all__ = ["CONVERTERS", "RAW_FOLDERS", "ConvertConfig", "ConvertExecutorConfig", "RejectedEpisode", "get_converter",
           "make_config", "open_dataset", "register_converter", "run"]


def make_config(name: str, src: str | Path, out: str | Path, **overrides: Any) -> ConvertConfig:
    """The config of source ``name`` with ``src``/``out`` and ``overrides`` (None values keep the default).

    Raises:
        ConfigError: an override the config class has no field for (named, with the valid ones).
    """
    cls = get_converter(name).config_class
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise ConfigError(f"unknown {name} config option(s) {unknown}; valid: {sorted(known - {'src', 'out'})}")
    return cls(src=Path(src), out=Path(out), **{k: v for k, v in overrides.items() if v is not None})
