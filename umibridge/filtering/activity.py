"""The activity filter stage: per-arm activity masks of every converted dataset.

For every arm (UMI and robot datasets: ``observation.ee_pose``) and every hand (EgoDex:
``observation.hand_pose`` wrists) the score is the mean relative translational displacement over
the LAM interval delta: ``mean_t |p_{t+k} - p_t|`` with ``k = round(delta_s * fps)``. The norm
of the translation of ``inv(T_t) @ T_{t+k}`` equals ``|p_{t+k} - p_t|`` (a rotation keeps
lengths), so positions suffice. EgoDex wrists are given in the moving head camera's frame; by
default they are first moved into the clip's first camera frame with ``observation.camera_pose``
so that head motion does not make a resting hand look active.

An arm whose score is below ``threshold_m`` is excluded (m_{t,k} = 0 for every t of the episode;
docs/method.md, Eq. 9 and 10). The data are read straight from
``<dataset>/data/**/*.parquet`` (no video decode), one parquet file at a time.

Outputs under ``out/``: ``masks.parquet`` and ``masks.json`` (dataset -> episode -> arm -> 0/1),
``exclusions.jsonl`` (one record per excluded arm or unreadable episode, with its reason),
``plots/activity_hist.png``, ``manifest.json`` (the completion record, written last).
:class:`~umibridge.filtering.activity_masks.ActivityMasks` reads the masks back.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow.parquet as pq

from umibridge import __version__
from umibridge.filtering.activity_masks import MASKS_FILE
from umibridge.filtering.config_filter import FilterConfig
from umibridge.filtering.plots import plot_activity_histogram
from umibridge.geometry import ARM_ORDER, rot6d_to_matrix
from umibridge.io import (
    arrow_values,
    atomic_path,
    atomic_write_json,
    atomic_write_text,
    config_hash,
    dataset_folders,
    read_json,
    read_jsonl,
    sha256_file,
)
from umibridge.schema import IDENTITY_PATH

STAGE = "filter"
EE_POSE_KEY = "observation.ee_pose"
HAND_POSE_KEY = "observation.hand_pose"
CAMERA_POSE_KEY = "observation.camera_pose"
POSE9 = 9  # [xyz(3), r6d(6)] per arm, LEFT first (umibridge.schema)

REASON_IDLE = "idle_arm"
REASON_NON_FINITE = "non_finite_pose"
REASON_TOO_SHORT = "too_short"
REASON_NO_POSE = "no_pose_column"


class ActivityInputError(ValueError):
    """A dataset cannot be read by the activity filter (no info.json, no parquet files)."""


def mean_displacement(positions: np.ndarray, lag: int) -> float:
    """``mean_t |p_{t+lag} - p_t|`` of a (T, 3) track."""
    return float(np.linalg.norm(positions[lag:] - positions[:-lag], axis=1).mean())


def arm_positions(pose: np.ndarray, camera_pose: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Per-arm (T, 3) positions from an (T, 18) ``[xyz, r6d]`` x 2 pose block (left first).

    With ``camera_pose`` (T, 9), the positions (camera frame) are mapped into the camera pose's
    reference frame: ``p_ref = R_cam @ p + t_cam``.
    """
    out = {}
    R = None if camera_pose is None else rot6d_to_matrix(camera_pose[:, 3:9].astype(np.float64))
    for k, arm in enumerate(ARM_ORDER):
        p = pose[:, k * POSE9 : k * POSE9 + 3].astype(np.float64)
        if R is not None:
            p = np.einsum("tij,tj->ti", R, p) + camera_pose[:, :3]
        out[arm] = p
    return out


def _dataset_dirs(cfg: FilterConfig) -> list[Path]:
    root = Path(cfg.datasets)
    found = dataset_folders(root) if root.is_dir() else []
    if cfg.include:
        found = [p for p in found if p.name in cfg.include]
        missing = set(cfg.include) - {p.name for p in found}
        if missing:
            raise ActivityInputError(f"datasets not found under {root}: {sorted(missing)}")
    if not found:
        raise ActivityInputError(f"no LeRobot dataset (*/meta/info.json) under {root}")
    return found


