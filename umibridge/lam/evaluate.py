"""``umibridge eval-lam``: the paper's Table II for a trained Stage 1 run, on held-out episodes.

Columns (definitions in ``docs/method.md``, "Stage 1 evaluation", and :mod:`umibridge.lam.metrics`):
wrist action RMSE per arm and gripper error per arm (D_U on each wrist's own latent), head action RMSE
per arm (D_U on the head latents), FDM score, head→wrist R@5 (HW) and ego→UMI-head R@5 (EH) with its
Wilson 95 % interval. Every action error is z-scored by the training split's statistics, idle arms
excluded. Beside each action metric: the mean-action and the task + phase baselines (a variant that
does not beat task + phase has learned the script, not the motion). A variant trained without L_U has
no trained D_U; its action columns come from a linear probe fit on its frozen latents over the
training split (the paper's † rows), and every variant gets the probe figures too. A reference row
reads the same actions with a linear probe on the wrist INPUT features (``[f_t, f_{t+Δ} − f_t]`` pooled to
at most 4x4, its ridge chosen by episode-grouped cross-validation on the training split): how much of
what the cache shows linearly the latent carries.

The held-out split is the trainer's own (same seed and fraction), written to ``split.json`` in the
run folder and checked on every later evaluation. ``train-lam`` ends with :func:`held_out_actions`:
the wrist, gripper, head and mean-action columns of this table for the model it just trained.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import torch

from umibridge.config import ConfigError
from umibridge.features.store import FeatureStore
from umibridge.filtering.activity_masks import ActivityMasks
from umibridge.geometry import ARM_ORDER
from umibridge.io import atomic_write_json, atomic_write_text, read_json
from umibridge.lam import metrics as m
from umibridge.lam.checkpoint import load_model
from umibridge.lam.config_eval import BATCH_SIZE, MAX_SAMPLES, PROBE_SAMPLES, LamEvalConfig
from umibridge.lam.config_lam import VARIANTS, LamTrainConfig
from umibridge.lam.losses import WRIST_VIEWS, arm_slot, swap_arm_latent
from umibridge.lam.model import LatentActionModel
from umibridge.lam.sampling import MixtureSampler, PoseTable, SamplerConfig, split_episodes
from umibridge.losses import rot6d_to_matrix
from umibridge.pairing.paired_dataset import PairedDataset, read_paired_dataset
from umibridge.pairing.pairing import read_episode_records
from umibridge.plotting import pyplot, save_png

ARMS = ARM_ORDER  # ("left", "right"), index = arm index; the table prints right first, as the paper
RECALL_KS = range(1, 21)
SPLIT_FILE = "split.json"
FEATURE_PROBE_GRID = 4  # the reference probe's largest token grid (cpu-small's own: the IDM's input)
FEATURE_PROBE_MAX_DIMS = 8192  # coarser pooling above this (ViT-B's 768-d grids: 2x2 -> 6,144 inputs)
FEATURE_PROBE_RIDGES = (1e-3, 1e-2, 1e-1, 1.0, 10.0)  # candidates, chosen by grouped CV on the training split


class SplitMismatchError(RuntimeError):
    """``split.json`` in the run folder disagrees with the split the run's config implies."""


# ----------------------------------------------------------------------------- inputs
def trained_config(cfg: LamEvalConfig) -> LamTrainConfig:
    """The run's training config with this evaluation's input overrides."""
    saved = read_json(cfg.run / "config.json")
    names = {f.name for f in dataclasses.fields(LamTrainConfig)}
    train_cfg = LamTrainConfig(**{k: v for k, v in saved.items() if k in names})
    for name in ("features", "datasets", "pairs", "filter"):
        if getattr(cfg, name) is not None:
            setattr(train_cfg, name, getattr(cfg, name) if name == "features" else Path(getattr(cfg, name)))
    return train_cfg


def run_split(tc: LamTrainConfig, store: FeatureStore) -> dict[str, Any]:
    """The run's UMI split by episode: its seed and ``val_fraction`` pick the held-out episodes."""
    train, held = split_episodes(store.episodes(tc.umi_dataset, "head"), tc.val_fraction, tc.seed)
    return {"dataset": tc.umi_dataset, "train": train, "held_out": held, "seed": tc.seed,
            "val_fraction": tc.val_fraction}


