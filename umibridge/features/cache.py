"""The feature-shard format, shard keys and checksums (the cache's on-disk contract).

Layout of a cache folder (``umibridge/dataset_cards/feature_shards.md`` is the user-facing version)::

    <out>/feature_store.json                          # index: shards, keys, shapes, dtype, encoder (written last)
    <out>/README.md                                   # card rendered from umibridge/dataset_cards/feature_shards.md
    <out>/<dataset>/<camera>/ep000000-000063.safetensors   # one shard: episodes 0..63 of one camera
    <out>/<dataset>/<camera>/ep000000-000063.json          # its completion manifest (key + sha256)

A shard is a standard **safetensors** file (8-byte little-endian header length, JSON header, raw
little-endian tensor bytes), so ``safetensors.safe_open`` reads it, and so does a plain ``np.memmap``
at the header's offsets (what :class:`umibridge.features.store.FeatureStore` does). Tensors, one row
per kept frame, episodes back to back in episode order:

* ``frame_index`` int64 ``(N,)``: the LeRobot ``frame_index`` of the row; ``episode_index`` int64 ``(N,)``;
* ``cls`` ``(N, D)`` and, unless ``pool="cls"``, ``pooled`` ``(N, n, n, D)`` in the cache dtype.

The writer knows every shape before the first frame is decoded (episode lengths, stride, D, grid),
so it writes the header first and streams each batch to its final offset: memory stays bounded by a
batch, never a whole episode.

Size per frame and camera: ``(n*n + 1) * D * b`` bytes (``b`` = 2 for fp16/bf16, 4 for fp32) plus
16 bytes of indices; docs/features.md works it out for DINOv2 and the whole of EgoDex.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from umibridge import __version__
from umibridge.io import atomic_write_json, read_json, sha256_file

SHARD_FORMAT_VERSION = 1
CODE_VERSION = f"umibridge.features/{__version__}/shard-v{SHARD_FORMAT_VERSION}"
STORE_INDEX = "feature_store.json"
STORE_FORMAT = "umibridge-feature-store"

# cache dtype -> (safetensors dtype tag, numpy storage dtype). numpy has no bfloat16: bf16 is stored as
# its raw uint16 bit pattern and widened to float32 on read (exact).
STORAGE_DTYPES: dict[str, tuple[str, type]] = {
    "fp16": ("F16", np.float16),
    "bf16": ("BF16", np.uint16),
    "fp32": ("F32", np.float32),
}
_TAG_TO_NUMPY = {"F16": np.float16, "BF16": np.uint16, "F32": np.float32, "I64": np.int64}


class ShardError(RuntimeError):
    """A shard file is unreadable: bad header, wrong size, or checksum mismatch."""


def episodes_content_hash(episode_hashes: list[str]) -> str:
    """A shard's ``dataset_hash``: the sha256 of its episodes' content hashes, in episode order."""
    return hashlib.sha256("".join(episode_hashes).encode()).hexdigest()


@dataclass(frozen=True)
class ShardKey:
    """Every input that determines a shard's bytes; its :meth:`digest` names the shard's content.

    Attributes:
        dataset: dataset name (its folder name).
        dataset_hash: content hash of the episodes in range (video packets + episode rows).
        camera: camera role (``head``, ``left_wrist``, ``right_wrist``).
        episodes: first and last episode index in the shard (inclusive).
        encoder_id: model id (``facebook/dinov2-base``, ``umibridge/tiny-random-dinov2@seed0``...).
        weights_sha256: sha256 of the model's state dict.
        config_hash: hash of preprocessing, compute precision, pooling and temporal stride.
        dtype: cache dtype (``fp16``, ``bf16``, ``fp32``).
        code_version: :data:`CODE_VERSION`.
    """

    dataset: str
    dataset_hash: str
    camera: str
    episodes: tuple[int, int]
    encoder_id: str
    weights_sha256: str
    config_hash: str
    dtype: str
    code_version: str = CODE_VERSION

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        d = dataclasses.asdict(self)
        d["episodes"] = list(self.episodes)
        return d

    def digest(self) -> str:
        """sha256 of the key's sorted JSON."""
        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()


def shard_stem(first_episode: int, last_episode: int) -> str:
    """File stem of a shard: ``ep000000-000063``."""
    return f"ep{first_episode:06d}-{last_episode:06d}"


def shard_tensor_specs(
    rows: int, hidden: int, pooled_side: int | None, dtype: str
) -> dict[str, tuple[str, tuple[int, ...]]]:
    """Name -> (safetensors dtype tag, shape) of a shard with ``rows`` kept frames."""
    tag = STORAGE_DTYPES[dtype][0]
    specs = {"frame_index": ("I64", (rows,)), "episode_index": ("I64", (rows,))}
    if pooled_side is not None:
        specs["pooled"] = (tag, (rows, pooled_side, pooled_side, hidden))
    specs["cls"] = (tag, (rows, hidden))
    return specs


