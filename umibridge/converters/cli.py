"""``umibridge convert egodex|hifi-umi|marvin|all ...``.

One source::

    umibridge convert egodex --src RAW/egodex --out DATASETS/egodex [--workers 2] [--fps 30]
        [--resolution 224x224] [--vcodec libsvtav1|h264] [--executor local|slurm|ray]

Every source of a raw tree (what ``make datasets`` runs; video defaults to h264 here)::

    umibridge convert all --raw RAW --out DATASETS [--workers 2] [--report report.json]

``--help`` after the source lists every field of its config.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path

from umibridge.config import parse_config


@dataclass
class ConvertAllConfig:
    """Options of ``umibridge convert all``.

    Attributes:
        raw: the raw tree (``RAW/{egodex,hifi_umi,marvin}``); ``--src`` is accepted too.
        out: the datasets folder (``OUT/{egodex,hifi_umi,marvin}``).
        workers: parallel conversion processes per source.
        fps / resolution / vcodec / kinematics_config / executor: applied to every source.
        report: the demo report to update with a ``convert`` entry.
        overwrite / keep_units: see :class:`umibridge.converters.base.ConvertConfig`.
    """

    raw: Path = Path("raw")
    out: Path = Path("datasets")
    workers: int = 2
    fps: int | None = None
    resolution: str | None = None
    vcodec: str = "h264"
    kinematics_config: Path | None = None
    executor: str = "local"
    report: Path | None = None
    overwrite: bool = False
    keep_units: bool = False


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``umibridge convert``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0].startswith("-"):
        print(__doc__)
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    from umibridge.converters.pipeline import ConversionError
    from umibridge.executors import OutputLocked

    source, rest = argv[0], argv[1:]  # parse_config accepts --dashed-flags
    try:
        figures = _run(source, rest)
    except (ConversionError, OutputLocked) as e:  # a named refusal: one line, the traceback only helps us
        print(f"umibridge convert {source}: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
    if figures is None:
        return 2
    print(json.dumps(figures, indent=2, sort_keys=True, default=str))
    return 0


def _run(source: str, rest: list[str]) -> dict | None:
    from umibridge.converters import convert_all
    from umibridge.converters.base import get_converter
    from umibridge.converters.pipeline import canonical_command, run_source

    if source == "all":
        rest = ["--raw" if a == "--src" else a.replace("--src=", "--raw=") for a in rest]
        cfg = parse_config(ConvertAllConfig, rest, prog="umibridge convert all")
        figures = convert_all(cfg.raw, cfg.out, workers=cfg.workers, report=cfg.report, fps=cfg.fps,
                              resolution=cfg.resolution, vcodec=cfg.vcodec, kinematics_config=cfg.kinematics_config,
                              executor=cfg.executor, overwrite=cfg.overwrite, keep_units=cfg.keep_units)
    else:
        from umibridge.config import ConfigError

        try:
            conv = get_converter(source)
        except ConfigError as e:
            print(f"umibridge convert: {e}", file=sys.stderr)
            return None
        cfg = parse_config(conv.config_class, rest, prog=f"umibridge convert {source}")
        try:  # a tree the converter refuses as a whole (e.g. UMI sessions with and without a head camera)
            figures = run_source(conv.name, cfg, command=canonical_command(conv, cfg))
        except ConfigError as e:
            print(f"umibridge convert {source}: {e}", file=sys.stderr)
            return None
        if cfg.report is not None:
            from umibridge.report import update_report

            update_report(cfg.report, f"convert_{conv.name}", figures)
    return figures
