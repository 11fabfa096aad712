"""Streaming merge of committed unit datasets into one LeRobot v3 dataset (what ``aggregate_datasets`` makes).

``lerobot.datasets.aggregate.aggregate_datasets`` (0.7) loads every source's metadata through
HF ``datasets`` (measured ~0.15-0.6 s per one-episode unit here), re-reads and rewrites the whole
destination parquet for every source and re-muxes the whole destination mp4 for every source,
so merging N units costs O(N^2) I/O. :func:`merge_datasets` produces the same dataset in one
pass over the sources:

* ``meta/info.json`` from ``LeRobotDatasetMetadata.create`` with the sources' features, the video
  features' encoder info (``video.g``, ``video.crf``, ...) merged by LeRobot's own
  ``merge_video_feature_info_for_aggregate``, then the totals and splits exactly as
  ``finalize_aggregation`` sets them; sources must agree as ``validate_all_metadata`` requires
  (``features_equal_for_merge``: the encoder info may differ);
* ``meta/tasks.parquet``: tasks in order of first appearance (LeRobot's ``write_tasks``);
* ``data/``: each source table re-indexed (``index``, ``episode_index``, ``task_index``) and
  appended to a streaming ``pq.ParquetWriter`` (one row group per source, as LeRobot's own
  writer makes one per episode); a new file starts under the same size rule as
  ``aggregate_datasets`` (uncompressed parquet MB of the file so far + the source >= the limit);
* ``videos/``: per camera, consecutive source mp4s are stream-copied into one file with
  LeRobot's ``concatenate_video_files`` (ONE call per destination file), a new file when the
  size limit would be reached; each source's time offset is the sum of the durations
  (``get_video_duration_in_s``) before it in that file, exactly as ``aggregate_videos`` does;
* ``meta/episodes/``: the sources' episode rows (row groups of :data:`EPISODES_ROW_GROUP`) with the
  same updated columns as ``update_meta_data`` (episode_index, dataset_from/to_index, data and
  video chunk/file indices, from/to timestamps, meta/episodes chunk/file). Since 0.7 ``update_meta_data``
  also rewrites the per-episode stats of the re-indexed columns: ``stats/index/*`` and
  ``stats/episode_index/*`` (all but std and count) shift by the frames/episodes before the source, and
  ``stats/task_index/*`` are recomputed from the episode's ``tasks`` in the merged task table; the other
  ``stats/*`` columns are copied unchanged;
* ``meta/stats.json``: LeRobot's ``aggregate_stats`` of the sources' own ``stats.json``, folded in blocks
  (count-weighted means, pooled variances and count-weighted quantiles are associative), so memory stays
  bounded. 0.7's ``finalize_aggregation`` still aggregates the sources' unshifted stats, so the global
  ``index``/``episode_index``/``task_index`` stats are the sources' ranges, not the merged ones.

Memory: one source table and one block of source stats at a time. The parquet column types are
the sources' own (LeRobot's writer: fixed-size lists and HF ``datasets`` schema metadata), where
``aggregate_datasets`` round-trips through pandas; the values are identical
(tests/test_convert_merge.py checks every table, every decoded frame and the stats against
``aggregate_datasets``, and that LeRobot loads and ``aggregate_datasets`` re-merges the result).
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

# LeRobot is imported inside the functions: ``lerobot.datasets`` takes 6-11 s to import on 2 cores
# (measured), which ``umibridge convert --help`` would pay otherwise.
STATS_BLOCK = 256  # source stats held at once while folding aggregate_stats
EPISODES_ROW_GROUP = 1000  # meta/episodes rows per parquet row group: one per unit made readers allocate per
# (row group x column) - ~0.8 MB per episode when validate read 100 one-row groups of ~250 stats columns (measured)


class MergeError(ValueError):
    """The sources cannot be merged (different fps, robot type or features, or a missing file)."""


@dataclass
class _Rolling:
    """Chunk/file position of one output file series plus the MB written to the current file."""

    chunks_size: int
    limit_mb: float
    chunk: int = 0
    file: int = 0
    size_mb: float = 0.0
    used: bool = False

    def place(self, size_mb: float) -> tuple[int, int, bool]:
        """Where a source of ``size_mb`` goes: ``(chunk, file, starts_a_new_file)``."""
        from lerobot.datasets.utils import update_chunk_file_indices  # still in utils in 0.7

        if not self.used:
            self.used, self.size_mb = True, size_mb
            return self.chunk, self.file, True
        if self.size_mb + size_mb >= self.limit_mb:
            self.chunk, self.file = update_chunk_file_indices(self.chunk, self.file, self.chunks_size)
            self.size_mb = size_mb
            return self.chunk, self.file, True
        self.size_mb += size_mb
        return self.chunk, self.file, False


@dataclass
class _VideoPlan:
    """Destination files of one camera: ``files[(chunk, file)] = [source mp4, ...]``."""

    rolling: _Rolling
    duration: float = 0.0
    files: dict[tuple[int, int], list[Path]] = field(default_factory=dict)


def _source_files(episodes, prefix: str) -> list[tuple[int, int]]:
    chunks, files = episodes.column(f"{prefix}/chunk_index"), episodes.column(f"{prefix}/file_index")
    return sorted(set(zip(chunks.to_pylist(), files.to_pylist(), strict=True)))


def _uncompressed_mb(path: Path) -> float:
    from lerobot.datasets.io_utils import get_parquet_file_size_in_mb

    return get_parquet_file_size_in_mb(path)


def _fold_stats(running: dict | None, block: list[dict]) -> dict | None:
    from lerobot.datasets.compute_stats import aggregate_stats

    items = ([running] if running is not None else []) + [s for s in block if s]
    return aggregate_stats(items) if items else running


def _replace(table, name: str, values):
    i = table.schema.get_field_index(name)
    return table.set_column(i, table.schema.field(i), pa.array(values, type=table.schema.field(i).type))


def _with_columns(table, new: dict):
    """``table`` with the columns named in ``new`` (arrays, or values of the column's type) replaced.

    Built once: a ``set_column`` per replaced column made a new ~130-column episodes table ~35 times a unit.
    """
    arrays = [col if f.name not in new else new[f.name] if isinstance(new[f.name], pa.Array)
              else pa.array(new[f.name], type=f.type) for f, col in zip(table.schema, table.columns, strict=True)]
    return pa.Table.from_arrays(arrays, schema=table.schema)


def _is_list(kind) -> bool:
    return pa.types.is_list(kind) or pa.types.is_large_list(kind) or pa.types.is_fixed_size_list(kind)


def _shift_stat(column, offset: int) -> pa.Array:
    """The stats ``column`` (a list per episode) plus ``offset``, its arrow type kept.

    ``update_meta_data`` adds the offset to each cell's numpy array, which keeps the cell's dtype (NEP 50: a
    Python int does not widen it), as numpy on the list's value buffer does. The offsets and validity are
    reused as they are: the ~25 stats columns of a one-episode unit took 3.7 ms with rebuilt offsets and
    an uncached :func:`_task_stat`, 1.3 ms now (measured).
    """
    col = column.combine_chunks()
    kind = col.type
    if not _is_list(kind):
        return pa.array(col.to_numpy(zero_copy_only=False) + offset, type=kind)
    mask = col.is_null() if col.null_count else None
    if pa.types.is_fixed_size_list(kind):  # its .values ignores a slice; flatten() does not
        values = pa.array(col.flatten().to_numpy(zero_copy_only=False) + offset, type=kind.value_type)
        return pa.FixedSizeListArray.from_arrays(values, type=kind, mask=mask)
    # the whole child buffer with the offsets as they are (a sliced array's offsets point into it)
    values = pa.array(col.values.to_numpy(zero_copy_only=False) + offset, type=kind.value_type)
    return type(col).from_arrays(col.offsets, values, type=kind, mask=mask)


def _fill_stat(column, per_row: np.ndarray) -> pa.Array:
    """The stats ``column`` with every value of row ``i`` set to ``per_row[i]``, as ``np.full_like(cell, v)``.

    ``full_like`` casts the value (unsafely: an int cell truncates a mean) to the cell's dtype; so does this.
    """
    col = column.combine_chunks()
    kind = col.type
    if not _is_list(kind):
        return pa.array(per_row.astype(kind.to_pandas_dtype(), casting="unsafe"), type=kind)
    lengths = pc.list_value_length(col).to_numpy(zero_copy_only=False)
    values = np.repeat(per_row, lengths).astype(kind.value_type.to_pandas_dtype(), casting="unsafe")
    values = pa.array(values, type=kind.value_type)
    if pa.types.is_fixed_size_list(kind):
        return pa.FixedSizeListArray.from_arrays(values, type=kind)
    offsets = np.concatenate(([0], np.cumsum(lengths))).astype(np.int64 if pa.types.is_large_list(kind) else np.int32)
    return type(col).from_arrays(pa.array(offsets), values, type=kind)


# The stats aggregate_datasets 0.7 rewrites per episode (update_meta_data): index/episode_index shift by a
# constant, which moves every location statistic but neither std nor count.
_SHIFTED_STATS = ("min", "max", "mean", "q01", "q10", "q50", "q90", "q99")
_TASK_QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}


@lru_cache(maxsize=4096)
def _task_stat(ids: tuple[int, ...], stat: str) -> float:
    """``update_meta_data``'s ``_task_stat`` (anything not named, e.g. mean, is the mean) of an episode's task ids.

    Cached: episodes share few task-id tuples, and one ``np.quantile`` costs ~50 us (measured).
    """
    x = np.array(ids, dtype=np.float64)
    if stat == "min":
        return float(x.min())
    if stat == "max":
        return float(x.max())
    if stat == "std":
        return float(x.std())
    if stat in _TASK_QUANTILES:
        return float(np.quantile(x, _TASK_QUANTILES[stat]))
    return float(x.mean())


def _reindex_episode_stats(episodes, n_episodes: int, n_frames: int, task_index: dict[str, int]) -> dict:
    """The per-episode ``stats/*`` columns of the re-indexed columns, as ``update_meta_data`` (0.7) rewrites them.

    Returns:
        ``{column name: new array}`` for :func:`_with_columns`.
    """
    names = set(episodes.schema.names)
    new = {}
    for column, offset in (("episode_index", n_episodes), ("index", n_frames)):
        for stat in _SHIFTED_STATS:
            if (name := f"stats/{column}/{stat}") in names:
                new[name] = _shift_stat(episodes.column(name), offset)
    task_cols = [s for s in ("min", "max", "mean", "std", *_TASK_QUANTILES) if f"stats/task_index/{s}" in names]
    if task_cols:
        ids = [tuple(task_index[t] for t in tasks) for tasks in episodes.column("tasks").to_pylist()]
        for stat in task_cols:
            per_row = np.array([_task_stat(x, stat) for x in ids], dtype=np.float64)
            new[f"stats/task_index/{stat}"] = _fill_stat(episodes.column(f"stats/task_index/{stat}"), per_row)
    return new


def _encoder_signature(features: dict, video_keys: list[str]) -> str:
    """The video encoder info of ``features``: sources with the same one merge alike."""
    from lerobot.configs import VIDEO_ENCODER_INFO_KEYS

    return json.dumps([[(features[k].get("info") or {}).get(i) for i in sorted(VIDEO_ENCODER_INFO_KEYS)]
                       for k in video_keys], default=repr)


def merge_datasets(roots: list[Path], out: Path, repo_id: str, *, data_files_size_in_mb: float | None = None,
                   video_files_size_in_mb: float | None = None, chunk_size: int | None = None) -> None:
    """Merge the LeRobot v3 datasets at ``roots`` (in order) into a new dataset at ``out``.

    Args:
        roots: source datasets, merged in this order (episode indices follow it).
        out: the output folder (must not exist, as for ``aggregate_datasets``).
        repo_id: the output's repo id.
        data_files_size_in_mb: data parquet size limit (None: LeRobot's default, 100 MB).
        video_files_size_in_mb: mp4 size limit (None: LeRobot's default, 200 MB).
        chunk_size: files per ``chunk-XXX`` folder (None: LeRobot's default, 1000).

    Raises:
        MergeError: sources with different fps, robot type or features, or an empty ``roots``.
    """
    from lerobot.datasets.aggregate import merge_video_feature_info_for_aggregate
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.datasets.feature_utils import features_equal_for_merge
    from lerobot.datasets.io_utils import (
        get_file_size_in_mb,
        load_info,
        load_stats,
        load_tasks,
        write_info,
        write_stats,
        write_tasks,
    )
    from lerobot.datasets.utils import (
        DEFAULT_CHUNK_SIZE,
        DEFAULT_DATA_FILE_SIZE_IN_MB,
        DEFAULT_DATA_PATH,
        DEFAULT_EPISODES_PATH,
        DEFAULT_VIDEO_FILE_SIZE_IN_MB,
        DEFAULT_VIDEO_PATH,
    )
    from lerobot.datasets.video_utils import concatenate_video_files, get_video_duration_in_s

    if not roots:
        raise MergeError("nothing to merge")
    roots = [Path(r) for r in roots]
    chunk_size = chunk_size or DEFAULT_CHUNK_SIZE
    first = load_info(roots[0])
    fps, robot_type, features = first.fps, first.robot_type, first.features
    video_keys = [k for k, v in features.items() if v["dtype"] == "video"]
    meta = LeRobotDatasetMetadata.create(
        repo_id=repo_id, fps=fps, features=features, robot_type=robot_type, root=out, use_videos=bool(video_keys),
        chunks_size=chunk_size, data_files_size_in_mb=data_files_size_in_mb,
        video_files_size_in_mb=video_files_size_in_mb,
    )
    data_roll = _Rolling(chunk_size, data_files_size_in_mb or DEFAULT_DATA_FILE_SIZE_IN_MB)
    meta_roll = _Rolling(DEFAULT_CHUNK_SIZE, DEFAULT_DATA_FILE_SIZE_IN_MB)  # aggregate_metadata's fixed limits
    videos = {k: _VideoPlan(_Rolling(chunk_size, video_files_size_in_mb or DEFAULT_VIDEO_FILE_SIZE_IN_MB))
              for k in video_keys}
    task_index: dict[str, int] = {}
    # merge_video_feature_info_for_aggregate keeps an encoder key where every source agrees with the first;
    # that depends only on the distinct encoder infos, so one source per distinct one is kept, not all N
    encoders = {_encoder_signature(features, video_keys): first}
    writers: dict[str, tuple[Path, pq.ParquetWriter]] = {}
    pending: dict[str, list] = {"data": [], "episodes": []}  # tables waiting for their writer, same file

    def flush(kind: str) -> None:
        if pending[kind]:
            writers[kind][1].write_table(pa.concat_tables(pending[kind]))
            pending[kind] = []

    def write(kind: str, path: Path, table, rows_per_group: int = 0) -> None:
        current = writers.get(kind)
        if current is None or current[0] != path:
            if current is not None:
                flush(kind)
                current[1].close()
            path.parent.mkdir(parents=True, exist_ok=True)
            writers[kind] = (path, pq.ParquetWriter(path, table.schema))
        pending[kind].append(table)
        if sum(t.num_rows for t in pending[kind]) >= rows_per_group:
            flush(kind)
        elif len(pending[kind]) >= 32:  # one contiguous table: a 1-row table of ~250 columns carries ~0.3 MB
            pending[kind] = [pa.concat_tables(pending[kind]).combine_chunks()]

    n_episodes = n_frames = 0
    running_stats, stats_block = None, []
    try:
        for root in roots:
            info = load_info(root)
            for name, mine, theirs in (("fps", info.fps, fps), ("robot_type", info.robot_type, robot_type),
                                       ("features", info.features, features)):
                # equal features need no normalising (features_equal_for_merge deep-copies them: ~2 ms a unit)
                same = mine == theirs or (name == "features" and features_equal_for_merge(theirs, mine))
                if not same:
                    raise MergeError(f"{root}: {name} differs from {roots[0]} ({mine!r} vs {theirs!r})")
            encoders.setdefault(_encoder_signature(info.features, video_keys), info)
            src_tasks = load_tasks(root)
            for task in src_tasks.index:
                task_index.setdefault(task, len(task_index))
            remap = np.array([task_index[t] for t in src_tasks.sort_values("task_index").index], dtype=np.int64)
            ep_files = sorted((root / "meta" / "episodes").rglob("*.parquet"))
            if not ep_files:  # e.g. a writer whose metadata was never flushed (finalize)
                raise MergeError(f"{root}: no meta/episodes parquet (an unfinished LeRobot dataset)")
            episodes = pa.concat_tables([pq.read_table(p) for p in ep_files])

            data_dst = {}
            for c, f in _source_files(episodes, "data"):
                src = root / DEFAULT_DATA_PATH.format(chunk_index=c, file_index=f)
                dc, df, _ = data_roll.place(_uncompressed_mb(src))
                data_dst[(c, f)] = (dc, df)
                t = pq.read_table(src)
                t = _replace(t, "index", t.column("index").to_numpy() + n_frames)
                t = _replace(t, "episode_index", t.column("episode_index").to_numpy() + n_episodes)
                t = _replace(t, "task_index", remap[t.column("task_index").to_numpy()])
                write("data", out / DEFAULT_DATA_PATH.format(chunk_index=dc, file_index=df), t)

            video_dst = {}
            for key, plan in videos.items():
                for c, f in _source_files(episodes, f"videos/{key}"):
                    src = root / DEFAULT_VIDEO_PATH.format(video_key=key, chunk_index=c, file_index=f)
                    dc, df, new = plan.rolling.place(get_file_size_in_mb(src))
                    if new:
                        plan.duration = 0.0
                    video_dst[(key, c, f)] = (dc, df, plan.duration)
                    plan.files.setdefault((dc, df), []).append(src)
                    plan.duration += get_video_duration_in_s(src)

            cols = {"episode_index": episodes.column("episode_index").to_numpy() + n_episodes,
                    "dataset_from_index": episodes.column("dataset_from_index").to_numpy() + n_frames,
                    "dataset_to_index": episodes.column("dataset_to_index").to_numpy() + n_frames}
            src_data = list(zip(episodes.column("data/chunk_index").to_pylist(),
                                episodes.column("data/file_index").to_pylist(), strict=True))
            cols["data/chunk_index"] = [data_dst[p][0] for p in src_data]
            cols["data/file_index"] = [data_dst[p][1] for p in src_data]
            for key in video_keys:
                src_v = list(zip(episodes.column(f"videos/{key}/chunk_index").to_pylist(),
                                 episodes.column(f"videos/{key}/file_index").to_pylist(), strict=True))
                dst = [video_dst[(key, c, f)] for c, f in src_v]
                cols[f"videos/{key}/chunk_index"] = [d[0] for d in dst]
                cols[f"videos/{key}/file_index"] = [d[1] for d in dst]
                offset = np.array([d[2] for d in dst])
                for end in ("from_timestamp", "to_timestamp"):
                    cols[f"videos/{key}/{end}"] = episodes.column(f"videos/{key}/{end}").to_numpy() + offset
            mc, mf, _ = meta_roll.place(sum(_uncompressed_mb(p) for p in ep_files))
            cols["meta/episodes/chunk_index"] = [mc] * episodes.num_rows
            cols["meta/episodes/file_index"] = [mf] * episodes.num_rows
            cols.update(_reindex_episode_stats(episodes, n_episodes, n_frames, task_index))
            episodes = _with_columns(episodes, cols)
            write("episodes", out / DEFAULT_EPISODES_PATH.format(chunk_index=mc, file_index=mf), episodes,
                  EPISODES_ROW_GROUP)

            n_episodes += int(info.total_episodes)
            n_frames += int(info.total_frames)
            stats_block.append(load_stats(root))
            if len(stats_block) >= STATS_BLOCK:
                running_stats, stats_block = _fold_stats(running_stats, stats_block), []
        for kind in writers:
            flush(kind)
    finally:
        for _, w in writers.values():
            w.close()

    for key, plan in videos.items():
        for (c, f), sources in plan.files.items():
            dst = out / DEFAULT_VIDEO_PATH.format(video_key=key, chunk_index=c, file_index=f)
            dst.parent.mkdir(parents=True, exist_ok=True)
            if len(sources) == 1:
                shutil.copy(sources[0], dst)
            else:
                # aggregate_videos asks for compatibility_check=True (height, width, fps, codec, pix_fmt of
                # each mp4); those are features[*]["info"] keys that features_equal_for_merge compared above
                concatenate_video_files(sources, dst)

    # the index named "task" as aggregate_datasets 0.7 names it (the parquet column is then "task", not
    # "__index_level_0__"; load_tasks renames the index on read either way)
    tasks = pd.DataFrame({"task_index": list(task_index.values())}, index=pd.Index(list(task_index), name="task"))
    write_tasks(tasks, out)
    if video_keys:  # it reads only ``.features`` of what it is given, which DatasetInfo has
        merged = merge_video_feature_info_for_aggregate(list(encoders.values()))
        meta.info.features.update({k: merged[k] for k in video_keys})
    meta.info.total_tasks = len(task_index)
    meta.info.total_episodes = n_episodes
    meta.info.total_frames = n_frames
    meta.info.splits = {"train": f"0:{n_episodes}"}
    write_info(meta.info, out)
    running_stats = _fold_stats(running_stats, stats_block)
    if running_stats is not None:
        # aggregate_stats keys its result by a set of feature names, whose order follows the process's
        # string-hash seed: two runs wrote stats.json (and the card's table) in different orders
        write_stats({key: running_stats[key] for key in sorted(running_stats)}, out)
