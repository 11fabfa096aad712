"""Stage 1 trainer: the action-anchored LAM from cached feature shards (one file, top to bottom).

config -> data (feature store, pose table, masks, pairs, mixture sampler) -> model -> loop
(AdamW, warmup + cosine, gradient clipping, bf16 autocast on CUDA) -> checkpoints.

Single process on CPU (``umibridge train-lam``) or several through ``torchrun`` (DDP; gloo on CPU,
NCCL on CUDA): each rank draws its own disjoint slice of every global batch, gradients are averaged
by DDP, so N ranks with batch B follow the same loss curve as one process with batch N·B.
Checkpoints (``out/checkpoints/step_XXXXXXX/``) hold the model as safetensors, the optimizer
tensors and torch RNG as safetensors, and everything else (config, scheduler, sampler cursors,
feature-store fingerprint) as JSON; ``--resume`` continues bit-for-bit on CPU.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from umibridge.features.store import FeatureStore
from umibridge.filtering.activity_masks import ActivityMasks
from umibridge.io import append_jsonl, atomic_path, atomic_write_json, read_json, read_jsonl
from umibridge.lam.config_lam import LamTrainConfig
from umibridge.lam.losses import LossWeights
from umibridge.lam.model import LamModelConfig, LatentActionModel, parameter_count
from umibridge.lam.sampling import Batch, MixtureSampler, PoseTable, SamplerConfig
from umibridge.pairing.paired_dataset import read_paired_dataset

CHECKPOINTS = "checkpoints"
LATEST = "latest.json"


class FeatureStoreMismatchError(RuntimeError):
    """The checkpoint was trained on another feature store (fingerprints differ); refusing to resume."""


class CheckpointError(RuntimeError):
    """``--resume`` found no checkpoint, or a checkpoint written by another config."""


# ----------------------------------------------------------------------------- data
def split_episodes(episodes: list[int], val_fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """(train, held-out) UMI episodes: a seeded shuffle, ``round(val_fraction · E)`` held out (≥ 1 if any)."""
    order = np.random.default_rng([seed, 0xE715]).permutation(sorted(episodes)).tolist()
    n_val = 0 if val_fraction == 0 or len(order) < 2 else max(1, round(val_fraction * len(order)))
    return sorted(order[n_val:]), sorted(order[:n_val])


@dataclasses.dataclass
class Data:
    """Everything the loop reads: the store, the training and held-out samplers."""

    store: FeatureStore
    train: MixtureSampler
    held_out: MixtureSampler | None
    val_episodes: list[int]


def build_data(cfg: LamTrainConfig, rank: int = 0, world_size: int = 1) -> Data:
    """Open the inputs and build the samplers of this rank (docs/lam.md, "Sampler")."""
    # A hub pull fetches only the shards of the two datasets Stage 1 reads.
    store = FeatureStore.open(cfg.features, allow_patterns=[f"{cfg.umi_dataset}/*", f"{cfg.ego_dataset}/*"])
    pose_args = (Path(cfg.datasets) / cfg.umi_dataset, Path(cfg.out) / "cache")
    if rank == 0:  # one rank builds the pose table; the others map it once it is there
        PoseTable.open(*pose_args)
    if world_size > 1:
        torch.distributed.barrier()
    poses = PoseTable.open(*pose_args)
    masks = ActivityMasks(cfg.filter)
    paired = read_paired_dataset(cfg.pairs) if cfg.pairs is not None else None
    weights = list(cfg.weights)
    if cfg.variant in ("dynamics_only", "no_eh"):  # no term reads paired batches: do not draw them
        weights[2] = 0
    scfg = SamplerConfig(delta_s=cfg.delta_s, horizon=cfg.horizon, batch_size=cfg.batch_size,
                         weights=tuple(weights), align_start=cfg.align_start, seed=cfg.seed)
    train_eps, val_eps = split_episodes(store.episodes(cfg.umi_dataset, "head"), cfg.val_fraction, cfg.seed)
    common = {"store": store, "umi_dataset": cfg.umi_dataset, "ego_dataset": cfg.ego_dataset, "poses": poses,
              "masks": masks}
    train = MixtureSampler(cfg=scfg, paired=paired, umi_episodes=train_eps, rank=rank, world_size=world_size,
                           **common)
    held_out = None
    if val_eps:
        held_cfg = dataclasses.replace(scfg, weights=(1, 0, 0), seed=cfg.seed + 1)
        held_out = MixtureSampler(cfg=held_cfg, umi_episodes=val_eps, **common)
    return Data(store, train, held_out, val_eps)


def to_torch(batch: Batch, device: torch.device) -> dict[str, Any]:
    """A sampler batch as the model's keyword arguments."""
    feats = {v: (torch.from_numpy(a).to(device), torch.from_numpy(b).to(device)) for v, (a, b) in
             batch.features.items()}
    actions = None if batch.actions is None else torch.from_numpy(batch.actions).to(device)
    return {"source": batch.source, "features": feats, "actions": actions,
            "arm_mask": torch.from_numpy(batch.arm_mask).to(device)}


