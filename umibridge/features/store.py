"""``FeatureStore``: random access into a feature cache, local or pulled from a hub by pattern.

Rows are memory-mapped (no copy for fp16/fp32; bf16 is widened to float32 on read), so a random
``(t, t+Δ)`` batch touches only the pages of its rows. Frame indices are LeRobot ``frame_index``
values: ``store.get(d, c, e)[i]`` is the feature of the frame at row ``frame_indices(d, c, e)[i]``
of episode ``e``, i.e. ``LeRobotDataset`` item ``dataset_from_index(e) + frame_indices[i]``.

Example::

    store = FeatureStore.open("outputs/demo/features")
    f_t, f_next = store.pair("hifi_umi", "head", episode_index=0, t=0, delta_s=1.0)
    batch = store.sample_pairs(256, delta_s=1.0, kind="pooled", rng=np.random.default_rng(0))
"""

from __future__ import annotations

import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from huggingface_hub import snapshot_download

from umibridge.config import InputError, is_hub_repo_id
from umibridge.features.cache import (
    STORE_FORMAT,
    STORE_INDEX,
    bf16_bits_to_float32,
    episodes_content_hash,
    memmap_shard,
    shard_intact,
)
from umibridge.io import read_json, sha256_file

KINDS = ("cls", "pooled")


class FeatureStoreError(InputError, LookupError):
    """A request the store cannot serve (no cache there, unknown dataset/camera/episode/kind, Δ off the grid...)."""


class DatasetMismatchError(FeatureStoreError):
    """The store's features were extracted from other data than the dataset folder a stage reads beside them."""


class MissingShardError(FeatureStoreError):
    """The shard is listed in ``feature_store.json`` but was not pulled (outside ``allow_patterns``)."""


class CorruptShardError(RuntimeError):
    """A shard's size or sha256 differs from ``feature_store.json`` (re-run ``umibridge features`` to rebuild it).

    Not a :class:`FeatureStoreError` (a ``LookupError``): readers turn those into per-episode records
    (``missing_features``), and a damaged cache must stop the run instead of thinning its results.
    """


@dataclass(frozen=True)
class _Episode:
    shard: int
    row_start: int
    row_end: int


@dataclass(frozen=True)
class _ValidStarts:
    """Per selected episode (sorted by dataset, camera, episode): where its valid ``t`` rows are."""

    cum: np.ndarray  # (E + 1,) running count of valid t; draws in [cum[j], cum[j+1]) fall in episode j
    offset: np.ndarray  # (E,) rows between t and t + delta
    row_start: np.ndarray  # (E,) first row of the episode in its shard
    shard: np.ndarray  # (E,)
    sources: list[tuple[str, str]]
    source: np.ndarray  # (E,) index into sources
    episode_index: np.ndarray  # (E,)
    stride: np.ndarray  # (E,) dataset frames per row


@dataclass
class PairBatch:
    """A batch of ``(f_t, f_{t+Δ})`` pairs with where each came from.

    Attributes:
        first: features at t, ``(B, D)`` or ``(B, n, n, D)``.
        second: features at t + Δ, same shape.
        sources: ``(dataset, camera)`` names; ``source[i]`` indexes into it.
        source: ``(B,)`` index into ``sources``.
        episode_index: ``(B,)`` LeRobot episode index.
        frame_index: ``(B,)`` LeRobot frame index of t (t + Δ is ``frame_index + offset``).
        offset: frames between t and t + Δ at the dataset fps.
    """

    first: np.ndarray
    second: np.ndarray
    sources: list[tuple[str, str]]
    source: np.ndarray
    episode_index: np.ndarray
    frame_index: np.ndarray
    offset: np.ndarray


