"""Helpers for typed stage configs: draccus parsing with clean errors, and named presets."""

from __future__ import annotations

from typing import TypeVar

import draccus

C = TypeVar("C")


class ConfigError(ValueError):
    """A config failed validation in ``__post_init__`` (bad value, unknown preset, ...)."""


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


def parse_config(cls: type[C], argv: list[str], prog: str) -> C:
    """Parse ``argv`` into ``cls`` with draccus; validation errors exit with status 2 and a message."""
    import sys

    from draccus.utils import ParsingError

    try:
        return draccus.parse(config_class=cls, args=normalise_flags(cls, list(argv)), prog=prog)
    except (ConfigError, ParsingError) as e:
        # draccus wraps __post_init__ errors in ParsingError: report the validation message itself.
        cause = e
        while cause.__cause__ is not None and not isinstance(cause, ConfigError):
            cause = cause.__cause__
        print(f"{prog}: error: {cause}", file=sys.stderr)
        raise SystemExit(2) from None


def unknown_choice(kind: str, value: str, choices) -> ConfigError:
    """A :class:`ConfigError` naming the valid choices and the closest one."""
    import difflib

    choices = list(choices)
    hint = difflib.get_close_matches(value, choices, n=1)
    suggestion = f" (did you mean {hint[0]!r}?)" if hint else ""
    return ConfigError(f"unknown {kind} {value!r}; choose one of {choices}{suggestion}")

