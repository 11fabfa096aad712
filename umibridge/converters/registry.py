"""The converter registry: every source by name, the built-in ones loaded on first use."""

from __future__ import annotations

import importlib

from umibridge.config import unknown_choice
from umibridge.converters.base import Converter

CONVERTERS: dict[str, type[Converter]] = {}
# The built-in readers by module name: the contract imports none of them (each imports it), and only
# the one asked for is loaded.
BUILTIN_CONVERTERS = {
    "egodex": "umibridge.converters.egodex.egodex",
    "hifi_umi": "umibridge.converters.hifi_umi.hifi_umi",
    "marvin": "umibridge.converters.marvin.marvin",
}
ALIASES = {"hifi-umi": "hifi_umi", "umi": "hifi_umi", "marvin-teleop": "marvin", "marvin_teleop": "marvin"}


def register_converter(cls: type[Converter]) -> type[Converter]:
    """Class decorator: make a converter available by ``cls.name`` (CLI, ``ConvertConfig.sources``).

    Raises:
        ValueError: the name is empty or taken, or the converter's config class names another source.
    """
    if not cls.name or cls.name in CONVERTERS:
        raise ValueError(f"converter name {cls.name!r} is empty or already registered")
    if cls.config_class.source_name != cls.name:
        raise ValueError(f"converter {cls.name!r}: its config class {cls.config_class.__name__} has source_name "
                         f"{cls.config_class.source_name!r}")
    CONVERTERS[cls.name] = cls
    return cls


def get_converter(name: str) -> Converter:
    """An instance of the converter registered as ``name`` (``hifi-umi`` and ``hifi_umi`` both work)."""
    key = ALIASES.get(name, name)
    if key not in CONVERTERS and key in BUILTIN_CONVERTERS:
        importlib.import_module(BUILTIN_CONVERTERS[key])  # registers itself (@register_converter)
    if key not in CONVERTERS:
        raise unknown_choice("source", name, sorted(set(CONVERTERS) | set(BUILTIN_CONVERTERS)))
    return CONVERTERS[key]()
