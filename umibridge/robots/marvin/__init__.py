"""Tianji Marvin bimanual robot: kinematics (real pymarvin SDK) and the LeRobot adapter.

``MarvinRobotConfig`` (``--robot.type=marvin``) and ``MarvinRobot`` are imported lazily so that
``umibridge.robots.marvin.kinematics`` stays light (no lerobot import).
"""

from __future__ import annotations

import importlib

_LAZY = {"MarvinRobotConfig": "config_marvin", "MarvinRobot": "marvin"}

__all__ = list(_LAZY)


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
