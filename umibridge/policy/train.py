"""Stage 2 trainer: LAM-regularized post-training of a LeRobot VLA on the UMI + robot mixture.

One file, in order: data, model, checkpoint, loop (the config is :mod:`umibridge.policy.config_policy`).

    L_S2 = L_R + λ_A L_align + λ_D L_policy-dyn       (regularizer.py; λ schedule 3k warm-up, 2k ramp)

* Optimizer: AdamW with the policy's own LeRobot preset (lr, betas, eps, weight decay, grad clip)
  and its scheduler preset; the query head joins the same param groups.
* bf16 autocast on CUDA, float32 on CPU; ``torchrun --nproc_per_node N -m umibridge.cli
  train-policy ...`` runs DDP (each rank draws its own batches; rank 0 writes).
* Checkpoints (``<out>/checkpoints/step_XXXXXX/``): ``model.safetensors`` (policy + head),
  ``optimizer.safetensors`` + ``training_state.json`` (optimizer scalars, scheduler, sampler,
  step, config) and ``rng.safetensors`` (torch CPU/CUDA generators). ``--resume`` continues from
  the newest one that loads and reproduces an uninterrupted run exactly (same batches, same noise).
* Metrics: ``metrics.jsonl`` one record per update, written before each checkpoint (a kill between
  the two leaves records past the checkpoint, which a resume drops and writes again); ``plots/losses.png``;
  with ``--wandb true`` each record also goes to Weights & Biases as it is made (rank 0, project
  ``umibridge-policy``; the ``wandb`` extra, refused by name at start when it is not installed).
* Artifact: ``<out>/policy``, a plain LeRobot policy folder (no query head, no teacher).
* Guards (shared with Stage 1, :mod:`umibridge.lam.checkpoint`): an ``out`` holding a run is refused
  without ``--resume`` or ``--overwrite``; ``--resume`` refuses changed settings; the feature cache
  must be the one extracted from the datasets read, its rows and the teacher's weights finite, the
  teacher's input shape that of ``--data.feature_kind``; a non-finite loss or gradient stops the
  run with an error naming the update (nothing of it is saved or exported).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from lerobot.configs.policies import PreTrainedConfig
from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
from lerobot.policies.factory import get_policy_class, make_pre_post_processors
from safetensors.torch import save_file
from torch import nn
from tqdm import tqdm

from umibridge.config import ConfigError, InputError, is_hub_repo_id, one_line
from umibridge.deploy.policies import CONFIG_FILE, WEIGHTS_FILE
from umibridge.executors import available_cores, output_lock, output_lock_path
from umibridge.features.store import FeatureStore
from umibridge.io import PartialPath, atomic_path, atomic_write_json, atomic_write_text, read_json, read_jsonl
from umibridge.lam.checkpoint import (
    RUN_MARKERS,
    CheckpointError,
    ConfigChangedError,
    NonFiniteError,
    check_finite_features,
    check_run_folder,
    clear_run,
    config_changes,
    config_defaults,
    load_weights,
    refuse_changes,
    resume_checkpoint,
)
from umibridge.lerobot_compat import WeightsNotLoadedError, check_weights_loaded, is_tiny_paligemma, pi05_sizes_for
from umibridge.plotting import pyplot
from umibridge.policy.adapters import (
    adapt,
    make_policy,
    set_trained_parts,
    train_smolvla_vlm_tail,
    trained_parameter_counts,
)
from umibridge.policy.config_policy import RESUMABLE, PolicyTrainConfig
from umibridge.policy.data import WRIST_CAMERAS, MixtureSampler, Stage2Dataset
from umibridge.policy.export import save_policy_folder
from umibridge.policy.frame_store import PolicyImageResize
from umibridge.policy.regularizer import LatentRegularizer, stage2_loss
from umibridge.policy.teacher import FrozenTeacher, TeacherMismatchError, load_teacher
from umibridge.policy.tiny_pi05 import build_tiny_paligemma, tiny_pi05_config
from umibridge.policy.tiny_smolvla import build_tiny_vlm, tiny_smolvla_config
from umibridge.schema import ACTION_KEY, STATE_KEY

log = logging.getLogger(__name__)

WRIST_KEYS = ("wrist.f_t", "wrist.f_next", "wrist.mask", "wrist.key")
CHECKPOINTS = "checkpoints"
LAST_CHECKPOINT = "last.json"
SUMMARY = "summary.json"
CHECKPOINT_FILES = ("model.safetensors", "optimizer.safetensors", "rng.safetensors", "training_state.json")
POLICY_DIR = "policy"
TINY_FOLDERS = {"smolvla": "tiny_vlm", "pi05": "tiny_pi05"}
"""Where a run without ``--policy.pretrained_path`` writes its tiny policy's model folder, by policy type."""
RUN_ARTIFACTS = (SUMMARY, "metrics.jsonl", CHECKPOINTS, POLICY_DIR, "plots", "episodes.json", *TINY_FOLDERS.values(),
                 "eval")
