"""A simulated pairing world: an in-memory feature store of time-warped copies of group templates.

The fixture of ``benchmarks/bench_dtw.py`` and ``tests/test_pairing.py``: the pair stage without
converted datasets or a feature cache (``umibridge.pairing.pairing.run(cfg, store=world.store)``).
Each group (operator, scene, task) has a smooth template trajectory in feature space; each take
of the group deviates from it smoothly; the bare-hand and the UMI recording of a take are the
take's trajectory under two different monotone time warps (different speeds and durations), plus
a per-domain appearance offset and per-frame noise. Extra ego takes without a UMI counterpart
and ego-only groups exercise the rejection reasons. The ground truth is written in the
``RAW/ground_truth`` format (docs/formats/raw_layouts.md) so the evaluation code runs unchanged.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from umibridge.io import atomic_write_json, atomic_write_text
from umibridge.schema import IDENTITY_PATH


@dataclass
class SimFeatureStore:
    """In-memory :class:`~umibridge.pairing.descriptors.FeatureStore` (CLS features only)."""

    features: dict[tuple[str, str, int], np.ndarray] = field(default_factory=dict)
    frames: dict[tuple[str, str, int], np.ndarray] = field(default_factory=dict)
    rates: dict[tuple[str, str], float] = field(default_factory=dict)

    def get(self, dataset: str, camera: str, episode_index: int, kind: str = "cls") -> np.ndarray:
        """(T, D) features; ``pooled`` gives them as a (T, 1, 1, D) patch grid."""
        x = self.features[(dataset, camera, int(episode_index))]
        return x[:, None, None, :] if kind == "pooled" else x

    def frame_indices(self, dataset: str, camera: str, episode_index: int) -> np.ndarray:
        """LeRobot frame index of each feature row."""
        return self.frames[(dataset, camera, int(episode_index))]

    def fps(self, dataset: str, camera: str) -> float:
        """Feature rows per second."""
        return self.rates[(dataset, camera)]

    def fingerprint(self) -> str:
        """Content identity, for the completion manifest."""
        h = hashlib.sha256()
        for k in sorted(self.features):
            h.update(repr(k).encode())
            h.update(np.ascontiguousarray(self.features[k]).tobytes())
        return h.hexdigest()[:16]


def _smooth_curve(rng: np.random.Generator, dim: int, n_waves: int = 4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return rng.normal(size=(n_waves, dim)), rng.uniform(0.5, 3.0, n_waves), rng.uniform(0, 2 * np.pi, n_waves)


def _eval_curve(curve, s: np.ndarray) -> np.ndarray:
    amp, freq, phase = curve
    return np.sin(2 * np.pi * freq[None, :] * s[:, None] + phase[None, :]) @ amp


def _warp(rng: np.random.Generator, n: int) -> np.ndarray:
    """A monotone phase in [0, 1] over n frames with smoothly varying speed."""
    speed = np.exp(np.convolve(rng.normal(0, 2.0, n + 20), np.ones(21) / 21, mode="valid")[:n])
    phase = np.concatenate([[0.0], np.cumsum(speed[:-1])])
    return phase / phase[-1]


@dataclass(frozen=True)
class SimWorld:
    """Where :func:`make_sim_world` wrote things, and the store serving the features."""

    datasets_dir: Path
    ground_truth_dir: Path
    store: SimFeatureStore
    true_pairs: list[tuple[int, int]]


def make_sim_world(
    root: str | Path,
    n_groups: int = 4,
    takes_per_group: int = 3,
    extra_ego_per_group: int = 1,
    ego_only_groups: int = 1,
    dim: int = 32,
    take_spread: float = 0.6,
    noise: float = 0.15,
    seed: int = 0,
    ego_fps: float = 30.0,
    umi_fps: float = 20.0,
    ego_stride: int = 3,
    umi_stride: int = 2,
    seconds: tuple[float, float] = (6.0, 10.0),
) -> SimWorld:
    """Write episodes.jsonl for ``egodex`` and ``hifi_umi`` plus a ground truth, and fill a store.

    Args:
        root: folder receiving ``datasets/`` and ``ground_truth/``.
        n_groups: (operator, scene, task) groups with both sides.
        takes_per_group: paired takes per group (each gives one ego and one UMI episode).
        extra_ego_per_group: ego takes with no UMI counterpart.
        ego_only_groups: groups with ego clips only.
        dim: feature width.
        take_spread: size of the per-take deviation from the group template.
        noise: per-frame noise.
        seed: RNG seed.
        ego_fps: ego dataset fps.
        umi_fps: UMI dataset fps.
        ego_stride: a feature row every ``ego_stride`` ego frames.
        umi_stride: a feature row every ``umi_stride`` UMI frames.
        seconds: range of clip durations.
    """
    rng = np.random.default_rng(seed)
    root = Path(root)
    store = SimFeatureStore()
    store.rates[("egodex", "head")] = ego_fps / ego_stride
    store.rates[("hifi_umi", "head")] = umi_fps / umi_stride
    common = rng.normal(size=dim) * 3.0  # DINOv2 CLS tokens share a large common component
    domain = {"egodex": rng.normal(size=dim) * 0.3, "hifi_umi": rng.normal(size=dim) * 0.3}
    records: dict[str, list[dict]] = {"egodex": [], "hifi_umi": []}
    index, pairs_json, true_pairs = [], [], []
    gt_dir = root / "ground_truth"
    gt_dir.mkdir(parents=True, exist_ok=True)

    def add(dataset: str, take_curve, group: dict, fps: float, stride: int) -> tuple[int, np.ndarray, str]:
        n = int(rng.uniform(*seconds) * fps)
        phase = _warp(rng, n)
        frames = np.arange(0, n, stride)
        x = common + _eval_curve(take_curve[0], phase[frames]) + take_spread * _eval_curve(take_curve[1], phase[frames])
        x = x + domain[dataset] + noise * rng.normal(size=x.shape)
        ep = len(records[dataset])
        store.features[(dataset, "head", ep)] = x.astype(np.float32)
        store.frames[(dataset, "head", ep)] = frames
        eid = f"{dataset}:{group['task_name']}/{group['session']}#{ep}"
        records[dataset].append({"episode_index": ep, "episode_id": eid, **group, "n_frames": n, "fps": fps})
        index.append({"source": dataset, "episode_id": eid, "fps": fps, "n_frames": n, "idle_arms": []})
        return ep, phase, eid

    for g in range(n_groups + ego_only_groups):
        group = {
            "operator": f"op{g % 3:02d}",
            "scene": f"scene{g:02d}",
            "task_name": f"task{g % 2}",
            "session": f"s{g:03d}",
        }
        template = _smooth_curve(rng, dim)
        for k in range(takes_per_group + extra_ego_per_group):
            take = (template, _smooth_curve(rng, dim))
            e_ep, e_phase, e_id = add("egodex", take, group, ego_fps, ego_stride)
            if g >= n_groups or k >= takes_per_group:
                continue
            u_ep, u_phase, u_id = add("hifi_umi", take, group, umi_fps, umi_stride)
            # True correspondence: the UMI frame at the same phase as each ego frame.
            np.savez(
                gt_dir / f"pair_{e_ep:04d}.npz", ego_to_umi_frame=np.interp(e_phase, u_phase, np.arange(len(u_phase)))
            )
            pairs_json.append({"ego": e_id, "umi": u_id, "ego_to_umi_frame": f"pair_{e_ep:04d}.npz:ego_to_umi_frame"})
            true_pairs.append((e_ep, u_ep))
    datasets = root / "datasets"
    for dataset, recs in records.items():
        atomic_write_text(datasets / dataset / IDENTITY_PATH, "".join(_line(r) for r in recs))
    atomic_write_json(gt_dir / "pairs.json", pairs_json)
    atomic_write_json(gt_dir / "index.json", index)
    return SimWorld(datasets_dir=datasets, ground_truth_dir=gt_dir, store=store, true_pairs=true_pairs)


def _line(record: dict) -> str:
    return json.dumps(record, sort_keys=True) + "\n"
