"""Config of the EgoDex converter (hdf5 + mp4 per clip, docs/formats/public_sources.md)."""

from __future__ import annotations

from dataclasses import dataclass

from umibridge.converters.base import ConvertConfig


@dataclass
class EgoDexConfig(ConvertConfig):
    """EgoDex options (the shared ones are documented on :class:`ConvertConfig`).

    Attributes:
        fingertips: also write ``observation.fingertips`` (5 tips x xyz per hand, camera frame).
        source_fps: the clip rate when the mp4 does not declare one (EgoDex is 30 Hz).
    """

    fingertips: bool = False
    source_fps: float = 30.0
