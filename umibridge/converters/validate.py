"""``umibridge validate <dataset>``: integrity checks of any LeRobot v3 dataset, with named findings.

Checks (docs/engineering.md, "Validation after packing"):

* ``meta/info.json`` totals == the episodes index == the data parquet rows;
* episode indices contiguous from 0, ``dataset_from_index``/``dataset_to_index`` spans
  contiguous and equal to ``length``; global ``index`` contiguous; ``frame_index`` restarts at 0;
* float columns finite;
* every video file opens and DECODES, and the frames inside each episode's
  ``[from_timestamp, to_timestamp)`` span equal the episode's length;
* ``meta/umibridge/episodes.jsonl`` (when present) has one record per episode with its length.

:func:`run` takes a :class:`~umibridge.converters.config_validate.ValidateConfig` and returns the
findings as figures; ``umibridge validate`` exits 0 when clean, 1 with one line per finding otherwise.
"""

from __future__ import annotations

import json
import sys
from collections import defaultdict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from umibridge.config import parse_config
from umibridge.converters.config_validate import ValidateConfig
from umibridge.executors import available_cores
from umibridge.io import arrow_values, read_jsonl
from umibridge.schema import IDENTITY_PATH


@dataclass(frozen=True)
class Finding:
    """One integrity problem: a stable ``code`` and a human-readable ``detail``."""

    code: str
    detail: str

    def __str__(self) -> str:
        return f"{self.code}: {self.detail}"


class DatasetInvalid(RuntimeError):
    """A dataset failed :func:`validate_dataset`; ``findings`` lists why."""

    def __init__(self, findings: list[Finding]) -> None:
        super().__init__("; ".join(map(str, findings[:10])) + (" ..." if len(findings) > 10 else ""))
        self.findings = findings


def _read_parquets(files: list[Path], skip_prefix: str | None = None):

    tables = []
    for path in files:
        names = [c for c in pq.read_schema(path).names if not (skip_prefix and c.startswith(skip_prefix))]
        tables.append(pq.read_table(path, columns=names))
    return pa.concat_tables(tables) if tables else None


def validate_dataset(root: str | Path, decode: bool = True) -> list[Finding]:
    """Run every check on the dataset at ``root``; returns the findings (empty: valid).

    Args:
        root: a LeRobot v3 dataset folder.
        decode: decode every video frame (True) or only count packets (faster, weaker).
    """
    root = Path(root)
    f: list[Finding] = []
    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        return [Finding("missing_info", f"{info_path} not found")]
    info = json.loads(info_path.read_text())
    if info.get("codebase_version") != "v3.0":
        f.append(Finding("unsupported_version", f"codebase_version {info.get('codebase_version')!r}, expected 'v3.0'"))
    n_ep, n_fr, fps = int(info.get("total_episodes", -1)), int(info.get("total_frames", -1)), info.get("fps")
    features: dict[str, Any] = info.get("features", {})
    video_keys = [k for k, v in features.items() if v.get("dtype") == "video"]
    if not (root / "meta" / "stats.json").is_file() and n_ep > 0:
        f.append(Finding("missing_stats", "meta/stats.json not found"))

    ep_files = sorted((root / "meta" / "episodes").rglob("*.parquet"))
    eps = _read_parquets(ep_files, skip_prefix="stats/")  # the per-episode stats are most of the bytes
    if eps is None:
        if n_ep != 0:
            f.append(Finding("missing_episodes_index", "no meta/episodes parquet"))
        return f
    ep = {c: np.asarray(eps.column(c).to_pylist()) for c in eps.column_names if not c.startswith("stats/")
          and c != "tasks"}
    order = np.argsort(ep["episode_index"], kind="stable")
    ep = {k: v[order] for k, v in ep.items()}
    if len(order) != n_ep:
        f.append(Finding("episode_count_mismatch", f"info.json total_episodes={n_ep}, episodes index has {len(order)}"))
    if not np.array_equal(ep["episode_index"], np.arange(len(order))):
        f.append(Finding("episode_index_not_contiguous", f"episode indices {ep['episode_index'][:10].tolist()}..."))
    lengths = ep["length"].astype(np.int64)
    lo, hi = ep["dataset_from_index"].astype(np.int64), ep["dataset_to_index"].astype(np.int64)
    expected_lo = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    if not (np.array_equal(lo, expected_lo) and np.array_equal(hi - lo, lengths)):
        f.append(Finding("episode_span_mismatch", "dataset_from/to_index are not contiguous spans of `length`"))
    if int(lengths.sum()) != n_fr:
        f.append(Finding("frame_count_mismatch",
                         f"info.json total_frames={n_fr}, episode lengths sum to {lengths.sum()}"))

    f += _check_data(root, info, features, lengths)
    # The video files decode in parallel (PyAV decodes without the GIL; the decode is the largest cost of
    # validating a converted dataset): at least one thread per camera, and one per core where there are
    # more files, so a large single-camera dataset (EgoDex) uses every core. With a file per core, each
    # decoder gets one thread: dav1d's own threads on top cost 18% more CPU for the same frames (2.5
    # against 2.1 s for 3 x 2,400 frames on 2 cores); fewer files than cores keep the codec's threads.
    jobs = []
    for key in video_keys:
        files = _video_files(ep, key)
        if files is None:
            f.append(Finding("missing_video_index", f"episodes index has no videos/{key}/* columns"))
            continue
        jobs += [(key, ci, episodes) for ci, episodes in sorted(files.items())]
    cores = available_cores()
    threads = 1 if len(jobs) >= cores else 0
    with ThreadPoolExecutor(max_workers=max(1, min(len(jobs), max(cores, len(video_keys)))),
                            thread_name_prefix="umibridge-validate") as pool:
        for found in pool.map(lambda job: _check_video_file(root, *job, ep, lengths, fps, decode, threads), jobs):
            f += found
    f += _check_identity(root, lengths)
    tasks = root / "meta" / "tasks.parquet"
    if tasks.is_file():
        n_tasks = _read_parquets([tasks]).num_rows
        if n_tasks != int(info.get("total_tasks", -1)):
            f.append(Finding("task_count_mismatch",
                             f"info.json total_tasks={info.get('total_tasks')}, tasks.parquet {n_tasks}"))
    return f


