"""The ``pair`` stage: candidate groups -> descriptors -> DTW -> one-to-one matching -> D_EH^P.

Outputs under ``out/`` (every file written atomically):

* ``pairs.parquet``: one row per accepted pair (episodes, cost, confidence, warping path).
* ``candidates.jsonl``: every candidate episode and match with its decision and, when dropped,
  a reason (``missing_metadata``, ``group_one_side_empty``, ``missing_features``,
  ``nan_features``, ``bad_features``, ``not_assigned``, ``below_confidence``).
* ``ego_umi_pairs/``: the paired training set D_EH^P (``data/samples.parquet``: aligned
  (t, t + delta) frame pairs along each path, ``meta/info.json``, ``README.md`` card).
* ``groups.json``, ``plots/*.png``, ``evaluation.json`` (with ``--ground-truth``), and
  ``manifest.json`` last: the completion record (input hashes, config hash, code version).

:func:`run` is the stage; :mod:`umibridge.pairing.paired_dataset` writes and reads D_EH^P.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from scipy.optimize import linear_sum_assignment
from tqdm import tqdm

from umibridge import __version__
from umibridge.features.cache import STORE_INDEX
from umibridge.features.store import FeatureStore as FeatureCache
from umibridge.features.store import FeatureStoreError
from umibridge.io import (
    _json_default,
    atomic_path,
    atomic_write_json,
    atomic_write_text,
    config_hash,
    read_json,
    read_jsonl,
    sha256_file,
)
from umibridge.pairing.config_pairing import PairConfig
from umibridge.pairing.descriptors import (
    FeatureShapeError,
    FeatureStore,
    MissingFeaturesError,
    NaNFeaturesError,
    PairingInputError,
    PCAProjection,
    RateMismatchError,
    Sequence,
    build_sequence,
    load_frame_features,
    with_motion,
)
from umibridge.pairing.dtw import dtw, dtw_normalized_costs_torch, sqeuclidean_cost
from umibridge.pairing.evaluation import evaluate_pairs
from umibridge.pairing.matching import REASON_BELOW_CONFIDENCE, REASON_NOT_ASSIGNED, NullModel, match_group
from umibridge.pairing.paired_dataset import PAIRED_DATASET_DIR, write_paired_dataset
from umibridge.pairing.plots import plot_alignment, plot_confidence_histogram
from umibridge.schema import IDENTITY_PATH

log = logging.getLogger(__name__)

STAGE = "pair"
TORCH_CELL_BUDGET = 1 << 27  # DP cells per torch batch (2^27 float64 = 1 GiB)
STD_FLOOR = 1e-6  # episode_std: a descriptor dimension constant over an episode is divided by this, not by 0
REASON_MISSING_METADATA = "missing_metadata"
REASON_ONE_SIDE_EMPTY = "group_one_side_empty"
_FEATURE_ERROR_REASONS: dict[type[Exception], str] = {
    MissingFeaturesError: "missing_features",
    NaNFeaturesError: "nan_features",
    FeatureShapeError: "bad_features",
}


class MissingEpisodeMetadataError(PairingInputError):
    """A dataset has no ``meta/umibridge/episodes.jsonl`` (not converted by umibridge?)."""


class FeatureStoreUnavailableError(PairingInputError):
    """No feature store was given and :class:`umibridge.features.store.FeatureStore` cannot open the cache."""


# ----------------------------------------------------------------------------- inputs
def episodes_path(datasets_dir: Path, dataset: str) -> Path:
    """``<datasets>/<dataset>/meta/umibridge/episodes.jsonl``, which must exist."""
    path = Path(datasets_dir) / dataset / IDENTITY_PATH
    if not path.exists():
        raise MissingEpisodeMetadataError(f"{path} not found: convert {dataset!r} with `umibridge convert` first")
    return path


def read_episode_records(datasets_dir: Path, dataset: str) -> list[dict[str, Any]]:
    """The per-episode identity records the converter wrote for ``dataset``."""
    return read_jsonl(episodes_path(datasets_dir, dataset))


def open_feature_store(features_dir: Path) -> FeatureStore:
    """Open the feature cache (a folder or a hub repo id) with :class:`umibridge.features.store.FeatureStore`."""
    try:
        return FeatureCache.open(features_dir)
    except (LookupError, OSError, ValueError) as e:  # a bad local path falls through to a hub repo id
        raise FeatureStoreUnavailableError(f"cannot open the feature cache {features_dir}: {e}") from e


def group_candidates(
    ego: list[dict[str, Any]], umi: list[dict[str, Any]], keys: list[str]
) -> tuple[dict[tuple, tuple[list[dict], list[dict]]], list[dict[str, Any]]]:
    """Candidate groups keyed by the metadata ``keys``; records missing a key are rejected."""
    groups: dict[tuple, tuple[list[dict], list[dict]]] = {}
    rejected = []
    for side, records in (("ego", ego), ("umi", umi)):
        for rec in records:
            missing = [k for k in keys if rec.get(k) in (None, "")]
            if missing:
                rejected.append(_episode_record(side, rec, REASON_MISSING_METADATA, detail=f"missing keys {missing}"))
                continue
            key = tuple(str(rec[k]) for k in keys)
            groups.setdefault(key, ([], []))[0 if side == "ego" else 1].append(rec)
    return dict(sorted(groups.items())), rejected


def _episode_record(side: str, rec: dict[str, Any], reason: str | None, **extra: Any) -> dict[str, Any]:
    out = {
        "kind": "episode",
        "side": side,
        "episode_index": rec.get("episode_index"),
        "episode_id": rec.get("episode_id"),
    }
    out.update({"decision": "rejected" if reason else "kept", "reason": reason, **extra})
    return out


# ----------------------------------------------------------------------------- stage
class _Descriptors:
    """Builds (and briefly caches) the sequence of an episode; failures become named reasons."""

    def __init__(self, store: FeatureStore, cfg: PairConfig, projection: PCAProjection | None):
        self.store, self.cfg, self.projection = store, cfg, projection
        try:
            self.store_fps = {d: float(store.fps(d, cfg.camera)) for d in (cfg.ego_dataset, cfg.umi_dataset)}
        except FeatureStoreError as e:  # e.g. a standard UMI rig's dataset: wrist views only, no head camera
            raise MissingFeaturesError(f"pairing compares the {cfg.camera!r} view of both datasets: {e}") from None
        if cfg.resample_hz == 0 and not np.isclose(*self.store_fps.values(), rtol=1e-3):
            raise RateMismatchError(
                f"feature rates differ ({self.store_fps}) and resample_hz=0: "
                "set resample_hz to compare them step for step"
            )

    def __call__(self, dataset: str, rec: dict[str, Any]) -> Sequence:
        feats = load_frame_features(
            self.store, dataset, self.cfg.camera, int(rec["episode_index"]), self.cfg.feature_kind, self.cfg.grid_side
        )
        frames = self.store.frame_indices(dataset, self.cfg.camera, int(rec["episode_index"]))
        rate = self.cfg.resample_hz or None
        return build_sequence(feats, frames, float(rec["fps"]), self.store_fps[dataset], rate, self.projection)


def _fit_projection(
    store: FeatureStore, cfg: PairConfig, groups: dict, rng: np.random.Generator
) -> PCAProjection | None:
    if cfg.pca_components == 0:
        return None
    members = [(cfg.ego_dataset, r) for e, _ in groups.values() for r in e]
    members += [(cfg.umi_dataset, r) for _, u in groups.values() for r in u]
    rng.shuffle(members)
    per_episode = max(1, cfg.pca_sample_frames // max(1, len(members)))
    sample: list[np.ndarray] = []
    for dataset, rec in members:
        if sum(len(s) for s in sample) >= cfg.pca_sample_frames:
            break
        try:
            x = load_frame_features(
                store, dataset, cfg.camera, int(rec["episode_index"]), cfg.feature_kind, cfg.grid_side
            )
        except PairingInputError:
            continue
        x = x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)
        sample.append(x[rng.choice(len(x), size=min(per_episode, len(x)), replace=False)])
    if not sample:
        return None
    return PCAProjection.fit(np.concatenate(sample), cfg.pca_components)


def _group_name(cfg: PairConfig, key: tuple) -> str:
    return "/".join(f"{k}={v}" for k, v in zip(cfg.group_keys, key, strict=True))


def _cost_matrix(ego: list[Sequence], umi: list[Sequence], cfg: PairConfig, radius: int | None) -> np.ndarray:
    if cfg.backend == "torch":
        # Chunk the ego side so one (batch, n, m) float64 tensor stays under ~1 GiB (three are alive at once).
        cells = max(len(s.values) for s in ego) * max(len(s.values) for s in umi) * len(umi)
        step = max(1, TORCH_CELL_BUDGET // cells)
        refs = [s.values for s in umi]
        return np.concatenate(
            [
                dtw_normalized_costs_torch([s.values for s in ego[k : k + step]], refs, radius, cfg.device)
                for k in range(0, len(ego), step)
            ]
        )
    jobs = [(i, j) for i in range(len(ego)) for j in range(len(umi))]

    def one(ij: tuple[int, int]) -> float:
        return dtw(ego[ij[0]].values, umi[ij[1]].values, radius).normalized_cost

    if cfg.workers > 1:
        with ThreadPoolExecutor(cfg.workers) as pool:
            values = list(pool.map(one, jobs))
    else:
        values = [one(ij) for ij in jobs]
    return np.asarray(values, dtype=np.float64).reshape(len(ego), len(umi))


def _band_steps(cfg: PairConfig, store_fps: dict[str, float]) -> int | None:
    if cfg.band_s is None:
        return None
    rate = cfg.resample_hz or next(iter(store_fps.values()))
    return int(round(cfg.band_s * rate))


def run(cfg: PairConfig, store: FeatureStore | None = None) -> dict[str, Any]:
    """Pair ego and UMI episodes and write the pair table and D_EH^P (the ``umibridge pair`` stage).

    Skipped, returning the recorded figures, when ``manifest.json`` records the same inputs and config.

    Args:
        cfg: the stage's config.
        store: an already-open feature store (e.g. an in-memory one in tests and benchmarks);
            None opens ``cfg.features``.

    Returns:
        The figures (also recorded in ``manifest.json``): counts, null calibration, rejections by
        reason, plots and, with ``cfg.ground_truth``, the ``eval_*`` scores.

    Raises:
        PairingInputError: a missing dataset, feature cache or metadata the stage needs.
    """
    return _PairingRun(cfg, store).run()


class _PairingRun:
    """One run of the pairing stage (see the module docstring for the outputs)."""

    def __init__(self, cfg: PairConfig, store: FeatureStore | None = None):
        self.cfg = cfg
        self.store = store if store is not None else open_feature_store(cfg.features)
        self.out = Path(cfg.out)
        self._side_means: dict[tuple, np.ndarray] = {}

    # -- resumability
    def _identity(self) -> dict[str, Any]:
        cfg = self.cfg
        inputs = {d: sha256_file(episodes_path(cfg.datasets, d)) for d in (cfg.ego_dataset, cfg.umi_dataset)}
        inputs["features"] = self._store_fingerprint()
        algo = {k: v for k, v in dataclasses.asdict(cfg).items() if k not in ("out", "overwrite", "workers")}
        return {"stage": STAGE, "code_version": __version__, "config_hash": config_hash(algo), "inputs": inputs}

    def _store_fingerprint(self) -> str | None:
        """The store's own content identity, else its shards'; None disables skipping.

        The shards' identity is each one's recorded sha256 and size, with the size and mtime of the
        file on disk: the index alone stayed the same while a shard was damaged or rebuilt, and a run
        that had read a damaged shard was then skipped onto forever. A changed file is read again
        (and sha-checked by the store) instead of trusted.
        """
        root, shards = getattr(self.store, "root", None), getattr(self.store, "shards", None)
        if root is not None and shards is not None:  # before the store's own fingerprint: that is the index's
            on_disk = []
            for s in shards:
                path = Path(root) / s["path"]
                st = path.stat() if path.is_file() else None
                on_disk.append([s["path"], s["sha256"], s["bytes"], *((st.st_size, st.st_mtime_ns) if st else ())])
            return config_hash(on_disk)
        fingerprint = getattr(self.store, "fingerprint", None)
        if fingerprint is not None:
            return fingerprint() if callable(fingerprint) else str(fingerprint)
        index = Path(self.cfg.features) / STORE_INDEX
        return sha256_file(index) if index.is_file() else None

    def run(self) -> dict[str, Any]:
        """Run (or skip, when the completion manifest matches) and return the summary."""
        cfg = self.cfg
        identity = self._identity()
        manifest_path = self.out / "manifest.json"
        if not cfg.overwrite and manifest_path.exists() and identity["inputs"]["features"] is not None:
            old = read_json(manifest_path)
            if {k: old.get(k) for k in identity} == identity:
                log.info("pair: outputs up to date (%s), skipping", manifest_path)
                return old["summary"]
        summary = self._compute()
        atomic_write_json(manifest_path, {**identity, "summary": summary})
        return summary

    # -- the work
    def _compute(self) -> dict[str, Any]:
        cfg = self.cfg
        rng = np.random.default_rng(cfg.seed)
        ego_records = read_episode_records(cfg.datasets, cfg.ego_dataset)
        umi_records = read_episode_records(cfg.datasets, cfg.umi_dataset)
        groups, records = group_candidates(ego_records, umi_records, cfg.group_keys)
        projection = _fit_projection(self.store, cfg, groups, rng)
        describe = _Descriptors(self.store, cfg, projection)
        radius = _band_steps(cfg, describe.store_fps)

        group_rows, solved = [], []
        for key, (ego, umi) in tqdm(groups.items(), desc="pair: groups", disable=None):
            name = _group_name(cfg, key)
            group_rows.append({"group": name, "n_ego": len(ego), "n_umi": len(umi)})
            if not ego or not umi:
                records += [_episode_record("ego", r, REASON_ONE_SIDE_EMPTY, group=name) for r in ego]
                records += [_episode_record("umi", r, REASON_ONE_SIDE_EMPTY, group=name) for r in umi]
                continue
            ego_ok, ego_seq = self._load_side("ego", cfg.ego_dataset, ego, describe, records, name)
            umi_ok, umi_seq = self._load_side("umi", cfg.umi_dataset, umi, describe, records, name)
            ego_seq, umi_seq = self._center(ego_seq, (key, "ego")), self._center(umi_seq, (key, "umi"))
            if not ego_ok or not umi_ok:
                records += [_episode_record("ego", r, REASON_ONE_SIDE_EMPTY, group=name) for r in ego_ok]
                records += [_episode_record("umi", r, REASON_ONE_SIDE_EMPTY, group=name) for r in umi_ok]
                continue
            costs = _cost_matrix(ego_seq, umi_seq, cfg, radius)
            solved.append((name, key, ego_ok, umi_ok, costs))

        null, null_source = self._null_model(solved, describe, radius, rng)
        pair_rows, samples, confidences = [], [], []
        first_alignment = None
        for name, key, ego_ok, umi_ok, costs in solved:
            matches, free_rows, free_cols = match_group(costs, cfg.threshold, null)
            records += [_episode_record("ego", ego_ok[r], REASON_NOT_ASSIGNED, group=name) for r in free_rows]
            records += [_episode_record("umi", umi_ok[c], REASON_NOT_ASSIGNED, group=name) for c in free_cols]
            for m in matches:
                e_rec, u_rec = ego_ok[m.row], umi_ok[m.col]
                scores = {
                    "cost": m.cost,
                    "margin": m.margin,
                    "cost_z": m.cost_z,
                    "margin_z": m.margin_z,
                    "score": m.score,
                    "confidence": m.confidence,
                }
                confidences.append(m.confidence)
                match_rec = {
                    "kind": "match",
                    "group": name,
                    "ego_episode_index": e_rec["episode_index"],
                    "ego_episode_id": e_rec.get("episode_id"),
                    "umi_episode_index": u_rec["episode_index"],
                    "umi_episode_id": u_rec.get("episode_id"),
                    **scores,
                }
                if not m.accepted:
                    records.append({**match_rec, "decision": "rejected", "reason": REASON_BELOW_CONFIDENCE})
                    continue
                records.append({**match_rec, "decision": "kept", "reason": None})
                # Recompute the two sequences for this pair only (memory stays bounded by a group).
                # The path's descriptor also carries motion (cfg.path_motion_s); the costs above do not.
                e_seq = self._center([describe(cfg.ego_dataset, e_rec)], (key, "ego"))[0]
                u_seq = self._center([describe(cfg.umi_dataset, u_rec)], (key, "umi"))[0]
                e_seq, u_seq = with_motion(e_seq, cfg.path_motion_s), with_motion(u_seq, cfg.path_motion_s)
                path = dtw(e_seq.values, u_seq.values, radius).path
                pair_id = len(pair_rows)
                if first_alignment is None:
                    title = f"{e_rec.get('episode_id')} vs {u_rec.get('episode_id')} (confidence {m.confidence:.2f})"
                    first_alignment = (sqeuclidean_cost(e_seq.values, u_seq.values), path, title)
                pair_rows.append(self._pair_row(pair_id, name, e_rec, u_rec, e_seq, u_seq, path, scores))
                samples += aligned_samples(
                    pair_id, e_rec, u_rec, e_seq, u_seq, path, cfg.delta_s, cfg.sample_stride_s, m.confidence
                )

        return self._write(
            ego_records + umi_records,
            records,
            group_rows,
            pair_rows,
            samples,
            confidences,
            null,
            null_source,
            first_alignment,
        )

    def _center(self, seqs: list[Sequence], side_key: tuple) -> list[Sequence]:
        """Apply ``cfg.center``; a group side's mean is computed on first use and kept (D floats)."""
        if self.cfg.center == "none" or not seqs:
            return seqs
        if self.cfg.center == "episode":
            return [s.centred(s.values.mean(axis=0)) for s in seqs]
        if self.cfg.center == "episode_std":
            return [s.centred(s.values.mean(axis=0), s.values.std(axis=0) + STD_FLOOR) for s in seqs]
        if side_key not in self._side_means:
            self._side_means[side_key] = np.concatenate([s.values for s in seqs]).mean(axis=0)
        return [s.centred(self._side_means[side_key]) for s in seqs]

    def _load_side(self, side, dataset, recs, describe, records, group) -> tuple[list[dict], list[Sequence]]:
        ok, seqs = [], []
        for rec in recs:
            try:
                seqs.append(describe(dataset, rec))
                ok.append(rec)
            except tuple(_FEATURE_ERROR_REASONS) as e:
                reason = next(r for cls, r in _FEATURE_ERROR_REASONS.items() if isinstance(e, cls))
                records.append(_episode_record(side, rec, reason, group=group, detail=str(e)))
        return ok, seqs

    def _null_model(self, solved, describe, radius, rng) -> tuple[NullModel | None, str]:
        """Fit the confidence's null on null groups: ego clips of group A x UMI clips of group B != A.

        Each side keeps its own group's centring, exactly as in a real group, so a null group is what
        a real group would look like if none of its takes had been recorded with both embodiments.
        """
        cfg = self.cfg
        combos = [(a, b) for a in range(len(solved)) for b in range(len(solved)) if a != b]
        picks = rng.permutation(len(combos))[: cfg.null_groups]
        # Each sampled ego side is described once for all of its null groups; holding every sampled
        # UMI side as well would break the one-group-at-a-time memory bound, so those are rebuilt.
        umi_by_ego: dict[int, list[tuple[int, int]]] = {}
        for position, k in enumerate(picks.tolist()):
            a, b = combos[k]
            umi_by_ego.setdefault(a, []).append((position, b))
        costs_at: dict[int, np.ndarray] = {}
        with tqdm(total=len(picks), desc="pair: null groups", disable=None) as progress:
            for a, uses in umi_by_ego.items():
                _, key_a, ego_a, _, _ = solved[a]
                try:
                    ego_seq = self._center([describe(cfg.ego_dataset, r) for r in ego_a], (key_a, "ego"))
                except PairingInputError:
                    progress.update(len(uses))
                    continue
                for position, b in uses:
                    progress.update()
                    _, key_b, _, umi_b, _ = solved[b]
                    try:
                        umi_seq = self._center([describe(cfg.umi_dataset, r) for r in umi_b], (key_b, "umi"))
                    except PairingInputError:
                        continue
                    costs_at[position] = _cost_matrix(ego_seq, umi_seq, cfg, radius)
        # In the sampled order, which NullModel.fit's means and spreads are summed in.
        null_costs = [costs_at[position] for position in sorted(costs_at)]
        if null_costs:
            null = NullModel.fit(null_costs)
            return null, f"null_groups ({len(null_costs)} groups, {null.n_assignments} assignments)"
        # One group only: the off-assignment costs inside the groups give (m0, s0); no score calibration.
        off = []
        for *_, c in solved:
            rows, cols = linear_sum_assignment(c)
            mask = np.ones_like(c, dtype=bool)
            mask[rows, cols] = False
            off += c[mask].tolist()
        if off:
            return NullModel.from_costs(np.asarray(off)), f"within_group_off_assignment ({len(off)} costs)"
        log.warning("pair: no non-pair alignment to calibrate the confidence; every match is below_confidence")
        return None, "none"

    def _pair_row(self, pair_id, group, e_rec, u_rec, e_seq, u_seq, path, scores) -> dict[str, Any]:
        return {
            "pair_id": pair_id,
            "group": group,
            "ego_episode_index": int(e_rec["episode_index"]),
            "ego_episode_id": e_rec.get("episode_id"),
            "umi_episode_index": int(u_rec["episode_index"]),
            "umi_episode_id": u_rec.get("episode_id"),
            **scores,
            "ego_fps": float(e_rec["fps"]),
            "umi_fps": float(u_rec["fps"]),
            "grid_hz": float(self.cfg.resample_hz),
            "path_ego_step": path[:, 0].astype(np.int32).tolist(),
            "path_umi_step": path[:, 1].astype(np.int32).tolist(),
            "path_ego_frame": e_seq.frame_at(e_seq.times[path[:, 0]]).tolist(),
            "path_umi_frame": u_seq.frame_at(u_seq.times[path[:, 1]]).tolist(),
        }

    def _write(
        self, episodes, records, group_rows, pair_rows, samples, confidences, null, null_source, first_alignment
    ) -> dict[str, Any]:
        cfg, out = self.cfg, self.out
        write_parquet(out / "pairs.parquet", pd.DataFrame(pair_rows, columns=PAIR_COLUMNS))
        atomic_write_text(out / "candidates.jsonl", "".join(_jsonl(r) for r in records))
        atomic_write_json(out / "groups.json", group_rows)
        n_samples = write_paired_dataset(out / PAIRED_DATASET_DIR, samples, cfg, len(pair_rows))
        reasons: dict[str, int] = {}
        for r in records:
            if r["decision"] == "rejected":
                reasons[r["reason"]] = reasons.get(r["reason"], 0) + 1
        n_candidates = len(episodes)
        sizes = [g["n_ego"] + g["n_umi"] for g in group_rows]
        summary: dict[str, Any] = {
            "n_pairs": len(pair_rows),
            "n_samples": n_samples,
            "n_candidate_episodes": n_candidates,
            "n_groups": len(group_rows),
            "group_size_max": max(sizes, default=0),
            "group_size_mean": float(np.mean(sizes)) if sizes else 0.0,
            "threshold": cfg.threshold,
            "null_cost_median": None if null is None else null.cost_median,
            "null_cost_spread": None if null is None else null.cost_spread,
            "null_score_mean": None if null is None else null.score_mean,
            "null_score_std": None if null is None else null.score_std,
            "null_cost_z_mean": None if null is None else null.cost_z_mean,
            "null_cost_z_std": None if null is None else null.cost_z_std,
            "null_margin_z_mean": None if null is None else null.margin_z_mean,
            "null_margin_z_std": None if null is None else null.margin_z_std,
            "null_source": null_source,
            "null_accepted_fraction": None if null is None else null.accepted_fraction(cfg.threshold),
            "rejected": reasons,
            "rejected_fraction": {k: v / max(1, n_candidates) for k, v in reasons.items()},
            "pairs_table": str(out / "pairs.parquet"),
            "paired_dataset": str(out / PAIRED_DATASET_DIR),
        }
        summary["confidence_histogram_png"] = plot_confidence_histogram(
            out / "plots/confidence_hist.png", confidences, cfg.threshold
        )
        if first_alignment is not None:
            summary["alignment_png"] = plot_alignment(out / "plots/alignment.png", *first_alignment)
        if cfg.ground_truth is not None:
            evaluation = evaluate_pairs(cfg, pair_rows, episodes)
            atomic_write_json(out / "evaluation.json", evaluation)
            summary.update({f"eval_{k}": v for k, v in evaluation.items() if not isinstance(v, (dict, list))})
        return summary


