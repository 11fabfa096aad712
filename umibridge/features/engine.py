"""The per-shard extraction engine: decode threads -> batched preprocess + DINOv2 -> writer thread.

Three stages overlap through bounded queues (memory stays at a few batches of uint8 frames):

1. ``decode_workers`` threads decode whole episodes sequentially with PyAV (FFmpeg releases the GIL)
   and push chunks of ``batch_size`` uint8 frames;
2. the calling thread stacks them into batches, moves them to the device as uint8 (4x smaller than
   float), preprocesses and runs the model; on CUDA the device-to-host copy of batch k runs on a
   side stream while batch k+1 computes;
3. a writer thread puts each batch's rows at their final offsets of the preallocated shard.

Per-stage busy time is measured (CUDA events on the GPU) and returned as :class:`StageTimes`.
Imports no lerobot, datatrove or draccus, so ``benchmarks/device_features.sh`` runs it on a bare box.
"""

from __future__ import annotations

import json
import queue
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from umibridge.features.cache import STORAGE_DTYPES, ShardKey, ShardWriter, shard_tensor_specs, write_manifest
from umibridge.features.encoder import PRECISIONS, DinoEncoder, parse_pool
from umibridge.features.source import EpisodeVideo, decode_episode
from umibridge.io import atomic_path

_DONE = object()
_POLL_S = 0.1


@dataclass
class StageTimes:
    """Busy seconds per stage (decode summed over its threads) plus wall time, for ``frames`` frames."""

    frames: int = 0
    decode: float = 0.0
    preprocess: float = 0.0
    model: float = 0.0
    write: float = 0.0
    wall: float = 0.0
    bytes: int = 0
    stages: tuple[str, ...] = field(default=("decode", "preprocess", "model", "write"), repr=False)

    def add(self, other: StageTimes) -> None:
        """Accumulate another shard's times."""
        for name in ("frames", "decode", "preprocess", "model", "write", "wall", "bytes"):
            setattr(self, name, getattr(self, name) + getattr(other, name))

    def figures(self) -> dict[str, float]:
        """Seconds and frames/s per stage, and end-to-end frames/s."""
        out: dict[str, float] = {"frames": self.frames, "seconds": round(self.wall, 3), "bytes": self.bytes}
        out["frames_per_s"] = self.frames / self.wall if self.wall else 0.0
        for s in self.stages:
            busy = getattr(self, s)
            out[f"{s}_seconds"] = round(busy, 3)
            out[f"{s}_frames_per_s"] = self.frames / busy if busy else float("inf")
        return out


class _Failure:
    def __init__(self, exc: BaseException) -> None:
        self.exc = exc


def _put(q: queue.Queue, item: Any, stop: threading.Event) -> bool:
    """Blocking put that gives up when ``stop`` is set (so no thread hangs after a failure)."""
    while not stop.is_set():
        try:
            q.put(item, timeout=_POLL_S)
            return True
        except queue.Full:
            continue
    return False


def _runs(rows: np.ndarray) -> list[tuple[int, int, int]]:
    """Split row indices into contiguous runs: ``(first_row, start, end)`` positions in ``rows``."""
    cuts = np.flatnonzero(np.diff(rows) != 1) + 1
    bounds = [0, *cuts.tolist(), len(rows)]
    return [(int(rows[a]), a, b) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]


def _to_storage(t: torch.Tensor, dtype: str) -> np.ndarray:
    """Host tensor in the storage dtype -> numpy (bf16 as its uint16 bits)."""
    if dtype == "bf16":
        return t.view(torch.int16).numpy().view(np.uint16)
    return t.numpy()


