"""Crash-safe file primitives shared by every stage (the reliability contract).

Every file is written to ``<name>.partial`` in the SAME folder, fsynced, then renamed with
``os.replace`` (atomic on POSIX), so a reader sees either the old file or the whole new one.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

PARTIAL_SUFFIX = ".partial"
REPLACED_SUFFIX = ".replaced"  # an old folder moved aside while its replacement is renamed in


class PartialPath:
    """A ``<name>.partial`` sibling of ``path`` to build into, then :meth:`commit` or :meth:`discard`.

    For writers whose commit is a method call rather than the end of a ``with`` block (the UMI
    zarr writer commits in ``close``); :func:`atomic_path` is the usual, scoped form.
    Works for files and folders (a folder target must not exist yet or is replaced whole).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = self.path.with_name(self.path.name + PARTIAL_SUFFIX)
        recover_replaced(self.path)
        _remove(self.tmp)

    def commit(self) -> None:
        """Rename the temporary file (fsynced first) or folder onto the target.

        A folder cannot be renamed over another one, and deleting the old one first left a
        half-deleted folder to a kill in between; so the old folder is renamed aside
        (``<name>.replaced``), the new one renamed in, and only then is the old one deleted.
        :func:`recover_replaced` finishes or undoes a swap that a kill interrupted.
        """
        if self.tmp.is_file():
            with open(self.tmp, "rb") as f:
                os.fsync(f.fileno())
        aside = _replaced_path(self.path)
        if self.path.is_dir() and self.tmp.is_dir():
            _remove(aside)
            os.replace(self.path, aside)
        os.replace(self.tmp, self.path)
        _fsync_dir(self.path.parent)
        _remove(aside)

    def discard(self) -> None:
        """Delete whatever was written under the temporary name."""
        _remove(self.tmp)


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary sibling path; on success rename it onto ``path``, else delete it (:class:`PartialPath`)."""
    partial = PartialPath(path)
    try:
        yield partial.tmp
        partial.commit()
    except BaseException:
        partial.discard()
        raise


def _replaced_path(path: Path) -> Path:
    return path.with_name(path.name + REPLACED_SUFFIX)


def recover_replaced(path: str | Path) -> None:
    """Finish a folder swap of :meth:`PartialPath.commit` that was killed half-way.

    Killed between the two renames, ``path`` is missing and the old folder, whole, is aside: it is
    renamed back. Killed while the old folder was being deleted, ``path`` is the new folder, whole,
    and what is left aside is deleted.
    """
    path = Path(path)
    aside = _replaced_path(path)
    if not (aside.exists() or aside.is_symlink()):
        return
    if path.exists():
        _remove(aside)
    else:
        os.replace(aside, path)
        _fsync_dir(path.parent)


def _remove(p: Path) -> None:
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p)
    elif p.exists() or p.is_symlink():
        p.unlink()


def _fsync_dir(d: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(d, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Atomically replace ``path`` with ``data``."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: str | Path, text: str) -> None:
    """Atomically replace ``path`` with UTF-8 ``text``."""
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | Path, obj: Any) -> None:
    """Atomically write ``obj`` as indented, key-sorted JSON."""
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=_json_default) + "\n")


@contextlib.contextmanager
def waiting_lock(path: str | Path) -> Iterator[None]:
    """Hold an exclusive ``flock`` on ``path`` (created) for the block, waiting for other holders first.

    For read-modify-write of a file several processes share (a frame store's build, a study's wall clock);
    :func:`umibridge.executors.output_lock` is the refusing kind, for outputs one run owns.
    """
    import fcntl

    with open(path, "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def _json_default(o: Any) -> Any:
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def read_json(path: str | Path) -> Any:
    """Read a JSON file (safe loading: JSON only, never pickle)."""
    with open(path, encoding="utf-8") as f:
        return json.load(f)


def append_jsonl(path: str | Path, record: dict[str, Any]) -> None:
    """Append one JSON line and fsync (used for exclusion/rejection logs)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a", encoding="utf-8") as f:
        f.write(json.dumps(record, sort_keys=True, default=_json_default) + "\n")
        f.flush()
        os.fsync(f.fileno())


def read_jsonl(path: str | Path) -> list[dict[str, Any]]:
    """Read a JSON-lines file; a torn last line (crash mid-append) is ignored."""
    path = Path(path)
    if not path.exists():
        return []
    out = []
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file's bytes, streamed."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while b := f.read(chunk):
            h.update(b)
    return h.hexdigest()


def sha256_tree(paths: list[Path] | list[str]) -> str:
    """Order-independent content hash of several files (names relative to their common root)."""
    paths = sorted(Path(p) for p in paths)
    h = hashlib.sha256()
    for p in paths:
        h.update(p.name.encode())
        h.update(sha256_file(p).encode())
    return h.hexdigest()


def config_hash(obj: Any) -> str:
    """Stable short hash of a JSON-serialisable config (dataclasses via ``asdict``)."""
    import dataclasses

    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        obj = dataclasses.asdict(obj)
    blob = json.dumps(obj, sort_keys=True, default=_json_default).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def dataset_folders(root: str | Path) -> list[Path]:
    """Every LeRobot dataset folder (``meta/info.json``) directly under ``root``, sorted by name.

    A ``<name>.partial`` (a writer's temporary) or ``<name>.replaced`` (an old dataset moved aside by
    :meth:`PartialPath.commit`, left by a kill during the swap) is never a dataset of its own: it is
    skipped with a warning. Only the writer, holding its lock, recovers or deletes it
    (:func:`recover_replaced`; the next ``umibridge convert`` of that output).
    """
    import logging

    found = []
    for p in sorted(Path(root).iterdir()):
        if not (p / "meta" / "info.json").is_file():
            continue
        if p.name.endswith((PARTIAL_SUFFIX, REPLACED_SUFFIX)):
            logging.getLogger(__name__).warning(
                "skipping %s: left by an interrupted write, not a dataset (the next convert of %s cleans it)",
                p, p.name.rsplit(".", 1)[0])
            continue
        found.append(p)
    return found


def remove_orphan_partials(root: str | Path) -> int:
    """Delete leftover ``*.partial`` files/folders under ``root`` (crashed writers); returns count."""
    root = Path(root)
    if not root.exists():
        return 0
    found = sorted(root.rglob("*" + PARTIAL_SUFFIX), key=lambda p: len(p.parts), reverse=True)
    for p in found:
        _remove(p)
    return len(found)


def arrow_values(column) -> Any:
    """The numbers of a scalar or (fixed-size) list Arrow column as one flat float64 array (nulls: NaN).

    ``to_pylist`` would build a Python list per row; this stays in Arrow buffers.
    """
    import numpy as np
    import pyarrow as pa

    arr = column.combine_chunks()
    while pa.types.is_list(arr.type) or pa.types.is_fixed_size_list(arr.type) or pa.types.is_large_list(arr.type):
        arr = arr.flatten()
    return np.asarray(arr.to_numpy(zero_copy_only=False), dtype=np.float64)