# ----------------------------------------------------------------------------- model
def build_model(cfg: LamTrainConfig, store: FeatureStore) -> LatentActionModel:
    """The LAM sized by the preset, its input shape read from the store."""
    n, _, d = store.index["pooled_shape"]
    mcfg = LamModelConfig(feature_dim=d, grid=n, token_grid=cfg.token_grid, width=cfg.width,
                          latent_dim=cfg.latent_dim, idm_layers=cfg.idm_layers, fdm_layers=cfg.fdm_layers,
                          heads=cfg.heads, horizon=cfg.horizon)
    torch.manual_seed(cfg.seed)
    return LatentActionModel(mcfg)


def fit_action_norm(model: LatentActionModel, sampler: MixtureSampler, n: int = 4096) -> None:
    """Fit the dp / g normalisation on training chunks (poses only, a stream of its own)."""
    chunks = sampler.action_sample(n)
    model.action_norm.fit(torch.from_numpy(chunks))


def lr_lambda(cfg: LamTrainConfig):
    """Linear warmup to the peak lr, then cosine to 0 at ``steps``."""
    def f(step: int) -> float:
        if step < cfg.warmup_steps:
            return (step + 1) / cfg.warmup_steps
        progress = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
        return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))
    return f


# ----------------------------------------------------------------------------- checkpoints
def save_checkpoint(out: Path, step: int, model, optimizer, scheduler, sampler: MixtureSampler,
                    cfg: LamTrainConfig, fingerprint: str) -> Path:
    """Write ``out/checkpoints/step_XXXXXXX`` atomically, then point ``latest.json`` at it."""
    from safetensors.torch import save_file

    root = out / CHECKPOINTS
    path = root / f"step_{step:07d}"
    opt = optimizer.state_dict()
    tensors = {f"state.{i}.{k}": v.detach().cpu().contiguous() for i, s in opt["state"].items()
               for k, v in s.items()}
    tensors["rng.torch"] = torch.get_rng_state()
    sched = {k: v for k, v in scheduler.state_dict().items() if k != "lr_lambdas"}
    state = {"step": step, "config": _config_json(cfg), "model_config": model.config_dict(),
             "feature_store_fingerprint": fingerprint, "sampler": sampler.state_dict(), "scheduler": sched,
             "optimizer_param_groups": opt["param_groups"]}
    with atomic_path(path) as tmp:
        tmp.mkdir(parents=True)
        save_file({k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()},
                  str(tmp / "model.safetensors"))
        save_file(tensors, str(tmp / "optimizer.safetensors"))
        atomic_write_json(tmp / "state.json", state)
    atomic_write_json(root / LATEST, {"step": step, "path": path.name})
    return path


