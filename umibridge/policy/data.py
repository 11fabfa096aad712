"""The Stage 2 data mixture: UMI + robot LeRobot datasets joined with cached wrist features and masks.

Each sample is the policy's own LeRobot item (images, ``task``, 20-D state, the action chunk through
``delta_timestamps``) plus, per arm k (left, right), the same demonstration's cached wrist features
``f^W_t``, ``f^W_{t+Δ}`` and the mask ``m_{t,k}`` = activity-filter verdict AND "t + Δ is inside the
episode". Robot samples read the robot wrist cameras' features, UMI samples the UMI wrist cameras'
(both are ``left_wrist`` / ``right_wrist`` in their own dataset); the teacher gives both e_UW.

Frames: a domain with a feature cache is sampled on the cache's kept frames (the frames the
regularizer can supervise); without one, on every frame (the regularizer is then off).

Sampling (:class:`MixtureSampler`) is with replacement and a pure function of
``(seed, step, rank)``: resuming at step s replays exactly the batches an uninterrupted run
would have drawn from s on, and every rank draws its own batches.
"""

from __future__ import annotations

import logging
import math
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.transforms import ImageTransforms, ImageTransformsConfig

from umibridge.config import ConfigError, InputError, is_hub_repo_id
from umibridge.filtering.activity_masks import ActivityMaskError, ActivityMasks
from umibridge.geometry import ARM_ORDER, pos_rotvec_to_pose, pose9d_to_pose, pose_to_pose9d
from umibridge.io import arrow_values, atomic_write_json
from umibridge.lerobot_compat import read_cameras_from
from umibridge.policy.frame_store import FrameStore, PolicyImageResize
from umibridge.schema import ACTION_KEY, EE_POSE_KEY, STATE_CONVENTIONS, STATE_KEY, state_in_convention

log = logging.getLogger(__name__)

DOMAINS = ("umi", "robot")
WRIST_CAMERAS = tuple(f"{arm}_wrist" for arm in ARM_ORDER)
ROBOT_BUDGETS = (0.25, 0.5, 1.0)


class MixtureError(InputError, ValueError):
    """The mixture cannot be built (missing dataset, empty selection, features or masks not covering it)."""


