"""``umibridge study stage2``: a named set of Stage 2 arms × seeds, scored by task success and offline.

The paper's Stage 2 results are success rates over 20 rollouts per task. Each trained run is rolled out
in closed loop on the simulated Marvin (:mod:`umibridge.deploy.evaluate`) on the tasks of the paper's
experiments it belongs to, every run in the same held-out scenes, and the paper's tables and claims are
rebuilt from the rollouts (:func:`success_table`, :func:`claim_verdicts`). Secondary, offline, is the
**held-out action error**: ``held_out_episodes`` robot episodes (the last of each task in turn) are
kept out of every arm's training (``data.robot_held_out``), and each trained policy, loaded from its
exported stock LeRobot folder, predicts the action chunk at evenly spaced frames of those episodes
from the recorded observations (images, state, instruction). The prediction is compared with the
recorded actions, per arm (left, right); the metric is defined in ``docs/policy.md`` ("Stage 2 study").

Resumable: a run whose checkpoint reached the study's steps and whose ``eval/stage2_eval.json``
exists is neither trained nor evaluated again; a killed run resumes from its last checkpoint. Every
arm is its ``pipelines/policy_<arm>.yaml`` preset with the study's world, steps, seed and held-out
episodes; the λ warm-up and ramp are the preset's fractions of its own steps, applied to the study's.
"""

from __future__ import annotations

import json
import logging
import os
import platform
import sys
import time
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

from umibridge.config import InputError, parse_config
from umibridge.deploy import LeRobotPolicy
from umibridge.executors import make_executor
from umibridge.geometry import (
    ARM_ORDER,
    IDENTITY_ROT6D,
    arm_slices,
    geodesic_distance_np,
    integrate_relative,
    pose9d_to_pose,
    pose_to_pos_rotvec,
)
from umibridge.io import atomic_path, atomic_write_json, atomic_write_text, config_hash, read_json, read_jsonl
from umibridge.lam import train as lam_train
from umibridge.lam.checkpoint import LAM_FILES, newest_intact
from umibridge.lam.config_lam import LamTrainConfig
from umibridge.lam.metrics import ErrorNormalizer, arm_errors, spread_over_seeds
from umibridge.policy import train as policy_train
from umibridge.policy.config_policy import PolicyTrainConfig
from umibridge.policy.config_study import (
    ARM_PRESETS,
    ARM_TASKS,
    BUDGET_TASKS,
    DYNAMICS_ONLY_ARM,
    MAIN_TASKS,
    TRANSFER_TASKS,
    Stage2StudyConfig,
)
from umibridge.policy.data import held_out_episodes
from umibridge.policy.train import CHECKPOINT_FILES
from umibridge.schema import EE_POSE_KEY, STATE_KEY, state_in_convention
from umibridge.synth.render import T_BODY_TABLE

log = logging.getLogger(__name__)

EVAL_FILE = "eval/stage2_eval.json"
ACTION = "action"
# column -> (label, unit multiplier) of the physical table; each is per arm.
PHYSICAL = {"pos_m": ("position (mm)", 1e3), "rot_deg": ("rotation (°)", 1.0), "gripper_m": ("gripper (mm)", 1e3)}
NORMALISED = {"pose_rmse": "pose RMSE (norm.)", "gripper_rmse": "gripper RMSE (norm.)"}
HEADLINE = "pose_rmse"  # the column the comparisons and the chart use
REFERENCE_ARM = "ours"


class StudyError(InputError):
    """The study cannot go on (a run folder from another configuration, held-out sets that disagree)."""


# ---- the metric ---------------------------------------------------------------------------------
def chunk_poses(actions: np.ndarray) -> np.ndarray:
    """Poses at t+1..t+H relative to t: the running product of one arm's per-step relative actions.

    Args:
        actions: ``(N, H, 10)`` per-step actions ``[Δp, r6d, g]`` (``inv(T[t+k]) @ T[t+k+1]``).

    Returns:
        ``(N, H, 4, 4)``.
    """
    steps = np.moveaxis(pose9d_to_pose(actions[..., :9]), 1, 0)  # (H, N, 4, 4): integrate along the chunk
    return np.moveaxis(integrate_relative(steps[0], steps), 0, 1)


def action_errors(pred: np.ndarray, true: np.ndarray, normalizer: dict[str, ErrorNormalizer]) -> dict[str, Any]:
    """Per-arm held-out action errors of predicted chunks against the recorded ones.

    Physical errors are on the chunk's integrated trajectory (what the robot would execute open loop):
    ``pos_m`` the mean Euclidean distance between predicted and recorded positions at t+1..t+H relative
    to t, ``rot_deg`` the mean geodesic angle between the two rotations there, ``gripper_m`` the mean
    absolute error of the (absolute) gripper opening. ``pose_rmse`` / ``gripper_rmse`` are Stage 1's
    normalised errors of the per-step actions (:class:`ErrorNormalizer`; predicting the training mean
    scores about 1.0).

    Args:
        pred: ``(N, H, 20)`` predicted chunks.
        true: ``(N, H, 20)`` recorded chunks.
        normalizer: arm -> the statistics of the training robot episodes' per-step ``(·, 10)`` actions.

    Returns:
        ``{arm: {pos_m, rot_deg, gripper_m, pose_rmse, gripper_rmse, n}}``.
    """
    if pred.shape != true.shape or pred.ndim != 3 or pred.shape[-1] != 20:
        raise ValueError(f"expected matching (N, H, 20) chunks, got {pred.shape} and {true.shape}")
    out: dict[str, Any] = {}
    for arm in ARM_ORDER:
        block = arm_slices(arm).all
        p, t = pred[..., block].astype(np.float64), true[..., block].astype(np.float64)
        tp, tt = chunk_poses(p), chunk_poses(t)
        norm = normalizer[arm]
        flat = (-1, p.shape[-1])
        errors = arm_errors(norm(p.reshape(flat)).reshape(p.shape), norm(t.reshape(flat)).reshape(t.shape))
        out[arm] = {
            "pos_m": float(np.linalg.norm(tp[..., :3, 3] - tt[..., :3, 3], axis=-1).mean()),
            "rot_deg": float(np.degrees(geodesic_distance_np(tp[..., :3, :3], tt[..., :3, :3])).mean()),
            "gripper_m": float(np.abs(p[..., 9] - t[..., 9]).mean()),
            "pose_rmse": errors["pose_rmse"], "gripper_rmse": errors["gripper_rmse"], "n": errors["n"],
        }
    return out