def _read_episodes(dataset_dir: Path, columns: list[str]):
    """Yield (episode_index, {column: (T, d) array}) per episode, reading one parquet file at a time."""
    files = sorted((dataset_dir / "data").glob("**/*.parquet"))
    if not files:
        raise ActivityInputError(f"{dataset_dir}/data has no parquet files")
    for f in files:
        table = pq.read_table(f, columns=["episode_index", "frame_index", *columns])
        episode = table.column("episode_index").to_numpy()
        order = np.lexsort((table.column("frame_index").to_numpy(), episode))
        arrays = {c: arrow_values(table.column(c)).reshape(table.num_rows, -1) for c in columns}
        episode = episode[order]
        for ep in np.unique(episode):
            rows = order[episode == ep]
            yield int(ep), {c: a[rows] for c, a in arrays.items()}


def filter_dataset(dataset_dir: Path, cfg: FilterConfig) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Score every arm of every episode of one dataset.

    Returns:
        (mask rows, exclusion records). A mask row: ``dataset, episode_index, arm, kind
        (arm|hand), mean_displacement_m, active``.
    """
    info = read_json(dataset_dir / "meta/info.json")
    fps = float(info["fps"])
    lag = max(1, int(round(cfg.delta_s * fps)))
    first = next(iter(sorted((dataset_dir / "data").glob("**/*.parquet"))), None)
    names = set(pq.read_schema(first).names) if first else set()
    name = dataset_dir.name
    if EE_POSE_KEY in names:
        kind, columns = "arm", [EE_POSE_KEY]
    elif HAND_POSE_KEY in names:
        kind, columns = "hand", [HAND_POSE_KEY]
        if cfg.egodex_world_frame and CAMERA_POSE_KEY in names:
            columns.append(CAMERA_POSE_KEY)
    else:
        return [], [
            {
                "dataset": name,
                "episode_index": None,
                "arm": None,
                "reason": REASON_NO_POSE,
                "detail": f"neither {EE_POSE_KEY} nor {HAND_POSE_KEY} in the parquet schema",
            }
        ]
    masks, exclusions = [], []
    for ep, data in _read_episodes(dataset_dir, columns):
        base = {"dataset": name, "episode_index": ep}
        pose = data[columns[0]]
        if len(pose) <= lag:
            for arm in ARM_ORDER:
                masks.append({**base, "arm": arm, "kind": kind, "mean_displacement_m": None, "active": False})
                exclusions.append(
                    {
                        **base,
                        "arm": arm,
                        "reason": REASON_TOO_SHORT,
                        "detail": f"{len(pose)} frames <= delta of {lag} frames",
                    }
                )
            continue
        positions = arm_positions(pose, data.get(CAMERA_POSE_KEY))
        for arm, p in positions.items():
            if not np.isfinite(p).all():
                masks.append({**base, "arm": arm, "kind": kind, "mean_displacement_m": None, "active": False})
                exclusions.append({**base, "arm": arm, "reason": REASON_NON_FINITE, "detail": "NaN/Inf in the pose"})
                continue
            score = mean_displacement(p, lag)
            active = score >= cfg.threshold_m
            masks.append({**base, "arm": arm, "kind": kind, "mean_displacement_m": score, "active": active})
            if not active:
                exclusions.append(
                    {
                        **base,
                        "arm": arm,
                        "reason": REASON_IDLE,
                        "detail": f"mean displacement {score:.4g} m over {cfg.delta_s:g} s < {cfg.threshold_m:g} m",
                    }
                )
    return masks, exclusions


def _evaluate(cfg: FilterConfig, masks: list[dict[str, Any]]) -> dict[str, Any]:
    """Idle arms excluded / active arms kept, against ``index.json``'s ``idle_arms``."""
    index = read_json(Path(cfg.ground_truth) / "index.json")
    idle = {rec["episode_id"]: set(rec.get("idle_arms") or []) for rec in index}
    ids = {}
    for ds in {m["dataset"] for m in masks}:
        for rec in read_jsonl(Path(cfg.datasets) / ds / IDENTITY_PATH):
            ids[(ds, int(rec["episode_index"]))] = rec.get("episode_id")
    idle_total = idle_excluded = active_total = active_kept = 0
    for m in masks:
        eid = ids.get((m["dataset"], m["episode_index"]))
        if eid not in idle:
            continue
        if m["arm"] in idle[eid]:
            idle_total += 1
            idle_excluded += not m["active"]
        else:
            active_total += 1
            active_kept += bool(m["active"])
    return {
        "idle_arms_true": idle_total,
        "idle_excluded_fraction": idle_excluded / idle_total if idle_total else None,
        "active_arms_true": active_total,
        "active_kept_fraction": active_kept / active_total if active_total else None,
    }