@dataclass
class MixtureConfig:
    """Which data Stage 2 trains on."""

    datasets: Path = Path("outputs/demo/datasets")
    """folder of converted LeRobot datasets (one sub-folder per dataset)."""
    umi_dataset: str = "hifi_umi"
    """sub-folder name of the UMI dataset."""
    robot_dataset: str = "marvin"
    """sub-folder name of the robot dataset."""
    umi_weight: float = 1.0
    """relative sampling weight of UMI samples (0 = Robot-only)."""
    robot_weight: float = 1.0
    """relative sampling weight of robot samples (0 = UMI-only). UMI : robot = umi_weight : robot_weight per drawn
    sample, whatever the datasets' sizes."""
    robot_budget: float = 1.0
    """fraction of robot episodes used (0.25 / 0.5 / 1.0), chosen by ``seed``."""
    robot_held_out: int = 0
    """N robot episodes are never drawn: the last episode of each task in turn, from the end of the dataset
    (:func:`held_out_episodes`; N = 1: the last episode). A test set for deployment (``umibridge deploy --policy DIR
    --episode N``); the budget applies to the rest."""
    tasks: list[str] = field(default_factory=list)
    """keep only episodes of these tasks, both domains (empty = all)."""
    umi_only_tasks: list[str] = field(default_factory=list)
    """tasks whose ROBOT episodes are dropped (the transfer setting: target tasks with UMI data only)."""
    features: Path | None = None
    """feature cache folder with the wrist cameras of both datasets, or a hub dataset repo id ``org/name`` (a cache
    ``umibridge publish`` uploaded: the two datasets' wrist shards are pulled through the Hugging Face cache, as
    ``train-lam --features`` does, and the run records the pulled folder). None = no regularizer data; L_R only."""
    filter: Path | None = None
    """``umibridge filter`` output folder (read by :class:`ActivityMasks`); None = every arm active."""
    feature_kind: str = "pooled"
    """``pooled`` (patch grid) or ``cls`` rows of the cache, as the teacher expects."""
    delta_s: float = 1.0
    """the LAM interval Δ in seconds (must match the Stage 1 teacher)."""
    seed: int = 0
    """selects the robot budget's episodes and seeds the sampler."""
    state: str = "relative"
    """what the policy's ``observation.state`` pose fields hold (:data:`~umibridge.schema.STATE_CONVENTIONS`):
    ``relative`` (the paper's: the pose relative to the previous frame) or ``absolute`` (the TCP pose in the robot
    body frame, ``observation.ee_pose``). With UMI data ``absolute`` needs ``umi_frame_in_robot``: UMI poses are in
    the table-tag frame. The policy folder records it (``umibridge.json``); deploy and evaluate-policy feed it."""
    umi_frame_in_robot: list[float] | None = None
    """with ``state`` ``absolute`` and UMI data: the UMI table-tag frame's pose in the robot body frame,
    ``[x, y, z, rx, ry, rz]`` (metres; rotation vector, radians), a calibration of the tag in the robot base. A
    UMI state's pose is mapped into the robot frame with it (``T_body_tag @ T_tag_tcp``) so both domains share one
    absolute state. The synthetic world's: ``[0.42, 0, -0.47, 0, 0, 0]`` (``synth.render.T_BODY_TABLE``)."""
    image_transforms: ImageTransformsConfig = field(default_factory=ImageTransformsConfig)
    """LeRobot's training-time image augmentation, the same config as ``lerobot-train --dataset.image_transforms``
    (``--data.image_transforms.enable true``; off by default, as in LeRobot): per frame up to 3 of colour,
    sharpness and small affine jitter, drawn from torch's global generator (saved in every checkpoint, so a
    resumed run draws what the uninterrupted one would). Training samples only; evaluation reads raw frames."""

    def __post_init__(self) -> None:
        for name in ("datasets", "features", "filter"):
            value = getattr(self, name)
            if value is not None and not isinstance(value, Path):
                setattr(self, name, Path(value))
        if self.features is not None and not self.features.exists() and is_hub_repo_id(str(self.features)):
            self.features = pull_wrist_features(str(self.features), (self.umi_dataset, self.robot_dataset))
        if self.umi_weight < 0 or self.robot_weight < 0 or self.umi_weight + self.robot_weight == 0:
            raise ConfigError("umi_weight and robot_weight must be >= 0 and not both 0")
        if self.robot_budget not in ROBOT_BUDGETS:
            raise ConfigError(f"robot_budget must be one of {ROBOT_BUDGETS}, got {self.robot_budget}")
        if self.robot_held_out < 0:
            raise ConfigError(f"robot_held_out must be >= 0, got {self.robot_held_out}")
        if self.feature_kind not in ("pooled", "cls"):
            raise ConfigError(f"feature_kind must be 'pooled' or 'cls', got {self.feature_kind!r}")
        if self.delta_s <= 0:
            raise ConfigError(f"delta_s must be > 0, got {self.delta_s}")
        if self.state not in STATE_CONVENTIONS:
            raise ConfigError(f"data.state must be one of {STATE_CONVENTIONS}, got {self.state!r}")
        if self.umi_frame_in_robot is not None:
            self.umi_frame_in_robot = [float(v) for v in self.umi_frame_in_robot]
            if len(self.umi_frame_in_robot) != 6 or not np.isfinite(self.umi_frame_in_robot).all():
                raise ConfigError("data.umi_frame_in_robot must be 6 finite numbers [x, y, z, rx, ry, rz], got "
                                  f"{self.umi_frame_in_robot}")
        if self.state == "absolute" and self.umi_weight > 0 and self.umi_frame_in_robot is None:
            raise ConfigError("data.state 'absolute' with UMI data needs data.umi_frame_in_robot: a UMI pose is in "
                              "its table-tag frame, a Marvin pose in the robot body frame, so without the tag's pose "
                              "in the robot frame the two absolute states do not agree (or set umi_weight 0)")
        if self.image_transforms.enable and self.image_transforms.backend != "dataloader":
            raise ConfigError("data.image_transforms.backend must be 'dataloader': the frames are augmented as "
                              f"they are read; got {self.image_transforms.backend!r}")

    def weights(self) -> dict[str, float]:
        """Sampling probability of each used domain."""
        raw = {"umi": self.umi_weight, "robot": self.robot_weight}
        total = sum(raw.values())
        return {d: w / total for d, w in raw.items() if w > 0}