def load_checkpoint(out: Path, model, optimizer, scheduler, sampler: MixtureSampler, fingerprint: str) -> int:
    """Restore everything :func:`save_checkpoint` wrote; returns the step to continue from.

    Raises:
        CheckpointError: no ``latest.json`` under ``out/checkpoints``.
        FeatureStoreMismatchError: the checkpoint's feature store is not the one being read.
    """
    from safetensors.torch import load_file

    latest = out / CHECKPOINTS / LATEST
    if not latest.is_file():
        raise CheckpointError(f"--resume: no {latest}")
    path = latest.parent / read_json(latest)["path"]
    state = read_json(path / "state.json")
    if state["feature_store_fingerprint"] != fingerprint:
        raise FeatureStoreMismatchError(
            f"{path} was trained on feature store {state['feature_store_fingerprint'][:12]}, "
            f"this store is {fingerprint[:12]}; use the same cache or start a new --out")
    model.load_state_dict(load_file(str(path / "model.safetensors")))
    tensors = load_file(str(path / "optimizer.safetensors"))
    opt_state: dict[int, dict[str, torch.Tensor]] = {}
    for key, v in tensors.items():
        if key.startswith("state."):
            _, i, name = key.split(".", 2)
            opt_state.setdefault(int(i), {})[name] = v
    optimizer.load_state_dict({"state": opt_state, "param_groups": state["optimizer_param_groups"]})
    scheduler.load_state_dict({**state["scheduler"], "lr_lambdas": [None] * len(optimizer.param_groups)})
    sampler.load_state_dict(state["sampler"])
    torch.set_rng_state(tensors["rng.torch"])
    return int(state["step"])


def _config_json(cfg: LamTrainConfig) -> dict[str, Any]:
    return {k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(cfg).items()}