def fit_normalizer(train_actions: np.ndarray) -> dict[str, ErrorNormalizer]:
    """Per arm, Stage 1's error statistics of ``(N, 20)`` per-step training actions."""
    return {arm: ErrorNormalizer.fit(train_actions[:, arm_slices(arm).all]) for arm in ARM_ORDER}


# ---- the held-out frames ------------------------------------------------------------------------
@dataclass
class HeldOutFrames:
    """Recorded observations and action chunks at the evaluated frames of the held-out robot episodes.

    Attributes:
        observations: the dataset items' ``observation.*`` tensors and ``task``, one dict per frame.
        actions: ``(N, H, 20)`` recorded chunks (whole chunks inside their episode only).
        episodes: the held-out episodes.
        frames: ``(N, 2)`` (episode, frame_index) of each evaluated frame.
        normalizer: the error statistics, fit on the robot episodes that are not held out.
        hold_still: ``(N, H, 20)`` the "hold still" baseline (identity motion, the current gripper opening).
        mean_action: ``(N, H, 20)`` the "mean action" baseline (the training episodes' mean per-step action).
        last_motion: ``(N, H, 20)`` the "repeat last motion" baseline: every row the frame's relative state (the
            motion since the previous frame) and its gripper, what a policy fed the relative state can copy.
    """

    observations: list[dict[str, Any]]
    actions: np.ndarray
    episodes: list[int]
    frames: np.ndarray
    normalizer: dict[str, ErrorNormalizer]
    hold_still: np.ndarray
    mean_action: np.ndarray
    last_motion: np.ndarray


def load_held_out(datasets: Path, robot: str, held_out: int, chunk: int, max_frames: int) -> HeldOutFrames:
    """Decode the evaluation frames of the last ``held_out`` episodes of the robot dataset (once per study).

    Args:
        datasets: the datasets folder.
        robot: the robot dataset's sub-folder name.
        held_out: how many episodes are held out (the trainer's ``robot_held_out`` rule, :func:`held_out_episodes`).
        chunk: the policies' action chunk length H.
        max_frames: evaluated frames, evenly spaced over every held-out frame with a whole chunk.
    """
    # lerobot's dataset module costs seconds to import; `umibridge study --help` should not pay them
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    from umibridge.converters.reader import open_dataset

    root = datasets / robot
    meta = LeRobotDatasetMetadata(robot, root=root)
    every = sorted(int(e) for e in meta.episodes["episode_index"])
    if held_out >= len(every):
        raise StudyError(f"{root} has {len(every)} episodes; holding out {held_out} leaves none to train on")
    episodes = held_out_episodes(zip(meta.episodes["episode_index"], meta.episodes["tasks"], strict=True), held_out)
    ds = open_dataset(root, delta_timestamps={ACTION: [k / meta.fps for k in range(chunk)]})
    table = ds.hf_dataset.with_format("numpy")
    episode_of = np.asarray(table["episode_index"])
    train_actions = np.asarray(table[ACTION])[~np.isin(episode_of, episodes)]
    candidates = []
    for ep in episodes:
        start, stop = int(meta.episodes[ep]["dataset_from_index"]), int(meta.episodes[ep]["dataset_to_index"])
        candidates.extend(range(start, stop - chunk + 1))  # whole chunks only: no padded steps to score
    if not candidates:
        raise StudyError(f"the held-out episodes {episodes} are shorter than one action chunk ({chunk} frames)")
    picks = sorted({candidates[int(i)] for i in np.linspace(0, len(candidates) - 1, min(max_frames, len(candidates)))})
    observations, actions, where = [], [], []
    with torch.inference_mode():
        for index in picks:
            item = ds[index]
            observations.append({**{k: v for k, v in item.items() if k.startswith("observation.")},
                                 "task": item["task"]})
            actions.append(item[ACTION].numpy())
            where.append((int(item["episode_index"]), int(item["frame_index"])))
    actions_arr = np.stack(actions).astype(np.float64)
    state = np.stack([o["observation.state"].numpy() for o in observations])
    hold = np.zeros_like(actions_arr)
    for arm in ARM_ORDER:
        s = arm_slices(arm)
        hold[..., s.rot6d] = IDENTITY_ROT6D
        hold[..., s.gripper] = state[:, None, s.gripper]
    mean = np.broadcast_to(train_actions.mean(0), actions_arr.shape).copy()
    # The per-step action's nearest copy in the relative state: on the stage2_corrective world it scores 0.18 / 0.20
    # normalised pose RMSE with no learning, below a closed-loop-successful absolute-state policy's 0.25 / 0.29.
    last = np.repeat(state[:, None, :].astype(np.float64), actions_arr.shape[1], axis=1)
    return HeldOutFrames(observations, actions_arr, episodes, np.asarray(where), fit_normalizer(train_actions),
                         hold, mean, last)


def predict_chunks(policy_dir: Path, frames: HeldOutFrames, seed: int = 0, batch: int = 16,
                   device: str = "cpu") -> np.ndarray:
    """The policy's action chunk at every evaluated frame: ``(N, H, 20)``, unnormalised.

    Loads the exported folder with LeRobot's own factory and processors (:class:`umibridge.deploy.LeRobotPolicy`)
    and calls ``predict_action_chunk`` on the recorded observations, their state in the policy's convention
    (``umibridge.json``). The flow-matching noise is seeded, so every policy sees the same noise.
    """
    loaded = LeRobotPolicy(policy_dir, task="", device=device)
    torch.manual_seed(seed)
    chunks = []
    with torch.inference_mode():
        for i in range(0, len(frames.observations), batch):
            group = frames.observations[i:i + batch]
            obs = {k: torch.stack([o[k] for o in group]) for k in group[0] if k != "task"}
            obs[STATE_KEY] = state_in_convention(obs[STATE_KEY], obs[EE_POSE_KEY], loaded.state)  # as it trained
            obs["task"] = [o["task"] for o in group]
            chunk = loaded.policy.predict_action_chunk(loaded.pre(obs))
            chunks.append(loaded.post(chunk).float().cpu().numpy())
    pred = np.concatenate(chunks).astype(np.float64)
    horizon = frames.actions.shape[1]
    if pred.shape[1] < horizon:
        raise StudyError(f"{policy_dir}: the policy predicts {pred.shape[1]} steps, the evaluation needs {horizon}")
    return pred[:, :horizon]