def _check_data(root: Path, info: dict, features: dict, lengths: np.ndarray) -> list[Finding]:
    f: list[Finding] = []
    files = sorted((root / "data").rglob("*.parquet"))
    n_fr = int(info["total_frames"])
    if not files:
        return [Finding("frame_count_mismatch", f"no data parquet for {n_fr} frames")] if n_fr else []

    float_cols = [k for k, v in features.items() if str(v.get("dtype", "")).startswith("float")
                  and k not in ("timestamp",)]
    idx, epi, fri = [], [], []
    for path in files:
        pf = pq.ParquetFile(path)
        names = pf.schema_arrow.names
        f += [Finding("missing_column", f"{path.relative_to(root)} lacks feature column {c!r}")
              for c in float_cols if c not in names]
        present = [c for c in float_cols if c in names]
        bad: set[str] = set()
        # one row group at a time (LeRobot writes one per episode): memory stays bounded by an episode
        # of numbers whatever the file size, where a whole-table to_pylist grew ~1 MB per episode (measured)
        for i in range(pf.num_row_groups):
            t = pf.read_row_group(i, columns=[c for c in ("index", "episode_index", "frame_index") if c in names]
                                  + present)
            idx.append(t.column("index").to_numpy())
            epi.append(t.column("episode_index").to_numpy())
            fri.append(t.column("frame_index").to_numpy())
            for c in present:
                if c not in bad and not np.isfinite(arrow_values(t.column(c))).all():
                    bad.add(c)
        f += [Finding("non_finite_values", f"{c} in {path.relative_to(root)}") for c in present if c in bad]
    idx, epi, fri = np.concatenate(idx), np.concatenate(epi), np.concatenate(fri)
    order = np.argsort(idx, kind="stable")
    idx, epi, fri = idx[order], epi[order], fri[order]
    if len(idx) != n_fr:
        f.append(Finding("frame_count_mismatch", f"info.json total_frames={n_fr}, data parquet rows={len(idx)}"))
    if not np.array_equal(idx, np.arange(len(idx))):
        f.append(Finding("index_not_contiguous", "global `index` is not 0..N-1"))
    expected_ep = np.repeat(np.arange(len(lengths)), lengths)
    expected_fr = np.concatenate([np.arange(n) for n in lengths]) if len(lengths) else np.zeros(0, np.int64)
    if len(epi) == len(expected_ep):
        if not np.array_equal(epi, expected_ep):
            f.append(Finding("episode_rows_mismatch", "rows' episode_index disagree with the episodes index spans"))
        if not np.array_equal(fri, expected_fr):
            f.append(Finding("frame_index_mismatch", "frame_index does not restart at 0 in each episode"))
    return f


def video_frame_times(path: Path, decode: bool, threads: int) -> np.ndarray:
    """Sorted presentation times (s) of an mp4's first video stream: of every decoded frame, or of its packets.

    Args:
        path: the mp4.
        decode: decode every frame (False: demux only, no decoding).
        threads: codec threads when decoding (0: the codec's default).
    """
    with av.open(str(path)) as c:
        return container_frame_times(c, decode, threads)


