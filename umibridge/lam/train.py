"""Stage 1 trainer: the action-anchored LAM from cached feature shards (one file, top to bottom).

config -> data (feature store, pose table, masks, pairs, mixture sampler) -> model -> loop
(AdamW, warmup + cosine, gradient clipping, bf16 autocast on CUDA) -> checkpoints.

Single process on CPU (``umibridge train-lam``) or several through ``torchrun`` (DDP; gloo on CPU,
NCCL on CUDA): each rank draws its own disjoint slice of every global batch, gradients are averaged
by DDP, so N ranks with batch B follow the same loss curve as one process with batch N·B.
Checkpoints (``out/checkpoints/step_XXXXXXX/``) hold the model as safetensors, the optimizer
tensors and torch RNG as safetensors, and everything else (config, scheduler, sampler cursors,
feature-store fingerprint, the open logging window) as JSON; ``--resume`` continues bit-for-bit on
CPU, weights and logged metrics alike. The run ends with the held-out action errors of
:func:`umibridge.lam.evaluate.held_out_actions` (``eval-lam``'s wrist, gripper, head and mean-action
columns) and a loss-curve PNG.

Guards (:mod:`umibridge.lam.checkpoint`): an ``out`` holding a run is refused without ``--resume`` or
``--overwrite``; ``--resume`` reads the newest checkpoint that loads and refuses changed settings; the
feature store must be the one extracted from ``--datasets``; NaN or Inf in the features, a checkpoint
or any update's loss or gradient stops the run with an error naming where.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import save_file
from tqdm import tqdm

from umibridge.executors import output_lock, output_lock_path
from umibridge.features.store import FeatureStore
from umibridge.filtering.activity_masks import ActivityMasks
from umibridge.io import append_jsonl, atomic_path, atomic_write_json, atomic_write_text, read_json, read_jsonl
from umibridge.lam.checkpoint import (
    CHECKPOINTS,
    LAM_FILES,
    LATEST,
    ConfigChangedError,
    NonFiniteError,
    check_fingerprint,
    check_finite_features,
    check_run_folder,
    clear_run,
    config_changes,
    latest_checkpoint,
    load_weights,
    refuse_changes,
    resume_checkpoint,
)
from umibridge.lam.config_lam import RESUMABLE, LamTrainConfig
from umibridge.lam.evaluate import SPLIT_FILE, held_out_actions, run_split
from umibridge.lam.losses import LossWeights, carries_terms
from umibridge.lam.model import LamModelConfig, LatentActionModel, parameter_count
from umibridge.lam.sampling import UMI_CAMERAS, Batch, MixtureSampler, PoseTable, SamplerConfig
from umibridge.pairing.paired_dataset import read_paired_dataset
from umibridge.plotting import loss_figure_title, pyplot, readable_loss_name, save_png

NOT_LOSSES = {"step", "lr", "grad_norm", "seconds"}  # metrics.jsonl fields that are not loss terms
RUN_ARTIFACTS = ("summary.json", "metrics.jsonl", CHECKPOINTS, "config.json", SPLIT_FILE, "plots", "eval",
                 "tensorboard", "wandb")
"""What ``--overwrite`` deletes of an old run (``cache/``, derived from the datasets and checked, stays)."""


# ----------------------------------------------------------------------------- data
@dataclasses.dataclass
class Data:
    """Everything the loop and the held-out check read: the inputs, the split and the training sampler."""

    store: FeatureStore
    poses: PoseTable
    masks: ActivityMasks
    split: dict[str, Any]
    train: MixtureSampler


def build_data(cfg: LamTrainConfig, rank: int = 0, world_size: int = 1) -> Data:
    """Open and check the inputs and build the samplers of this rank (docs/lam.md, "Sampler").

    Raises:
        DatasetMismatchError: the store's UMI features were extracted from another dataset than ``datasets``'.
        NonFiniteError: a feature row the run reads holds NaN or Inf.
    """
    # A hub pull fetches only the shards of the two datasets Stage 1 reads.
    store = FeatureStore.open(cfg.features, allow_patterns=[f"{cfg.umi_dataset}/*", f"{cfg.ego_dataset}/*"])
    pose_args = (Path(cfg.datasets) / cfg.umi_dataset, Path(cfg.out) / "cache")
    if rank == 0:  # one rank checks the inputs and builds the pose table; the others map it once it is there
        # The actions come from the dataset's poses, the features from the store: both must be the same
        # episodes (features of another world trained to rc 0 on wrong actions).
        store.check_dataset(cfg.umi_dataset, pose_args[0], UMI_CAMERAS, memo_dir=pose_args[1])
        for dataset, cameras in ((cfg.umi_dataset, UMI_CAMERAS), (cfg.ego_dataset, ("head",))):
            check_finite_features(store, dataset, cameras, "pooled")
        PoseTable.open(*pose_args)
    if world_size > 1:
        torch.distributed.barrier()
    poses = PoseTable.open(*pose_args)
    masks = ActivityMasks(cfg.filter)
    paired = read_paired_dataset(cfg.pairs) if cfg.pairs is not None else None
    # Every variant draws the same mixture (equal budgets): a variant without L_EH keeps the paired steps and
    # skips their update (run()), so it sees the same UMI and ego batches in the same order as `full`.
    scfg = SamplerConfig(delta_s=cfg.delta_s, horizon=cfg.horizon, batch_size=cfg.batch_size,
                         weights=tuple(cfg.weights), align_start=cfg.align_start, seed=cfg.seed)
    split = run_split(cfg, store)
    train = MixtureSampler(store=store, cfg=scfg, umi_dataset=cfg.umi_dataset, ego_dataset=cfg.ego_dataset,
                           poses=poses, masks=masks, paired=paired, umi_episodes=split["train"], rank=rank,
                           world_size=world_size)
    return Data(store, poses, masks, split, train)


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
                    cfg: LamTrainConfig, fingerprint: str, window: dict[str, list[float]] | None = None,
                    seconds: float = 0.0) -> Path:
    """Write ``out/checkpoints/step_XXXXXXX`` atomically, then point ``latest.json`` at it.

    ``window`` (the per-update values of the logging window still open) and ``seconds`` (training time
    so far) let a resumed run log exactly the records of an uninterrupted one.
    """
    root = out / CHECKPOINTS
    path = root / f"step_{step:07d}"
    opt = optimizer.state_dict()
    tensors = {f"state.{i}.{k}": v.detach().cpu().contiguous() for i, s in opt["state"].items()
               for k, v in s.items()}
    tensors["rng.torch"] = torch.get_rng_state()
    sched = {k: v for k, v in scheduler.state_dict().items() if k != "lr_lambdas"}
    state = {"step": step, "config": _config_json(cfg), "model_config": model.config_dict(),
             "feature_store_fingerprint": fingerprint, "sampler": sampler.state_dict(), "scheduler": sched,
             "optimizer_param_groups": opt["param_groups"], "log_window": window or {}, "seconds": seconds}
    with atomic_path(path) as tmp:
        tmp.mkdir(parents=True)
        save_file({k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()},
                  str(tmp / "model.safetensors"))
        save_file(tensors, str(tmp / "optimizer.safetensors"))
        atomic_write_json(tmp / "state.json", state)
    atomic_write_json(root / LATEST, {"step": step, "path": path.name})
    return path


@dataclasses.dataclass
class Resume:
    """The checkpoint a ``--resume`` continues from (chosen and checked before any input is read)."""

    folder: Path
    state: dict[str, Any]
    changed: dict[str, list[Any]]  # the RESUMABLE fields this run changes: field -> [saved, now]
    skipped: list[str]  # newer checkpoints that do not load, and why


def prepare_out(cfg: LamTrainConfig, out: Path, rank: int = 0, world: int = 1) -> Resume | None:
    """Refuse an ``out`` that holds a run (or clear it with ``overwrite``), or pick the checkpoint to resume.

    Runs before anything is written: a refusal leaves ``out`` untouched.

    Raises:
        RunExists: ``out`` holds a run and neither ``resume`` nor ``overwrite`` is set.
        CheckpointError: ``resume`` and no checkpoint loads.
        ConfigChangedError: ``resume`` with settings other than the checkpoint's (except ``RESUMABLE``).
    """
    held = check_run_folder(out, cfg.resume, cfg.overwrite)
    resume = None
    if cfg.resume:
        folder, skipped = resume_checkpoint(out / CHECKPOINTS, LAM_FILES, "train-lam")
        state = read_json(folder / "state.json")
        # A checkpoint from before `feature_l1` existed trained with the mean L1 (its only form then).
        saved = {"feature_l1": "mean", **state.get("config", {})}
        refused, changed = config_changes(saved, json.loads(json.dumps(_config_json(cfg))), RESUMABLE)
        refuse_changes(refused, folder)
        if cfg.steps < int(state["step"]):
            raise ConfigChangedError(f"--steps {cfg.steps} is below the step {state['step']} of {folder}: "
                                     "a resume can only keep or extend the run")
        resume = Resume(folder, state, changed, skipped)
    elif held and rank == 0:
        clear_run(out, RUN_ARTIFACTS)
    if world > 1:
        torch.distributed.barrier()
    return resume


def load_checkpoint(resume: Resume, model, optimizer, scheduler, sampler: MixtureSampler, store: FeatureStore) -> int:
    """Restore everything :func:`save_checkpoint` wrote; returns the step to continue from.

    Raises:
        FeatureStoreMismatchError: the checkpoint's feature store is not the one being read.
        CheckpointError: a file does not load.
        NonFiniteError: its weights or optimizer moments hold NaN or Inf.
    """
    path, state = resume.folder, resume.state
    check_fingerprint(path, state, store)
    model.load_state_dict(load_weights(path / "model.safetensors"))
    tensors = load_weights(path / "optimizer.safetensors")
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


def run(cfg: LamTrainConfig) -> dict[str, Any]:
    """``umibridge train-lam``: train (or resume) Stage 1.

    Writes checkpoints, ``metrics.jsonl``, ``plots/loss_curves.png``, ``split.json`` and ``summary.json``
    under ``cfg.out`` (read a run back with :mod:`umibridge.lam.checkpoint`).

    Returns:
        The report's figures (empty on ranks other than 0): the summary's scalars, ``final_<term>`` for
        each loss term and ``held_out_<figure>`` for the held-out action errors.
    """
    cfg.check_loggers()  # a missing wandb / tensorboard package: a ConfigError naming its extra, before any I/O
    rank, world = _distributed()
    # Two trainers on one --out (e.g. study invocations with overlapping --seeds) would interleave their
    # checkpoints and metrics: the second is refused (OutputLocked) before it reads or writes anything.
    with output_lock(output_lock_path(cfg.out)) if rank == 0 else contextlib.nullcontext():
        return _train(cfg, rank, world)


def _train(cfg: LamTrainConfig, rank: int, world: int) -> dict[str, Any]:
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    out, device = Path(cfg.out), _device(cfg)
    resume = prepare_out(cfg, out, rank, world)
    data = build_data(cfg, rank, world)
    fingerprint = data.store.fingerprint()
    model = build_model(cfg, data.store).to(device)
    fit_action_norm(model, data.train)
    # foreach: torch's multi-tensor AdamW, which it picks on CUDA but not on CPU. Not fused (Stage 2's choice,
    # docs/policy.md): fused rounds differently, and docs/lam.md's figures reproduce bit for bit with foreach.
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, foreach=True)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lr_lambda(cfg))
    start = 0 if resume is None else load_checkpoint(resume, model, optimizer, scheduler, data.train, data.store)
    net = model
    if world > 1:  # unused parameters: a batch runs only its source's terms (e.g. no D_U on ego batches)
        net = torch.nn.parallel.DistributedDataParallel(model, find_unused_parameters=True)
    weights = LossWeights(cfg.lambda_p, cfg.lambda_r, cfg.lambda_g, cfg.lambda_hw, cfg.lambda_eh,
                          rotation_loss=cfg.rotation_loss, feature_l1=cfg.feature_l1)
    metrics_path = out / "metrics.jsonl"
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        _truncate_metrics(metrics_path, start)
        atomic_write_json(out / "config.json", _config_json(cfg))
        atomic_write_json(out / SPLIT_FILE, data.split)  # the trainer's split, which eval-lam checks and reuses
    loggers = _optional_loggers(cfg, out) if rank == 0 else []
    # The logging window still open at the checkpoint: without it a resumed run's next record averaged only
    # the updates since the resume (step 50 `total` 4.561 uninterrupted, 5.738 resumed).
    window: dict[str, list[float]] = {} if resume is None else {k: list(v) for k, v in
                                                                 resume.state.get("log_window", {}).items()}
    last: dict[str, float] = {}
    skipped = 0  # updates skipped this run: batches none of the variant's terms reads (paired without L_EH)
    before = 0.0 if resume is None else float(resume.state.get("seconds", 0.0))  # training seconds so far
    t0 = time.perf_counter()
    end = cfg.steps if cfg.stop_at is None else min(cfg.steps, cfg.stop_at)
    bar = tqdm(range(start, end), initial=start, total=cfg.steps, desc="train-lam",
               disable=not cfg.progress or rank != 0, dynamic_ncols=True)
    for step in bar:
        if not carries_terms(cfg.variant, data.train.source_at(data.train.step)):
            # Equal budgets: the batch is skipped, not replaced (no term of this variant reads it); the schedule
            # still counts the step, so the lr at every step is the same in every variant.
            data.train.advance()
            with warnings.catch_warnings():  # a run whose first batch is skipped: "scheduler before optimizer"
                warnings.simplefilter("ignore", UserWarning)
                scheduler.step()
            skipped += 1
            done = step + 1
            if done % cfg.log_every == 0 or done == cfg.steps:
                window = _log(metrics_path if rank == 0 else None, loggers, done, scheduler, 0.0, before, t0, window)
            if rank == 0 and (done % cfg.checkpoint_every == 0 or done == end):
                save_checkpoint(out, done, model, optimizer, scheduler, data.train, cfg, fingerprint, window,
                                before + time.perf_counter() - t0)
            continue
        batch = to_torch(next(data.train), device)
        with torch.autocast("cuda", dtype=torch.bfloat16, enabled=device.type == "cuda"):
            terms = net(**batch, variant=cfg.variant, weights=weights)
        optimizer.zero_grad(set_to_none=True)
        if not terms["total"].requires_grad:  # a batch none of the variant's terms reads: nothing to learn
            raise RuntimeError(f"variant {cfg.variant!r} has no term for a {batch['source']!r} batch")
        terms["total"].backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        values = _reduce_mean({k: float(v.detach()) for k, v in terms.items()}, world)  # the same on every rank
        done = step + 1
        _check_update(done, batch["source"], values, float(grad_norm), out)  # before the step: no NaN is saved
        optimizer.step()
        scheduler.step()
        for k, v in values.items():
            window.setdefault(k, []).append(v)
        window.setdefault(f"total_{batch['source']}", []).append(values["total"])
        last.update(values)
        bar.set_postfix({k: f"{v:.3f}" for k, v in values.items()}, refresh=False)
        # Records fall on the schedule's grid only (not at a --stop_at): a sliced run logs what one piece does.
        if done % cfg.log_every == 0 or done == cfg.steps:
            window = _log(metrics_path if rank == 0 else None, loggers, done, scheduler, float(grad_norm), before,
                          t0, window)
        if rank == 0 and (done % cfg.checkpoint_every == 0 or done == end):
            save_checkpoint(out, done, model, optimizer, scheduler, data.train, cfg, fingerprint, window,
                            before + time.perf_counter() - t0)
    seconds = time.perf_counter() - t0
    figures: dict[str, Any] = {}
    if rank == 0:
        summary = _summarise(cfg, model, data, out, start, end, seconds, last, device, resume, skipped)
        figures = _report_figures(summary)
    if world > 1:
        torch.distributed.barrier()
    return figures


def _log(metrics_path: Path | None, loggers: list, done: int, scheduler, grad_norm: float, before: float, t0: float,
         window: dict[str, list[float]]) -> dict[str, list[float]]:
    """Write the record of the logging window ending at update ``done``; returns the next, empty window.

    Rank 0 passes ``metrics_path`` (the others None). ``grad_norm`` is the last update's (0.0 when it was skipped).
    """
    record = {"step": done, "lr": scheduler.get_last_lr()[0], "grad_norm": grad_norm,
              "seconds": round(before + time.perf_counter() - t0, 3),
              **{k: float(np.mean(v)) for k, v in window.items()}}
    if metrics_path is not None:
        append_jsonl(metrics_path, record)
        for log in loggers:
            log(record)
    return {}


def _check_update(done: int, source: str, values: dict[str, float], grad_norm: float, out: Path) -> None:
    """Stop at the first update whose loss terms or gradient norm are not finite.

    Raises:
        NonFiniteError: naming the update, the batch source and the terms.
    """
    bad = {k: v for k, v in values.items() if not math.isfinite(v)}
    if not math.isfinite(grad_norm):
        bad["grad_norm"] = grad_norm
    if bad:
        listed = ", ".join(f"{k}={v}" for k, v in bad.items())
        raise NonFiniteError(f"train-lam update {done} ({source} batch): {listed}; nothing of it was saved, "
                             f"the checkpoints under {out / CHECKPOINTS} predate it "
                             "(check the inputs or lower --lr)")


def _truncate_metrics(path: Path, step: int) -> None:
    """On resume, drop records past the checkpoint (they will be written again); atomic, so a kill keeps them."""
    if path.exists():
        keep = [r for r in read_jsonl(path) if r["step"] <= step]
        atomic_write_text(path, "".join(json.dumps(r, sort_keys=True) + "\n" for r in keep))


def _optional_loggers(cfg: LamTrainConfig, out: Path) -> list:
    # Imported only when asked for: neither logger is a dependency of the package (both off by default; the
    # `wandb` and `tensorboard` extras install them, and run() checks they are importable before it starts).
    loggers = []
    if cfg.wandb:
        import wandb

        run = wandb.init(project="umibridge-lam", config=_config_json(cfg), dir=str(out))
        loggers.append(lambda r: run.log(r, step=r["step"]))
    if cfg.tensorboard:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(out / "tensorboard"))

        def log_tensorboard(record: dict[str, float]) -> None:
            for k, v in record.items():
                if k != "step":
                    writer.add_scalar(k, v, record["step"])
            # Flushed per record, like metrics.jsonl: the writer is never closed, and its own 120 s flush lost
            # every scalar of a shorter run (and the tail of a longer or killed one).
            writer.flush()

        loggers.append(log_tensorboard)
    return loggers


def _summarise(cfg, model, data: Data, out: Path, start: int, end: int, seconds: float, last: dict[str, float],
               device: torch.device, resume: Resume | None, skipped: int = 0) -> dict[str, Any]:
    records = read_jsonl(out / "metrics.jsonl")
    final = {k: round(v, 5) for k, v in records[-1].items() if k not in NOT_LOSSES} if records else last
    summary: dict[str, Any] = {
        "variant": cfg.variant, "preset": cfg.preset, "steps": end, "steps_this_run": end - start,
        "seconds": round(seconds, 2), "steps_per_s": round((end - start) / max(seconds, 1e-9), 3),
        "batch_size": cfg.batch_size, "parameters": parameter_count(model)["total"],
        # steps whose batch carries no term of the variant (paired batches without L_EH): drawn, not trained on
        "skipped_this_run": skipped,
        "final_loss": final,  # means over the last logging window (a single update sees one source only)
        "loss_png": plot_loss_curves(records, out / "plots/loss_curves.png", cfg.variant),
        "checkpoint": str(latest_checkpoint(out)),
    }
    if resume is not None:  # what this run continued from and the settings it changed (RESUMABLE ones)
        summary["resumed"] = {"from_step": start, "checkpoint": str(resume.folder), "changed": resume.changed,
                              "skipped": resume.skipped}
    if data.split["held_out"]:
        summary["held_out"] = held_out_actions(model.eval(), cfg, data.store, data.poses, data.masks, data.split,
                                               device)
    atomic_write_json(out / "summary.json", summary)
    return summary


def _report_figures(summary: dict[str, Any]) -> dict[str, Any]:
    """The summary flattened for the report: ``final_<term>`` and ``held_out_<figure>`` (lists left out)."""
    figures = {k: v for k, v in summary.items() if k not in ("final_loss", "held_out")}
    figures.update({f"final_{k}": v for k, v in summary["final_loss"].items()})
    figures.update({f"held_out_{k}": v for k, v in summary.get("held_out", {}).items() if not isinstance(v, list)})
    return figures


def plot_loss_curves(records: list[dict[str, Any]], path: str | Path, variant: str | None = None) -> str | None:
    """One panel per loss term over the updates (log scale); returns the PNG path (None if no records).

    Panels are titled with the terms' readable names (``umibridge.plotting.readable_loss_name``), the figure with
    the stage, ``variant`` and the last record's update.
    """
    if not records:
        return None
    terms = sorted({k for r in records for k in r if k not in NOT_LOSSES and not k.startswith("total_")})
    plt = pyplot()
    cols = min(4, len(terms))
    rows = -(-len(terms) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.4 * rows), squeeze=False)
    for ax, term in zip(axes.ravel(), terms, strict=False):
        pts = [(r["step"], r[term]) for r in records if term in r and r[term] > 0]
        if pts:
            ax.plot(*zip(*pts, strict=True), color="#4472c4")
            ax.set_yscale("log")
        ax.set_title(readable_loss_name(term), fontsize=9)
        ax.set_xlabel("update", fontsize=8)
    for ax in axes.ravel()[len(terms):]:
        ax.axis("off")
    fig.suptitle(loss_figure_title("Stage 1 (LAM)", variant, records[-1].get("step")), fontsize=10)
    fig.tight_layout()
    return save_png(fig, Path(path))