class _Encoder:
    """Runs batches through the encoder; on CUDA, overlaps each batch's D2H copy with the next batch."""

    def __init__(self, encoder: DinoEncoder, pool: str, dtype: str) -> None:
        self.encoder, self.pool, self.dtype = encoder, pool, dtype
        self.cuda = encoder.device.type == "cuda"
        self.copy_stream = torch.cuda.Stream(encoder.device) if self.cuda else None
        self.pending: list[tuple[np.ndarray, list[torch.Tensor], Any]] = []
        self.events: list[tuple[Any, Any, Any]] = []  # CUDA (start, preprocessed, encoded) per batch
        self.preprocess_s = 0.0
        self.model_s = 0.0

    def submit(self, rows: np.ndarray, frames: np.ndarray) -> list[tuple[np.ndarray, list[np.ndarray]]]:
        """Queue one batch; returns the finished batches ``(rows, [cls, pooled?])`` ready to write."""
        storage = PRECISIONS[self.dtype]
        x = torch.from_numpy(frames)
        if not self.cuda:
            t0 = time.perf_counter()
            pixels = self.encoder.preprocess(x)
            t1 = time.perf_counter()
            outs = [o.to(storage) for o in self.encoder.encode(pixels, self.pool) if o is not None]
            self.preprocess_s += t1 - t0
            self.model_s += time.perf_counter() - t1
            return [(rows, [_to_storage(o, self.dtype) for o in outs])]
        ev = [torch.cuda.Event(enable_timing=True) for _ in range(3)]
        ev[0].record()
        pixels = self.encoder.preprocess(x.pin_memory())
        ev[1].record()
        outs = [o.to(storage) for o in self.encoder.encode(pixels, self.pool) if o is not None]
        ev[2].record()
        self.events.append(tuple(ev))
        self.pending.append((rows, outs, ev[2]))
        return self._drain(keep=1)

    def flush(self) -> list[tuple[np.ndarray, list[np.ndarray]]]:
        """Finish every queued batch."""
        return self._drain(keep=0) if self.cuda else []

    def _drain(self, keep: int) -> list[tuple[np.ndarray, list[np.ndarray]]]:
        done = []
        while len(self.pending) > keep:
            rows, outs, ready = self.pending.pop(0)
            self.copy_stream.wait_event(ready)
            with torch.cuda.stream(self.copy_stream):
                host = [torch.empty(o.shape, dtype=o.dtype, pin_memory=True) for o in outs]
                for h, o in zip(host, outs, strict=True):
                    h.copy_(o, non_blocking=True)
                    o.record_stream(self.copy_stream)  # keep o's memory until the copy has read it
            self.copy_stream.synchronize()
            done.append((rows, [_to_storage(h, self.dtype) for h in host]))
        return done

    def close_timing(self) -> None:
        """Fold CUDA event timings into seconds (one sync at the end, none per batch)."""
        if self.cuda:
            torch.cuda.synchronize(self.encoder.device)
            for a, b, c in self.events:
                self.preprocess_s += a.elapsed_time(b) / 1e3
                self.model_s += b.elapsed_time(c) / 1e3
            self.events.clear()


def extract_shard(
    encoder: DinoEncoder,
    episodes: Sequence[EpisodeVideo],
    path: Path,
    key: ShardKey,
    *,
    pool: str = "full",
    dtype: str = "fp16",
    stride: int = 1,
    batch_size: int = 64,
    decode_workers: int = 2,
    queue_batches: int = 4,
    progress: bool = False,
    record: dict[str, Any] | None = None,
) -> tuple[dict[str, Any], StageTimes]:
    """Encode every kept frame of ``episodes`` (one camera) into the shard at ``path``; commit its manifest.

    Args:
        encoder: the frozen DINOv2.
        episodes: the shard's episodes, in episode order.
        path: final ``.safetensors`` path (written as ``.partial``, renamed when complete).
        key: the shard key (stored in the header and the manifest).
        pool: ``full``, ``NxN`` or ``cls``.
        dtype: cache dtype, ``fp16``, ``bf16`` or ``fp32``.
        stride: keep every ``stride``-th frame (frame_index 0, stride, ...).
        batch_size: frames per model call.
        decode_workers: decoding threads (each decodes whole episodes).
        queue_batches: bound of each queue, in batches.
        progress: show a tqdm bar.
        record: extra fields for the manifest (dataset, camera, fps...).

    Returns:
        ``(manifest, times)``.
    """
    if dtype not in STORAGE_DTYPES:
        raise ValueError(f"dtype must be one of {sorted(STORAGE_DTYPES)}, got {dtype!r}")
    side = parse_pool(pool, encoder.grid)
    kept = [ep.kept_frames(stride) for ep in episodes]
    offsets = np.concatenate([[0], np.cumsum([len(k) for k in kept])]).astype(np.int64)
    total = int(offsets[-1])
    specs = shard_tensor_specs(total, encoder.hidden_size, side, dtype)
    names = [n for n in ("cls", "pooled") if n in specs]  # the order encode() returns them
    times = StageTimes()
    t_start = time.perf_counter()
    with atomic_path(path) as tmp:
        writer = ShardWriter(tmp, specs, {"umibridge.shard_key": json.dumps(key.to_dict(), sort_keys=True)})
        try:
            writer.write_rows("frame_index", 0, np.concatenate(kept) if kept else np.zeros(0, np.int64))
            writer.write_rows(
                "episode_index", 0, np.repeat([ep.episode_index for ep in episodes], [len(k) for k in kept])
            )
            bar = tqdm(total=total, unit="frame", desc=path.stem, disable=not progress, leave=False)
            written = _pipeline(
                encoder,
                episodes,
                offsets,
                writer,
                names,
                times,
                bar,
                pool=pool,
                dtype=dtype,
                stride=stride,
                batch_size=batch_size,
                workers=max(1, decode_workers),
                queue_batches=max(1, queue_batches),
            )
            bar.close()
        finally:
            writer.close()
        if written != total:
            raise RuntimeError(f"{path.name}: wrote {written} of {total} rows")
    eps = [
        {
            "episode_index": ep.episode_index,
            "length": ep.length,
            "row_start": int(offsets[i]),
            "row_end": int(offsets[i + 1]),
        }
        for i, ep in enumerate(episodes)
    ]
    tensors = {n: {"dtype": tag, "shape": list(shape)} for n, (tag, shape) in specs.items()}
    manifest = write_manifest(path, key, {**(record or {}), "stride": stride, "episodes": eps, "tensors": tensors})
    times.frames, times.bytes, times.wall = total, manifest["bytes"], time.perf_counter() - t_start
    return manifest, times