# ---- runs ---------------------------------------------------------------------------------------
def run_dir(cfg: Stage2StudyConfig, arm: str, seed: int) -> Path:
    """``out/runs/<arm>/seed<k>``."""
    return cfg.out / "runs" / arm / f"seed{seed}"


def _newest_state(run: Path) -> dict[str, Any] | None:
    """``training_state.json`` of a run's newest checkpoint that loads (None: none does)."""
    folder, _ = newest_intact(run / "checkpoints", CHECKPOINT_FILES)
    return None if folder is None else read_json(folder / "training_state.json")


def trained_steps(run: Path) -> int:
    """Updates of a run's newest intact checkpoint (-1: none; a damaged ``last.json`` is not needed)."""
    state = _newest_state(run)
    return -1 if state is None else int(state["step"])


def resumable(run: Path, steps: int) -> bool:
    """Whether a run's newest checkpoint is of a run of ``steps`` updates (a killed run of this study).

    A run trained for another ``--steps`` is trained again instead: its λ warm-up and ramp derive
    from ``steps``, so ``train-policy --resume`` refuses the change (it would be half applied).
    """
    state = _newest_state(run)
    return state is not None and (state.get("config") or {}).get("steps") == steps


def is_finished(run: Path, steps: int) -> bool:
    """A run is finished when its checkpoint reached ``steps``, its policy is exported and it is evaluated."""
    return (trained_steps(run) == steps and (run / "summary.json").is_file() and (run / "policy/config.json").is_file()
            and (run / EVAL_FILE).is_file())


def train_args(cfg: Stage2StudyConfig, arm: str, seed: int, resume: bool) -> list[str]:
    """``umibridge train-policy`` flags of one (arm, seed): the preset with the study's overrides."""
    preset = cfg.presets / ARM_PRESETS[arm]
    spec = yaml.safe_load(preset.read_text()) or {}
    args = ["--config_path", str(preset), "--out", str(run_dir(cfg, arm, seed)), "--steps", str(cfg.steps),
            "--seed", str(seed), "--batch_size", str(cfg.batch_size),
            "--save_every", str(min(cfg.checkpoint_every, cfg.steps)),  # a killed run resumes from its last
            "--device", cfg.device, "--progress", "false", "--resume", str(resume).lower(),
            "--overwrite", str(not resume).lower(),  # a run killed before its checkpoint starts again
            "--data.datasets", str(cfg.datasets), "--data.features", str(cfg.features),
            "--data.filter", str(cfg.filter), "--data.seed", str(seed),
            "--data.robot_held_out", str(cfg.held_out_episodes)]
    if cfg.lr is not None:
        args += ["--lr", str(cfg.lr)]
    if cfg.frame_store is not None:
        args += ["--frame_store", str(cfg.frame_store)]
    if cfg.state != "relative":
        args += ["--data.state", cfg.state]
        if float((spec.get("data") or {}).get("umi_weight", 1.0)) > 0:  # the world's table tag, in the robot frame
            tag = pose_to_pos_rotvec(T_BODY_TABLE)
            args += ["--data.umi_frame_in_robot", json.dumps([round(float(v), 6) for v in np.concatenate(tag)])]
    reg = spec.get("regularizer", {})
    if reg.get("enabled", True):
        teacher = cfg.dynamics_only_teacher if arm == DYNAMICS_ONLY_ARM else cfg.teacher
        args += ["--teacher", str(teacher)]
        preset_steps = int(spec.get("steps", cfg.steps))
        for key in ("warmup_steps", "ramp_steps"):  # the preset's fraction of its run (3k, 2k of 60k)
            if key in reg:
                args += [f"--regularizer.{key}", str(max(1, round(cfg.steps * int(reg[key]) / preset_steps)))]
        if cfg.head_width is not None:
            args += ["--regularizer.head_width", str(cfg.head_width)]
    return args


def is_trained(run: Path, steps: int) -> bool:
    """The run's checkpoint reached ``steps`` and its summary and exported policy are written."""
    return trained_steps(run) == steps and (run / "summary.json").is_file() and (run / "policy/config.json").is_file()


class _TrainStep:
    """The datatrove step: rank ``r`` trains (or resumes) the ``r``-th of ``runs``, an ``(arm, seed)`` each.

    Each rank is a whole ``train-policy`` run on ``cfg.threads`` threads: on the 2-core box two 1-thread runs
    side by side each kept 3.6 updates/s (batch 16, the learning curve's runs in docs/policy.md).
    """

    def __init__(self, cfg: Stage2StudyConfig, runs: list[tuple[str, int]]) -> None:
        self.cfg, self.runs = cfg, runs

    def __call__(self, data, rank: int = 0, world_size: int = 1):
        if self.cfg.threads:
            torch.set_num_threads(self.cfg.threads)
        train_run(self.cfg, *self.runs[rank])
        yield from data or ()


def train_in_parallel(cfg: Stage2StudyConfig, runs: list[tuple[str, int]]) -> None:
    """Train the unfinished ones of ``runs`` over ``cfg.executor`` (local: one process per worker)."""
    todo = [(arm, seed) for arm, seed in runs if not is_trained(run_dir(cfg, arm, seed), cfg.steps)]
    if any(arm == DYNAMICS_ONLY_ARM for arm, _ in todo):
        ensure_dynamics_only_teacher(cfg)  # before the ranks: every one of them would train it otherwise
    if len(todo) < 2 or cfg.executor.workers < 2:
        return  # the study's loop trains it in this process
    # one logging folder per task list: datatrove's completion markers then skip finished ranks of this list only
    logs = cfg.out / "logs" / f"train_{config_hash([todo, cfg.steps, cfg.batch_size, cfg.lr])[:12]}"
    make_executor(cfg.executor, [_TrainStep(cfg, todo)], tasks=len(todo), logging_dir=logs,
                  job_name="umibridge-study-train").run()


def train_run(cfg: Stage2StudyConfig, arm: str, seed: int) -> None:
    """Train (or resume) one (arm, seed) to ``cfg.steps``; a longer run from another study is refused."""
    run = run_dir(cfg, arm, seed)
    done = trained_steps(run)
    if done > cfg.steps:
        raise StudyError(f"{run} has {done} updates, the study asks {cfg.steps}: give another --out")
    if is_trained(run, cfg.steps):
        return
    train_cfg = parse_config(PolicyTrainConfig, train_args(cfg, arm, seed, resume=resumable(run, cfg.steps)),
                             prog=f"study stage2 ({arm}, seed {seed})")
    (run / EVAL_FILE).unlink(missing_ok=True)
    policy_train.run(train_cfg)