def _identity(cfg: FilterConfig, dirs: list[Path]) -> dict[str, Any]:
    inputs = {}
    for d in dirs:
        files = sorted((d / "data").glob("**/*.parquet"))
        inputs[d.name] = {str(f.relative_to(d)): sha256_file(f) for f in files}
    algo = {k: v for k, v in dataclasses.asdict(cfg).items() if k not in ("out", "overwrite")}
    return {"stage": STAGE, "code_version": __version__, "config_hash": config_hash(algo), "inputs": inputs}


def run(cfg: FilterConfig) -> dict[str, Any]:
    """Score every arm of every dataset, write the masks (skipped when the completion manifest matches).

    Returns:
        The figures: arm trajectories scored and excluded (by reason and dataset), the histogram,
        and with ``cfg.ground_truth`` the ``eval_*`` scores against the true idle arms.

    Raises:
        ActivityInputError: a dataset the filter cannot read (or none found).
    """
    out = Path(cfg.out)
    dirs = _dataset_dirs(cfg)
    identity = _identity(cfg, dirs)
    manifest_path = out / "manifest.json"
    if not cfg.overwrite and manifest_path.exists():
        old = read_json(manifest_path)
        if {k: old.get(k) for k in identity} == identity:
            return old["summary"]
    masks, exclusions = [], []
    for d in dirs:
        m, e = filter_dataset(d, cfg)
        masks += m
        exclusions += e
    frame = pd.DataFrame(masks, columns=["dataset", "episode_index", "arm", "kind", "mean_displacement_m", "active"])
    with atomic_path(out / MASKS_FILE) as tmp:
        frame.to_parquet(tmp, index=False)
    nested: dict[str, dict[str, dict[str, int]]] = {}
    for m in masks:
        nested.setdefault(m["dataset"], {}).setdefault(str(m["episode_index"]), {})[m["arm"]] = int(m["active"])
    atomic_write_json(out / "masks.json", nested)
    atomic_write_text(out / "exclusions.jsonl", "".join(json.dumps(e, sort_keys=True) + "\n" for e in exclusions))
    scores = [m["mean_displacement_m"] for m in masks if m["mean_displacement_m"] is not None]
    reasons: dict[str, int] = {}
    for e in exclusions:
        reasons[e["reason"]] = reasons.get(e["reason"], 0) + 1
    summary: dict[str, Any] = {
        "n_arm_trajectories": len(masks),
        "n_excluded": sum(not m["active"] for m in masks),
        "excluded_fraction": sum(not m["active"] for m in masks) / len(masks) if masks else 0.0,
        "excluded_by_reason": reasons,
        "excluded_by_dataset": {
            d.name: sum(1 for m in masks if m["dataset"] == d.name and not m["active"]) for d in dirs
        },
        "threshold_m": cfg.threshold_m,
        "delta_s": cfg.delta_s,
        "masks": str(out / MASKS_FILE),
        "activity_histogram_png": plot_activity_histogram(
            out / "plots/activity_hist.png", scores, cfg.threshold_m, cfg.delta_s
        ),
    }
    if cfg.ground_truth is not None:
        summary.update({f"eval_{k}": v for k, v in _evaluate(cfg, masks).items()})
    atomic_write_json(manifest_path, {**identity, "summary": summary})
    return summary