class ShardWriter:
    """Streams rows into a preallocated safetensors file at their final offsets.

    Args:
        path: file to create (normally the ``.partial`` path of :func:`umibridge.io.atomic_path`).
        specs: :func:`shard_tensor_specs`; tensors are laid out back to back in this order.
        metadata: string metadata stored in the header (the shard key, for self-description).
    """

    def __init__(self, path: Path, specs: dict[str, tuple[str, tuple[int, ...]]], metadata: dict[str, str]) -> None:
        self.specs = specs
        header: dict[str, Any] = {"__metadata__": metadata}
        self._offsets: dict[str, int] = {}
        self._row_bytes: dict[str, int] = {}
        offset = 0
        for name, (tag, shape) in specs.items():
            itemsize = np.dtype(_TAG_TO_NUMPY[tag]).itemsize
            nbytes = int(np.prod(shape)) * itemsize
            header[name] = {"dtype": tag, "shape": list(shape), "data_offsets": [offset, offset + nbytes]}
            self._offsets[name] = offset
            self._row_bytes[name] = nbytes // shape[0] if shape[0] else 0
            offset += nbytes
        blob = json.dumps(header, separators=(",", ":")).encode()
        blob += b" " * (-len(blob) % 8)  # safetensors pads the header so tensor data starts 8-aligned
        self._data_start = 8 + len(blob)
        self.nbytes = self._data_start + offset
        self._fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o644)
        os.pwrite(self._fd, struct.pack("<Q", len(blob)) + blob, 0)
        os.ftruncate(self._fd, self.nbytes)

    def write_rows(self, name: str, row_start: int, array: np.ndarray) -> None:
        """Write ``array`` (rows ``row_start..``, storage dtype) into tensor ``name``."""
        tag, shape = self.specs[name]
        array = np.ascontiguousarray(array, dtype=_TAG_TO_NUMPY[tag])
        if array.shape[1:] != tuple(shape[1:]) or row_start + len(array) > shape[0]:
            raise ShardError(f"{name}: rows {row_start}+{array.shape} do not fit {shape}")
        os.pwrite(
            self._fd,
            memoryview(array).cast("B"),
            self._data_start + self._offsets[name] + row_start * self._row_bytes[name],
        )

    def close(self) -> None:
        """Fsync and close (the caller renames the file into place)."""
        os.fsync(self._fd)
        os.close(self._fd)


def read_shard_header(path: str | Path) -> tuple[dict[str, Any], int]:
    """Parse a shard's safetensors header; returns ``(header, data_start)``."""
    path = Path(path)
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(8)
        if len(head) < 8:
            raise ShardError(f"{path}: truncated header")
        (n,) = struct.unpack("<Q", head)
        if n > min(size - 8, 1 << 26):
            raise ShardError(f"{path}: header length {n} exceeds the file")
        try:
            header = json.loads(f.read(n))
        except json.JSONDecodeError as e:
            raise ShardError(f"{path}: header is not JSON ({e})") from e
    end = max((v["data_offsets"][1] for k, v in header.items() if k != "__metadata__"), default=0)
    if 8 + n + end != size:
        raise ShardError(f"{path}: {size} bytes on disk, header describes {8 + n + end}")
    return header, 8 + n


def memmap_shard(path: str | Path) -> dict[str, np.ndarray]:
    """Zero-copy read-only numpy views of every tensor of a shard (bf16 as its uint16 bit pattern)."""
    header, start = read_shard_header(path)
    mm = np.memmap(path, dtype=np.uint8, mode="r")
    out = {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        a, b = info["data_offsets"]
        out[name] = mm[start + a : start + b].view(_TAG_TO_NUMPY[info["dtype"]]).reshape(info["shape"])
    return out


def bf16_bits_to_float32(bits: np.ndarray) -> np.ndarray:
    """Widen bf16 bit patterns (uint16) to float32 exactly (bf16 is the top half of a float32)."""
    return (bits.astype(np.uint32) << 16).view(np.float32)


def manifest_path(shard_path: Path) -> Path:
    """The completion manifest beside a shard."""
    return shard_path.with_suffix(".json")


def write_manifest(shard_path: Path, key: ShardKey, record: dict[str, Any]) -> dict[str, Any]:
    """Commit a finished shard: its manifest (key, digest, sha256, size, rows) is written LAST."""
    manifest = {
        "key": key.to_dict(),
        "key_digest": key.digest(),
        "sha256": sha256_file(shard_path),
        "bytes": shard_path.stat().st_size,
        **record,
    }
    atomic_write_json(manifest_path(shard_path), manifest)
    return manifest


def valid_manifest(shard_path: Path, key: ShardKey) -> dict[str, Any] | None:
    """The shard's manifest if the shard is complete, current (same key) and intact (sha256), else None.

    A missing/stale manifest, a size mismatch (truncation) or a checksum mismatch (corruption) all
    return None, so the caller recomputes exactly that shard.
    """
    mpath = manifest_path(shard_path)
    if not (mpath.is_file() and shard_path.is_file()):
        return None
    try:
        manifest = read_json(mpath)
    except (OSError, ValueError):
        return None
    if manifest.get("key_digest") != key.digest():
        return None
    return manifest if shard_intact(shard_path, manifest.get("bytes"), manifest.get("sha256")) else None


def shard_intact(path: Path, nbytes: int | None, sha256: str | None) -> bool:
    """The file has the recorded size (a cheap truncation check first) and sha256."""
    return path.stat().st_size == nbytes and sha256_file(path) == sha256
