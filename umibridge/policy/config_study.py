"""``umibridge study stage2``'s configuration: the arms, seeds and world (see :mod:`umibridge.policy.study`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from umibridge.config import ConfigError
from umibridge.executors import ExecutorConfig, available_cores
from umibridge.schema import STATE_CONVENTIONS

# arm -> preset file under ``presets`` (pipelines/policy_<arm>.yaml).
ARM_PRESETS: dict[str, str] = {
    "robot_only": "policy_robot_only.yaml",
    "umi_only": "policy_umi_only.yaml",
    "naive_cotraining": "policy_naive_cotraining.yaml",
    "dynamics_only_teacher": "policy_dynamics_only_teacher.yaml",
    "ours": "policy_ours.yaml",
    "robot_only_budget50": "policy_robot_only_budget50.yaml",
    "naive_budget50": "policy_naive_budget50.yaml",
    "ours_budget50": "policy_ours_budget50.yaml",
    "robot_only_budget25": "policy_robot_only_budget25.yaml",
    "naive_budget25": "policy_naive_budget25.yaml",
    "ours_budget25": "policy_ours_budget25.yaml",
    "naive_transfer": "policy_naive_transfer.yaml",
    "ours_transfer": "policy_ours_transfer.yaml",
}
TINY_POLICY_LR = 1e-3
"""Peak LR for the tiny policies trained from random weights (the demo, this study). SmolVLA's preset 1e-4 is for
post-training a pretrained VLA: on the ``stage2`` world it left Robot-only at a held-out pose RMSE of 0.71 after 500
updates, against 0.29 at 1e-3 (docs/policy.md, "Learning curve")."""
STUDY_SCALES: dict[str, dict[str, object]] = {
    # 8,000 updates of batch 16: the fewest at which any arm succeeded in closed loop on the stage2 world (at 2,000
    # none did, 0 of 15; docs/policy.md "Learning curve"). 19 min per run on one core from the frame store.
    "cpu": {"steps": 8000, "batch_size": 16, "seeds": [0, 1], "device": "cpu"},
    # For a GPU: 5x the updates at 4x the batch, 3 seeds. Not yet run (no GPU was lent to this work).
    "gpu": {"steps": 10000, "batch_size": 64, "seeds": [0, 1, 2], "device": "cuda"},
}
"""``--scale``: the defaults of ``steps``, ``batch_size``, ``seeds`` and ``device`` (each flag given wins)."""
DEFAULT_ARMS = ("robot_only", "umi_only", "naive_cotraining", "dynamics_only_teacher", "ours")
DYNAMICS_ONLY_ARM = "dynamics_only_teacher"

# The paper's three real-robot experiments: which tasks each scores, and its arms (rows of its table).
MAIN_TASKS = ("stain_wiping", "shirt_folding", "produce_sorting")  # Table: Naive / Dynamics-Only / Ours
BUDGET_TASKS = ("stain_wiping", "produce_sorting")  # Fig. (a, b): Robot-only vs Ours at 25 / 50 / 100 %
TRANSFER_TASKS = ("cup_placement", "snack_placement")  # no task robot data: UMI-only / Naive / Ours
ARM_TASKS: dict[str, tuple[str, ...]] = {
    "robot_only": BUDGET_TASKS,
    "umi_only": TRANSFER_TASKS,
    "naive_cotraining": MAIN_TASKS,
    "dynamics_only_teacher": MAIN_TASKS,
    "ours": MAIN_TASKS,
    "robot_only_budget50": BUDGET_TASKS,
    "naive_budget50": BUDGET_TASKS,
    "ours_budget50": BUDGET_TASKS,
    "robot_only_budget25": BUDGET_TASKS,
    "naive_budget25": BUDGET_TASKS,
    "ours_budget25": BUDGET_TASKS,
    "naive_transfer": TRANSFER_TASKS,
    "ours_transfer": TRANSFER_TASKS,
}
"""arm -> the tasks its closed-loop success is measured on (the experiments it is a row of)."""


def _every_core() -> ExecutorConfig:
    return ExecutorConfig(workers=available_cores())


@dataclass
class Stage2StudyConfig:
    """The Stage 2 study (``umibridge study stage2 --help``)."""

    out: Path = Path("outputs/study_stage2")
    """study folder (``runs/<arm>/seed<k>/``, ``lam_dynamics_only/``, ``study.json``)."""
    world: Path = Path("outputs/stage2_world")
    """a demo output folder (``umibridge demo --scale stage2 --out outputs/stage2_world`` builds the study's world:
    12 robot episodes per task; the ``small`` world's 2 per task trained no arm past "hold still"); ``datasets``,
    ``features``, ``filter``, ``pairs`` and ``teacher`` default to its sub-folders of those names (``teacher``:
    ``lam``)."""
    datasets: Path | None = None
    """converted LeRobot datasets (the UMI and robot ones the presets name)."""
    features: Path | None = None
    """feature cache with both datasets' wrist cameras."""
    filter: Path | None = None
    """``umibridge filter`` output."""
    pairs: Path | None = None
    """``umibridge pair`` output (only to train the Dynamics-Only-LAM teacher)."""
    teacher: Path | None = None
    """the Stage 1 run of the regularized arms."""
    dynamics_only_teacher: Path | None = None
    """a Stage 1 ``dynamics_only`` run for that arm (None: ``out/lam_dynamics_only``, trained with the teacher's own
    settings if absent)."""
    teacher_steps: int | None = None
    """updates of that Dynamics-Only-LAM run (None: the teacher's own)."""
    arms: list[str] = field(default_factory=lambda: list(DEFAULT_ARMS))
    """the arms to train, rows of the table (keys of ``ARM_PRESETS``)."""
    presets: Path = Path("pipelines")
    """the folder of the ``policy_*.yaml`` presets."""
    scale: str = "cpu"
    """``cpu`` or ``gpu`` (:data:`STUDY_SCALES`): the defaults of the next four settings."""
    steps: int | None = None
    """policy updates per run (None: the scale's). On the ``stage2`` world at batch 16 and lr 1e-3 the held-out pose
    RMSE keeps falling to 8,000 (Robot-only 0.170 / 0.132 / 0.095 at 2,000 / 4,000 / 8,000), and only at 8,000 did a
    policy succeed in closed loop (docs/policy.md, "Learning curve" and "Why the closed loop fails")."""
    batch_size: int | None = None
    """samples per update (None: the scale's)."""
    lr: float | None = TINY_POLICY_LR
    """peak learning rate of every arm (LeRobot's warm-up and cosine decay, scaled to ``steps``). 1e-3 suits the tiny
    SmolVLA from random weights: on the ``stage2`` world, Robot-only after 500 updates of batch 16 reached a
    flow-matching loss of 0.56 at 1e-3 and 2.15 at SmolVLA's preset 1e-4 (docs/policy.md, "Learning curve").
    None = the policy preset's (1e-4, for post-training a pretrained VLA)."""
    state: str = "absolute"
    """every arm's ``--data.state``: ``absolute`` (the TCP pose; the UMI poses mapped into the robot frame by the
    synthetic world's table pose, ``synth.render.T_BODY_TABLE``) or ``relative`` (the paper's). Absolute by default:
    with the relative state no policy succeeded in closed loop (0 of 35 in each of eight runs of 2,000-8,000
    updates), with the absolute one the study's arms do (docs/policy.md, "The state convention")."""
    head_width: int | None = 64
    """query head width (None: the preset's 256; 64 fits the 64-wide tiny VLM, as the demo)."""
    seeds: list[int] | None = None
    """training seeds, None: the scale's (each sets the policy init, the noise, the sampler and the budget draw)."""
    held_out_episodes: int = 5
    """N robot episodes, never trained on by any arm: the evaluation set, the last episode of each task in turn
    (``data.robot_held_out``; 5: one of each task)."""
    eval_frames: int = 96
    """held-out frames evaluated (evenly thinned over the held-out episodes)."""
    checkpoint_every: int = 1000
    """updates between a run's checkpoints (capped at ``steps``): an interrupted study resumes each unfinished run
    from its last one. 1,000 updates are ~8 min of one core here (2.1 updates/s for the co-training arms at batch
    16) and ~6 MB of checkpoint."""
    train: bool = True
    """train (or resume) the unfinished runs. False: train nothing; the finished runs are evaluated and the page
    aggregates them, listing the runs still to train (a study continued later, reported now)."""
    frame_store: Path | None = None
    """where every run reads its cameras from, decoded once at the policy's size (``train-policy --frame_store``;
    the same batches as decoding, bit for bit). None: ``<world>/frame_store``, shared by every study of the world;
    ``--decode_videos true`` decodes instead."""
    decode_videos: bool = False
    """decode every sample's frames from the videos (no frame store)."""
    threads: int = 1
    """CPU threads for training and evaluation (1: two threads on a shared 2-core box ran small updates several times
    slower, from oversubscription)."""
    device: str | None = None
    """None: the scale's; ``cpu``, ``cuda`` or ``auto``."""
    results_md: Path = Path("docs/results/stage2_synthetic.md")
    """where the table goes (the PNG and JSON go beside it)."""
    rollouts: int = 20
    """closed-loop rollouts per task and run (``umibridge evaluate-policy``; the paper: 20); 0 skips task success."""
    rollout_tasks: list[str] | None = None
    """only these tasks of each arm's experiments are rolled out (None: all of them)."""
    max_rollout_s: float | None = None
    """cap every rollout at this many seconds (quick checks; None: each task's documented horizon)."""
    eval_seed: int = 0
    """seed of the evaluation scenes: every run is rolled out in the same scenes (paired comparisons)."""
    executor: ExecutorConfig = field(default_factory=_every_core)
    """where the rollout shards run (local: one process per core)."""

    def __post_init__(self) -> None:
        if self.state not in STATE_CONVENTIONS:
            raise ConfigError(f"state must be one of {STATE_CONVENTIONS}, got {self.state!r}")
        if self.scale not in STUDY_SCALES:
            raise ConfigError(f"unknown scale {self.scale!r}; choose one of {sorted(STUDY_SCALES)}")
        for name, value in STUDY_SCALES[self.scale].items():
            if getattr(self, name) is None:
                setattr(self, name, list(value) if isinstance(value, list) else value)
        self.out, self.world, self.presets, self.results_md = (Path(self.out), Path(self.world), Path(self.presets),
                                                              Path(self.results_md))
        for name, sub in (("datasets", "datasets"), ("features", "features"), ("filter", "filter"),
                          ("pairs", "pairs"), ("teacher", "lam")):
            value = getattr(self, name)
            setattr(self, name, self.world / sub if value is None else Path(value))
        if self.decode_videos and self.frame_store is not None:
            raise ConfigError("frame_store and decode_videos are exclusive: the runs read one or the other")
        self.frame_store = None if self.decode_videos else Path(self.frame_store or self.world / "frame_store")
        if self.dynamics_only_teacher is None:
            self.dynamics_only_teacher = self.out / "lam_dynamics_only"
        self.dynamics_only_teacher = Path(self.dynamics_only_teacher)
        unknown = sorted(set(self.arms) - set(ARM_PRESETS))
        if not self.arms or unknown or len(set(self.arms)) != len(self.arms):
            raise ConfigError(f"arms must be distinct names from {list(ARM_PRESETS)}; got {self.arms}")
        if len(self.seeds) < 1 or len(set(self.seeds)) != len(self.seeds):
            raise ConfigError(f"seeds must be distinct and non-empty, got {self.seeds}")
        if self.lr is not None and not self.lr > 0:
            raise ConfigError(f"lr must be > 0 (or None for the preset's), got {self.lr}")
        if (self.steps < 1 or self.batch_size < 1 or self.eval_frames < 1 or self.checkpoint_every < 1
                or self.threads < 0):
            raise ConfigError("steps, batch_size, eval_frames and checkpoint_every must be >= 1 and threads >= 0")
        if self.held_out_episodes < 1:
            raise ConfigError("held_out_episodes must be >= 1: the metric is computed on held-out robot episodes")
        if self.head_width is not None and self.head_width < 1:
            raise ConfigError(f"head_width must be >= 1, got {self.head_width}")
        unknown_tasks = sorted(set(self.rollout_tasks or ()) - {t for ts in ARM_TASKS.values() for t in ts})
        if unknown_tasks or (self.rollout_tasks is not None and not self.rollout_tasks):
            raise ConfigError(f"rollout_tasks must be tasks of the study's experiments, got {self.rollout_tasks}")
        if self.max_rollout_s is not None and self.max_rollout_s <= 0:
            raise ConfigError(f"max_rollout_s must be > 0, got {self.max_rollout_s}")
        if self.rollouts < 0 or self.eval_seed < 0:
            raise ConfigError(f"rollouts and eval_seed must be >= 0, got {self.rollouts}, {self.eval_seed}")
        if self.teacher_steps is not None and self.teacher_steps < 1:
            raise ConfigError(f"teacher_steps must be >= 1, got {self.teacher_steps}")
        if self.device not in ("auto", "cpu", "cuda"):
            raise ConfigError(f"device must be auto, cpu or cuda, got {self.device!r}")
        missing = [self.presets / ARM_PRESETS[a] for a in self.arms if not (self.presets / ARM_PRESETS[a]).is_file()]
        if missing:
            raise ConfigError(f"presets not found: {[str(p) for p in missing]} (--presets names their folder)")
