"""Names in raw trees: relative paths, natural sort keys, session names and HDF5 string attributes."""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

import numpy as np


def rel(path: Path, root: Path) -> str:
    """``path`` relative to ``root`` as a POSIX string."""
    return Path(os.path.relpath(path, root)).as_posix()


def parse_session_name(session_name: str | None) -> dict[str, str | None]:
    """``"<operator>/<scene>/<session>"`` -> parts; anything else -> nulls (pairing treats them as unknown)."""
    parts = str(session_name).split("/") if session_name else []
    if len(parts) == 3 and all(parts):
        return {"operator": parts[0], "scene": parts[1], "session": parts[2]}
    return {"operator": None, "scene": None, "session": None}


def natural_key(text: str) -> list[Any]:
    """Sort key that orders ``.../2`` before ``.../10`` (episode indices follow raw numbering)."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", text)]


def attr_str(attrs: Any, key: str) -> str | None:
    """An HDF5 attribute as ``str`` (EgoDex attributes may be bytes), or None when absent/empty."""
    if key not in attrs:
        return None
    v = attrs[key]
    if isinstance(v, bytes):
        v = v.decode("utf-8", errors="replace")
    elif isinstance(v, np.ndarray) and v.shape == ():
        v = v.item()
        v = v.decode("utf-8", errors="replace") if isinstance(v, bytes) else v
    v = str(v).strip()
    return v or None
