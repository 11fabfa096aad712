"""Helpers for typed stage configs: draccus parsing with clean errors, and named presets."""

from __future__ import annotations

from typing import TypeVar

import draccus

C = TypeVar("C")


class ConfigError(ValueError):
    """A config failed validation in ``__post_init__`` (bad value, unknown preset, ...)."""


def parse_config(cls: type[C], argv: list[str], prog: str) -> C:
    """Parse ``argv`` into ``cls`` with draccus; validation errors exit with status 2 and a message."""
    import sys

    from draccus.utils import ParsingError

    try:
        return draccus.parse(config_class=cls, args=argv, prog=prog)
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