def pull_wrist_features(repo_id: str, datasets: Sequence[str]) -> Path:
    """The local folder of hub feature cache ``repo_id``, its ``datasets``' wrist-camera shards pulled.

    ``FeatureStore.open`` as ``train-lam`` uses it: the Hugging Face cache, ``HF_HUB_OFFLINE=1`` honoured,
    a failure a :class:`~umibridge.features.store.FeatureStoreError` naming the repo.
    """
    from umibridge.features.store import FeatureStore

    patterns = [f"{d}/{cam}/*" for d in datasets for cam in WRIST_CAMERAS]
    store = FeatureStore.open(repo_id, allow_patterns=patterns)
    log.info("--data.features %s: pulled into %s", repo_id, store.root)
    return Path(store.root)


def held_out_episodes(episode_tasks: Sequence[tuple[int, Sequence[str]]], n: int) -> list[int]:
    """The ``n`` held-out robot episodes: from the end of the dataset, one task at a time.

    The last episode of each task, the task of the dataset's last episode first, then each task's
    second-to-last, and so on. A converted dataset is ordered by task (its source folders), so "the last
    ``n`` by index" would hold out one task only: on the ``stage2`` world the last 5 were all stain wiping.
    ``n = 1`` is the dataset's last episode either way.

    Args:
        episode_tasks: ``(episode_index, tasks)`` of every episode (LeRobot's ``meta.episodes`` columns).
        n: how many to hold out (fewer than the episodes).

    Returns:
        The held-out episode indices, sorted.
    """
    by_task: dict[tuple[str, ...], list[int]] = {}
    for ep, tasks in sorted((int(e), tuple(t)) for e, t in episode_tasks):
        by_task.setdefault(tasks, []).append(ep)
    order = sorted(by_task, key=lambda t: -by_task[t][-1])
    picked: list[int] = []
    for depth in range(1, max(len(v) for v in by_task.values()) + 1):
        picked += [by_task[t][-depth] for t in order if len(by_task[t]) >= depth][: n - len(picked)]
    return sorted(picked)


def select_episodes(episodes: Sequence[int], budget: float, seed: int) -> list[int]:
    """A reproducible ``budget`` fraction of ``episodes`` (at least one), sorted.

    The draw is a seeded permutation, so the 25 % set is a subset of the 50 % set for one seed.
    """
    episodes = sorted(int(e) for e in episodes)
    if not episodes:
        return []
    keep = max(1, math.ceil(budget * len(episodes)))
    order = np.random.default_rng([seed, 0x5EED]).permutation(len(episodes))
    return sorted(episodes[i] for i in order[:keep])


@dataclass
class DomainIndex:
    """The samplable frames of one domain.

    Attributes:
        name: "umi" or "robot".
        dataset: LeRobot dataset folder name.
        episodes: the selected episodes.
        episode: ``(N,)`` episode index of each frame.
        frame: ``(N,)`` LeRobot ``frame_index``.
        row: ``(N,)`` feature-cache row of the frame (-1 without a cache).
        next_row: ``(N,)`` row of t + Δ (-1 where it leaves the episode or there is no cache).
    """

    name: str
    dataset: str
    episodes: list[int]
    episode: np.ndarray
    frame: np.ndarray
    row: np.ndarray
    next_row: np.ndarray

    def __len__(self) -> int:
        return len(self.frame)


