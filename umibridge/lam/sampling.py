"""The Stage 1 mixture sampler: UMI, ego and paired batches from the feature cache.

Every batch is homogeneous in its source so that each loss term sees exactly the samples that
carry its supervision (docs/lam.md):

* ``umi``: head + left wrist + right wrist features at ``(t, t+Δ)`` of one instant, the action
  chunk ``u_{t:t+H}`` of each arm (10-D per step, relative to the pose at t) and the per-arm
  activity masks;
* ``ego``: EgoDex ``(t, t+Δ)`` head features and the per-hand activity masks;
* ``paired``: an ego ``(t, t+Δ)`` with its DTW-aligned UMI head ``(w(t), w(t+Δ))`` from D_EH^P.

Which source a step draws follows integer weights (UMI : ego : paired = 6 : 3 : 1 once
cross-domain alignment starts; before it paired batches are off and the rest renormalise) laid
out in shuffled blocks of ``sum(weights)`` steps, so the realised ratio is exact every block.
Within a source, samples come in epochs, each a keyed pseudo-random permutation of the
source's sample indices computed on the fly (a Feistel network with cycle walking): memory is
O(episodes), never O(samples), and the position in the stream is one integer per source. Every
rank draws the same source at a step (so DDP ranks run the same loss terms) and takes its own
disjoint slice of the step's global batch. ``state_dict()`` is ``{step, cursors}``: a resumed
sampler continues the identical stream.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from umibridge.features.store import FeatureStore
from umibridge.filtering.activity_masks import ActivityMasks
from umibridge.geometry import ARM_DIM, ARM_ORDER, matrix_to_rot6d, rot6d_to_matrix
from umibridge.io import arrow_values, atomic_path, atomic_write_json, read_json
from umibridge.pairing.paired_dataset import PairedDataset
from umibridge.schema import EE_POSE_KEY, STATE_KEY

SOURCES = ("umi", "ego", "paired")
UMI_CAMERAS = ("head", "left_wrist", "right_wrist")
POSE_TABLE_VERSION = 1
_MASK64 = np.uint64(0xFFFFFFFFFFFFFFFF)


class SamplerError(ValueError):
    """The sampler cannot be built from these inputs (no valid sample, mismatched cameras, bad state)."""


# ----------------------------------------------------------------------------- permutation
def _mix64(x: np.ndarray) -> np.ndarray:
    """splitmix64 finaliser: a cheap, well-mixing bijection on uint64 (wraps on overflow)."""
    with np.errstate(over="ignore"):
        x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return x ^ (x >> np.uint64(31))


def _seed_key(*parts: int) -> int:
    """A 64-bit key from integers (stable across processes and platforms)."""
    digest = hashlib.sha256(json.dumps([int(p) for p in parts]).encode()).digest()
    return int.from_bytes(digest[:8], "little")


def feistel_permute(i: np.ndarray, n: int, keys: np.ndarray, rounds: int = 4) -> np.ndarray:
    """Image of ``i`` (each in ``[0, n)``) under the keyed permutation of ``[0, n)``.

    A balanced Feistel network permutes ``[0, 4^h)`` (``4^h >= n``); cycle walking re-applies it
    until the value lands inside ``[0, n)``, which keeps it a bijection of ``[0, n)``.

    Args:
        i: positions, any int array.
        n: the permuted range.
        keys: a uint64 key per element (or one, broadcast).
        rounds: Feistel rounds (4 mix well for shuffling; this is not cryptography).
    """
    i = np.asarray(i, dtype=np.uint64)
    if n <= 1:
        return np.zeros_like(i, dtype=np.int64)
    half = max(1, (int(n - 1).bit_length() + 1) // 2)
    low = np.uint64((1 << half) - 1)
    keys = np.broadcast_to(np.asarray(keys, dtype=np.uint64), i.shape)

    def encrypt(x: np.ndarray, k: np.ndarray) -> np.ndarray:
        left, right = x >> np.uint64(half), x & low
        for r in range(rounds):
            with np.errstate(over="ignore"):
                f = _mix64(right ^ k ^ np.uint64(r * 0x9E3779B97F4A7C15 & 0xFFFFFFFFFFFFFFFF)) & low
            left, right = right, left ^ f
        return (left << np.uint64(half)) | right

    out = encrypt(i, keys)
    todo = out >= np.uint64(n)
    while todo.any():  # expected < 4 passes: 4^h < 4n
        out[todo] = encrypt(out[todo], keys[todo])
        todo = out >= np.uint64(n)
    return out.astype(np.int64)


@dataclass(frozen=True)
class SampleStream:
    """Position ``p`` of an endless stream over ``n`` samples: epoch ``p // n``, shuffled per epoch."""

    n: int
    seed: int
    source_id: int

    def __call__(self, positions: np.ndarray) -> np.ndarray:
        """Sample indices at stream ``positions``."""
        positions = np.asarray(positions, dtype=np.int64)
        epochs = positions // self.n
        keys = np.array([_seed_key(self.seed, self.source_id, e) for e in epochs], dtype=np.uint64)
        return feistel_permute(positions % self.n, self.n, keys)