PAIR_COLUMNS = [
    "pair_id",
    "group",
    "ego_episode_index",
    "ego_episode_id",
    "umi_episode_index",
    "umi_episode_id",
    "cost",
    "margin",
    "cost_z",
    "margin_z",
    "score",
    "confidence",
    "ego_fps",
    "umi_fps",
    "grid_hz",
    "path_ego_step",
    "path_umi_step",
    "path_ego_frame",
    "path_umi_frame",
]


def _jsonl(record: dict[str, Any]) -> str:
    return json.dumps(record, sort_keys=True, default=_json_default) + "\n"


def write_parquet(path: Path, frame) -> None:
    """Atomically write a pandas frame as parquet."""
    with atomic_path(path) as tmp:
        frame.to_parquet(tmp, index=False)


def warp_function(e_seq: Sequence, u_seq: Sequence, path: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """Ego time (s) -> aligned UMI time (s): mean UMI time matched to each ego step, interpolated."""
    steps = np.arange(len(e_seq.times))
    sums = np.bincount(path[:, 0], weights=u_seq.times[path[:, 1]], minlength=len(steps))
    counts = np.bincount(path[:, 0], minlength=len(steps))
    umi_t = sums / np.maximum(counts, 1)
    return lambda t: np.interp(t, e_seq.times, umi_t)


def aligned_samples(
    pair_id: int,
    e_rec,
    u_rec,
    e_seq: Sequence,
    u_seq: Sequence,
    path: np.ndarray,
    delta_s: float,
    stride_s: float,
    confidence: float,
) -> list[dict[str, Any]]:
    """The D_EH^P samples of one pair: ego (t, t+delta) and the aligned UMI (w(t), w(t+delta)).

    Anchors are every ``stride_s`` along the ego clip while ``t + delta_s`` stays inside it. A
    sample whose aligned UMI interval collapses onto one cached frame carries no motion, so it is
    skipped.
    """
    warp = warp_function(e_seq, u_seq, path)
    t0, t_end = e_seq.times[0], e_seq.times[-1]
    anchors = np.arange(t0, t_end - delta_s + 1e-9, stride_s)
    if len(anchors) == 0:
        return []
    u0, u1 = warp(anchors), warp(anchors + delta_s)
    ego_a, ego_b = e_seq.frame_at(anchors), e_seq.frame_at(anchors + delta_s)
    umi_a, umi_b = u_seq.frame_at(u0), u_seq.frame_at(u1)
    rows = []
    for k in range(len(anchors)):
        if umi_b[k] <= umi_a[k] or ego_b[k] <= ego_a[k]:
            continue
        rows.append(
            {
                "pair_id": pair_id,
                "ego_episode_index": int(e_rec["episode_index"]),
                "ego_frame_t": int(ego_a[k]),
                "ego_frame_t_delta": int(ego_b[k]),
                "umi_episode_index": int(u_rec["episode_index"]),
                "umi_frame_t": int(umi_a[k]),
                "umi_frame_t_delta": int(umi_b[k]),
                "ego_time_s": float(anchors[k]),
                "umi_time_s": float(u0[k]),
                "umi_delta_s": float(u1[k] - u0[k]),
                "confidence": float(confidence),
            }
        )
    return rows