"""What ``--overwrite`` deletes of an old run (``cache/``, derived from the datasets and checked, stays)."""
REPORT_FIGURES = ("steps", "steps_per_s", "final", "policy", "policy_type", "pretrained_path", "regularizer",
                  "trained_vlm_params", "trained_expert_params", "trained_head_params", "held_out", "losses_png")


@dataclass
class Distributed:
    """Where this process sits in a ``torchrun`` job (world_size 1 without one)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        """Rank 0 writes checkpoints, metrics and the artifact."""
        return self.rank == 0


def init_distributed(device: torch.device) -> Distributed:
    """Join the ``torchrun`` process group if the environment names one."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world == 1:
        return Distributed()
    dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return Distributed(rank=dist.get_rank(), world_size=world, local_rank=int(os.environ.get("LOCAL_RANK", "0")))


def pick_device(name: str) -> torch.device:
    """The torch device for ``name`` ("auto" = CUDA when available); one GPU per local rank."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        return torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
    return torch.device("cpu")


# ---- data ---------------------------------------------------------------------------------------
def loader_workers(num_workers: int | None, device: torch.device) -> int:
    """DataLoader workers per rank: ``num_workers``, or None = the device's default (see ``PolicyTrainConfig``)."""
    if num_workers is not None:
        return num_workers
    if device.type != "cuda":
        return 0
    return max(0, min(4, available_cores() // int(os.environ.get("LOCAL_WORLD_SIZE", "1")) - 1))


def split_batch(batch: dict[str, Any], device: torch.device) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """Separate the wrist features / masks (LeRobot's preprocessor would drop them) from the policy batch."""
    wrist = {k: batch.pop(k).to(device) for k in WRIST_KEYS if k in batch}
    return batch, wrist


# ---- model --------------------------------------------------------------------------------------
class Stage2Model(nn.Module):
    """Policy + query head in one module (what DDP wraps); the teacher stays outside.

    Args:
        policy: the LeRobot policy.
        regularizer: the query head and losses (None = Naive Co-training).
    """

    def __init__(self, policy: nn.Module, regularizer: LatentRegularizer | None) -> None:
        super().__init__()
        self.policy = policy
        self.regularizer = regularizer
        self.adapter = adapt(policy)

    def forward(self, batch: dict[str, Any], wrist: dict[str, torch.Tensor], weights: tuple[float, float]):
        """L_S2 of a preprocessed policy batch and its wrist features at weights (λ_A, λ_D)."""
        out = self.adapter.forward(batch)
        terms = None
        if self.regularizer is not None:
            terms = self.regularizer(out.prefix, out.prefix_mask, wrist["wrist.f_t"], wrist["wrist.f_next"],
                                     wrist["wrist.mask"], wrist.get("wrist.key"))
        return stage2_loss(out.loss, terms, weights)


def _metadata(cfg: PolicyTrainConfig) -> list[Any]:
    """LeRobot metadata of the used datasets (cheap: no frames are read)."""
    names = {"umi": cfg.data.umi_dataset, "robot": cfg.data.robot_dataset}
    return [LeRobotDatasetMetadata(names[d], root=cfg.data.datasets / names[d]) for d in cfg.data.weights()]


class PretrainedPolicyError(InputError):
    """``--policy.pretrained_path`` is neither a LeRobot policy folder nor a hub id that can be had here."""


PRETRAINED_FILES = (CONFIG_FILE, WEIGHTS_FILE)  # processors are built anew from the training statistics
PRETRAINED_PATTERNS = ["*.json", "*.safetensors"]  # config, weights, processors and their normaliser states


def resolve_pretrained(path_or_id: str) -> Path:
    """The local folder of a pretrained policy: ``path_or_id`` itself, or its hub snapshot.

    A hub id is fetched through the Hugging Face cache (``huggingface_hub.snapshot_download``: the
    config, weights and processor files only). With ``HF_HUB_OFFLINE=1`` only a cached snapshot is
    used; a missing one is an error naming the id and how to get it, never a hang or a traceback.

    Raises:
        PretrainedPolicyError: no such folder, a folder without the policy files, or a hub id that
            cannot be had (offline and not cached, unknown repository, network failure).
    """
    local = Path(path_or_id).expanduser()
    if not local.exists() and is_hub_repo_id(path_or_id):
        from huggingface_hub import constants, snapshot_download

        try:
            local = Path(snapshot_download(path_or_id, allow_patterns=PRETRAINED_PATTERNS))
        except Exception as e:  # LocalEntryNotFoundError, RepositoryNotFoundError, HTTP and network errors
            offline = " (HF_HUB_OFFLINE=1: only the local cache is read)" if constants.HF_HUB_OFFLINE else ""
            raise PretrainedPolicyError(
                f"--policy.pretrained_path {path_or_id}: not a local folder, and the hub snapshot could not be had"
                f"{offline}: {type(e).__name__}: {one_line(e)[:300]}. Download it first "
                f"(huggingface-cli download {path_or_id}) or give a policy folder") from None
    if not local.is_dir():
        state = "is not a folder" if local.exists() else "does not exist"
        raise PretrainedPolicyError(f"--policy.pretrained_path {path_or_id} {state}: expected a LeRobot policy folder "
                                    "(config.json, model.safetensors) or a hub id such as lerobot/smolvla_base")
    missing = [f for f in PRETRAINED_FILES if not (local / f).is_file()]
    if missing:
        raise PretrainedPolicyError(f"--policy.pretrained_path {path_or_id}: {local} lacks {', '.join(missing)} "
                                    "(a folder written by LeRobot's save_pretrained, or our exported policy/)")
    return local


def _dataset_features(cfg: PolicyTrainConfig) -> dict[str, Any]:
    """Policy features of the mixture: the cameras every used dataset has, the state and the action."""
    from lerobot.utils.feature_utils import dataset_to_policy_features  # moved from lerobot.datasets.utils in 0.7

    metas = _metadata(cfg)
    cameras = set.intersection(*[set(m.camera_keys) for m in metas])
    features = dataset_to_policy_features(metas[0].features)
    return {k: v for k, v in features.items() if k in cameras or k in (STATE_KEY, ACTION_KEY)}


def build_policy(cfg: PolicyTrainConfig, device: torch.device) -> nn.Module:
    """The policy to post-train, with the parts ``cfg.policy`` trains (:func:`set_trained_parts`).

    A pretrained policy (folder or hub id, :func:`resolve_pretrained`) keeps its weights and reads the
    mixture's features, as ``lerobot-train`` does for a pretrained policy on a new dataset: its
    outputs are the datasets' action, its inputs the cameras every used dataset has plus the state
    (SmolVLA and pi0.5 embed each camera with the same vision tower, so camera names carry no
    weights). Without one, a fresh tiny policy of ``policy.type`` over those cameras (tests and the demo):
    SmolVLA on a SmolVLM folder written to ``out/tiny_vlm``, or the stock pi0.5 at the sizes of the
    PaliGemma + action-expert folder and tokenizer written to ``out/tiny_pi05`` (:mod:`umibridge.policy.tiny_pi05`).

    Raises:
        PretrainedPolicyError: see :func:`resolve_pretrained`; or its type is not ``policy.type``.
    """
    spec = cfg.policy
    if spec.pretrained_path is not None:
        folder = resolve_pretrained(spec.pretrained_path)
        pcfg = PreTrainedConfig.from_pretrained(folder)
        if pcfg.type != spec.type:
            raise PretrainedPolicyError(f"--policy.pretrained_path {spec.pretrained_path} is a {pcfg.type!r} policy, "
                                        f"--policy.type is {spec.type!r}")
        features = _dataset_features(cfg)
        pcfg.output_features = {k: v for k, v in features.items() if k == ACTION_KEY}
        pcfg.input_features = {k: v for k, v in features.items() if k != ACTION_KEY}
        pcfg.device = device.type
        set_trained_parts(pcfg, spec.train_vlm, spec.train_vision_encoder)
        with pi05_sizes_for(pcfg):  # a tiny pi0.5 export is rebuilt at its own sizes (stock sizes otherwise)
            policy = get_policy_class(spec.type).from_pretrained(folder, config=pcfg).to(device)
        if spec.type == "pi05":  # its loader hides a failed load (check_weights_loaded)
            try:
                check_weights_loaded(policy, folder / "model.safetensors")
            except WeightsNotLoadedError as e:
                raise PretrainedPolicyError(f"--policy.pretrained_path {spec.pretrained_path}: {e}") from e
        train_smolvla_vlm_tail(policy)
        return policy
    metas = _metadata(cfg)
    image_keys = sorted(set.intersection(*[set(m.camera_keys) for m in metas]))
    tasks = [t for m in metas for t in m.tasks.index]
    # absolute: the exported policy's config names the folder, from any cwd
    tiny = (cfg.out / TINY_FOLDERS[spec.type]).resolve()
    parts = {"device": device.type, "train_vlm": spec.train_vlm, "train_vision_encoder": spec.train_vision_encoder}
    built = is_tiny_paligemma(tiny) if spec.type == "pi05" else (tiny / "config.json").is_file()
    # One writer: DDP ranks writing the same folder at once let one rank read another's half-written
    # processor files (seen with LeRobot 0.7 on 2 CPU ranks); the others wait at the barrier.
    if not built and (not dist.is_initialized() or dist.get_rank() == 0):
        (build_tiny_paligemma if spec.type == "pi05" else build_tiny_vlm)(tiny, corpus=tasks)
    if dist.is_initialized():
        dist.barrier()
    if spec.type == "pi05":
        return make_policy("pi05", tiny_pi05_config(tiny, image_keys, **parts)).to(device)
    return make_policy("smolvla", tiny_smolvla_config(tiny, image_keys, **parts)).to(device)


def head_init_seed(seed: int) -> int:
    """Seed of the query head's own init generator (:class:`LatentRegularizer` ``init_seed``): same on every rank."""
    return (seed * 1_000_003 + 17) % (2**63)


def build_optimizer(cfg: PolicyTrainConfig, model: Stage2Model):
    """AdamW + LR scheduler from the policy's LeRobot presets; returns (optimizer, scheduler, grad_clip)."""
    preset = model.policy.config.get_optimizer_preset()
    if cfg.lr is not None:
        preset.lr = cfg.lr
    params = [p for p in model.parameters() if p.requires_grad]
    # fused: one kernel per parameter tensor for the whole AdamW update (torch >= 2.4 on CPU and CUDA)
    # instead of ~10 per-tensor ops and two .item() calls on CPU's foreach path (measured on one CPU
    # thread, tiny SmolVLA, batch 8, the trainer's whole step: Naive 37.5 -> 35.1 ms, Ours 49.6 -> 46.4 ms)
    optimizer = torch.optim.AdamW(params, lr=preset.lr, betas=tuple(preset.betas), eps=preset.eps,
                                  weight_decay=preset.weight_decay, fused=True)
    scheduler = None
    sched_preset = model.policy.config.get_scheduler_preset()
    if sched_preset is not None:
        if cfg.lr is not None and hasattr(sched_preset, "peak_lr"):
            sched_preset.peak_lr = cfg.lr
        scheduler = sched_preset.build(optimizer, cfg.steps)
    return optimizer, scheduler, float(preset.grad_clip_norm)


# ---- checkpoint ---------------------------------------------------------------------------------
def _optimizer_tensors(optimizer: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Split an optimizer state dict into safetensors-able tensors and JSON-able rest."""
    state = optimizer.state_dict()
    tensors, scalars = {}, {}
    for idx, slots in state["state"].items():
        for name, value in slots.items():
            if torch.is_tensor(value):
                tensors[f"{idx}.{name}"] = value.detach().cpu().contiguous()
            else:
                scalars[f"{idx}.{name}"] = value
    return tensors, {"param_groups": state["param_groups"], "scalars": scalars}


def _load_optimizer(optimizer: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> None:
    state: dict[int, dict[str, Any]] = {}
    for key, value in {**tensors, **meta["scalars"]}.items():
        idx, name = key.split(".", 1)
        state.setdefault(int(idx), {})[name] = value
    optimizer.load_state_dict({"state": state, "param_groups": meta["param_groups"]})


def save_checkpoint(out: Path, step: int, model: Stage2Model, optimizer, scheduler, sampler: MixtureSampler,
                    config: dict[str, Any] | None = None) -> Path:
    """Write checkpoint ``step`` (updates done) atomically, then point ``last.json`` at it.

    ``config``: the run's settings (JSON), which a resume compares with its own.
    """
    folder = out / CHECKPOINTS / f"step_{step:06d}"
    partial = PartialPath(folder)
    partial.tmp.mkdir(parents=True)
    try:
        weights = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
        save_file(weights, str(partial.tmp / "model.safetensors"))
        opt_tensors, opt_meta = _optimizer_tensors(optimizer)
        save_file(opt_tensors, str(partial.tmp / "optimizer.safetensors"))
        rng = {"torch_cpu": torch.get_rng_state()}
        if torch.cuda.is_available():
            rng.update({f"torch_cuda_{i}": s for i, s in enumerate(torch.cuda.get_rng_state_all())})
        save_file(rng, str(partial.tmp / "rng.safetensors"))
        sampler.start_step = step
        state = {"step": step, "optimizer": opt_meta, "sampler": sampler.state_dict(),
                 "scheduler": None if scheduler is None else scheduler.state_dict(), "config": config}
        (partial.tmp / "training_state.json").write_text(json.dumps(state, indent=2))
        partial.commit()
    except BaseException:
        partial.discard()
        raise
    atomic_write_json(out / CHECKPOINTS / LAST_CHECKPOINT, {"step": step, "path": folder.name})
    return folder


@dataclass
class Resume:
    """The checkpoint a ``--resume`` continues from (chosen and checked before any input is read)."""

    folder: Path
    state: dict[str, Any]
    changed: dict[str, list[Any]]  # the RESUMABLE fields this run changes: field -> [saved, now]
    skipped: list[str]  # newer checkpoints that do not load, and why


def prepare_out(cfg: PolicyTrainConfig, out: Path, dist_info: Distributed) -> Resume | None:
    """Refuse an ``out`` that holds a run (or clear it with ``overwrite``), or pick the checkpoint to resume.

    Runs before anything is written: a refusal leaves ``out`` untouched.

    Raises:
        RunExists: ``out`` holds a run and neither ``resume`` nor ``overwrite`` is set.
        CheckpointError: ``resume`` and no checkpoint loads (``last.json`` is not needed).
        ConfigChangedError: ``resume`` with settings other than the checkpoint's (except ``RESUMABLE``).
    """
    held = check_run_folder(out, cfg.resume, cfg.overwrite, (*RUN_MARKERS, POLICY_DIR))
    resume = None
    if cfg.resume:
        folder, skipped = resume_checkpoint(out / CHECKPOINTS, CHECKPOINT_FILES, "train-policy")
        state = read_json(folder / "training_state.json")
        changed: dict[str, list[Any]] = {}
        if state.get("config") is None:  # written before checkpoints recorded their settings
            log.warning("%s records no settings: the resume cannot check them against this run's", folder)
        else:
            refused, changed = config_changes(state["config"], _jsonable(dataclasses.asdict(cfg)), RESUMABLE,
                                              _jsonable(config_defaults(PolicyTrainConfig)))
            refuse_changes(refused, folder)
        if cfg.steps < int(state["step"]):
            raise ConfigChangedError(f"--steps {cfg.steps} is below the step {state['step']} of {folder}: "
                                     "a resume can only keep or extend the run")
        resume = Resume(folder, state, changed, skipped)
    elif held and dist_info.main:
        clear_run(out, RUN_ARTIFACTS)
    if dist_info.world_size > 1:
        dist.barrier()
    return resume


def load_checkpoint(resume: Resume, model: Stage2Model, optimizer, scheduler, sampler: MixtureSampler) -> int:
    """Restore a checkpoint into the live objects; returns the number of updates done.

    Raises:
        CheckpointError: a file does not load or does not fit this run's model.
        NonFiniteError: its weights or optimizer moments hold NaN or Inf.
    """
    folder, state = resume.folder, resume.state
    try:
        model.load_state_dict(load_weights(folder / "model.safetensors"), strict=True)
    except RuntimeError as e:  # missing / unexpected keys or shapes: another model than this run builds
        raise CheckpointError(f"{folder}/model.safetensors does not fit this run's model: {e}") from e
    _load_optimizer(optimizer, load_weights(folder / "optimizer.safetensors"), state["optimizer"])
    if scheduler is not None and state["scheduler"] is not None:
        scheduler.load_state_dict(state["scheduler"])
    sampler.load_state_dict(state["sampler"])
    rng = load_weights(folder / "rng.safetensors")
    torch.set_rng_state(rng["torch_cpu"])
    cuda = [rng[k] for k in sorted(rng) if k.startswith("torch_cuda_")]
    if cuda and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(cuda)
    return int(state["step"])


def check_inputs(cfg: PolicyTrainConfig, teacher: FrozenTeacher | None, out: Path) -> None:
    """The cached wrist features against the datasets they stand beside, their rows, and the teacher's input.

    Reads the store's index and rows only (no policy, no LeRobot dataset), so a mismatch is refused before
    the run builds anything.

    Raises:
        DatasetMismatchError: the cache was extracted from other datasets than ``data.datasets``' ones.
        NonFiniteError: a wrist feature row of a used dataset holds NaN or Inf.
        TeacherMismatchError: the teacher reads another feature shape than ``data.feature_kind`` gives.
    """
    if cfg.data.features is None:
        return
    store = FeatureStore(cfg.data.features)
    expected = getattr(teacher, "feature_shape", None)
    kind = cfg.data.feature_kind
    shapes = {"cls": (int(store.index["hidden_size"]),),
              "pooled": None if store.index["pooled_shape"] is None else tuple(store.index["pooled_shape"])}
    if expected is not None and shapes[kind] != tuple(expected):
        fits = [k for k, shape in shapes.items() if shape == tuple(expected)]
        hint = f"use --data.feature_kind {fits[0]}" if fits else "use the feature cache the teacher was trained on"
        # a cls row fed to the LAM's grid input failed deep inside it with "not enough values to unpack"
        raise TeacherMismatchError(f"--data.feature_kind {kind} gives wrist features of shape {shapes[kind]}, the "
                                   f"teacher {cfg.teacher} reads {tuple(expected)}: {hint}")
    names = {"umi": cfg.data.umi_dataset, "robot": cfg.data.robot_dataset}
    for domain in cfg.data.weights():
        root = cfg.data.datasets / names[domain]
        if not (root / "meta/info.json").is_file() or names[domain] not in store.datasets():
            continue  # Stage2Dataset names a missing dataset or its missing features
        store.check_dataset(names[domain], root, WRIST_CAMERAS, memo_dir=out / "cache")
        check_finite_features(store, names[domain], [c for c in WRIST_CAMERAS if c in store.cameras(names[domain])],
                              kind)


def _check_update(step: int, metrics: dict[str, float], grad_norm: float, dist_info: Distributed,
                  device: torch.device) -> None:
    """Stop at the first update with a non-finite loss term or gradient norm, on every rank alike.

    Raises:
        NonFiniteError: naming the update and the terms.
    """
    bad = {k: v for k, v in metrics.items() if not math.isfinite(v)}
    if not math.isfinite(grad_norm):
        bad["grad_norm"] = grad_norm
    stop = bool(bad)
    if dist_info.world_size > 1:  # a rank that raised alone would leave the others waiting in the next all-reduce
        flag = torch.tensor([float(stop)], device=device)
        dist.all_reduce(flag, op=dist.ReduceOp.MAX)
        stop = bool(flag.item())
    if stop:
        listed = ", ".join(f"{k}={v}" for k, v in bad.items()) or "on another rank"
        raise NonFiniteError(f"train-policy update {step}: {listed}; nothing of it was saved or exported "
                             "(check the inputs and the teacher, or lower --lr)")


def plot_losses(path: Path, records: list[dict[str, Any]]) -> str:
    """PNG: L_R, L_align, L_policy-dyn (left) and the λ schedule (right) against the update."""
    from umibridge.plotting import readable_loss_name

    plt = pyplot()
    steps = [r["step"] for r in records]
    fig, (ax_loss, ax_lam) = plt.subplots(1, 2, figsize=(11, 3.9))
    plotted = []
    for key, style in (("loss_R", "-"), ("loss_align", "--"), ("loss_policy_dyn", "-.")):
        if any(key in r for r in records):
            values = [r.get(key, np.nan) for r in records]
            ax_loss.plot(steps, values, style, label=readable_loss_name(key))
            plotted += [v for v in values if np.isfinite(v)]
    if plotted and min(plotted) > 0:  # the terms differ by orders of magnitude: a log axis shows all three
        ax_loss.set_yscale("log")
    ax_loss.set(xlabel="update", ylabel="loss (log scale)" if ax_loss.get_yscale() == "log" else "loss",
                title="losses (unweighted)")
    ax_loss.grid(alpha=0.3)
    if ax_loss.lines:
        ax_loss.legend(fontsize=8)
    lam_a = [r.get("lambda_align", np.nan) for r in records]
    lam_d = [r.get("lambda_dyn", np.nan) for r in records]
    mark = max(1, len(steps) // 12)
    if any("lambda_align" in r for r in records):
        ax_lam.plot(steps, lam_a, "-", color="C1", linewidth=3.5, alpha=0.55, label=readable_loss_name("lambda_align"))
    if any("lambda_dyn" in r for r in records):
        same = np.allclose(lam_a, lam_d, equal_nan=True)
        label = readable_loss_name("lambda_dyn") + (" = λ_A" if same else "")
        ax_lam.plot(steps, lam_d, "--", color="C2", linewidth=1.5, marker="o", markersize=4, markevery=mark,
                    label=label)
    top = max([1.0] + [v for v in lam_a + lam_d if np.isfinite(v)])
    ax_lam.set(xlabel="update", ylabel="weight in L_S2", title="λ schedule (warm-up, then ramp)",
               ylim=(-0.05 * top, 1.08 * top))
    ax_lam.grid(alpha=0.3)
    if ax_lam.lines:
        ax_lam.legend(fontsize=8)
    else:
        ax_lam.text(0.5, 0.5, "no regularizer (Naive co-training):\nL_S2 = L_R", ha="center", va="center",
                    transform=ax_lam.transAxes, fontsize=9)
        ax_lam.set_xticks([])
        ax_lam.set_yticks([])
    ax_loss.xaxis.get_major_locator().set_params(integer=True)  # updates are whole numbers
    if ax_lam.lines:
        ax_lam.xaxis.get_major_locator().set_params(integer=True)
    objective = "L_R + λ_A·L_align + λ_D·L_policy-dyn" if ax_lam.lines else "L_R (no regularizer)"
    fig.suptitle(f"Stage 2 policy training: L_S2 = {objective}", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png", bbox_inches="tight")
    plt.close(fig)
    return str(path)


# ---- loop ---------------------------------------------------------------------------------------
def run(cfg: PolicyTrainConfig, teacher: FrozenTeacher | None = None) -> dict[str, Any]:
    """``umibridge train-policy``: Stage 2 post-training (or its resumption).

    Writes checkpoints, ``metrics.jsonl``, ``plots/losses.png``, ``episodes.json``, ``summary.json``
    (:func:`read_summary`) and the exported LeRobot policy folder ``policy`` under ``cfg.out``.

    Args:
        cfg: the run.
        teacher: an already-built frozen teacher (None = load ``cfg.teacher``).

    Returns:
        The report's figures (empty on ranks other than 0): steps, steps/s, the final losses, the policy
        folder and type, whether the regularizer ran, the held-out episodes, the loss PNG, seconds, batch size.
    """
    t0 = time.perf_counter()
    cfg.check_loggers()  # --wandb without the wandb package: a ConfigError naming its extra, before any I/O
    device = pick_device(cfg.device)
    dist_info = init_distributed(device)
    # Two trainers on one --out (e.g. study invocations over one folder) would interleave their checkpoints:
    # the second is refused (OutputLocked) before it reads or writes anything.
    with output_lock(output_lock_path(cfg.out)) if dist_info.rank == 0 else contextlib.nullcontext():
        return _train(cfg, teacher, device, dist_info, t0)


def _train(cfg: PolicyTrainConfig, teacher: FrozenTeacher | None, device: torch.device, dist_info: Distributed,
           t0: float) -> dict[str, Any]:
    torch.manual_seed(cfg.seed + dist_info.rank)
    out = Path(cfg.out)
    resume = prepare_out(cfg, out, dist_info)
    out.mkdir(parents=True, exist_ok=True)

    # inputs first: a teacher or a cache that does not fit fails before the policy and the data are built
    if cfg.regularizer.enabled:
        teacher = teacher if teacher is not None else load_teacher(cfg.teacher, device)
        teacher_delta = getattr(teacher, "delta_s", None)
        if teacher_delta is not None and abs(teacher_delta - cfg.data.delta_s) > 1e-9:
            raise ConfigError(f"the teacher was trained with delta_s={teacher_delta}, the data use "
                              f"{cfg.data.delta_s}: set --data.delta_s={teacher_delta}")
    if dist_info.main:  # one rank reads every cached row once; a failure ends the torchrun job
        check_inputs(cfg, teacher if cfg.regularizer.enabled else None, out)

    # data
    policy = build_policy(cfg, device)
    resize = None if cfg.frame_store is None else PolicyImageResize.of_policy(policy.config)
    dataset = Stage2Dataset(cfg.data, action_delta_indices=policy.config.action_delta_indices,
                            video_backend=cfg.video_backend, frame_store=cfg.frame_store, image_resize=resize)
    sampler = MixtureSampler(dataset, cfg.batch_size, seed=cfg.data.seed, rank=dist_info.rank,
                             world_size=dist_info.world_size)
    preprocessor, postprocessor = make_pre_post_processors(policy.config, dataset_stats=dataset.stats())

    # model
    regularizer = None
    if cfg.regularizer.enabled:
        prefix_width = adapt_width(policy)
        # its own generator: Naive (no head) and Ours start from the same policy and draw the same noise
        regularizer = LatentRegularizer(prefix_width, teacher, cfg.regularizer,
                                        init_seed=head_init_seed(cfg.seed)).to(device)
        if hasattr(teacher, "precompute"):  # z*, Δf^W once per sample: docs/policy.md, regularizer overhead
            teacher.precompute(dataset.wrist_samples())
    model = Stage2Model(policy, regularizer)
    optimizer, scheduler, grad_clip = build_optimizer(cfg, model)
    start = 0 if resume is None else load_checkpoint(resume, model, optimizer, scheduler, sampler)
    train_model: nn.Module = model
    if dist_info.world_size > 1:
        train_model = nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None, find_unused_parameters=True)
    if dist_info.main:
        dataset.save_selection(out / "episodes.json")
    workers = loader_workers(cfg.num_workers, device)
    # A private generator: creating the loader's iterator must not draw from the global torch RNG,
    # or a resumed run's flow-matching noise would be shifted by one draw.
    loader = torch.utils.data.DataLoader(dataset, batch_sampler=sampler, num_workers=workers,
                                         pin_memory=device.type == "cuda",
                                         generator=torch.Generator().manual_seed(cfg.seed))
    metrics_path = out / "metrics.jsonl"
    records = [r for r in read_jsonl(metrics_path) if r["step"] < start] if start else []
    config = _jsonable(dataclasses.asdict(cfg))
    wandb_run = start_wandb(cfg, out, config) if dist_info.main else None

    # loop
    model.train()
    if regularizer is not None:
        regularizer.teacher.model.eval()
    weights_fn = regularizer.weights if regularizer is not None else (lambda step: (0.0, 0.0))
    autocast = torch.autocast("cuda", dtype=torch.bfloat16) if device.type == "cuda" else contextlib.nullcontext()
    bar = tqdm(total=cfg.steps, initial=start, desc="train-policy", disable=not (cfg.progress and dist_info.main))
    t_loop, step = time.perf_counter(), start
    end = cfg.steps if cfg.stop_at is None else max(start, cfg.stop_at)
    batches = iter(loader)
    while step < end:
        batch, wrist = split_batch(next(batches), device)
        batch = preprocessor(batch)
        lams = weights_fn(step)
        with autocast:
            result = train_model(batch, wrist, lams)
        optimizer.zero_grad(set_to_none=True)
        result.total.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_([p for p in model.parameters() if p.requires_grad], grad_clip)
        _check_update(step, result.metrics, float(grad_norm), dist_info, device)  # before the step: no NaN is saved
        optimizer.step()
        if scheduler is not None:
            scheduler.step()
        step += 1
        record = {"step": step - 1, **result.metrics, "grad_norm": float(grad_norm),
                  "lr": optimizer.param_groups[0]["lr"]}
        records.append(record)
        if wandb_run is not None:
            wandb_run.log(record, step=record["step"])
        bar.update(1)
        bar.set_postfix(loss=f"{record['loss']:.3f}", L_R=f"{record['loss_R']:.3f}")
        if dist_info.main and (step % cfg.save_every == 0 or step == end):
            # metrics first: a kill between the two leaves records past the checkpoint, which a resume drops
            # and writes again (the other order lost the records between the two checkpoints)
            atomic_write_text(metrics_path, "".join(json.dumps(r) + "\n" for r in records))
            save_checkpoint(out, step, model, optimizer, scheduler, sampler, config)
    bar.close()
    if wandb_run is not None:
        wandb_run.finish()
    elapsed = time.perf_counter() - t_loop
    model.adapter.close()
    summary: dict[str, Any] = {}
    if dist_info.main:
        policy_dir = save_policy_folder(policy, out / POLICY_DIR, preprocessor, postprocessor, state=cfg.data.state)
        last = records[-1] if records else {}
        summary = {
            "steps": step,
            "resumed_from": start,
            "steps_per_s": (step - start) / elapsed if elapsed > 0 else math.nan,
            "world_size": dist_info.world_size,
            "loader_workers": workers,
            "final": {k: last[k] for k in ("loss", "loss_R", "loss_align", "loss_policy_dyn") if k in last},
            "policy": str(policy_dir),
            "held_out": dataset.selection()["held_out"],
            "policy_type": cfg.policy.type,
            "pretrained_path": cfg.policy.pretrained_path,
            **trained_parameter_counts(policy, None if regularizer is None else regularizer.head),
            "regularizer": cfg.regularizer.enabled,
            "metrics": str(metrics_path),
            "losses_png": plot_losses(out / "plots/losses.png", records),
            "config": config,
        }
        if resume is not None:  # what this run continued from and the settings it changed (RESUMABLE ones)
            summary["resumed"] = {"checkpoint": str(resume.folder), "changed": resume.changed,
                                  "skipped": resume.skipped}
        atomic_write_json(out / SUMMARY, summary)
    if not summary:
        return {}
    figures = {k: summary[k] for k in REPORT_FIGURES}
    figures["seconds"] = round(time.perf_counter() - t0, 2)
    figures["batch_size"] = cfg.batch_size
    return figures


def start_wandb(cfg: PolicyTrainConfig, out: Path, config: dict[str, Any]) -> Any:
    """The Weights & Biases run of ``--wandb true`` (None when it is off), project ``umibridge-policy``.

    Imported only when asked for: wandb is no dependency (the ``wandb`` extra installs it; ``run`` has checked it
    imports). The run logs under ``out`` with the run's settings as its config; ``wandb`` reads the API key from
    the environment (``WANDB_API_KEY``, ``wandb login``'s netrc), none is passed here. A resumed run starts a new
    W&B run whose records begin at the checkpoint's update.
    """
    if not cfg.wandb:
        return None
    import wandb

    return wandb.init(project="umibridge-policy", config=config, dir=str(out))


def read_summary(out: str | Path) -> dict[str, Any]:
    """The ``summary.json`` a run wrote (steps, resumed_from, world size, final losses, config, ...)."""
    return read_json(Path(out) / SUMMARY)


def adapt_width(policy: nn.Module) -> int:
    """Width of the policy's prefix hidden states H_t."""
    adapter = adapt(policy)
    try:
        return adapter.hidden_size
    finally:
        adapter.close()


def _jsonable(obj: Any) -> Any:
    return json.loads(json.dumps(obj, default=str))