def _pipeline(
    encoder, episodes, offsets, writer, names, times, bar, *, pool, dtype, stride, batch_size, workers, queue_batches
) -> int:
    stop = threading.Event()
    frames_q: queue.Queue = queue.Queue(maxsize=queue_batches)
    write_q: queue.Queue = queue.Queue(maxsize=queue_batches)
    jobs = iter(list(enumerate(episodes)))
    jobs_lock = threading.Lock()
    decode_s = [0.0] * workers
    write_state = {"seconds": 0.0, "rows": 0, "error": None}

    def decoder(w: int) -> None:
        try:
            while not stop.is_set():
                with jobs_lock:
                    job = next(jobs, None)
                if job is None:
                    break
                e, ep = job
                chunks = decode_episode(ep, stride=stride, chunk=batch_size)
                while True:
                    t0 = time.perf_counter()
                    chunk = next(chunks, None)
                    decode_s[w] += time.perf_counter() - t0
                    if chunk is None:
                        break
                    idx, frames = chunk
                    if not _put(frames_q, (offsets[e] + idx // stride, frames), stop):
                        return
        except BaseException as exc:  # handed to the main thread, which re-raises it
            _put(frames_q, _Failure(exc), stop)
        finally:
            _put(frames_q, _DONE, stop)

    def write_loop() -> None:
        try:
            while True:
                item = write_q.get()
                if item is _DONE:
                    return
                rows, arrays = item
                t0 = time.perf_counter()
                for first, a, b in _runs(rows):
                    for name, arr in zip(names, arrays, strict=True):
                        writer.write_rows(name, first, arr[a:b])
                write_state["seconds"] += time.perf_counter() - t0
                write_state["rows"] += len(rows)
        except BaseException as exc:
            write_state["error"] = exc
            stop.set()

    threads = [threading.Thread(target=decoder, args=(w,), daemon=True, name=f"decode-{w}") for w in range(workers)]
    writer_thread = threading.Thread(target=write_loop, daemon=True, name="shard-writer")
    for t in (*threads, writer_thread):
        t.start()
    runner = _Encoder(encoder, pool, dtype)

    def emit(finished) -> None:
        for rows, arrays in finished:
            if not _put(write_q, (rows, arrays), stop):
                raise write_state["error"] or RuntimeError("shard writer stopped")
            bar.update(len(rows))

    ok = False
    try:
        pending_rows: list[np.ndarray] = []
        pending_frames: list[np.ndarray] = []
        n_pending = 0
        finished_workers = 0
        while finished_workers < workers:
            item = frames_q.get()
            if item is _DONE:
                finished_workers += 1
            elif isinstance(item, _Failure):
                raise item.exc
            else:
                pending_rows.append(item[0])
                pending_frames.append(item[1])
                n_pending += len(item[0])
            while n_pending >= batch_size or (finished_workers == workers and n_pending):
                rows = np.concatenate(pending_rows) if len(pending_rows) > 1 else pending_rows[0]
                frames = np.concatenate(pending_frames) if len(pending_frames) > 1 else pending_frames[0]
                emit(runner.submit(rows[:batch_size], frames[:batch_size]))
                pending_rows, pending_frames = [rows[batch_size:]], [frames[batch_size:]]
                n_pending = len(rows[batch_size:])
        emit(runner.flush())
        runner.close_timing()
        ok = True
    finally:
        if not ok:
            stop.set()  # decoders give up their puts and exit
        while writer_thread.is_alive():  # the writer finishes what it holds, then sees _DONE
            try:
                write_q.put(_DONE, timeout=_POLL_S)
                break
            except queue.Full:
                continue
        writer_thread.join()
        stop.set()
        for t in threads:
            t.join(timeout=5)
    if write_state["error"] is not None:
        raise write_state["error"]
    times.decode += sum(decode_s)
    times.preprocess += runner.preprocess_s
    times.model += runner.model_s
    times.write += write_state["seconds"]
    return write_state["rows"]