class FeatureStore:
    """Read side of a feature cache (see :mod:`umibridge.features.cache` for the format).

    Args:
        root: the cache folder (holding ``feature_store.json``).
    """

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        index_path = self.root / STORE_INDEX
        if not index_path.is_file():
            raise FeatureStoreError(f"{self.root}: no {STORE_INDEX} (not a feature cache, or extraction unfinished)")
        self.index: dict[str, Any] = read_json(index_path)
        if self.index.get("format") != STORE_FORMAT:
            raise FeatureStoreError(f"{index_path}: format {self.index.get('format')!r} is not {STORE_FORMAT!r}")
        self.shards: list[dict[str, Any]] = self.index["shards"]
        self._episodes: dict[tuple[str, str, int], _Episode] = {}
        for s_i, shard in enumerate(self.shards):
            for e in shard["episodes"]:
                self._episodes[(shard["dataset"], shard["camera"], int(e["episode_index"]))] = _Episode(
                    s_i, int(e["row_start"]), int(e["row_end"])
                )
        self._maps: dict[int, dict[str, np.ndarray]] = {}
        self._valid_starts: dict[tuple, _ValidStarts] = {}

    @classmethod
    def open(
        cls,
        path_or_repo_id: str | Path,
        cache_dir: str | Path | None = None,
        allow_patterns: list[str] | str | None = None,
        offline: bool = False,
        revision: str | None = None,
    ) -> FeatureStore:
        """Open a local cache folder, or pull a hub dataset repo (only the shards matching ``allow_patterns``).

        Args:
            path_or_repo_id: a folder with ``feature_store.json``, or a hub repo id (``org/name``).
            cache_dir: HF cache folder for hub pulls.
            allow_patterns: glob(s) of shard files to pull (e.g. ``"hifi_umi/head/*"``); the index and
                card are always pulled. None pulls everything.
            offline: never touch the network (serve from the local HF cache only).
            revision: hub revision (branch, tag or commit).

        Raises:
            FeatureStoreError: no such folder and no repo id (a missing local path is never looked up on
                the hub), the hub pull failed, or the folder is not a feature cache.
        """
        path = Path(path_or_repo_id)
        if path.is_dir():
            return cls(path)
        if path.exists() or not is_hub_repo_id(str(path_or_repo_id)):
            # a path that is not there is the user's typo: naming it beats a hub lookup's HFValidationError
            state = "is not a folder" if path.exists() else "does not exist"
            raise FeatureStoreError(f"--features {path_or_repo_id} {state}: expected a feature cache folder (with "
                                    f"{STORE_INDEX}, from `umibridge features`) or a hub dataset repo id org/name")
        patterns = None
        if allow_patterns is not None:
            patterns = [
                STORE_INDEX,
                "README.md",
                *([allow_patterns] if isinstance(allow_patterns, str) else allow_patterns),
            ]
        try:
            local = snapshot_download(
                str(path_or_repo_id),
                repo_type="dataset",
                allow_patterns=patterns,
                cache_dir=cache_dir,
                local_files_only=offline,
                revision=revision,
            )
        except OSError as e:  # the hub's HTTP, network and local-cache errors are all OSErrors
            raise FeatureStoreError(f"--features {path_or_repo_id}: no such local folder, and the hub gives no "
                                    f"dataset repo of that name ({type(e).__name__}: {e})") from e
        return cls(local)

    # ---- metadata --------------------------------------------------------------------------
    @property
    def encoder(self) -> dict[str, Any]:
        """Encoder identity (id, weights sha256, preprocessing, precision)."""
        return self.index["encoder"]

    def datasets(self) -> list[str]:
        """Dataset names in the store."""
        return sorted(self.index["datasets"])

    def cameras(self, dataset: str) -> list[str]:
        """Camera roles of ``dataset`` in the store."""
        return sorted(self._dataset(dataset)["cameras"])

    def episodes(self, dataset: str, camera: str) -> list[int]:
        """Episode indices of ``(dataset, camera)``."""
        return sorted(e for d, c, e in self._episodes if d == dataset and c == camera)

    def fps(self, dataset: str, camera: str) -> float:
        """Rows per second after the temporal stride."""
        return float(self._camera(dataset, camera)["fps"])

    def stride(self, dataset: str, camera: str) -> int:
        """Dataset frames between consecutive rows."""
        return int(self._camera(dataset, camera)["stride"])

    def frame_indices(self, dataset: str, camera: str, episode_index: int) -> np.ndarray:
        """LeRobot ``frame_index`` of each row of the episode."""
        return self._rows(dataset, camera, episode_index, "frame_index")

    # ---- features --------------------------------------------------------------------------
    def get(self, dataset: str, camera: str, episode_index: int, kind: str = "cls") -> np.ndarray:
        """All rows of one episode: ``(T, D)`` for ``cls``, ``(T, n, n, D)`` for ``pooled``.

        fp16/fp32 caches return a read-only memory-mapped view; bf16 caches a float32 copy.
        """
        return self._decode(self._rows(dataset, camera, episode_index, self._kind(kind)))

    def pair(
        self, dataset: str, camera: str, episode_index: int, t: int, delta_s: float, kind: str = "pooled"
    ) -> tuple[np.ndarray, np.ndarray]:
        """Features of frame ``t`` (a kept LeRobot ``frame_index``) and of the frame ``delta_s`` seconds later.

        Raises:
            FeatureStoreError: ``t`` is not a kept frame, ``delta_s`` is not a whole number of rows, or
                t + Δ falls outside the episode.
        """
        k = self._row_offset(dataset, camera, delta_s)
        frames = self.frame_indices(dataset, camera, episode_index)
        stride = self.stride(dataset, camera)
        row = t // stride
        if t % stride or not 0 <= row < len(frames):
            raise FeatureStoreError(f"frame {t} is not a kept frame of {dataset}/{camera} episode {episode_index}")
        if not 0 <= row + k < len(frames):
            raise FeatureStoreError(f"t={t} + {delta_s}s leaves {dataset}/{camera} episode {episode_index}")
        data = self._rows(dataset, camera, episode_index, self._kind(kind))
        return self._decode(data[row]), self._decode(data[row + k])

    def sample_pairs(
        self,
        batch_size: int,
        delta_s: float,
        kind: str = "pooled",
        rng: np.random.Generator | None = None,
        datasets: list[str] | None = None,
        cameras: list[str] | None = None,
    ) -> PairBatch:
        """Uniformly random ``(t, t+Δ)`` pairs over every valid t of the selected datasets/cameras."""
        rng = rng or np.random.default_rng()
        kind = self._kind(kind)
        st = self._starts(delta_s, tuple(datasets or ()), tuple(cameras or ()))
        if st.cum[-1] == 0:
            raise FeatureStoreError(f"no episode is longer than delta_s={delta_s}")
        draw = rng.integers(0, st.cum[-1], size=batch_size)
        which = np.searchsorted(st.cum, draw, side="right") - 1  # the episode of each draw
        first = st.row_start[which] + (draw - st.cum[which])  # row of t in its shard
        k = st.offset[which]
        shard_of = st.shard[which]
        frame_idx = np.empty((batch_size,), dtype=np.int64)
        out_a = out_b = None
        for s in np.unique(shard_of):
            sel = np.flatnonzero(shard_of == s)
            sel = sel[np.argsort(first[sel])]  # ascending rows: sequential page access
            tensors = self._map(int(s))
            arr = tensors[kind]
            if out_a is None:
                out_a = np.empty((batch_size, *arr.shape[1:]), dtype=arr.dtype)
                out_b = np.empty_like(out_a)
            out_a[sel], out_b[sel] = arr[first[sel]], arr[first[sel] + k[sel]]
            frame_idx[sel] = tensors["frame_index"][first[sel]]
        return PairBatch(
            first=self._decode(out_a),
            second=self._decode(out_b),
            sources=st.sources,
            source=st.source[which],
            episode_index=st.episode_index[which],
            frame_index=frame_idx,
            offset=k * st.stride[which],
        )

    def check_dataset(self, dataset: str, root: str | Path, cameras: Sequence[str],
                      memo_dir: str | Path | None = None) -> None:
        """Refuse a dataset folder that is not the data this store's ``dataset`` features were extracted from.

        Every shard's key records the content hash of its episodes (video packets, episode rows and
        source identity; :class:`umibridge.features.cache.ShardKey`); it is computed again from ``root``
        (packets demuxed, never decoded) and compared. Shards without a key are not checked.

        Args:
            dataset: the dataset's name in the store.
            root: the LeRobot dataset folder the stage reads beside the features.
            cameras: the cameras to check.
            memo_dir: where the per-video hashes are memoised by (size, mtime) (None: not kept).
                Seeded from the cache's own memo when that is here.

        Raises:
            DatasetMismatchError: an episode of the store is missing from ``root`` or has other content.
        """
        from umibridge.features.source import DatasetVideos, FeatureSourceError

        root = Path(root)
        try:
            videos = DatasetVideos.open(root)
        except (FeatureSourceError, OSError) as e:
            raise DatasetMismatchError(f"{root}: cannot read it to check it against the feature cache {self.root} "
                                       f"({e})") from e
        for camera in cameras:
            shards = [s for s in self.shards if s["dataset"] == dataset and s["camera"] == camera
                      and "dataset_hash" in s.get("key", {})]
            if not shards:
                continue
            if camera not in videos.cameras:
                raise DatasetMismatchError(f"{root} has no {camera} videos, the feature cache {self.root} has "
                                           f"{dataset}/{camera} features: another dataset?")
            memo = None
            if memo_dir is not None:
                memo = Path(memo_dir) / f"{dataset}.{camera}.hashes.json"
                seed = self.root / ".hashes" / f"{dataset}.{camera}.json"  # the extraction's memo, same format
                if not memo.is_file() and seed.is_file():
                    memo.parent.mkdir(parents=True, exist_ok=True)
                    shutil.copyfile(seed, memo)
            hashes = videos.episode_hashes(camera, memo_path=memo)
            for shard in shards:
                eps = [int(e["episode_index"]) for e in shard["episodes"]]
                missing = [e for e in eps if e not in hashes]
                if missing:
                    raise DatasetMismatchError(
                        f"the feature cache {self.root} has {dataset}/{camera} episodes {missing[:5]} that {root} "
                        "lacks: it was extracted from another dataset; point --features and --datasets at "
                        "matching folders or re-run `umibridge features`")
                if episodes_content_hash([hashes[e] for e in eps]) != shard["key"]["dataset_hash"]:
                    raise DatasetMismatchError(
                        f"the feature cache {self.root} was extracted from another {dataset} than {root}: "
                        f"{camera} episodes {eps[0]}-{eps[-1]} ({shard['path']}) differ; point --features and "
                        "--datasets at matching folders or re-run `umibridge features`")

    # ---- row-level API (samplers) -----------------------------------------------------------
    def fingerprint(self) -> str:
        """Content identity of the cache: the sha256 of its ``feature_store.json``.

        The index lists every shard's sha256, the encoder identity and the pooling, so two stores
        with the same fingerprint serve the same features; a local folder and its hub pull agree.
        """
        return sha256_file(self.root / STORE_INDEX)

    def rows_at(
        self, dataset: str, camera: str, episode_index: int, frames: np.ndarray, kind: str = "pooled"
    ) -> np.ndarray:
        """Features of the kept LeRobot frames ``frames`` (any order, repeats allowed) of one episode.

        Raises:
            FeatureStoreError: a frame is not a kept frame of the episode.
        """
        frames = np.asarray(frames, dtype=np.int64)
        kept = self.frame_indices(dataset, camera, episode_index)
        stride = self.stride(dataset, camera)
        rows = frames // stride
        bad = (frames % stride != 0) | (rows < 0) | (rows >= len(kept))
        if bad.any():
            raise FeatureStoreError(
                f"frames {frames[bad][:5].tolist()} are not kept frames of {dataset}/{camera} episode {episode_index}"
            )
        return self._decode(self._rows(dataset, camera, episode_index, self._kind(kind))[rows])

    def n_rows(self, dataset: str, camera: str, episode_index: int) -> int:
        """Rows (kept frames) of one episode, without mapping its shard."""
        self._camera(dataset, camera)
        ep = self._episodes.get((dataset, camera, int(episode_index)))
        if ep is None:
            raise FeatureStoreError(f"{dataset}/{camera} has no episode {episode_index}")
        return ep.row_end - ep.row_start

    def valid_starts(self, dataset: str, camera: str, episode_index: int, delta_s: float) -> np.ndarray:
        """LeRobot frame indices t of the episode whose t + Δ is also a kept frame of it (ascending)."""
        k = self._row_offset(dataset, camera, delta_s)
        n = self.n_rows(dataset, camera, episode_index)
        return np.arange(max(0, n - k), dtype=np.int64) * self.stride(dataset, camera)

    def verify(self) -> list[str]:
        """sha256-check every pulled shard; returns the paths that fail (missing shards are skipped)."""
        bad = []
        for shard in self.shards:
            p = self.root / shard["path"]
            if p.is_file() and not shard_intact(p, shard["bytes"], shard["sha256"]):
                bad.append(shard["path"])
        return bad

    # ---- internals -------------------------------------------------------------------------
    def _dataset(self, dataset: str) -> dict[str, Any]:
        if dataset not in self.index["datasets"]:
            raise FeatureStoreError(f"unknown dataset {dataset!r}; the store has {self.datasets()}")
        return self.index["datasets"][dataset]

    def _camera(self, dataset: str, camera: str) -> dict[str, Any]:
        cams = self._dataset(dataset)["cameras"]
        if camera not in cams:
            raise FeatureStoreError(f"{dataset} has no camera {camera!r} in the store; it has {sorted(cams)}")
        return cams[camera]

    def _kind(self, kind: str) -> str:
        if kind not in KINDS:
            raise FeatureStoreError(f"kind must be one of {KINDS}, got {kind!r}")
        if kind == "pooled" and self.index["pooled_shape"] is None:
            raise FeatureStoreError("this cache holds CLS tokens only (pool='cls'); ask for kind='cls'")
        return kind

    def _map(self, shard: int) -> dict[str, np.ndarray]:
        if shard not in self._maps:
            path = self.root / self.shards[shard]["path"]
            if not path.is_file():
                raise MissingShardError(
                    f"{self.shards[shard]['path']} was not pulled; widen allow_patterns to include it"
                )
            # checked once per shard and store: a damaged shard read without it gave wrong features
            # silently (pairing found 0 of 4 pairs); the sha costs one read of the shard, the memmap
            # then serves its rows from the page cache
            record = self.shards[shard]
            if not shard_intact(path, record["bytes"], record["sha256"]):
                raise CorruptShardError(
                    f"{record['path']}: size or sha256 differs from {STORE_INDEX}; re-run `umibridge features` "
                    "to rebuild it"
                )
            self._maps[shard] = memmap_shard(path)
        return self._maps[shard]

    def _rows(self, dataset: str, camera: str, episode_index: int, tensor: str) -> np.ndarray:
        self._camera(dataset, camera)
        ep = self._episodes.get((dataset, camera, int(episode_index)))
        if ep is None:
            raise FeatureStoreError(f"{dataset}/{camera} has no episode {episode_index}")
        return self._map(ep.shard)[tensor][ep.row_start : ep.row_end]

    def _decode(self, a: np.ndarray) -> np.ndarray:
        return bf16_bits_to_float32(a) if self.index["dtype"] == "bf16" else a

    def _row_offset(self, dataset: str, camera: str, delta_s: float) -> int:
        k = delta_s * self.fps(dataset, camera)
        if delta_s < 0 or abs(k - round(k)) > 1e-6:
            raise FeatureStoreError(
                f"delta_s={delta_s} is not a whole number of rows at {self.fps(dataset, camera):g} rows/s"
            )
        return int(round(k))

    def _starts(self, delta_s: float, datasets: tuple[str, ...], cameras: tuple[str, ...]) -> _ValidStarts:
        key = (delta_s, datasets, cameras)
        if key not in self._valid_starts:
            eps = sorted(
                (d, c, e)
                for d, c, e in self._episodes
                if (not datasets or d in datasets) and (not cameras or c in cameras)
            )
            offset = np.array([self._row_offset(d, c, delta_s) for d, c, _ in eps], dtype=np.int64)
            where = [self._episodes[x] for x in eps]
            counts = [max(0, ep.row_end - ep.row_start - int(k)) for ep, k in zip(where, offset, strict=True)]
            sources = sorted({(d, c) for d, c, _ in eps})
            src_id = {sc: i for i, sc in enumerate(sources)}
            self._valid_starts[key] = _ValidStarts(
                cum=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
                offset=offset,
                row_start=np.array([ep.row_start for ep in where], dtype=np.int64),
                shard=np.array([ep.shard for ep in where], dtype=np.int64),
                sources=sources,
                source=np.array([src_id[(d, c)] for d, c, _ in eps], dtype=np.int64),
                episode_index=np.array([e for _, _, e in eps], dtype=np.int64),
                stride=np.array([self.stride(d, c) for d, c, _ in eps], dtype=np.int64),
            )
        return self._valid_starts[key]