# ----------------------------------------------------------------------------- pose table
@dataclass
class PoseTable:
    """Per-frame end-effector poses and gripper openings of one UMI dataset, memory-mapped.

    ``poses[row]`` is ``[pose9_left, pose9_right, g_left, g_right]`` (20 float32) where
    ``pose9 = [xyz, r6d]`` is ``observation.ee_pose`` and ``g`` the absolute gripper opening of
    ``observation.state``; ``start[e]`` is the first row of episode ``e`` (rows in frame order).
    Built once from the dataset's parquet files (one file in memory at a time) into
    ``cache_dir/<dataset>.poses.npy``; later runs map it.
    """

    poses: np.ndarray
    start: dict[int, int]
    length: dict[int, int]

    @classmethod
    def open(cls, dataset_dir: Path, cache_dir: Path) -> PoseTable:
        """Map the table of ``dataset_dir``, building it first if absent or stale."""
        files = sorted((dataset_dir / "data").glob("**/*.parquet"))
        if not files:
            raise SamplerError(f"{dataset_dir}/data has no parquet files (not a converted dataset)")
        identity = {"version": POSE_TABLE_VERSION, "files": [[str(f.relative_to(dataset_dir)), f.stat().st_size,
                                                               f.stat().st_mtime_ns] for f in files]}
        meta_path, npy_path = cache_dir / f"{dataset_dir.name}.poses.json", cache_dir / f"{dataset_dir.name}.poses.npy"
        if not (meta_path.is_file() and npy_path.is_file() and read_json(meta_path).get("identity") == identity):
            counts = [pq.read_metadata(f).num_rows for f in files]
            start: dict[int, int] = {}
            length: dict[int, int] = {}
            with atomic_path(npy_path) as tmp:
                out = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.float32, shape=(sum(counts), 20))
                row = 0
                for f in files:
                    row = cls._fill(pq.read_table(f, columns=["episode_index", "frame_index", EE_POSE_KEY,
                                                              STATE_KEY]), out, row, start, length)
                out.flush()
                del out
            atomic_write_json(meta_path, {"identity": identity, "start": start, "length": length})
        meta = read_json(meta_path)
        return cls(np.load(npy_path, mmap_mode="r"), {int(k): v for k, v in meta["start"].items()},
                   {int(k): v for k, v in meta["length"].items()})

    @staticmethod
    def _fill(table, out: np.ndarray, row: int, start: dict[int, int], length: dict[int, int]) -> int:
        episode = table.column("episode_index").to_numpy()
        order = np.lexsort((table.column("frame_index").to_numpy(), episode))
        pose = arrow_values(table.column(EE_POSE_KEY)).reshape(table.num_rows, -1)[order]
        state = arrow_values(table.column(STATE_KEY)).reshape(table.num_rows, -1)[order]
        episode = episode[order]
        block = np.concatenate([pose, state[:, [ARM_DIM - 1, 2 * ARM_DIM - 1]]], axis=1)
        out[row : row + len(block)] = block
        for ep in np.unique(episode):
            idx = np.flatnonzero(episode == ep)
            start[int(ep)], length[int(ep)] = row + int(idx[0]), len(idx)
        return row + len(block)

    def action_chunks(self, episodes: np.ndarray, frames: np.ndarray, offsets: np.ndarray) -> np.ndarray:
        """``u_{t:t+H}`` per arm: ``(B, 2, H, 10)`` of ``[dp, r6d, g]`` relative to the pose at t.

        Step ``k`` is ``inv(T_t) @ T_{t+offsets[k]}`` and the absolute gripper opening at
        ``t + offsets[k]`` (the UMI "relative" chunk; docs/conventions.md).
        """
        base = np.array([self.start[int(e)] for e in episodes], dtype=np.int64) + frames
        rows = self.poses[np.concatenate([base, (base[:, None] + offsets[None, :]).ravel()])].astype(np.float64)
        now, future = rows[: len(base)], rows[len(base) :].reshape(len(base), len(offsets), 20)
        out = np.empty((len(base), 2, len(offsets), ARM_DIM), dtype=np.float32)
        for a in range(len(ARM_ORDER)):
            sl = slice(9 * a, 9 * a + 9)
            R0 = rot6d_to_matrix(now[:, sl][:, 3:])  # (B, 3, 3)
            R1 = rot6d_to_matrix(future[:, :, sl][..., 3:])  # (B, H, 3, 3)
            dp = np.einsum("bji,bhj->bhi", R0, future[:, :, sl][..., :3] - now[:, None, sl][..., :3])
            rel = np.einsum("bji,bhjk->bhik", R0, R1)
            out[:, a, :, :3] = dp
            out[:, a, :, 3:9] = matrix_to_rot6d(rel)
            out[:, a, :, 9] = future[:, :, 18 + a]
        return out