def ensure_dynamics_only_teacher(cfg: Stage2StudyConfig) -> None:
    """Train the Dynamics-Only-LAM Stage 1 run with the teacher's own settings, unless it is there."""
    target = cfg.dynamics_only_teacher
    started = newest_intact(target / "checkpoints", LAM_FILES)[0] is not None
    if started and (target / "summary.json").is_file():
        return
    if not (cfg.teacher / "config.json").is_file():
        raise StudyError(f"{cfg.teacher}: no config.json; the Dynamics-Only-LAM teacher copies the teacher's settings")
    known = {f.name for f in fields(LamTrainConfig)}
    base = {k: v for k, v in read_json(cfg.teacher / "config.json").items() if k in known}
    base.update(features=str(cfg.features), datasets=cfg.datasets, pairs=cfg.pairs, filter=cfg.filter, out=target,
                variant="dynamics_only", resume=started, progress=False, overwrite=not started,
                threads=cfg.threads, stop_at=None, device=cfg.device, wandb=False, tensorboard=False)
    base.pop("report", None)
    if cfg.teacher_steps is not None:
        base["steps"] = cfg.teacher_steps
    log.info("training the Dynamics-Only-LAM teacher in %s", target)
    lam_train.run(LamTrainConfig(**base))


def evaluate_run(cfg: Stage2StudyConfig, arm: str, seed: int, frames: HeldOutFrames) -> dict[str, Any]:
    """Score one trained run on the held-out frames; written to ``<run>/eval/stage2_eval.json``."""
    run = run_dir(cfg, arm, seed)
    path = run / EVAL_FILE
    if path.is_file():
        return read_json(path)
    recorded = (read_json(run / "summary.json").get("held_out") or {}).get("robot", {}).get("episodes") or []
    if recorded and sorted(recorded) != sorted(frames.episodes):  # empty for arms without robot data
        raise StudyError(f"{run} held out robot episodes {recorded}, the evaluation uses {frames.episodes}")
    result = {"arm": arm, "seed": seed, "steps": trained_steps(run), "held_out": frames.episodes,
              "frames": len(frames.actions),
              "arms": action_errors(predict_chunks(run / "policy", frames, device=cfg.device), frames.actions,
                                    frames.normalizer)}
    atomic_write_json(path, result)
    return result


# ---- task success (closed loop) ------------------------------------------------------------------
SUCCESS_DIR = "success"
ALPHA = 0.05  # two-sided level of the exact McNemar test behind every success verdict
# Fewest discordant scenes at which the exact test can reach ALPHA at all (all of them one way: p = 2 * 0.5**n; 6 at
# 0.05). Below it "within noise" would be read as "no effect" although no outcome could have shown one.
MIN_DISCORDANT = next(n for n in range(1, 64) if 2 * 0.5**n < ALPHA)
CLAIMS: tuple[tuple[str, str, str, tuple[str, ...], str], ...] = (
    ("Ours > Naive Co-training", "ours", "naive_cotraining", MAIN_TASKS, "91.7 vs 73.3 %"),
    ("Ours > Dynamics-Only teacher", "ours", "dynamics_only_teacher", MAIN_TASKS, "91.7 vs 53.3 %"),
    ("Ours > Robot-only at 100 % robot data", "ours", "robot_only", BUDGET_TASKS, "95.0 vs 62.5 %"),
    ("Ours > Robot-only at 50 %", "ours_budget50", "robot_only_budget50", BUDGET_TASKS, "80.0 vs 47.5 %"),
    ("Ours > Robot-only at 25 %", "ours_budget25", "robot_only_budget25", BUDGET_TASKS, "77.5 vs 35.0 %"),
    ("Ours at 25 % > Robot-only at 100 %", "ours_budget25", "robot_only", BUDGET_TASKS, "77.5 vs 62.5 %"),
    ("Ours > Naive Co-training, transfer", "ours_transfer", "naive_transfer", TRANSFER_TASKS, "87.5 vs 67.5 %"),
    ("Ours > UMI-only, transfer", "ours_transfer", "umi_only", TRANSFER_TASKS, "87.5 vs 47.5 %"),
)
"""The paper's Stage 2 claims: (claim, arm A, arm B, tasks, the paper's mean success A vs B)."""


def evaluate_success(cfg: Stage2StudyConfig, arm: str, seed: int) -> list[dict[str, Any]]:
    """Roll one trained run out in closed loop (``umibridge evaluate-policy``); its rollout records.

    Every run is rolled out in the same evaluation scenes (``cfg.eval_seed``), so two arms are compared
    scene by scene; ``<run>/success/`` resumes like any evaluation.
    """
    from umibridge.deploy.config_evaluate import EvaluatePolicyConfig
    from umibridge.deploy.evaluate import JSONL_FILE, evaluate

    run = run_dir(cfg, arm, seed)
    device = ("cuda" if torch.cuda.is_available() else "cpu") if cfg.device == "auto" else cfg.device
    tasks = [t for t in ARM_TASKS[arm] if cfg.rollout_tasks is None or t in cfg.rollout_tasks]
    if not tasks:
        return []
    # rollouts recorded by other code, settings or weights are redone; the trained run is kept
    evaluate(EvaluatePolicyConfig(policy=str(run / "policy"), out=run / SUCCESS_DIR, tasks=tasks,
                                  rollouts=cfg.rollouts, seed=cfg.eval_seed, executor=cfg.executor,
                                  threads=max(1, cfg.threads), device=device, progress=False,
                                  max_seconds=cfg.max_rollout_s), redo_other=True)
    return [{**r, "train_seed": seed} for r in read_jsonl(run / SUCCESS_DIR / JSONL_FILE)]


def _rate(records: list[dict[str, Any]]) -> dict[str, Any]:
    from umibridge.lam.metrics import wilson_interval

    k, n = sum(r["success"] for r in records), len(records)
    lo, hi = wilson_interval(k, n)
    return {"successes": k, "n": n, "rate": k / n if n else float("nan"), "wilson95": [lo, hi]}


