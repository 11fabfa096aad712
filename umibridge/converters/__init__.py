"""Raw EgoDex / HiFi-UMI / Marvin teleop data -> LeRobot v3 datasets (crash-safe, resumable, sharded).

Python API for the demo orchestrator::

    from umibridge.converters import convert_all, convert_source
    figures = convert_all("outputs/demo/raw", "outputs/demo/datasets", workers=2, report="outputs/demo/report.json")

See :mod:`umibridge.converters.pipeline` for the unit/manifest/aggregation design and
:mod:`umibridge.converters.base` for the converter interface and registry.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

from umibridge.config import ConfigError
from umibridge.converters.base import CONVERTERS, ConvertConfig, RejectedEpisode, get_converter, register_converter

# raw sub-folder of each source under RAW/ (docs/formats/raw_layouts.md), in conversion order
RAW_FOLDERS = {"egodex": "egodex", "hifi_umi": "hifi_umi", "marvin": "marvin"}
DEMO_VCODEC = "h264"  # the synthetic world's default: NVDEC-friendly and ~3x faster to encode on 2 cores than AV1

__all__ = ["CONVERTERS", "ConvertConfig", "RejectedEpisode", "convert_all", "convert_source", "get_converter",
           "make_config", "register_converter"]


def config_fields(name: str) -> set[str]:
    """The field names of source ``name``'s config class."""
    return {f.name for f in dataclasses.fields(get_converter(name).config_class)}


def make_config(name: str, src: str | Path, out: str | Path, **overrides: Any) -> ConvertConfig:
    """The config of source ``name`` with ``src``/``out`` and ``overrides`` (None values keep the default).

    Raises:
        ConfigError: an override the config class has no field for (named, with the valid ones).
    """
    known = config_fields(name)
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise ConfigError(f"unknown {name} config option(s) {unknown}; valid: {sorted(known - {'src', 'out'})}")
    cls = get_converter(name).config_class
    return cls(src=Path(src), out=Path(out), **{k: v for k, v in overrides.items() if v is not None})


def convert_source(name: str, src: str | Path, out: str | Path, cfg: ConvertConfig | None = None,
                   **overrides: Any) -> dict[str, Any]:
    """Convert one source tree into one LeRobot dataset (resumable); returns its figures.

    Args:
        name: registered converter (``egodex``, ``hifi_umi`` / ``hifi-umi``, ``marvin``).
        src: the source's raw tree.
        out: the dataset folder to write.
        cfg: a full config (its ``src``/``out`` are replaced by the arguments); else built from overrides.
        **overrides: config fields (``fps``, ``resolution``, ``vcodec``, ...) when ``cfg`` is None.
    """
    from umibridge.converters.pipeline import run_source

    if cfg is None:
        cfg = make_config(name, src, out, **overrides)
    else:
        cfg = dataclasses.replace(cfg, src=Path(src), out=Path(out))
    return run_source(name, cfg)


def convert_all(raw: str | Path, out: str | Path, workers: int = 2, report: str | Path | None = None,
                **overrides: Any) -> dict[str, Any]:
    """Convert ``RAW/{egodex,hifi_umi,marvin}`` into ``OUT/{egodex,hifi_umi,marvin}``.

    Args:
        raw: the raw tree root (``umibridge synth`` output or real data in the same layout).
        out: the datasets folder.
        workers: parallel conversion processes per source.
        report: demo report to update with a ``convert`` entry (None: no report).
        **overrides: config fields applied to every source that has them (``fps``, ``resolution``,
            ``vcodec`` (default h264 here), ``kinematics_config``, ...).

    Returns:
        ``{"sources": {name: figures}, "episodes", "frames", "rejections", "seconds", "frames_per_s"}``,
        or ``{"submitted": True, "sources": ...}`` when Slurm jobs were queued (``executor="slurm"``).
    """
    from umibridge.converters.pipeline import SourceNotFound
    from umibridge.report import update_report

    raw, out = Path(raw), Path(out)
    overrides.setdefault("vcodec", DEMO_VCODEC)
    # staging beside the datasets folder, so OUT/ holds nothing but datasets
    staging_root = Path(overrides.pop("staging", None) or out.with_name(out.name + ".staging"))
    fields = {name: config_fields(name) for name in RAW_FOLDERS}
    unknown = sorted(set(overrides) - set().union(*fields.values()))
    if unknown:  # an option no source has; one that only some have goes to those alone
        raise ConfigError(f"unknown convert option(s) {unknown}; valid: {sorted(set().union(*fields.values()))}")
    if not any((raw / folder).is_dir() for folder in RAW_FOLDERS.values()):
        raise SourceNotFound(f"raw folder {raw} {'has none of' if raw.is_dir() else 'does not exist; expected'} "
                             f"the source folders {sorted(RAW_FOLDERS.values())}; nothing was written")
    t0 = time.perf_counter()
    per_source = {}
    for name, folder in RAW_FOLDERS.items():
        if not (raw / folder).is_dir():
            continue
        mine = {k: v for k, v in overrides.items() if k in fields[name]}
        cfg = make_config(name, raw / folder, out / name, workers=workers, staging=staging_root / name, **mine)
        per_source[name] = convert_source(name, cfg.src, cfg.out, cfg)
    seconds = time.perf_counter() - t0
    if any(f.get("submitted") for f in per_source.values()):  # Slurm: jobs queued, nothing to count yet
        return {"submitted": True, "sources": per_source}
    frames = sum(f["frames"] for f in per_source.values())
    figures = {
        "episodes": sum(f["episodes"] for f in per_source.values()), "frames": frames,
        "rejections": sum(f["rejections"] for f in per_source.values()), "seconds": round(seconds, 3),
        "frames_per_s": round(frames / seconds, 2) if seconds > 0 else None, "workers": workers,
        "sources": per_source,
    }
    update_report(report, "convert", figures)
    return figures
