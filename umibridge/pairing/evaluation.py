"""Pairing quality against the synthetic ground truth (``RAW/ground_truth``, docs/formats/raw_layouts.md).

Never used to pair: only to score the pairs afterwards. Precision/recall count episode pairs by
their ``episode_id``; the frame error compares, at every point of an accepted true pair's warping
path, the aligned UMI time with the true one (``pairs.json``'s per-ego-frame UMI frame, raw rates).
The linear baseline scores the same pairs with no alignment at all: the ego clip stretched
uniformly onto the UMI clip (ego frame i -> UMI time i / (n_ego - 1) x UMI duration), every ego frame.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from umibridge.io import read_json
from umibridge.pairing.config_pairing import PairConfig
from umibridge.pairing.descriptors import PairingInputError


class GroundTruthError(PairingInputError):
    """The ground-truth sidecar is missing or malformed."""


def load_npz_ref(gt_dir: Path, ref: str) -> np.ndarray:
    """Array ``key`` of ``<file>.npz:key`` (relative to the ground-truth folder), safely."""
    file, _, key = ref.rpartition(":")
    path = (gt_dir / file).resolve()
    if gt_dir.resolve() not in path.parents:
        raise GroundTruthError(f"ground-truth reference {ref!r} points outside {gt_dir}")
    with np.load(path, allow_pickle=False) as z:
        if key not in z:
            raise GroundTruthError(f"{path} has no array {key!r}")
        return np.asarray(z[key], dtype=np.float64)


def evaluate_pairs(cfg: PairConfig, pair_rows: list[dict[str, Any]], episodes: list[dict[str, Any]]) -> dict[str, Any]:
    """Precision, recall and warping-path frame error of the accepted pairs.

    Args:
        cfg: the pairing config (``ground_truth`` names the sidecar folder).
        pair_rows: the accepted pairs, as in ``pairs.parquet``.
        episodes: the episode records of both datasets (their ``episodes.jsonl``, already read by
            the caller): which true pairs are present, and each episode's ``n_frames``.

    Returns:
        ``precision``, ``recall``, ``n_true_pairs`` (both episodes present in the datasets),
        ``n_true_accepted``, ``mean_abs_frame_error`` (UMI dataset frames), ``mean_abs_time_error_s``,
        ``linear_baseline_frame_error`` (the uniform stretch on the same pairs).
    """
    gt_dir = Path(cfg.ground_truth)
    pairs_path, index_path = gt_dir / "pairs.json", gt_dir / "index.json"
    if not pairs_path.exists() or not index_path.exists():
        raise GroundTruthError(f"{gt_dir} lacks pairs.json or index.json")
    true_pairs = read_json(pairs_path)
    raw_fps = {rec["episode_id"]: float(rec["fps"]) for rec in read_json(index_path)}
    n_frames = {r.get("episode_id"): int(r["n_frames"]) for r in episodes}  # keys: the episodes present
    truth = {(p["ego"], p["umi"]): p for p in true_pairs if p["ego"] in n_frames and p["umi"] in n_frames}
    accepted = [(r["ego_episode_id"], r["umi_episode_id"]) for r in pair_rows]
    hits = [r for r in pair_rows if (r["ego_episode_id"], r["umi_episode_id"]) in truth]
    time_err, frame_err, linear_err = [], [], []
    for row in hits:
        gt = truth[(row["ego_episode_id"], row["umi_episode_id"])]
        true_umi_raw = load_npz_ref(gt_dir, gt["ego_to_umi_frame"])

        def true_umi_time(ego_t: np.ndarray, row=row, true_umi_raw=true_umi_raw) -> np.ndarray:
            ego_raw_frame = ego_t * raw_fps[row["ego_episode_id"]]
            return np.interp(ego_raw_frame, np.arange(len(true_umi_raw)), true_umi_raw) / raw_fps[row["umi_episode_id"]]

        ego_t = np.asarray(row["path_ego_frame"], dtype=np.float64) / row["ego_fps"]
        umi_t = np.asarray(row["path_umi_frame"], dtype=np.float64) / row["umi_fps"]
        err = np.abs(umi_t - true_umi_time(ego_t))
        time_err.append(float(err.mean()))
        frame_err.append(float(err.mean() * row["umi_fps"]))
        n_ego, n_umi = n_frames[row["ego_episode_id"]], n_frames[row["umi_episode_id"]]
        all_ego_t = np.arange(n_ego) / row["ego_fps"]
        stretched = np.arange(n_ego) / max(n_ego - 1, 1) * (n_umi - 1) / row["umi_fps"]
        linear_err.append(float(np.abs(stretched - true_umi_time(all_ego_t)).mean() * row["umi_fps"]))
    n_hit = len(hits)
    return {
        "precision": n_hit / len(accepted) if accepted else None,
        "recall": n_hit / len(truth) if truth else None,
        "n_true_pairs": len(truth),
        "n_true_accepted": n_hit,
        "mean_abs_frame_error": float(np.mean(frame_err)) if frame_err else None,
        "mean_abs_time_error_s": float(np.mean(time_err)) if time_err else None,
        "linear_baseline_frame_error": float(np.mean(linear_err)) if linear_err else None,
        "per_pair_frame_error": frame_err,
    }