def success_table(success: dict[str, list[dict[str, Any]]]) -> dict[str, dict[str, Any]]:
    """``{arm: {task | "mean": {successes, n, rate, wilson95, per_seed}}}``, pooled over training seeds.

    ``mean`` weighs the arm's tasks equally (the paper's "Mean"); its interval is of the pooled count.
    """
    table: dict[str, dict[str, Any]] = {}
    for arm, records in success.items():
        tasks = sorted({r["task"] for r in records}, key=lambda t: [*MAIN_TASKS, *TRANSFER_TASKS].index(t)
                       if t in (*MAIN_TASKS, *TRANSFER_TASKS) else 99)
        seeds = sorted({r["train_seed"] for r in records})
        row: dict[str, Any] = {}
        for task in tasks:
            rows = [r for r in records if r["task"] == task]
            row[task] = {**_rate(rows), "per_seed": [_rate([r for r in rows if r["train_seed"] == s])["rate"]
                                                     for s in seeds]}
        row["mean"] = {**_rate(records), "rate": float(np.mean([row[t]["rate"] for t in tasks])) if tasks else 0.0,
                       "per_seed": [float(np.mean([row[t]["per_seed"][i] for t in tasks])) for i in range(len(seeds))]}
        table[arm] = row
    return table


def paired_comparison(success: dict[str, list[dict[str, Any]]], a: str, b: str,
                      tasks: tuple[str, ...]) -> dict[str, Any] | None:
    """Arm ``a`` against ``b`` on the scenes both were rolled out in: difference, spread, exact McNemar test.

    Rollouts are paired by (training seed, task, scene). The difference is the mean success of ``a`` minus
    ``b`` over the pairs; its spread is the standard deviation of the per-seed differences; the test is the
    two-sided exact binomial test on the discordant pairs (McNemar). ``p < ALPHA`` reads "better" or "worse",
    anything else "within noise", or "undecidable" when there are fewer than :data:`MIN_DISCORDANT` discordant
    pairs (no outcome of them could reach ``ALPHA``: both arms near the floor, or the ceiling). None when either
    arm was not rolled out on these tasks.
    """
    from scipy.stats import binomtest

    key = lambda r: (r["train_seed"], r["task"], r["index"])  # noqa: E731
    ra = {key(r): r["success"] for r in success.get(a, []) if r["task"] in tasks}
    rb = {key(r): r["success"] for r in success.get(b, []) if r["task"] in tasks}
    common = sorted(set(ra) & set(rb))
    if not common:
        return None
    only_a = sum(ra[k] and not rb[k] for k in common)
    only_b = sum(rb[k] and not ra[k] for k in common)
    per_seed = [float(np.mean([ra[k] - rb[k] for k in common if k[0] == s])) for s in sorted({k[0] for k in common})]
    p = binomtest(only_a, only_a + only_b).pvalue if only_a + only_b else 1.0
    diff = float(np.mean([ra[k] - rb[k] for k in common]))
    if p < ALPHA:
        verdict = "better" if diff > 0 else "worse"
    else:
        verdict = "within noise" if only_a + only_b >= MIN_DISCORDANT else "undecidable"
    return {"a": a, "b": b, "pairs": len(common), "a_rate": float(np.mean([ra[k] for k in common])),
            "b_rate": float(np.mean([rb[k] for k in common])), "difference": diff,
            "per_seed": per_seed, "std_over_seeds": float(np.std(per_seed, ddof=1)) if len(per_seed) > 1 else 0.0,
            "only_a": only_a, "only_b": only_b, "p_value": float(p), "verdict": verdict}


def claim_verdicts(success: dict[str, list[dict[str, Any]]]) -> list[dict[str, Any]]:
    """Every paper claim: the paired comparison when both arms ran, else "not run"."""
    out = []
    for claim, a, b, tasks, paper in CLAIMS:
        c = paired_comparison(success, a, b, tasks)
        out.append({"claim": claim, "paper": paper, "tasks": list(tasks),
                    **(c if c is not None else {"a": a, "b": b, "verdict": "not run"})})
    return out


# ---- aggregate, table, chart --------------------------------------------------------------------
def aggregate(results: dict[str, list[dict[str, Any]]]) -> dict[str, dict[str, dict[str, dict[str, float]]]]:
    """``{row: {arm: {column: {mean, std, n}}}}`` over seeds (std with ddof 1; 0 for one seed)."""
    table: dict[str, Any] = {}
    for row, evals in results.items():
        table[row] = {}
        for arm in ARM_ORDER:
            table[row][arm] = {}
            for col in (*PHYSICAL, *NORMALISED):
                table[row][arm][col] = spread_over_seeds([e["arms"][arm][col] for e in evals])
    return table


def headline(cell: dict[str, dict[str, dict[str, float]]]) -> tuple[float, float]:
    """Mean over both arms of the headline column, and the larger of the two arms' spreads."""
    return (float(np.mean([cell[a][HEADLINE]["mean"] for a in ARM_ORDER])),
            float(max(cell[a][HEADLINE]["std"] for a in ARM_ORDER)))


def comparisons(table: dict[str, Any], arms: list[str]) -> list[dict[str, Any]]:
    """Each arm against ``ours`` on the headline error: lower / higher, or "within noise".

    A difference no larger than the larger of the two rows' spreads over seeds is reported as "within noise". A row
    with one seed has no spread to compare with: its verdict is "one seed: no spread" (none is given).
    """
    if REFERENCE_ARM not in table:
        return []
    ref, ref_std = headline(table[REFERENCE_ARM])
    out = []
    for arm in arms:
        if arm == REFERENCE_ARM:
            continue
        value, std = headline(table[arm])
        noise = max(std, ref_std)
        diff = ref - value
        seeds = min(table[a][ARM_ORDER[0]][HEADLINE]["n"] for a in (arm, REFERENCE_ARM))
        if seeds < 2:
            verdict = "one seed: no spread"
        else:
            verdict = "within noise" if abs(diff) <= noise else ("ours lower" if diff < 0 else "ours higher")
        out.append({"arm": arm, "ours": ref, "other": value, "difference": diff, "noise": noise, "verdict": verdict})
    return out