# ----------------------------------------------------------------------------- loop
def _distributed() -> tuple[int, int]:
    """(rank, world size) from torchrun's environment; initialises the process group when > 1."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    return int(os.environ.get("RANK", "0")), world


def _device(cfg: LamTrainConfig) -> torch.device:
    if cfg.device == "cuda" or (cfg.device == "auto" and torch.cuda.is_available()):
        return torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
    return torch.device("cpu")


def _reduce_mean(values: dict[str, float], world: int) -> dict[str, float]:
    """Mean of each logged term over the ranks (every rank runs the same terms at a step)."""
    if world == 1:
        return values
    keys = sorted(values)
    t = torch.tensor([values[k] for k in keys], dtype=torch.float64)
    torch.distributed.all_reduce(t)
    return {k: float(v) / world for k, v in zip(keys, t.tolist(), strict=True)}


def train(cfg: LamTrainConfig) -> dict[str, Any]:
    """Train (or resume) Stage 1; returns the summary written to ``out/summary.json``."""
    from tqdm import tqdm

    rank, world = _distributed()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    out, device = Path(cfg.out), _device(cfg)
    data = build_data(cfg, rank, world)
    fingerprint = data.store.fingerprint()
    model = build_model(cfg, data.store).to(device)
    fit_action_norm(model, data.train)
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lr_lambda(cfg))
    start = load_checkpoint(out, model, optimizer, scheduler, data.train, fingerprint) if cfg.resume else 0
    net = model
    if world > 1:  # unused parameters: a batch runs only its source's terms (e.g. no D_U on ego batches)
        net = torch.nn.parallel.DistributedDataParallel(model, find_unused_parameters=True)
    weights = LossWeights(cfg.lambda_p, cfg.lambda_r, cfg.lambda_g, cfg.lambda_hw, cfg.lambda_eh)
    metrics_path = out / "metrics.jsonl"
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        _truncate_metrics(metrics_path, start)
        atomic_write_json(out / "config.json", _config_json(cfg))
    loggers = _optional_loggers(cfg, out) if rank == 0 else []
    window: dict[str, list[float]] = {}
    last: dict[str, float] = {}
    t0 = time.perf_counter()
    end = cfg.steps if cfg.stop_at is None else min(cfg.steps, cfg.stop_at)
    bar = tqdm(range(start, end), initial=start, total=cfg.steps, desc="train-lam",
               disable=not cfg.progress or rank != 0, dynamic_ncols=True)
    for step in bar:
        batch = to_torch(next(data.train), device)
        with torch.autocast("cuda", dtype=torch.bfloat16, enabled=device.type == "cuda"):
            terms = net(**batch, variant=cfg.variant, weights=weights)
        optimizer.zero_grad(set_to_none=True)
        if not terms["total"].requires_grad:  # a batch none of the variant's terms reads: nothing to learn
            raise RuntimeError(f"variant {cfg.variant!r} has no term for a {batch['source']!r} batch")
        terms["total"].backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        optimizer.step()
        scheduler.step()
        values = _reduce_mean({k: float(v.detach()) for k, v in terms.items()}, world)
        for k, v in values.items():
            window.setdefault(k, []).append(v)
        window.setdefault(f"total_{batch['source']}", []).append(values["total"])
        last.update(values)
        bar.set_postfix({k: f"{v:.3f}" for k, v in values.items()}, refresh=False)
        done = step + 1
        if done % cfg.log_every == 0 or done == end:
            record = {"step": done, "lr": scheduler.get_last_lr()[0], "grad_norm": float(grad_norm),
                      "seconds": round(time.perf_counter() - t0, 3),
                      **{k: float(np.mean(v)) for k, v in window.items()}}
            window = {}
            if rank == 0:
                append_jsonl(metrics_path, record)
                for log in loggers:
                    log(record)
        if rank == 0 and (done % cfg.checkpoint_every == 0 or done == end):
            save_checkpoint(out, done, model, optimizer, scheduler, data.train, cfg, fingerprint)
    seconds = time.perf_counter() - t0
    summary: dict[str, Any] = {}
    if rank == 0:
        summary = _summarise(cfg, model, data, out, start, end, seconds, last, device)
    if world > 1:
        torch.distributed.barrier()
    return summary


def _truncate_metrics(path: Path, step: int) -> None:
    """On resume, drop records past the checkpoint (they will be written again)."""
    if path.exists():
        keep = [r for r in read_jsonl(path) if r["step"] <= step]
        path.unlink()
        for r in keep:
            append_jsonl(path, r)


def _optional_loggers(cfg: LamTrainConfig, out: Path) -> list:
    loggers = []
    if cfg.wandb:
        import wandb

        run = wandb.init(project="umibridge-lam", config=_config_json(cfg), dir=str(out))
        loggers.append(lambda r: run.log(r, step=r["step"]))
    if cfg.tensorboard:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(out / "tensorboard"))
        loggers.append(lambda r: [writer.add_scalar(k, v, r["step"]) for k, v in r.items() if k != "step"])
    return loggers


def _summarise(cfg, model, data: Data, out: Path, start: int, end: int, seconds: float, last: dict[str, float],
               device: torch.device) -> dict[str, Any]:
    from umibridge.lam.evaluate import held_out_action_error, plot_loss_curves

    records = read_jsonl(out / "metrics.jsonl")
    skip = {"step", "lr", "grad_norm", "seconds"}
    final = {k: round(v, 5) for k, v in records[-1].items() if k not in skip} if records else last
    summary: dict[str, Any] = {
        "variant": cfg.variant, "preset": cfg.preset, "steps": end, "steps_this_run": end - start,
        "seconds": round(seconds, 2), "steps_per_s": round((end - start) / max(seconds, 1e-9), 3),
        "batch_size": cfg.batch_size, "parameters": parameter_count(model)["total"],
        "final_loss": final,  # means over the last logging window (a single update sees one source only)
        "loss_png": plot_loss_curves(records, out / "plots/loss_curves.png"),
        "checkpoint": str(out / CHECKPOINTS / read_json(out / CHECKPOINTS / LATEST)["path"]),
    }
    if data.held_out is not None:
        summary["held_out"] = held_out_action_error(model.eval(), data.held_out, device=device)
        summary["held_out"]["episodes"] = data.val_episodes
    atomic_write_json(out / "summary.json", summary)
    return summary