def container_frame_times(container, decode: bool, threads: int) -> np.ndarray:
    """:func:`video_frame_times` of an mp4 already open for reading (a PyAV input container)."""
    s = container.streams.video[0]
    tb = float(s.time_base)
    if decode:
        s.codec_context.thread_count = threads
        return np.asarray([fr.pts * tb for fr in container.decode(s)], dtype=np.float64)
    return np.asarray(sorted(p.pts * tb for p in container.demux(s) if p.size > 0 and p.pts is not None))


def _video_files(ep: dict, key: str) -> dict[tuple[int, int], list[int]] | None:
    """``{(chunk, file): episodes in it}`` of one camera (None: the episodes index lacks its columns)."""
    by_file: dict[tuple[int, int], list[int]] = defaultdict(list)
    try:
        for e, (c, i) in enumerate(zip(ep[f"videos/{key}/chunk_index"], ep[f"videos/{key}/file_index"], strict=True)):
            by_file[(int(c), int(i))].append(e)
    except KeyError:
        return None
    return by_file


def _check_video_file(root: Path, key: str, chunk_file: tuple[int, int], episodes: list[int], ep: dict,
                      lengths: np.ndarray, fps: float, decode: bool, threads: int) -> list[Finding]:
    """One mp4 decodes (or demuxes) with each of its episodes' frame counts inside their time spans."""
    f: list[Finding] = []
    c, i = chunk_file
    path = root / f"videos/{key}/chunk-{c:03d}/file-{i:03d}.mp4"
    if not path.is_file():
        return [Finding("missing_video", f"{path.relative_to(root)} (episodes {episodes[:5]})")]
    try:
        times = video_frame_times(path, decode, threads)
    except Exception as e:  # noqa: BLE001 - any decoder error is a finding, not a crash
        return [Finding("video_undecodable", f"{path.relative_to(root)}: {type(e).__name__}: {e}")]
    half = 0.5 / float(fps)
    for e in episodes:
        a, b = float(ep[f"videos/{key}/from_timestamp"][e]), float(ep[f"videos/{key}/to_timestamp"][e])
        got = int(np.count_nonzero((times >= a - half) & (times < b - half)))
        if got != int(lengths[e]):
            f.append(Finding("video_frame_count_mismatch",
                             f"{key} episode {e}: {got} decoded frames in [{a:.3f}, {b:.3f}) s, "
                             f"length {lengths[e]}"))
    return f


def _check_identity(root: Path, lengths: np.ndarray) -> list[Finding]:
    path = root / IDENTITY_PATH
    if not path.is_file():
        return []
    rows = read_jsonl(path)
    got = sorted(int(r["episode_index"]) for r in rows)
    if got != list(range(len(lengths))):
        return [Finding("identity_mismatch", f"episodes.jsonl has {len(rows)} records for {len(lengths)} episodes")]
    bad = [r["episode_index"] for r in rows if int(r.get("n_frames", -1)) != int(lengths[int(r["episode_index"])])]
    return [Finding("identity_mismatch", f"n_frames differ from lengths for episodes {bad[:5]}")] if bad else []


def positional_first(argv: list[str], flag: str) -> list[str]:
    """Let ``cmd <value> --x ...`` mean ``cmd --<flag> <value> --x ...`` (draccus has no positionals)."""
    if argv and not argv[0].startswith("-"):
        return [f"--{flag}", argv[0], *argv[1:]]
    return argv


def run(cfg: ValidateConfig) -> dict[str, Any]:
    """Validate ``cfg.dataset`` (:func:`validate_dataset`); returns its figures.

    Returns:
        ``{"dataset", "valid", "findings": [{"code", "detail"}, ...]}``.
    """
    findings = validate_dataset(cfg.dataset, decode=cfg.decode)
    return {"dataset": str(cfg.dataset), "valid": not findings,
            "findings": [{"code": x.code, "detail": x.detail} for x in findings]}


def main(argv: list[str] | None = None) -> int:
    """``umibridge validate <dataset> [--decode false] [--json true]``."""
    argv = positional_first(list(sys.argv[1:] if argv is None else argv), "dataset")
    cfg = parse_config(ValidateConfig, argv, prog="umibridge validate")
    figures = run(cfg)
    if cfg.json:
        print(json.dumps(figures["findings"], indent=2))
    else:
        for x in figures["findings"]:
            print(f"{x['code']}: {x['detail']}")
        n = len(figures["findings"])
        print(f"{cfg.dataset}: {'OK' if figures['valid'] else f'{n} finding(s)'}")
    return 0 if figures["valid"] else 1