def plot_study(path: Path, table: dict[str, Any], baselines: dict[str, Any]) -> Path:
    """PNG: the headline error per row (left / right bars, ± std over seeds), baselines as reference lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(table)
    x = np.arange(len(rows))
    fig, ax = plt.subplots(figsize=(1.4 * len(rows) + 2.5, 3.8))
    for i, arm in enumerate(ARM_ORDER):
        ax.bar(x + (i - 0.5) * 0.38, [table[r][arm][HEADLINE]["mean"] for r in rows], 0.38,
               yerr=[table[r][arm][HEADLINE]["std"] for r in rows], capsize=3, label=f"{arm} arm")
    for (name, base), style in zip(baselines.items(), ("--", ":", "-."), strict=False):
        ax.axhline(np.mean([base[a][HEADLINE] for a in ARM_ORDER]), color="grey", ls=style, label=f"{name} (baseline)")
    ax.set_xticks(x, [r.replace("_", "\n") for r in rows], fontsize=8)
    ax.set(ylabel="held-out pose RMSE (normalised)", title="Stage 2 study: held-out robot action error")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return path


def _cell(c: dict[str, float], scale: float = 1.0) -> str:
    if c.get("n", 2) < 2:  # one seed: no spread to show
        return f"{c['mean'] * scale:.3g}"
    return f"{c['mean'] * scale:.3g} ± {c['std'] * scale:.2g}"


ARM_LABELS = {"robot_only": "Robot-only", "umi_only": "UMI-only", "naive_cotraining": "Naive Co-training",
              "dynamics_only_teacher": "Dynamics-Only teacher", "ours": "Ours", "naive_transfer": "Naive Co-training",
              "ours_transfer": "Ours"}


def _success_cell(table: dict[str, Any], arm: str, task: str) -> str:
    c = table.get(arm, {}).get(task)
    if c is None:
        return "—"
    lo, hi = c["wilson95"]
    return f"{100 * c['rate']:.0f} % ({c['successes']}/{c['n']}) [{100 * lo:.0f}–{100 * hi:.0f}]"


def _success_table(table: dict[str, Any], arms: list[str], rows: list[str],
                   labels: list[str] | None = None) -> list[str]:
    """One of the paper's tables.

    An arm's Mean only where its tasks are exactly this table's, else "—" (Robot-only has two of the main table's
    three tasks, UMI-only none).
    """
    head = " | ".join(ARM_LABELS.get(a, a) for a in arms)
    out = [f"| task | {head} |", "|---|" + "---|" * len(arms)]
    tasks = {r for r in rows if r != "mean"}
    for row, label in zip(rows, labels or rows, strict=True):
        cells = [_success_cell(table, a, row) if row != "mean" or set(table.get(a, {})) - {"mean"} == tasks else "—"
                 for a in arms]
        out.append(f"| {label} | " + " | ".join(cells) + " |")
    return out


def success_markdown(summary: dict[str, Any]) -> list[str]:
    """The paper's three Stage 2 tables from the rollouts, and a verdict for each of its claims."""
    table, claims = summary["success"], summary["claims"]
    lines = ["## Task success in closed loop (the paper's metric)", "",
             f"{summary['rollouts']} rollouts per task and run on the simulated Marvin, in the same held-out scenes "
             f"for every run (evaluation seed {summary['eval_seed']}); counts pooled over the training seeds "
             f"{summary['seeds']}. Cells: success rate (successes/rollouts) [Wilson 95 % interval]. Mean weighs the "
             "tasks equally, as the paper does. Predicates and horizons: docs/policy.md (\"Closed-loop task "
             "success\").", "",
             "### Main comparison (paper: Naive 73.3 %, Dynamics-Only 53.3 %, Ours 91.7 %)", ""]
    lines += _success_table(table, ["robot_only", "umi_only", "naive_cotraining", "dynamics_only_teacher", "ours"],
                            [*MAIN_TASKS, "mean"], [*MAIN_TASKS, "Mean"])
    budgets = [("25 %", "robot_only_budget25", "ours_budget25"), ("50 %", "robot_only_budget50", "ours_budget50"),
               ("100 %", "robot_only", "ours")]
    if any(a in table for _, *arms in budgets for a in arms):
        lines += ["", "### Robot-data efficiency (paper, mean of the two tasks: Robot-only 35.0 / 47.5 / 62.5 %, "
                  "Ours 77.5 / 80.0 / 95.0 %)", "",
                  "| robot data | " + " | ".join(f"{w} {t}" for t in (*BUDGET_TASKS, "mean")
                                                  for w in ("Robot-only", "Ours")) + " |",
                  "|---|" + "---|" * (2 * (len(BUDGET_TASKS) + 1))]
        for label, ro, ours in budgets:
            cells = []
            for task in (*BUDGET_TASKS, "mean"):
                for arm in (ro, ours):
                    cells.append(_success_cell(table, arm, task) if task != "mean" else _budget_mean(table, arm))
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
    if any(a in table for a in ("naive_transfer", "ours_transfer", "umi_only")):
        lines += ["", "### Transfer from UMI demonstrations, no task robot data (paper: UMI-only 47.5 %, Naive "
                  "67.5 %, Ours 87.5 %)", ""]
        lines += _success_table(table, ["umi_only", "naive_transfer", "ours_transfer"], [*TRANSFER_TASKS, "mean"],
                                [*TRANSFER_TASKS, "Mean"])
    lines += ["", "### The paper's claims", "",
              "Paired by (training seed, task, scene): difference of success rates A − B (± its standard deviation "
              f"over seeds), the discordant scenes, and the exact McNemar test; p < {ALPHA} reads better / worse, "
              f"anything else within noise; with fewer than {MIN_DISCORDANT} discordant scenes no outcome could reach "
              f"p < {ALPHA}, so the claim is undecidable here (not evidence of no effect).", "",
              "| claim | paper | here A vs B | A − B | A only / B only | p | verdict |",
              "|---|---|---|---|---|---|---|"]
    for c in claims:
        if c["verdict"] == "not run":
            lines.append(f"| {c['claim']} | {c['paper']} | — | — | — | — | not run ({c['a']} / {c['b']}) |")
            continue
        lines.append(f"| {c['claim']} | {c['paper']} | {100 * c['a_rate']:.1f} vs {100 * c['b_rate']:.1f} % "
                     f"({c['pairs']} pairs) | {100 * c['difference']:+.1f} ± {100 * c['std_over_seeds']:.1f} pp | "
                     f"{c['only_a']} / {c['only_b']} | {c['p_value']:.3g} | {c['verdict']} |")
    return lines + ["", *floor_reading(table, claims), ""]