def held_out_split(run: Path, tc: LamTrainConfig, store: FeatureStore) -> dict[str, Any]:
    """The trainer's UMI split, written to ``run/split.json`` when absent and checked when present.

    Raises:
        SplitMismatchError: ``split.json`` holds another split than the run's config gives.
        ConfigError: the split holds no episode out.
    """
    split = run_split(tc, store)
    path = run / SPLIT_FILE
    if path.is_file():
        if read_json(path) != split:
            raise SplitMismatchError(f"{path} does not match the run's config (another seed or store?)")
    else:
        atomic_write_json(path, split)
    if not split["held_out"]:
        raise ConfigError(f"{run}: no held-out UMI episode (val_fraction={tc.val_fraction})")
    return split


def umi_sampler(tc: LamTrainConfig, store: FeatureStore, poses: PoseTable, masks: ActivityMasks, episodes: list[int],
                batch_size: int = BATCH_SIZE, paired: PairedDataset | None = None) -> MixtureSampler:
    """A UMI-only sampler over ``episodes`` (and the paired samples that touch them), read by index."""
    scfg = SamplerConfig(delta_s=tc.delta_s, horizon=tc.horizon, batch_size=batch_size, weights=(1, 0, 0),
                         seed=tc.seed)
    return MixtureSampler(store=store, cfg=scfg, umi_dataset=tc.umi_dataset, ego_dataset=tc.ego_dataset,
                          poses=poses, masks=masks, paired=paired, umi_episodes=episodes)


# ----------------------------------------------------------------------------- encoding
def _spaced(n: int, k: int) -> np.ndarray:
    """Up to ``k`` evenly spaced indices of ``range(n)`` (every index when ``n <= k``)."""
    return np.arange(n) if n <= k else np.unique(np.linspace(0, n - 1, k).round().astype(np.int64))


def feature_probe_grid(grid: int, feature_dim: int, token_grid: int) -> int:
    """Side of the pooled grid the reference feature probe reads.

    The finest divisor of ``grid`` up to ``min(token_grid, FEATURE_PROBE_GRID)`` whose ``2 g² D`` inputs
    fit :data:`FEATURE_PROBE_MAX_DIMS` (1 when none does).
    """
    sides = [g for g in range(min(token_grid, FEATURE_PROBE_GRID), 0, -1) if grid % g == 0]
    return next((g for g in sides if 2 * g * g * feature_dim <= FEATURE_PROBE_MAX_DIMS), 1)


