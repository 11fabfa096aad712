"""Helpers for typed stage configs: draccus parsing with clean errors, and named presets."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import draccus
import yaml
from draccus.utils import ParsingError

DEBUG_ENV = "UMIBRIDGE_DEBUG"
"""Set to ``1`` (or pass ``umibridge --debug``) to get the traceback of an input error."""


class InputError(Exception):
    """The user's input is wrong: a value, a path or a file that is not what the stage expects.

    The message names the bad value and what was expected. The ``umibridge`` command prints it
    on one line and exits 2; tracebacks are for bugs (see :data:`DEBUG_ENV`).
    """


class ConfigError(InputError, ValueError):
    """A config failed validation in ``__post_init__`` (bad value, unknown preset, missing path, ...)."""


def debug_enabled() -> bool:
    """Whether input errors should propagate with their traceback (``UMIBRIDGE_DEBUG=1``)."""
    return os.environ.get(DEBUG_ENV, "").strip().lower() not in ("", "0", "false", "no")


def one_line(text: object) -> str:
    """``text`` with its line breaks and runs of spaces folded, so an error prints on one line."""
    return " ".join(str(text).split())


def require_dir(flag: str, path: Path, expected: str) -> None:
    """Raise :class:`ConfigError` unless ``path`` is an existing folder; ``expected`` says what it should hold."""
    if not Path(path).is_dir():
        state = "is not a folder" if Path(path).exists() else "does not exist"
        raise ConfigError(f"{flag} {path} {state}: expected {expected}")


def looks_like_local_path(name: str) -> bool:
    """Whether ``name`` is written as a filesystem path (``/x``, ``./x``, ``~/x``, ``a/b/c``), never a hub id."""
    return name.startswith(("/", ".", "~")) or "\\" in name or name.count("/") > 1


def is_hub_repo_id(name: str) -> bool:
    """Whether ``name`` can only be a hub repo id, ``org/name`` (a path-like or invalid name is not).

    Callers check for an existing local folder first: a relative folder ``runs/x`` also has the form.
    """
    if looks_like_local_path(name) or name.count("/") != 1:
        return False
    from huggingface_hub.errors import HFValidationError
    from huggingface_hub.utils import validate_repo_id

    try:
        validate_repo_id(name)
    except HFValidationError:
        return False
    return True


def _config_path_of(argv: list[str]) -> Path | None:
    for i, arg in enumerate(argv):
        if arg == "--config_path" and i + 1 < len(argv):
            return Path(argv[i + 1])
        if arg.startswith("--config_path="):
            return Path(arg.partition("=")[2])
    return None


def normalise_flags(cls: type, argv: list[str]) -> list[str]:
    """Accept the spellings users type: ``--dry-run`` for draccus' ``--dry_run`` and bare booleans.

    Dashes in option names become underscores (dots, for nested fields, are kept), and a
    top-level ``bool`` field given without a value (``--overwrite``) means ``--overwrite=true``.
    """
    import dataclasses
    import typing

    hints = typing.get_type_hints(cls) if dataclasses.is_dataclass(cls) else {}
    bools = {f.name for f in dataclasses.fields(cls) if hints.get(f.name) is bool} if hints else set()
    out: list[str] = []
    for i, arg in enumerate(argv):
        if arg.startswith("--") and len(arg) > 2:
            name, eq, value = arg[2:].partition("=")
            name = name.replace("-", "_")
            nxt = argv[i + 1] if i + 1 < len(argv) else None
            if not eq and name in bools and (nxt is None or nxt.startswith("--")):
                eq, value = "=", "true"
            arg = f"--{name}{eq}{value}"
        out.append(arg)
    return out


def parse_config[C](cls: type[C], argv: list[str], prog: str) -> C:
    """Parse ``argv`` into ``cls`` with draccus; bad input exits with status 2 and a one-line message.

    Covered: ``__post_init__`` validation, a ``--config_path`` that does not exist or is not plain
    YAML data (tags such as ``!!python/object`` are refused by the safe loader, never run), and
    draccus' own parsing errors. With :func:`debug_enabled` the original exception propagates.
    """
    argv = normalise_flags(cls, list(argv))
    try:
        preset = _config_path_of(argv)
        if preset is not None and not preset.is_file():
            raise ConfigError(f"--config_path {preset} does not exist: expected a YAML preset file "
                              f"(e.g. one of pipelines/*.yaml)")
        try:
            return draccus.parse(config_class=cls, args=argv, prog=prog)
        except yaml.YAMLError as e:
            raise ConfigError(f"--config_path {preset}: not plain YAML data ({one_line(e)}); presets hold values "
                              f"only, tags such as !!python are refused") from e
    except (ConfigError, ParsingError) as e:
        if debug_enabled():
            raise
        # draccus wraps __post_init__ errors in ParsingError: report the validation message itself.
        cause = e
        while cause.__cause__ is not None and not isinstance(cause, ConfigError):
            cause = cause.__cause__
        print(f"{prog}: error: {one_line(cause)}", file=sys.stderr)
        raise SystemExit(2) from None


def unknown_choice(kind: str, value: str, choices) -> ConfigError:
    """A :class:`ConfigError` naming the valid choices and the closest one."""
    import difflib

    choices = list(choices)
    hint = difflib.get_close_matches(value, choices, n=1)
    suggestion = f" (did you mean {hint[0]!r}?)" if hint else ""
    return ConfigError(f"unknown {kind} {value!r}; choose one of {choices}{suggestion}")