def floor_reading(table: dict[str, Any], claims: list[dict[str, Any]]) -> list[str]:
    """Whether these rollouts could have shown the paper's effects: the verdicts counted, the arms' success."""
    run = [c for c in claims if c["verdict"] != "not run"]
    if not run:
        return []
    counts = {v: sum(c["verdict"] == v for c in run) for v in ("better", "worse", "within noise", "undecidable")}
    best = max(table, key=lambda arm: table[arm]["mean"]["rate"])
    line = (f"**Could this show an effect?** Of {len(run)} claim{'s' * (len(run) != 1)} run: "
            + ", ".join(f"{n} {v}" for v, n in counts.items() if n) + ". "
            f"The best arm, {best}, succeeds in {table[best]['mean']['successes']} of {table[best]['mean']['n']} "
            "rollouts.")
    if counts["undecidable"]:
        line += (f" An undecidable claim has fewer than {MIN_DISCORDANT} scenes where one arm succeeds and the other "
                 "fails: the arms sit at the floor (or both at the ceiling), and the page cannot say whether the "
                 "method helps.")
    return [line]


def _budget_mean(table: dict[str, Any], arm: str) -> str:
    cells = [table.get(arm, {}).get(t) for t in BUDGET_TASKS]
    if any(c is None for c in cells):
        return "—"
    return f"{100 * float(np.mean([c['rate'] for c in cells])):.1f} %"


def results_markdown(cfg: Stage2StudyConfig, summary: dict[str, Any], argv: list[str] | None) -> str:
    """The study's page: how it ran, the physical and normalised tables, the comparisons with Ours."""
    table, base = summary["table"], summary["baselines"]
    arms_hdr = " | ".join(f"{label} {a[0].upper()}" for label, _ in PHYSICAL.values() for a in ARM_ORDER)
    norm_hdr = " | ".join(f"{label} {a[0].upper()}" for label in NORMALISED.values() for a in ARM_ORDER)
    lines = [
        "# Stage 2 study on the synthetic world", "",
        f"- command: `umibridge study stage2 {' '.join(argv or [])}`".rstrip(),
        f"- world: `{cfg.world}`; teacher `{cfg.teacher}`; Dynamics-Only-LAM teacher `{cfg.dynamics_only_teacher}`",
        "- presets: " + ", ".join(f"`{cfg.presets / ARM_PRESETS[a]}`" for a in cfg.arms),
        f"- per run: {cfg.steps} updates of batch {cfg.batch_size}, the tiny SmolVLA; seeds {cfg.seeds}; "
        f"query head width {cfg.head_width or 'preset'}; state {cfg.state} (docs/policy.md, \"The state convention\")",
        f"- evaluation: {summary['frames']} frames of the held-out robot episodes {summary['held_out']} "
        f"(never trained on by any arm), chunk of {summary['chunk']} steps",
        f"- runs evaluated: {summary['runs_done']} of {summary['runs']}"
        + (f"; not trained yet (`--train false`): {', '.join(summary['untrained'])}" if summary.get("untrained")
           else ""),
        f"- compute of the evaluated runs, over every invocation: ≈{summary['compute']['train_s'] / 3600:.2f} h of "
        f"training (each run's updates over its updates/s) and {summary['compute']['rollout_worker_s'] / 3600:.2f} h "
        f"of rollout worker time ({summary['compute']['rollouts']} rollouts)",
        f"- wall time of this invocation: {summary['seconds']:.0f} s on {platform.machine()} with "
        f"{os.cpu_count()} cores ({platform.processor() or platform.platform()}), {cfg.threads} thread(s); "
        f"Python {sys.version.split()[0]}",
        "",
    ]
    if summary.get("success"):
        lines += success_markdown(summary)
    lines += [
        "## Offline: held-out robot action error (secondary)", "",
        "Open-loop chunk error on a few held-out episodes says nothing of closed-loop recovery; it is kept "
        "beside the hold-still, mean-action and repeat-last-motion baselines. The last copies the relative state "
        "(the motion since the previous frame) into every row: a relative-state policy that scores near it may "
        "have learnt only that copy, which fails in closed loop (docs/policy.md, \"The state convention\").", "",
        "Mean ± standard deviation over seeds. L / R = left / right arm. Physical errors are on the "
        "chunk's integrated trajectory (the poses at t+1..t+H relative to t, averaged over the chunk); "
        "normalised RMSEs are of the per-step actions, z-scored with Stage 1's rule by the training robot "
        "episodes (predicting their mean scores about 1.0). Lower is better everywhere.", "",
        f"| arm | {arms_hdr} |", "|---|" + "---|" * (len(PHYSICAL) * 2),
    ]
    label = {row: row if cell["left"][HEADLINE]["n"] == len(cfg.seeds) else f"{row} (n={cell['left'][HEADLINE]['n']})"
             for row, cell in table.items()}
    for row, cell in table.items():
        lines.append(f"| {label[row]} | " + " | ".join(_cell(cell[a][c], scale) for c, (_, scale) in PHYSICAL.items()
                                                 for a in ARM_ORDER) + " |")
    for name, b in base.items():
        lines.append(f"| *{name}* | " + " | ".join(f"{b[a][c] * scale:.3g}" for c, (_, scale) in PHYSICAL.items()
                                                   for a in ARM_ORDER) + " |")
    lines += ["", f"| arm | {norm_hdr} |", "|---|" + "---|" * (len(NORMALISED) * 2)]
    for row, cell in table.items():
        lines.append(f"| {label[row]} | " + " | ".join(_cell(cell[a][c]) for c in NORMALISED for a in ARM_ORDER) + " |")
    for name, b in base.items():
        lines.append(f"| *{name}* | " + " | ".join(f"{b[a][c]:.3g}" for c in NORMALISED for a in ARM_ORDER) + " |")
    if summary["comparisons"]:
        lines += ["", "## Each arm against Ours (normalised pose RMSE, mean of both arms)", "",
                  "| arm | Ours | arm's | Ours − arm | noise (larger std) | verdict |", "|---|---|---|---|---|---|"]
        for c in summary["comparisons"]:
            lines.append(f"| {c['arm']} | {c['ours']:.3f} | {c['other']:.3f} | {c['difference']:+.3f} | "
                         f"{c['noise']:.3f} | {c['verdict']} |")
    lines += ["", f"![held-out pose RMSE per arm]({Path(summary['png']).name})", ""]
    return "\n".join(lines)


