"""``umibridge convert egodex|hifi-umi|marvin|all ...``.

One source::

    umibridge convert egodex --src RAW/egodex --out DATASETS/egodex [--executor.workers 2] [--fps 30]
        [--resolution 224x224] [--vcodec libsvtav1|h264] [--executor.kind local|slurm|ray]

Every source of a raw tree (what ``make datasets`` runs; video defaults to h264 and 2 workers here)::

    umibridge convert all --src RAW --out DATASETS [--executor.workers 2] [--sources '[egodex,marvin]']

``--help`` after the source lists every field of its config.
"""

from __future__ import annotations

import dataclasses
import json
import sys

from umibridge.config import ConfigError, parse_config
from umibridge.converters.config_convert import ALL_SOURCES_VCODEC, RAW_FOLDERS, ConvertConfig
from umibridge.converters.pipeline import ConversionError, run
from umibridge.converters.registry import get_converter
from umibridge.executors import OutputLocked, WorkerDied

# `convert all`'s own defaults, given before the user's flags (a later flag wins); no --sources: every source
ALL_DEFAULTS = ["--vcodec", ALL_SOURCES_VCODEC, "--executor.workers", "2"]


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``umibridge convert``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0].startswith("-"):
        print(__doc__)
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    source, rest = argv[0], argv[1:]  # parse_config accepts --dashed-flags
    try:
        cfg = _parse(source, rest)
        if cfg is None:
            return 2
        figures = run(cfg)
    except ConfigError as e:  # a tree refused as a whole (e.g. UMI sessions with and without a head camera)
        print(f"umibridge convert {source}: {e}", file=sys.stderr)
        return 2
    except (ConversionError, OutputLocked, WorkerDied) as e:  # a named refusal: one line, the traceback only helps us
        print(f"umibridge convert {source}: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
    print(json.dumps(figures, indent=2, sort_keys=True, default=str))
    return 0


def _parse(source: str, rest: list[str]) -> ConvertConfig | None:
    """The config of ``umibridge convert <source> <rest>`` (None: an unknown source, reported)."""
    if source == "all":
        cfg = parse_config(ConvertConfig, ALL_DEFAULTS + rest, prog="umibridge convert all")
        return cfg if cfg.sources is not None else dataclasses.replace(cfg, sources=list(RAW_FOLDERS))
    try:
        conv = get_converter(source)
    except ConfigError as e:
        print(f"umibridge convert: {e}", file=sys.stderr)
        return None
    return parse_config(conv.config_class, rest, prog=f"umibridge convert {source}")