# ----------------------------------------------------------------------------- batches
@dataclass
class Batch:
    """One homogeneous batch (numpy; the trainer moves it to torch).

    Attributes:
        source: ``umi``, ``ego`` or ``paired``.
        features: view -> ``(f_t, f_{t+Δ})``, each ``(B, n, n, D)`` float32. Views: ``umi``:
            ``head``, ``left_wrist``, ``right_wrist``; ``ego``: ``ego``; ``paired``: ``ego``, ``head``.
        actions: ``umi`` only: ``(B, 2, H, 10)`` per-arm chunks (left, right).
        arm_mask: ``(B, 2)`` float32 activity of (left, right) (UMI arms; ego hands for ``ego``).
        index: ``(B,)`` the sample indices within the source (for tests and logging).
    """

    source: str
    features: dict[str, tuple[np.ndarray, np.ndarray]]
    actions: np.ndarray | None
    arm_mask: np.ndarray
    index: np.ndarray


def split_episodes(episodes: list[int], val_fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """(train, held-out) UMI episodes: a seeded shuffle, ``round(val_fraction · E)`` held out (≥ 1 if any)."""
    order = np.random.default_rng([seed, 0xE715]).permutation(sorted(episodes)).tolist()
    n_val = 0 if val_fraction == 0 or len(order) < 2 else max(1, round(val_fraction * len(order)))
    return sorted(order[n_val:]), sorted(order[:n_val])


@dataclass
class SamplerConfig:
    """What the sampler draws (a slice of the trainer config).

    Attributes:
        delta_s: the LAM interval Δ, seconds (a whole number of feature rows).
        horizon: H, steps of the action chunk; step k lies ``k·Δ/H`` after t (rounded to a frame).
        batch_size: samples per rank per step.
        weights: integer UMI : ego : paired batch weights once alignment starts.
        align_start: first step that may draw paired batches.
        seed: the whole stream is a function of the seed.
    """

    delta_s: float = 1.0
    horizon: int = 10
    batch_size: int = 32
    weights: tuple[int, int, int] = (6, 3, 1)
    align_start: int = 0
    seed: int = 0


@dataclass
class _UmiIndex:
    episodes: np.ndarray  # (E,)
    cum: np.ndarray  # (E + 1,)
    stride: int
    masks: np.ndarray  # (E, 2)


@dataclass
class MixtureSampler:
    """Deterministic, resumable, rank-aware Stage 1 batches (see the module docstring).

    Args:
        store: the feature cache.
        cfg: the sampler settings.
        umi_dataset / ego_dataset: dataset names in the store (``ego_dataset`` None: no ego batches).
        poses: the UMI pose table (actions).
        masks: activity masks of both datasets.
        paired: D_EH^P, or None for no paired batches.
        umi_episodes / ego_episodes: the episodes to draw from (None: every episode; a held-out
            split passes the rest).
        rank / world_size: this process's slice of each global batch.
        kind: store tensor to read (``pooled`` patch grid).
    """

    store: FeatureStore
    cfg: SamplerConfig
    umi_dataset: str
    ego_dataset: str | None
    poses: PoseTable
    masks: ActivityMasks
    paired: PairedDataset | None = None
    umi_episodes: list[int] | None = None
    ego_episodes: list[int] | None = None
    rank: int = 0
    world_size: int = 1
    kind: str = "pooled"
    step: int = 0
    cursors: dict[str, int] = field(default_factory=lambda: dict.fromkeys(SOURCES, 0))

    def __post_init__(self) -> None:
        if not 0 <= self.rank < self.world_size:
            raise SamplerError(f"rank {self.rank} outside world_size {self.world_size}")
        if any(w < 0 for w in self.cfg.weights) or self.cfg.weights[0] + self.cfg.weights[1] == 0:
            raise SamplerError(f"weights must be non-negative integers with UMI or ego > 0, got {self.cfg.weights}")
        self.umi = self._index(self.umi_dataset, UMI_CAMERAS, self.umi_episodes)
        self.ego = self._index(self.ego_dataset, ("head",), self.ego_episodes)
        fps = self.store.fps(self.umi_dataset, "head") * self.store.stride(self.umi_dataset, "head")
        k = np.arange(1, self.cfg.horizon + 1) * self.cfg.delta_s * fps / self.cfg.horizon
        self.action_offsets = np.maximum(1, np.round(k)).astype(np.int64)  # dataset frames after t
        self.paired_rows = np.zeros(0, dtype=np.int64)
        if self.paired is not None:  # only pairs whose both episodes are in this split
            keep = np.isin(self.paired.arrays["umi_episode_index"], self.umi.episodes) & np.isin(
                self.paired.arrays["ego_episode_index"], self.ego.episodes)
            self.paired_rows = np.flatnonzero(keep)
        n_paired = len(self.paired_rows)
        self.sizes = {"umi": int(self.umi.cum[-1]), "ego": int(self.ego.cum[-1]), "paired": n_paired}
        self.streams = {s: SampleStream(max(1, self.sizes[s]), self.cfg.seed, i) for i, s in enumerate(SOURCES)}
        self._blocks: dict[tuple[int, int], list[int]] = {}

    def _index(self, dataset: str | None, cameras: tuple[str, ...], episodes: list[int] | None) -> _UmiIndex:
        if dataset is None:
            return _UmiIndex(np.zeros(0, np.int64), np.zeros(1, np.int64), 1, np.zeros((0, 2), bool))
        store, eps = self.store, self.store.episodes(dataset, cameras[0])
        if episodes is not None:
            eps = [e for e in eps if e in set(episodes)]
        strides = {store.stride(dataset, c) for c in cameras}
        if len(strides) != 1:
            raise SamplerError(f"{dataset}: cameras {cameras} have different strides {strides}")
        counts = []
        for e in eps:
            n = min(len(store.valid_starts(dataset, c, e, self.cfg.delta_s)) for c in cameras)
            counts.append(n)
        masks = np.array([self.masks(dataset, e) for e in eps], dtype=bool).reshape(len(eps), 2)
        return _UmiIndex(np.asarray(eps, dtype=np.int64), np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
                         strides.pop(), masks)

    # -- schedule
    def active_weights(self, step: int) -> tuple[int, int, int]:
        """The integer weights in force at ``step`` (paired off before ``align_start`` or without pairs)."""
        u, e, p = self.cfg.weights
        if step < self.cfg.align_start or self.sizes["paired"] == 0:
            p = 0
        if self.sizes["ego"] == 0:
            e = 0
        if self.sizes["umi"] == 0:
            u = 0
        if u + e + p == 0:
            raise SamplerError("no source has samples")
        return u, e, p

    def source_at(self, step: int) -> str:
        """Which source step ``step`` draws: a seeded shuffle of each block of ``sum(weights)`` steps."""
        weights = self.active_weights(step)
        phase_start = self.cfg.align_start if step >= self.cfg.align_start else 0
        period = sum(weights)
        block = (step - phase_start) // period
        key = (phase_start, block)
        if key not in self._blocks:
            order = np.repeat(np.arange(3), weights)
            rng = np.random.default_rng([self.cfg.seed, phase_start, block, 0x5A3])
            self._blocks = {key: rng.permutation(order).tolist()}
        return SOURCES[self._blocks[key][(step - phase_start) % period]]

    # -- resume
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue the identical stream (JSON-serialisable)."""
        return {"step": self.step, "cursors": dict(self.cursors), "sizes": dict(self.sizes),
                "seed": self.cfg.seed, "world_size": self.world_size}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Continue from :meth:`state_dict` (same data, seed and world size)."""
        for k in ("sizes", "seed", "world_size"):
            mine = self.state_dict()[k]
            if state.get(k) != mine:
                raise SamplerError(f"sampler state has {k}={state.get(k)!r}, this sampler {mine!r}")
        self.step, self.cursors = int(state["step"]), {s: int(v) for s, v in state["cursors"].items()}

    # -- drawing
    def action_sample(self, n: int) -> np.ndarray:
        """``(min(n, N), 2, H, 10)`` UMI chunks from a stream of their own (the main stream is untouched)."""
        size = self.sizes["umi"]
        if size == 0:
            raise SamplerError("no UMI sample to fit the action normalisation on")
        index = SampleStream(size, self.cfg.seed, len(SOURCES))(np.arange(min(n, size)))
        _, eps, t = self.locate(self.umi, index)
        return self.poses.action_chunks(eps, t, self.action_offsets)

    def __iter__(self):
        return self

    def __next__(self) -> Batch:
        source, index = self._take()
        return getattr(self, f"_draw_{source}")(index)

    def advance(self) -> tuple[str, np.ndarray]:
        """Move past this step's batch without reading it: ``(source, sample indices)`` of the batch skipped.

        The stream after it is the one :meth:`__next__` would have left (a trainer skips a batch that carries no
        term of its variant this way, so every variant sees the same batches in the same order).
        """
        return self._take()

    def _take(self) -> tuple[str, np.ndarray]:
        source = self.source_at(self.step)
        b = self.cfg.batch_size
        start = self.cursors[source] + self.rank * b
        index = self.streams[source](np.arange(start, start + b))
        self.cursors[source] += b * self.world_size
        self.step += 1
        return source, index

    def draw(self, source: str, index: np.ndarray) -> Batch:
        """The batch of samples ``index`` of ``source`` (``umi``, ``ego``, ``paired``), outside the stream.

        Evaluation enumerates every held-out sample this way; the training stream is not advanced.
        """
        if source not in SOURCES:
            raise SamplerError(f"unknown source {source!r}; expected one of {SOURCES}")
        index = np.asarray(index, dtype=np.int64)
        if len(index) and (index.min() < 0 or index.max() >= self.sizes[source]):
            raise SamplerError(f"{source} sample index outside [0, {self.sizes[source]})")
        return getattr(self, f"_draw_{source}")(index)

    def locate(self, idx: _UmiIndex, index: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(row in ``idx``, episode, frame t) of sample indices of the ``umi`` or ``ego`` index."""
        which = np.searchsorted(idx.cum, index, side="right") - 1
        return which, idx.episodes[which], (index - idx.cum[which]) * idx.stride

    def _pairs(self, dataset: str, camera: str, episodes: np.ndarray, t0: np.ndarray,
               t1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        first = second = None
        for e in np.unique(episodes):
            sel = np.flatnonzero(episodes == e)
            a = self.store.rows_at(dataset, camera, int(e), t0[sel], self.kind)
            c = self.store.rows_at(dataset, camera, int(e), t1[sel], self.kind)
            if first is None:
                first = np.empty((len(episodes), *a.shape[1:]), dtype=np.float32)
                second = np.empty_like(first)
            first[sel], second[sel] = a, c
        return first, second

    def _delta_frames(self, dataset: str) -> int:
        fps = self.store.fps(dataset, "head")
        return int(round(self.cfg.delta_s * fps)) * self.store.stride(dataset, "head")

    def _draw_umi(self, index: np.ndarray) -> Batch:
        which, eps, t = self.locate(self.umi, index)
        t1 = t + self._delta_frames(self.umi_dataset)
        feats = {c: self._pairs(self.umi_dataset, c, eps, t, t1) for c in UMI_CAMERAS}
        actions = self.poses.action_chunks(eps, t, self.action_offsets)
        return Batch("umi", feats, actions, self.umi.masks[which].astype(np.float32), index)

    def _draw_ego(self, index: np.ndarray) -> Batch:
        which, eps, t = self.locate(self.ego, index)
        t1 = t + self._delta_frames(self.ego_dataset)
        feats = {"ego": self._pairs(self.ego_dataset, "head", eps, t, t1)}
        return Batch("ego", feats, None, self.ego.masks[which].astype(np.float32), index)

    def _draw_paired(self, index: np.ndarray) -> Batch:
        a = {k: v[self.paired_rows[index]] for k, v in self.paired.arrays.items()}
        cam = self.paired.camera
        feats = {
            "ego": self._pairs(self.ego_dataset, cam, a["ego_episode_index"], a["ego_frame_t"], a["ego_frame_t_delta"]),
            "head": self._pairs(self.umi_dataset, cam, a["umi_episode_index"], a["umi_frame_t"],
                                a["umi_frame_t_delta"]),
        }
        mask = np.stack([self.masks(self.umi_dataset, e) for e in a["umi_episode_index"]]).astype(np.float32)
        return Batch("paired", feats, None, mask, index)