# ---- the study ----------------------------------------------------------------------------------
def run(cfg: Stage2StudyConfig, argv: list[str] | None = None) -> dict[str, Any]:
    """Train (or resume) and evaluate every (arm, seed), seed by seed; rewrite the outputs after each run.

    A seed's unfinished runs train side by side over ``cfg.executor`` (one process per worker), then
    each is evaluated in turn.

    Seeds are the outer loop and the page is rewritten after every evaluated run, so an interrupted
    study already shows one seed of every arm, and its ``runs`` line says how many are done.

    Each run is scored twice: task success over ``cfg.rollouts`` closed-loop rollouts per task of its
    experiments (:data:`~umibridge.policy.config_study.ARM_TASKS`; skipped with ``--rollouts 0``), and the
    offline held-out action error.

    Returns:
        ``{success, claims, table, baselines, comparisons, held_out, frames, chunk, runs_done, runs, seconds,
        json, png, results_md}``.
    """
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    t0 = time.perf_counter()
    frames: HeldOutFrames | None = None
    results: dict[str, list[dict[str, Any]]] = {}
    success: dict[str, list[dict[str, Any]]] = {}
    summary: dict[str, Any] = {}
    untrained: list[str] = []  # with --train false: the runs the page cannot show yet
    for seed in cfg.seeds:
        if cfg.train:
            train_in_parallel(cfg, [(arm, seed) for arm in cfg.arms])  # this seed's runs side by side
        for arm in cfg.arms:
            folder = run_dir(cfg, arm, seed)
            if not cfg.train and not is_trained(folder, cfg.steps):
                untrained.append(f"{arm} seed {seed}")
                continue
            if not is_finished(folder, cfg.steps):
                if arm == DYNAMICS_ONLY_ARM:
                    ensure_dynamics_only_teacher(cfg)
                train_run(cfg, arm, seed)
            if frames is None:  # decoded once: every arm's tiny SmolVLA reads the same robot dataset and chunk
                robot = read_json(folder / "summary.json")["config"]["data"]["robot_dataset"]
                chunk = int(read_json(folder / "policy/config.json")["chunk_size"])
                frames = load_held_out(cfg.datasets, robot, cfg.held_out_episodes, chunk, cfg.eval_frames)
            results.setdefault(arm, []).append(evaluate_run(cfg, arm, seed, frames))
            if cfg.rollouts:
                success.setdefault(arm, []).extend(evaluate_success(cfg, arm, seed))
            summary = write_outputs(cfg, results, frames, time.perf_counter() - t0, argv, success)
    if frames is None:
        raise StudyError(f"--train false and no run of {cfg.arms} x seeds {cfg.seeds} under {cfg.out / 'runs'} has "
                         f"finished {cfg.steps} updates: nothing to report")
    if untrained:
        summary = write_outputs(cfg, results, frames, time.perf_counter() - t0, argv, success, untrained)
    return summary


def compute_spent(cfg: Stage2StudyConfig, results: dict[str, list[dict[str, Any]]],
                  success: dict[str, list[dict[str, Any]]]) -> dict[str, float]:
    """What the evaluated runs cost (seconds), summed over every invocation that trained or rolled them out.

    Training seconds are each run's updates over its updates/s (``summary.json``: the rate of its last
    invocation, so a run resumed on other hardware is an estimate); rollout hours are the rollouts' own wall
    times (worker time: with 2 workers the wall clock is about half).
    """
    train_s = 0.0
    for arm, evals in results.items():
        for e in evals:
            summary = read_json(run_dir(cfg, arm, int(e["seed"])) / "summary.json")
            train_s += summary["steps"] / summary["steps_per_s"] if summary.get("steps_per_s") else 0.0
    rollout_s = sum(float(r["wall_s"]) for records in success.values() for r in records)
    return {"runs": sum(map(len, results.values())), "train_s": round(train_s, 1),
            "rollout_worker_s": round(rollout_s, 1), "rollouts": sum(map(len, success.values()))}


def write_outputs(cfg: Stage2StudyConfig, results: dict[str, list[dict[str, Any]]], frames: HeldOutFrames,
                  seconds: float, argv: list[str] | None,
                  success: dict[str, list[dict[str, Any]]] | None = None,
                  untrained: list[str] | None = None) -> dict[str, Any]:
    """The aggregate of the evaluated runs: ``<out>/study.json``, and the page, its JSON and chart.

    ``untrained``: the runs left out by ``--train false`` (named on the page).
    """
    success = success or {}
    table = aggregate(results)
    baselines = {name: action_errors(pred, frames.actions, frames.normalizer)
                 for name, pred in (("mean action", frames.mean_action), ("hold still", frames.hold_still),
                                    ("repeat last motion", frames.last_motion))}
    png = plot_study(cfg.results_md.with_suffix(".png"), table, baselines)
    summary = {"success": success_table(success), "claims": claim_verdicts(success), "rollouts": cfg.rollouts,
               "eval_seed": cfg.eval_seed,
               "table": table, "baselines": baselines, "comparisons": comparisons(table, list(table)),
               "held_out": frames.episodes, "frames": len(frames.actions), "chunk": int(frames.actions.shape[1]),
               "arms": cfg.arms, "seeds": cfg.seeds, "steps": cfg.steps, "batch_size": cfg.batch_size,
               "state": cfg.state,
               "runs_done": sum(map(len, results.values())), "runs": len(cfg.arms) * len(cfg.seeds),
               "untrained": list(untrained or []),
               "seconds": round(seconds, 1), "png": str(png), "json": str(cfg.results_md.with_suffix(".json")),
               "results_md": str(cfg.results_md)}
    summary["compute"] = compute_spent(cfg, results, success)
    atomic_write_json(cfg.out / "study.json", summary)
    atomic_write_json(cfg.results_md.with_suffix(".json"), summary)
    atomic_write_text(cfg.results_md, results_markdown(cfg, summary, argv))
    return summary


def main(argv: list[str] | None = None) -> int:
    """CLI entry: ``umibridge study stage2 [--world DIR] [--arms [...]] [--seeds [0,1]] [--steps N] ...``."""
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    argv = list(sys.argv[1:] if argv is None else argv)
    cfg = parse_config(Stage2StudyConfig, argv, prog="umibridge study stage2")
    summary = run(cfg, argv)
    for arm, row in summary["success"].items():
        print(f"{arm:>24}: success {100 * row['mean']['rate']:.0f} % over {row['mean']['n']} rollouts")
    for c in summary["claims"]:
        print(f"{c['verdict']:>15}: {c['claim']}")
    for row in summary["table"]:
        value, std = headline(summary["table"][row])
        print(f"{row:>24}: pose RMSE {value:.3f} ± {std:.3f}")
    for c in summary["comparisons"]:
        print(f"{c['verdict']:>15}: ours vs {c['arm']}")
    print(f"study stage2: wrote {cfg.results_md} in {summary['seconds']:.0f} s")
    return 0