class Stage2Dataset(torch.utils.data.Dataset):
    """Map-style dataset over the used domains; global index = domain offset + frame position.

    Args:
        config: the mixture.
        action_delta_indices: the policy's action chunk offsets in frames (``config.action_delta_indices``);
            turned into each dataset's ``delta_timestamps`` at its own fps.
        video_backend: LeRobot video backend (None: :func:`~umibridge.lerobot_compat.default_video_backend`).
        frame_store: a :mod:`~umibridge.policy.frame_store` folder: every camera of the sampled episodes is read
            from it (built there first where missing) instead of decoded; None: decode the videos.
        image_resize: the policy's resize, which the stored frames have had (required with ``frame_store``).
    """

    def __init__(self, config: MixtureConfig, action_delta_indices: Sequence[int] | None = None,
                 video_backend: str | None = None, frame_store: Path | None = None,
                 image_resize: PolicyImageResize | None = None) -> None:
        from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

        from umibridge.converters.reader import open_dataset
        from umibridge.features.store import FeatureStore

        self.config = config
        self.store = FeatureStore(config.features) if config.features is not None else None
        self.datasets: dict[str, Any] = {}
        self.domains: list[DomainIndex] = []
        self.held_out: list[int] = []
        self.frame_stores: dict[str, FrameStore] = {}
        if frame_store is not None and (image_resize is None or config.image_transforms.enable):
            raise ConfigError("a frame store needs the policy's image_resize and no data.image_transforms (the "
                              "augmentation acts on the dataset's frames, before the resize the store has applied)")
        try:
            self.masks = ActivityMasks(config.filter) if config.filter is not None else None
        except ActivityMaskError as e:
            raise MixtureError(str(e)) from e
        tag = config.umi_frame_in_robot  # the UMI table tag in the robot frame, built once (every UMI sample uses it)
        self._T_robot_tag = None if tag is None else pos_rotvec_to_pose(np.asarray(tag[:3]), np.asarray(tag[3:]))
        names = {"umi": config.umi_dataset, "robot": config.robot_dataset}
        transforms = ImageTransforms(config.image_transforms) if config.image_transforms.enable else None
        for domain in config.weights():
            root = config.datasets / names[domain]
            if not (root / "meta/info.json").is_file():
                raise MixtureError(f"{root}: not a LeRobot dataset (no meta/info.json)")
            fps = LeRobotDatasetMetadata(names[domain], root=root).fps
            delta = None if action_delta_indices is None else {"action": [i / fps for i in action_delta_indices]}
            ds = open_dataset(root, delta_timestamps=delta, video_backend=video_backend, image_transforms=transforms)
            self.datasets[domain] = ds
            episodes = self._episodes(domain, ds)
            if frame_store is not None:
                store = FrameStore(frame_store, ds, ds.meta.video_keys, image_resize)
                store.ensure(episodes)
                read_cameras_from(ds, store.cameras, store.reader(ds.tolerance_s))
                self.frame_stores[domain] = store
            self.domains.append(self._index(domain, names[domain], episodes, ds))
            if self.masks is not None:
                missing = [e for e in episodes if not self.masks.covers(names[domain], e)]
                if missing:
                    raise MixtureError(f"activity masks of {names[domain]} miss episodes {missing[:10]}")
        self.offsets = np.cumsum([0] + [len(d) for d in self.domains])

    # ---- building ------------------------------------------------------------------------------
    def _episodes(self, domain: str, ds: Any) -> list[int]:
        cfg = self.config
        table = ds.meta.episodes
        if domain == "robot" and cfg.robot_held_out:
            every = sorted(int(e) for e in table["episode_index"])
            if cfg.robot_held_out >= len(every):
                raise MixtureError(f"robot_held_out={cfg.robot_held_out} leaves no robot episode of {ds.root} "
                                   f"({len(every)} in all) to train on")
            self.held_out = held_out_episodes(zip(table["episode_index"], table["tasks"], strict=True),
                                              cfg.robot_held_out)
        keep = []
        for ep, tasks in zip(table["episode_index"], table["tasks"], strict=True):
            if int(ep) in self.held_out and domain == "robot":
                continue
            if cfg.tasks and not set(tasks) & set(cfg.tasks):
                continue
            if domain == "robot" and set(tasks) & set(cfg.umi_only_tasks):
                continue
            keep.append(int(ep))
        if domain == "robot":
            keep = select_episodes(keep, cfg.robot_budget, cfg.seed)
        if not keep:
            raise MixtureError(f"no {domain} episodes left in {ds.root} after the task filter "
                               f"(tasks={cfg.tasks}, umi_only_tasks={cfg.umi_only_tasks})")
        return keep

    def _index(self, domain: str, dataset: str, episodes: list[int], ds: Any) -> DomainIndex:
        parts: dict[str, list[np.ndarray]] = {"episode": [], "frame": [], "row": [], "next_row": []}
        for ep in episodes:
            if self.store is None:
                length = int(ds.meta.episodes[ep]["length"])
                frames, rows, nxt = np.arange(length), np.full(length, -1), np.full(length, -1)
            else:
                frames, rows, nxt = self._cached_frames(dataset, ep)
            parts["episode"].append(np.full(len(frames), ep))
            parts["frame"].append(frames)
            parts["row"].append(rows)
            parts["next_row"].append(nxt)
        arrays = {k: np.concatenate(v).astype(np.int64) for k, v in parts.items()}
        return DomainIndex(name=domain, dataset=dataset, episodes=episodes, **arrays)

    def _cached_frames(self, dataset: str, episode: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        from umibridge.features.store import FeatureStoreError

        store = self.store
        try:
            frames = [np.asarray(store.frame_indices(dataset, c, episode)) for c in WRIST_CAMERAS]
        except FeatureStoreError as e:
            raise MixtureError(f"the feature cache {self.config.features} lacks {dataset} wrist features: {e}") from e
        if not np.array_equal(frames[0], frames[1]):
            raise MixtureError(f"{dataset} episode {episode}: left and right wrist caches keep different frames")
        steps = self.config.delta_s * store.fps(dataset, WRIST_CAMERAS[0])
        if abs(steps - round(steps)) > 1e-6:
            raise MixtureError(f"delta_s={self.config.delta_s} is not a whole number of cached rows of {dataset}")
        rows = np.arange(len(frames[0]))
        nxt = rows + int(round(steps))
        nxt[nxt >= len(rows)] = -1
        return frames[0], rows, nxt

    # ---- access --------------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self.offsets[-1])

    def locate(self, index: int) -> tuple[DomainIndex, int]:
        """The domain and in-domain position of a global index."""
        which = int(np.searchsorted(self.offsets, index, side="right") - 1)
        if not 0 <= which < len(self.domains):
            raise IndexError(f"index {index} outside [0, {len(self)})")
        return self.domains[which], int(index - self.offsets[which])

    def __getitem__(self, index: int) -> dict[str, Any]:
        dom, j = self.locate(index)
        ds = self.datasets[dom.name]
        ep, frame = int(dom.episode[j]), int(dom.frame[j])
        item = ds[int(ds.meta.episodes[ep]["dataset_from_index"]) + frame]
        if int(item["episode_index"]) != ep or int(item["frame_index"]) != frame:
            raise MixtureError(f"{dom.dataset}: item for episode {ep} frame {frame} came back as "
                               f"episode {int(item['episode_index'])} frame {int(item['frame_index'])}")
        if self.config.state != "relative":
            ee_pose = self._in_robot_frame(dom.name, item[EE_POSE_KEY].numpy())
            item[STATE_KEY] = state_in_convention(item[STATE_KEY], torch.from_numpy(ee_pose), self.config.state)
        item["domain_index"] = torch.tensor(DOMAINS.index(dom.name))
        item.update(self._wrist(dom, j))
        return item

    def _in_robot_frame(self, domain: str, ee_pose: np.ndarray) -> np.ndarray:
        """``(..., 18)`` ee_pose rows of ``domain`` in the robot body frame (UMI's mapped by ``umi_frame_in_robot``)."""
        if domain != "umi" or self._T_robot_tag is None:
            return ee_pose
        rows = np.asarray(ee_pose, dtype=np.float64).reshape(*np.shape(ee_pose)[:-1], len(ARM_ORDER), 9)
        return pose_to_pose9d(self._T_robot_tag @ pose9d_to_pose(rows)).reshape(np.shape(ee_pose)).astype(ee_pose.dtype)

    def wrist_samples(self) -> Iterator[dict[str, torch.Tensor]]:
        """Every sample's wrist features, mask and key, in dataset order (the teacher's target cache reads them)."""
        if self.store is not None:
            for dom in self.domains:
                for j in range(len(dom)):
                    yield self._wrist(dom, j)

    def _wrist(self, dom: DomainIndex, j: int) -> dict[str, torch.Tensor]:
        if self.store is None:
            return {"wrist.mask": torch.zeros(len(ARM_ORDER))}
        ep = int(dom.episode[j])
        active = self.masks(dom.dataset, ep) if self.masks is not None else np.ones(len(ARM_ORDER), dtype=bool)
        return wrist_sample(self.store, dom.dataset, ep, int(dom.row[j]), int(dom.next_row[j]), active,
                            self.config.feature_kind)

    # ---- bookkeeping ---------------------------------------------------------------------------
    def selection(self) -> dict[str, Any]:
        """The chosen episodes per domain and the sampling weights (saved next to the run)."""
        return {
            "weights": self.config.weights(),
            "robot_budget": self.config.robot_budget,
            "seed": self.config.seed,
            "tasks": list(self.config.tasks),
            "umi_only_tasks": list(self.config.umi_only_tasks),
            "held_out": {"robot": {"dataset": self.config.robot_dataset, "episodes": self.held_out}},
            "episodes": {d.name: {"dataset": d.dataset, "episodes": d.episodes, "frames": len(d)}
                         for d in self.domains},
        }

    def save_selection(self, path: str | Path) -> Path:
        """Write :meth:`selection` as JSON (atomic)."""
        atomic_write_json(path, self.selection())
        return Path(path)

    def stats(self, keys: Sequence[str] = (STATE_KEY, ACTION_KEY)) -> dict[str, dict[str, np.ndarray]]:
        """Normalization statistics of ``keys`` over the training episodes of this mixture, both domains.

        LeRobot's ``meta.stats`` cover every episode of a dataset, the held-out robot episodes too
        (measured up to 0.94 std away from the training-only statistics on the demo world): a policy
        normalised with them has seen test data. Here each training episode's rows are summarised with
        LeRobot's own ``get_feature_stats`` (min, max, mean, std, quantiles) and the episodes are pooled
        with its ``aggregate_stats``, so memory stays one episode's rows. The statistics go into the
        policy's normaliser and are saved with it; images need none (SmolVLA and pi0.5 normalise them
        with IDENTITY).

        Args:
            keys: the numeric columns to summarise (the policy's state and action).
        """
        from lerobot.datasets.compute_stats import aggregate_stats, get_feature_stats

        per_episode = []
        for dom in self.domains:
            ds = self.datasets[dom.name]
            table = ds.hf_dataset.data  # the Arrow table LeRobot memory-maps: no copy of the dataset
            for ep in dom.episodes:
                row = ds.meta.episodes[ep]
                start, stop = int(row["dataset_from_index"]), int(row["dataset_to_index"])
                part = table.slice(start, stop - start)
                stats = {}
                for key in keys:
                    values = arrow_values(part.column(key)).reshape(stop - start, -1)
                    if key == STATE_KEY and self.config.state != "relative":  # the rows the policy is fed
                        ee_pose = arrow_values(part.column(EE_POSE_KEY)).reshape(stop - start, -1)
                        values = state_in_convention(values, self._in_robot_frame(dom.name, ee_pose), self.config.state)
                    stats[key] = get_feature_stats(values, axis=0, keepdims=False)
                per_episode.append(stats)
        return aggregate_stats(per_episode)


def wrist_sample(store: Any, dataset: str, episode: int, row: int, next_row: int, active: np.ndarray,
                 kind: str) -> dict[str, torch.Tensor]:
    """Both wrist cameras' cached features at rows ``row`` and ``next_row`` of one episode, with the mask.

    ``next_row = -1`` (t + Δ leaves the episode) or ``row = -1`` (t is not a cached frame) give
    m = 0 for both arms; the feature slots then hold a valid row so shapes stay fixed.
    """
    first, second = [], []
    for cam in WRIST_CAMERAS:
        rows = store.get(dataset, cam, episode, kind)
        first.append(np.asarray(rows[max(row, 0)], dtype=np.float32))
        second.append(np.asarray(rows[next_row] if next_row >= 0 else rows[max(row, 0)], dtype=np.float32))
    mask = np.asarray(active, dtype=bool) & (row >= 0) & (next_row >= 0)  # no t + Δ: no teacher target
    return {
        "wrist.f_t": torch.from_numpy(np.stack(first)),
        "wrist.f_next": torch.from_numpy(np.stack(second)),
        "wrist.mask": torch.from_numpy(mask.astype(np.float32)),
        # which cached rows these are: the frozen teacher's targets are computed once per key and arm
        "wrist.key": torch.tensor([zlib.crc32(dataset.encode()), episode, row, next_row], dtype=torch.int64),
    }


class WristFeatureLookup:
    """Wrist features + masks for a batch that carries only LeRobot ``episode_index`` and ``index``.

    ``lerobot-train`` batches keep ``index`` (the dataset's global frame index) and ``episode_index``
    but drop ``frame_index``; ``frame_index = index - dataset_from_index[episode]``. Frames that are
    not cached (the cache keeps every ``stride``-th frame) get m = 0.

    Args:
        features: feature cache folder, or a hub repo id ``org/name`` of a published cache (its wrist shards of
            ``dataset`` are pulled, as ``train-policy --data.features`` does: the plugin's checkpoints keep the id).
        dataset_root: the LeRobot dataset being trained on.
        dataset: its name in the feature cache.
        filter_dir: ``umibridge filter`` output (None = every arm active).

    Raises:
        ActivityMaskError: no masks there (at construction) or an episode they miss (per call).
        delta_s: Δ in seconds.
        kind: "pooled" or "cls".
    """

    def __init__(self, features: str | Path, dataset_root: str | Path, dataset: str, filter_dir: str | Path | None,
                 delta_s: float, kind: str = "pooled") -> None:
        from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

        from umibridge.features.store import FeatureStore

        if not Path(features).exists() and is_hub_repo_id(str(features)):
            features = pull_wrist_features(str(features), (dataset,))
        self.store, self.dataset, self.kind = FeatureStore(features), dataset, kind
        meta = LeRobotDatasetMetadata(dataset, root=dataset_root)
        self.from_index = dict(zip((int(e) for e in meta.episodes["episode_index"]),
                                   (int(f) for f in meta.episodes["dataset_from_index"]), strict=True))
        self.masks = ActivityMasks(filter_dir) if filter_dir is not None else None
        steps = delta_s * self.store.fps(dataset, WRIST_CAMERAS[0])
        if abs(steps - round(steps)) > 1e-6:
            raise MixtureError(f"delta_s={delta_s} is not a whole number of cached rows of {dataset}")
        self.offset = int(round(steps))
        self.stride = self.store.stride(dataset, WRIST_CAMERAS[0])

    def __call__(self, episode_index: torch.Tensor, index: torch.Tensor) -> dict[str, torch.Tensor]:
        """``(B,)``, ``(B,)`` -> ``wrist.f_t`` / ``wrist.f_next`` ``(B, 2, *F)`` and ``wrist.mask`` ``(B, 2)``."""
        samples = []
        for ep, idx in zip(episode_index.reshape(-1).tolist(), index.reshape(-1).tolist(), strict=True):
            frame = int(idx) - self.from_index[int(ep)]
            frames = self.store.frame_indices(self.dataset, WRIST_CAMERAS[0], int(ep))
            row = frame // self.stride if frame % self.stride == 0 else -1
            if row >= len(frames) or (row >= 0 and int(frames[row]) != frame):
                row = -1
            nxt = row + self.offset if row >= 0 and row + self.offset < len(frames) else -1
            # An episode the filter did not score raises ActivityMaskError naming it.
            active = self.masks(self.dataset, int(ep)) if self.masks is not None else np.ones(len(ARM_ORDER), bool)
            samples.append(wrist_sample(self.store, self.dataset, int(ep), row, nxt, active, self.kind))
        return {k: torch.stack([s[k] for s in samples]) for k in samples[0]}


class MixtureSampler(torch.utils.data.Sampler):
    """Infinite batch sampler: batch ``s`` of rank ``r`` is a pure function of ``(seed, s, r)``.

    Each sample's domain is drawn with the mixture weights, then a frame uniformly within that
    domain. Start from ``start_step`` to resume.

    Args:
        dataset: the :class:`Stage2Dataset`.
        batch_size: samples per batch on this rank.
        seed: sampler seed.
        rank: this process's rank.
        world_size: number of processes.
        start_step: first batch to yield.
    """

    def __init__(self, dataset: Stage2Dataset, batch_size: int, seed: int = 0, rank: int = 0, world_size: int = 1,
                 start_step: int = 0) -> None:
        if batch_size <= 0 or not 0 <= rank < world_size:
            raise ConfigError(f"bad sampler setup: batch_size={batch_size}, rank={rank}, world_size={world_size}")
        self.sizes = np.array([len(d) for d in dataset.domains])
        if (self.sizes == 0).any():
            raise MixtureError(f"an empty domain: {[(d.name, len(d)) for d in dataset.domains]}")
        weights = dataset.config.weights()
        self.probs = np.array([weights[d.name] for d in dataset.domains])
        self.offsets = dataset.offsets[:-1]
        self.batch_size, self.seed, self.rank, self.world_size = batch_size, seed, rank, world_size
        self.start_step = start_step

    def batch(self, step: int) -> list[int]:
        """Global dataset indices of batch ``step`` on this rank."""
        rng = np.random.default_rng([self.seed, step, self.rank])
        domain = rng.choice(len(self.probs), size=self.batch_size, p=self.probs)
        position = (rng.random(self.batch_size) * self.sizes[domain]).astype(np.int64)
        return (self.offsets[domain] + position).tolist()

    def __iter__(self) -> Iterator[list[int]]:
        step = self.start_step
        while True:
            yield self.batch(step)
            step += 1

    def state_dict(self) -> dict[str, int]:
        """What a checkpoint needs to replay the stream (the trainer sets ``start_step``)."""
        return {"seed": self.seed, "start_step": self.start_step, "rank": self.rank, "world_size": self.world_size,
                "batch_size": self.batch_size}

    def load_state_dict(self, state: dict[str, int]) -> None:
        """Resume; a different seed / world size / batch size would not replay the same stream.

        Raises:
            MixtureError: the saved stream does not match this sampler's setup.
        """
        for key in ("seed", "world_size", "batch_size"):
            if int(state[key]) != getattr(self, key):
                raise MixtureError(f"checkpoint sampler {key}={state[key]} != this run's {getattr(self, key)}")
        self.start_step = int(state["start_step"])