def probe_inputs(f_t: torch.Tensor, f_next: torch.Tensor, grid: int) -> torch.Tensor:
    """``[f_t, f_{t+Δ} − f_t]`` average-pooled to ``grid x grid`` and flattened: ``(B, 2 g² D)``."""
    def pool(f: torch.Tensor) -> torch.Tensor:
        x = f.float().permute(0, 3, 1, 2)
        return torch.nn.functional.avg_pool2d(x, x.shape[-1] // grid).flatten(1)

    now = pool(f_t)
    return torch.cat([now, pool(f_next) - now], 1)


@torch.no_grad()
def encode_umi(model: LatentActionModel, sampler: MixtureSampler, index: np.ndarray, batch_size: int,
               device: torch.device, feature_grid: int | None = None) -> dict[str, np.ndarray]:
    """Latents, decoded chunks (metres / raw r6d), FDM cosines and bookkeeping of UMI samples ``index``.

    With ``feature_grid``, also each wrist view's :func:`probe_inputs` (``x_<view>``), for the reference probe.
    """
    out: dict[str, list[np.ndarray]] = {}

    def put(name: str, value) -> None:
        out.setdefault(name, []).append(value.detach().cpu().numpy() if torch.is_tensor(value) else value)

    for s in range(0, len(index), batch_size):
        idx = index[s : s + batch_size]
        batch = sampler.draw("umi", idx)
        feats = {v: (torch.from_numpy(a).to(device), torch.from_numpy(b).to(device))
                 for v, (a, b) in batch.features.items()}
        h_t, h_n = feats["head"]
        z_head = model.encode(h_t, h_n)
        put("z_head", z_head)
        put("fdm_head", _cosine(model.predict_residual(h_t, z_head, "head"), model.residual_target(h_t, h_n)))
        for arm, view in enumerate(WRIST_VIEWS):
            w_t, w_n = feats[view]
            z_wrist = model.encode(w_t, w_n)[:, arm]
            pred = model.predict_residual(w_t, swap_arm_latent(z_head, arm, z_wrist), "wrist", arm_slot(arm))
            put(f"fdm_{view}", _cosine(pred, model.residual_target(w_t, w_n)))
            put(f"z_{view}", z_wrist)
            if feature_grid is not None:
                put(f"x_{view}", probe_inputs(w_t, w_n, feature_grid))
            put(f"pred_wrist_{arm}", decoded_chunk(model, z_wrist, arm))
            put(f"pred_head_{arm}", decoded_chunk(model, z_head[:, arm], arm))
        _, eps, t = sampler.locate(sampler.umi, idx)
        put("episode", eps)
        put("frame", t)
        put("actions", batch.actions)
        put("mask", batch.arm_mask > 0)
    return {k: np.concatenate(v) for k, v in out.items()}


def umi_targets(sampler: MixtureSampler, index: np.ndarray, batch_size: int) -> dict[str, np.ndarray]:
    """Action chunks and arm masks of UMI samples ``index`` (what the error normalisation is fit on)."""
    actions, mask = [], []
    for s in range(0, len(index), batch_size):
        batch = sampler.draw("umi", index[s : s + batch_size])
        actions.append(batch.actions)
        mask.append(batch.arm_mask > 0)
    return {"actions": np.concatenate(actions), "mask": np.concatenate(mask)}


@torch.no_grad()
def encode_pairs(model: LatentActionModel, sampler: MixtureSampler, batch_size: int,
                 device: torch.device) -> dict[str, np.ndarray]:
    """Ego and UMI-head latents (both arms, flattened) of every paired sample the sampler holds."""
    index = np.arange(sampler.sizes["paired"])
    ego, head = [], []
    for s in range(0, len(index), batch_size):
        batch = sampler.draw("paired", index[s : s + batch_size])
        (e_t, e_n), (u_t, u_n) = ([torch.from_numpy(x).to(device) for x in batch.features[v]] for v in ("ego", "head"))
        ego.append(model.encode(e_t, e_n).flatten(1).cpu().numpy())
        head.append(model.encode(u_t, u_n).flatten(1).cpu().numpy())
    rows = sampler.paired_rows[index]
    arrays = sampler.paired.arrays
    return {"z_ego": np.concatenate(ego) if ego else np.zeros((0, 1)),
            "z_head": np.concatenate(head) if head else np.zeros((0, 1)),
            "umi_episode": arrays["umi_episode_index"][rows], "umi_frame": arrays["umi_frame_t"][rows],
            "pair_id": arrays["pair_id"][rows]}


def decoded_chunk(model: LatentActionModel, z: torch.Tensor, arm: int) -> torch.Tensor:
    """D_U's chunk in metres with its r6d made a rotation (Gram–Schmidt, as L_U reads it).

    L_U only sees the rotation Gram–Schmidt recovers, so the raw 6 numbers' scale is unconstrained;
    comparing them raw would score an arbitrary scale, not the predicted rotation.
    """
    chunk = model.action_norm.denormalize(model.decode_actions(z), arm)
    rows = rot6d_to_matrix(chunk[..., 3:9])[..., :2, :].flatten(-2)
    return torch.cat([chunk[..., :3], rows, chunk[..., 9:]], -1)


def _cosine(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return torch.nn.functional.cosine_similarity(a.flatten(1), b.flatten(1), dim=1, eps=1e-8)


# ----------------------------------------------------------------------------- metrics
def _task_phase(records: dict[int, dict[str, Any]], tasks: list[str], eps: np.ndarray, frames: np.ndarray,
                bins: int) -> np.ndarray:
    task = np.array([tasks.index(records[int(e)]["task"]) for e in eps])
    phase = np.array([f / max(records[int(e)]["n_frames"] - 1, 1) for e, f in zip(eps, frames, strict=True)])
    return m.task_phase_features(task, phase, len(tasks), bins)


def arm_normalizer(train: dict[str, np.ndarray], arm: int) -> m.ErrorNormalizer:
    """The error normalisation of one arm, fit on its active training-split chunks (the same for every variant)."""
    return m.ErrorNormalizer.fit(train["actions"][train["mask"][:, arm], arm])


def decoder_errors(train: dict[str, np.ndarray], held: dict[str, np.ndarray]) -> dict[str, dict[str, Any]]:
    """Per arm: D_U's errors from the wrist and the head latents, and the mean-action baseline.

    Args:
        train: :func:`umi_targets` (or :func:`encode_umi`) of training-split samples.
        held: :func:`encode_umi` of held-out samples.
    """
    out: dict[str, dict[str, Any]] = {}
    for arm, name in enumerate(ARMS):
        norm = arm_normalizer(train, arm)
        true, active = norm(held["actions"][:, arm]), held["mask"][:, arm]
        out[name] = {"wrist": m.arm_errors(norm(held[f"pred_wrist_{arm}"]), true, active),
                     "head": m.arm_errors(norm(held[f"pred_head_{arm}"]), true, active),
                     "mean_action": m.mean_action_rmse(true, active)}
    return out


def action_columns(train: dict[str, np.ndarray], held: dict[str, np.ndarray], trained_decoder: bool,
                   baseline_x: tuple[np.ndarray, np.ndarray], ridge: float) -> dict[str, Any]:
    """Per arm: D_U and probe errors from the wrist and the head latents, and both baselines."""
    decoded = decoder_errors(train, held)
    out: dict[str, Any] = {}
    for arm, name in enumerate(ARMS):
        view = WRIST_VIEWS[arm]
        t_active = train["mask"][:, arm]
        norm = arm_normalizer(train, arm)
        true = norm(held["actions"][:, arm])
        active = held["mask"][:, arm]
        shape = true.shape
        target_train = norm(train["actions"][t_active, arm]).reshape(int(t_active.sum()), -1)

        def probe(x_train: np.ndarray, x_held: np.ndarray, penalty: float = ridge, t_active=t_active,
                  target_train=target_train, shape=shape) -> np.ndarray:
            return m.apply_linear_probe(m.fit_linear_probe(x_train[t_active], target_train, penalty),
                                        x_held).reshape(shape)

        arm_out: dict[str, Any] = {
            "wrist_decoder": decoded[name]["wrist"],
            "head_decoder": decoded[name]["head"],
            "wrist_probe": m.arm_errors(probe(train[f"z_{view}"], held[f"z_{view}"]), true, active),
            "head_probe": m.arm_errors(probe(train["z_head"][:, arm], held["z_head"][:, arm]), true, active),
            "mean_action": decoded[name]["mean_action"],
            "task_phase": m.arm_errors(probe(*baseline_x), true, active),
        }
        if f"x_{view}" in train:  # the reference: a linear probe on the wrist's input features
            x_train, x_held = train[f"x_{view}"], held[f"x_{view}"]
            chosen = m.select_ridge(x_train[t_active], target_train, train["episode"][t_active], FEATURE_PROBE_RIDGES)
            pred = probe(x_train, x_held, chosen)
            arm_out["wrist_feature_probe"] = {**m.arm_errors(pred, true, active), "ridge": chosen}
        source = "decoder" if trained_decoder else "probe"
        arm_out["wrist"], arm_out["head"] = arm_out[f"wrist_{source}"], arm_out[f"head_{source}"]
        arm_out["source"] = source
        out[name] = arm_out
    return out


def hw_retrieval(held: dict[str, np.ndarray], tolerance: int) -> dict[str, Any]:
    """Head latent of an arm → the same instant's wrist latent of that arm, over active samples.

    Pool: every evaluated held-out instant where the arm is active; a hit is the query's episode within
    ``tolerance`` frames.
    """
    out: dict[str, Any] = {}
    for arm, name in enumerate(ARMS):
        keep = held["mask"][:, arm]
        ep, t = held["episode"][keep], held["frame"][keep]
        if not keep.any():
            out[name] = {"pool": 0}
            continue
        ranks = m.hit_ranks(held["z_head"][keep, arm], held[f"z_{WRIST_VIEWS[arm]}"][keep], ep, t, ep, t, tolerance)
        hits = np.array([((ep == e) & (np.abs(t - ti) <= tolerance)).sum() for e, ti in zip(ep, t, strict=True)])
        out[name] = {"pool": int(keep.sum()), "recall": _str_keys(m.recall_curve(ranks, RECALL_KS)),
                     "chance": {str(k): m.chance_recall_at_k(len(ep), hits, k) for k in (1, 5, 10)}}
        out[name]["r_at_5"] = out[name]["recall"]["5"]
    pools = [out[a]["r_at_5"] for a in ARMS if "r_at_5" in out[a]]
    out["r_at_5"] = float(np.mean(pools)) if pools else float("nan")
    return out


def eh_retrieval(pairs: dict[str, np.ndarray], tolerance: int) -> dict[str, Any]:
    """Ego latent → its DTW-paired UMI-head latent among every held-out pair sample (Wilson 95 % CI)."""
    n = len(pairs["umi_episode"])
    if n == 0:
        return {"pool": 0, "r_at_5": float("nan"), "ci95": [float("nan"), float("nan")]}
    ep, t = pairs["umi_episode"], pairs["umi_frame"]
    ranks = m.hit_ranks(pairs["z_ego"], pairs["z_head"], ep, t, ep, t, tolerance)
    hits = np.array([((ep == e) & (np.abs(t - ti) <= tolerance)).sum() for e, ti in zip(ep, t, strict=True)])
    r5 = int((ranks <= 5).sum())
    return {"pool": n, "pairs": int(len(np.unique(pairs["pair_id"]))),
            "recall": _str_keys(m.recall_curve(ranks, RECALL_KS)), "r_at_5": r5 / n,
            "ci95": list(m.wilson_interval(r5, n)),
            "chance": {str(k): m.chance_recall_at_k(n, hits, k) for k in (1, 5, 10)}}


def _str_keys(curve: dict[int, float]) -> dict[str, float]:
    return {str(k): v for k, v in curve.items()}  # as JSON stores them, so a re-read result looks the same


# ----------------------------------------------------------------------------- the command
EVAL_FILE = "eval.json"
ACTION_FIGURES = (  # report figure -> (column of the result's per-arm actions, error)
    ("wrist_rmse", "wrist", "pose_rmse"), ("gripper", "wrist", "gripper_rmse"), ("head_rmse", "head", "pose_rmse"),
    ("mean_action_wrist_rmse", "mean_action", "pose_rmse"), ("task_phase_wrist_rmse", "task_phase", "pose_rmse"),
    ("wrist_translation_rmse", "wrist", "translation_rmse"), ("wrist_rotation_rmse", "wrist", "rotation_rmse"),
    ("mean_action_wrist_translation_rmse", "mean_action", "translation_rmse"),
    ("task_phase_wrist_translation_rmse", "task_phase", "translation_rmse"),
    ("feature_probe_wrist_rmse", "wrist_feature_probe", "pose_rmse"),
    ("feature_probe_wrist_rotation_rmse", "wrist_feature_probe", "rotation_rmse"))


def _device(name: str) -> torch.device:
    return torch.device("cuda" if name == "cuda" or (name == "auto" and torch.cuda.is_available()) else "cpu")


@torch.no_grad()
def held_out_actions(model: LatentActionModel, tc: LamTrainConfig, store: FeatureStore, poses: PoseTable,
                     masks: ActivityMasks, split: dict[str, Any], device: torch.device) -> dict[str, Any]:
    """The wrist, gripper and head errors of D_U and the mean-action baseline on the run's held-out episodes.

    Exactly ``eval-lam``'s columns of these (same split, samples and normalisation), for a model in memory;
    what ``train-lam`` reports at the end of a run.

    Args:
        model: the trained model (eval mode).
        tc: its training config.
        store: the run's feature cache.
        poses: its UMI pose table.
        masks: its activity masks.
        split: :func:`run_split` of the run.
        device: where the model lives.

    Returns:
        ``{"episodes", "samples", <figure>_<arm>...}`` (figures as :data:`ACTION_FIGURES`), plus
        ``wrist_rmse`` and ``mean_action_wrist_rmse`` averaged over the arms.
    """
    held_s = umi_sampler(tc, store, poses, masks, split["held_out"])
    train_s = umi_sampler(tc, store, poses, masks, split["train"])
    held = encode_umi(model, held_s, _spaced(held_s.sizes["umi"], MAX_SAMPLES), BATCH_SIZE, device)
    train = umi_targets(train_s, _spaced(train_s.sizes["umi"], PROBE_SAMPLES), BATCH_SIZE)
    out: dict[str, Any] = {"episodes": split["held_out"], "samples": int(len(held["episode"])),
                           **action_figures(decoder_errors(train, held))}
    for name in ("wrist_rmse", "mean_action_wrist_rmse", "wrist_translation_rmse",
                 "mean_action_wrist_translation_rmse"):
        out[name] = round(float(np.nanmean([out[f"{name}_{arm}"] for arm in ARMS])), 4)
    return out


def action_figures(actions: dict[str, dict[str, Any]]) -> dict[str, float]:
    """The per-arm action columns of a result as flat report figures (the columns ``actions`` holds)."""
    return {f"{figure}_{arm}": round(actions[arm][column][error], 4) for arm in ("right", "left")
            for figure, column, error in ACTION_FIGURES if column in actions[arm]}


def _evaluate(cfg: LamEvalConfig) -> dict[str, Any]:
    """Table II of the run's latest checkpoint; writes ``eval.json``, ``table.md`` and ``recall.png``."""
    device = _device(cfg.device)
    tc = trained_config(cfg)
    store = FeatureStore.open(tc.features, allow_patterns=[f"{tc.umi_dataset}/*", f"{tc.ego_dataset}/*"])
    model, state = load_model(cfg.run, store, device)
    split = held_out_split(cfg.run, tc, store)
    poses = PoseTable.open(Path(tc.datasets) / tc.umi_dataset, cfg.run / "cache")
    masks = ActivityMasks(tc.filter)
    paired = read_paired_dataset(tc.pairs) if tc.pairs is not None and Path(tc.pairs).exists() else None
    held_s = umi_sampler(tc, store, poses, masks, split["held_out"], cfg.batch_size, paired)
    train_s = umi_sampler(tc, store, poses, masks, split["train"], cfg.batch_size)
    grid = feature_probe_grid(model.cfg.grid, model.cfg.feature_dim, model.cfg.token_grid)
    held = encode_umi(model, held_s, _spaced(held_s.sizes["umi"], cfg.max_samples), cfg.batch_size, device, grid)
    train = encode_umi(model, train_s, _spaced(train_s.sizes["umi"], cfg.probe_samples), cfg.batch_size, device,
                       grid)
    records = {int(r["episode_index"]): r for r in read_episode_records(Path(tc.datasets), tc.umi_dataset)}
    tasks = sorted({r["task"] for r in records.values()})
    baseline_x = (_task_phase(records, tasks, train["episode"], train["frame"], cfg.phase_bins),
                  _task_phase(records, tasks, held["episode"], held["frame"], cfg.phase_bins))
    fps = store.fps(tc.umi_dataset, "head") * store.stride(tc.umi_dataset, "head")
    tolerance = int(round(cfg.tolerance_s * fps))
    pairs = encode_pairs(model, held_s, cfg.batch_size, device) if paired is not None else {"umi_episode": []}
    result = {
        "variant": tc.variant, "run": str(cfg.run), "step": state["step"], "seed": tc.seed,
        "held_out_episodes": split["held_out"], "samples": int(len(held["episode"])),
        "probe_samples": int(len(train["episode"])), "tolerance_s": cfg.tolerance_s, "tolerance_frames": tolerance,
        "feature_probe": {"grid": grid, "inputs": int(train[f"x_{WRIST_VIEWS[0]}"].shape[1])},
        "actions": action_columns(train, held, VARIANTS[tc.variant][1], baseline_x, cfg.ridge),
        "fdm": {v: float(held[f"fdm_{v}"].mean()) for v in ("head", *WRIST_VIEWS)},
        "hw": hw_retrieval(held, tolerance),
        "eh": eh_retrieval(pairs, tolerance) if paired is not None else {"pool": 0, "r_at_5": float("nan")},
    }
    result["fdm"]["score"] = float(np.mean([result["fdm"][v] for v in ("head", *WRIST_VIEWS)]))
    cfg.out.mkdir(parents=True, exist_ok=True)
    result["recall_png"] = plot_recall(result, cfg.out / "recall.png")
    atomic_write_json(cfg.out / EVAL_FILE, result)
    atomic_write_text(cfg.out / "table.md", table_markdown([result]))
    return result


def run(cfg: LamEvalConfig) -> dict[str, Any]:
    """``umibridge eval-lam``: Table II of the run's latest checkpoint on its held-out episodes.

    Writes ``eval.json`` (the full result, :func:`read_eval`), ``table.md`` and ``recall.png`` under ``cfg.out``.

    Returns:
        Every Table II column per arm, both baselines' wrist errors, the FDM score, HW and EH R@5 with
        their pool sizes and the EH interval, the table as markdown (``table_md``) and the R@k PNG.
    """
    return figures(_evaluate(cfg))


def figures(result: dict[str, Any]) -> dict[str, Any]:
    """The report's flat view of a result: every Table II column, the baselines and the pool sizes."""
    hw, eh = result["hw"], result["eh"]
    out: dict[str, Any] = {"variant": result["variant"], "step": result["step"], "samples": result["samples"],
                           "action_source": result["actions"]["left"]["source"], **action_figures(result["actions"])}
    out.update({"fdm_score": round(result["fdm"]["score"], 4), "hw_r_at_5": round(hw["r_at_5"], 4),
                "hw_pool": [hw[arm].get("pool", 0) for arm in ("left", "right")],
                "eh_r_at_5": round(eh["r_at_5"], 4), "eh_pool": eh.get("pool", 0),
                "eh_ci95": [round(x, 4) for x in eh.get("ci95", [])], "table_md": table_markdown([result]),
                "recall_png": result["recall_png"]})
    return out


def read_eval(folder: str | Path) -> dict[str, Any]:
    """The result an evaluation wrote to ``folder/eval.json`` (``eval-lam``'s ``--out``, default ``RUN/eval``)."""
    return read_json(Path(folder) / EVAL_FILE)


# ----------------------------------------------------------------------------- output
def table_row(r: dict[str, Any]) -> dict[str, str]:
    """One Table II row (right arm first, as the paper) of an evaluation result (:func:`read_eval`)."""
    a = r["actions"]
    mark = "†" if a["left"]["source"] == "probe" else ""

    def pair(key: str, field: str) -> str:
        return " / ".join(f"{a[arm][key][field]:.3f}" for arm in ("right", "left"))

    eh = r["eh"]
    ci = f" [{eh['ci95'][0]:.3f}, {eh['ci95'][1]:.3f}]" if "ci95" in eh and eh.get("pool") else ""
    return {"Variant": f"{r['variant']}{mark}", "Wrist RMSE ↓ (R/L)": pair("wrist", "pose_rmse"),
            "Gripper ↓ (R/L)": pair("wrist", "gripper_rmse"), "Head RMSE ↓ (R/L)": pair("head", "pose_rmse"),
            "FDM ↑": f"{r['fdm']['score']:.3f}", "HW R@5 ↑": f"{r['hw']['r_at_5']:.3f}",
            "EH R@5 ↑ [95% CI]": f"{eh['r_at_5']:.3f}{ci} (n={eh.get('pool', 0)})"}


def table_markdown(results: list[dict[str, Any]]) -> str:
    """Table II in the paper's layout, the variants as rows, then the two baselines of the first result."""
    rows = [table_row(r) for r in results]
    if results:
        a = results[0]["actions"]
        references = [("mean action (baseline)", "mean_action"), ("task + phase (baseline)", "task_phase")]
        if "wrist_feature_probe" in a["right"]:
            references.append(("input-feature probe (reference)", "wrist_feature_probe"))
        for name, key in references:
            rows.append({"Variant": name,
                         "Wrist RMSE ↓ (R/L)": " / ".join(f"{a[s][key]['pose_rmse']:.3f}" for s in ("right", "left")),
                         "Gripper ↓ (R/L)": " / ".join(f"{a[s][key]['gripper_rmse']:.3f}" for s in ("right", "left")),
                         "Head RMSE ↓ (R/L)": "", "FDM ↑": "", "HW R@5 ↑": "", "EH R@5 ↑ [95% CI]": ""})
        hw, eh = results[0]["hw"], results[0]["eh"]
        chance_hw = np.mean([hw[s]["chance"]["5"] for s in ARMS if "chance" in hw[s]])
        rows.append({"Variant": "chance", "Wrist RMSE ↓ (R/L)": "", "Gripper ↓ (R/L)": "", "Head RMSE ↓ (R/L)": "",
                     "FDM ↑": "0.000", "HW R@5 ↑": f"{chance_hw:.3f}",
                     "EH R@5 ↑ [95% CI]": f"{eh.get('chance', {}).get('5', float('nan')):.3f}"})
    head = list(rows[0]) if rows else []
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(row[h] for h in head) + " |" for row in rows]
    notes = ("\nAction errors are z-scored by the training split (1.0 = predicting the mean); † = linear probe on "
             "the frozen latents (no trained D_U); input-feature probe: a linear probe on the wrist's own "
             "pooled [f_t, f_{t+Δ} − f_t] (how much the cache shows linearly). HW pool: held-out instants of "
             "the active arm; EH pool: held-out pair samples (n); hits within the stated time tolerance.\n")
    return "\n".join(lines) + "\n" + notes


def below_chance(data: dict[str, Any]) -> list[int]:
    """The k's (of those chance was computed at) where a retrieval's R@k is at or below a random ranking's."""
    recall, chance = data.get("recall", {}), data.get("chance", {})
    return sorted(int(k) for k in chance if k in recall and recall[k] <= chance[k])


def plot_recall(result: dict[str, Any], path: Path) -> str:
    """R@k for k = 1..20: head→wrist per arm and ego→UMI-head, each with its chance level (a random ranking).

    A view whose R@k is at or below chance at a k where chance was computed (1, 5, 10) is named under the
    plot: in a small pool chance is high (head→wrist, 12 instants: 0.95 at k=5), and such an R@k says nothing.
    """
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8.6, 4.0))
    curves = [(f"head→wrist, {arm} arm", result["hw"].get(arm, {})) for arm in ARMS]
    curves.append(("ego→UMI head", result["eh"]))
    warnings, drew_chance = [], False
    for i, (label, data) in enumerate(curves):
        if not data.get("recall"):
            continue
        color = f"C{i}"
        ks = sorted(int(k) for k in data["recall"])
        ax.plot(ks, [data["recall"][str(k)] for k in ks], marker=".", color=color,
                label=f"{label} (pool n={data['pool']})")
        if data.get("chance"):
            cks = sorted(int(k) for k in data["chance"])
            ax.plot(cks, [data["chance"][str(k)] for k in cks], linestyle=":", marker="x", color=color, alpha=0.8)
            drew_chance = True
        if low := below_chance(data):
            k = 5 if 5 in low else low[0]  # R@5 is the reported figure
            model, chance = data["recall"][str(k)], data["chance"][str(k)]
            warnings.append(f"{label}: at or below chance at k = {', '.join(map(str, low))} "
                            f"(R@{k} {model:.2f} vs chance {chance:.2f}, pool n={data['pool']})")
            ax.annotate(f"chance {chance:.2f} ≥ R@{k} {model:.2f}", (k, chance), xytext=(8, -4),
                        textcoords="offset points", fontsize=7, color=color, va="top")
    if drew_chance:  # one legend entry for every view's chance line (same colour as its curve)
        ax.plot([], [], linestyle=":", marker="x", color="grey", label="chance: random ranking (same colour)")
    ax.set_xlabel("k (top k of the pool)")
    ax.set_ylabel("R@k (match within the top k)")
    ax.set_xticks([1, 5, 10, 15, 20])
    ax.set_ylim(0, 1.02)
    ax.set_xlim(0.5, max(RECALL_KS) + 0.5)
    ax.grid(alpha=0.3)
    tol = result.get("tolerance_s")
    hit = f"a hit: the query's own episode within ±{tol:g} s" if tol is not None else "a hit: the query's own episode"
    ax.set_title(f"Latent retrieval R@k, variant {result['variant']}\n{hit}; ×: chance at k = 1, 5, 10",
                 fontsize=9)
    if ax.lines:
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))  # beside: the curves and notes stay visible
    else:
        ax.text(0.5, 0.5, "no retrieval pool (no active held-out instant or pair)", ha="center",
                transform=ax.transAxes, fontsize=8)
    if warnings:
        ax.text(0.0, -0.2, "⚠ " + "\n⚠ ".join(warnings) + "\n  (a small pool has a high chance level: "
                "such an R@k says nothing about the latents)", transform=ax.transAxes, va="top", fontsize=7,
                color="#b00000")
    fig.tight_layout()
    return save_png(fig, path)
