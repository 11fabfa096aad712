"""``umibridge study stage1-ablation``: the five Stage 1 variants × seeds on one synthetic world, as Table II.

One command runs the whole study and is resumable at every level: the world (``synth`` keeps an
unchanged world), its datasets, features, pairs and masks (each stage skips finished work), and each
(variant, seed) run — a run whose checkpoint reached its steps and whose ``eval/eval.json`` exists is
not trained or evaluated again; a run short of a larger ``--steps`` is extended from its checkpoint.
``study_time.json`` in the study folder adds up the wall time of every invocation, interrupted ones
included, so the page states the study's total. Invocations with disjoint ``--seeds`` run side by side
on one folder; ``--train false`` writes the page from the variants already at the budget.

Every variant trains on the same data, schedule and feature cache; seed ``k`` sets the held-out split,
the initialization and the batch stream, the same for every variant. So a comparison is made on the
per-seed PAIRED differences (variant − reference, same seed), which cancel the split-to-split spread:

* a "better" / "worse" claim is a one-sided paired t-test at level ``alpha``;
* a "same" claim ("keeps", "nearly unchanged") is an equivalence test (TOST, two one-sided paired
  t-tests) with the margin ``± margin × |reference mean|``;
* a "no worse" claim ("improves slightly") is a non-inferiority test at that margin.

Each claim gets ``reproduced``, ``contradicted`` or ``inconclusive`` (:func:`decide`): a null result no
longer counts for a "same" claim, it is inconclusive unless the paired interval lies inside the margin.
:data:`CLAIMS` holds every comparison Table II makes against ``full`` (each variant on each column) and
the text's "highest FDM", each with the paper's own numbers; :data:`BASELINE_CLAIMS` the check that
``full`` beats the mean-action and task + phase baselines on every action column.
"""

from __future__ import annotations

import datetime as dt
import os
import platform
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from umibridge import synth
from umibridge.config import ConfigError, parse_config
from umibridge.executors import ExecutorConfig
from umibridge.geometry import ARM_ORDER as ARMS
from umibridge.io import atomic_write_json, atomic_write_text, read_json, read_jsonl, waiting_lock
from umibridge.lam.checkpoint import CHECKPOINTS, LAM_FILES, newest_intact
from umibridge.lam.config_eval import LamEvalConfig
from umibridge.lam.config_lam import PRESETS, VARIANTS, LamTrainConfig
from umibridge.lam.metrics import mean_interval, one_sided_t_p, sign_flip_p, spread_over_seeds

READING_HEADING = "## Reading"  # the results page's hand-written part starts here and survives a re-run
TIME_FILE = "study_time.json"  # the wall time of every invocation of the study in this folder


def _arms(r: dict[str, Any], source: str, error: str) -> float:
    return float(np.mean([r["actions"][a][source][error] for a in ARMS]))


COLUMNS = {  # column -> (how to read it from an eval.json, lower is better)
    "wrist_rmse": (lambda r: _arms(r, "wrist", "pose_rmse"), True),
    "gripper": (lambda r: _arms(r, "wrist", "gripper_rmse"), True),
    "head_rmse": (lambda r: _arms(r, "head", "pose_rmse"), True),
    "fdm": (lambda r: r["fdm"]["score"], False),
    "hw_r5": (lambda r: r["hw"]["r_at_5"], False),
    "eh_r5": (lambda r: r["eh"]["r_at_5"], False),
}
ACTION_COLUMNS = ("wrist_rmse", "gripper", "head_rmse")
# The baselines of every action column, read from each seed's `full` evaluation (same split as every variant
# of that seed). The head column decodes the same arm chunk as the wrist column, so its baseline is the
# wrist's pose error: a baseline sees no latent, only the target.
BASELINES = {"mean_action": "mean action", "task_phase": "task + phase"}
BASELINE_ERRORS = {"wrist_rmse": "pose_rmse", "gripper": "gripper_rmse", "head_rmse": "pose_rmse"}

# Table II of the paper, per arm (right, left) for the action columns.
PAPER_TABLE: dict[str, dict[str, float | tuple[float, float]]] = {
    "full": {"wrist_rmse": (0.092, 0.117), "gripper": (0.082, 0.068), "head_rmse": (0.126, 0.126), "fdm": 0.476,
             "hw_r5": 0.180, "eh_r5": 0.448},
    "dynamics_only": {"wrist_rmse": (0.295, 0.373), "gripper": (0.282, 0.270), "head_rmse": (0.330, 0.335),
                      "fdm": 0.589, "hw_r5": 0.007, "eh_r5": 0.309},
    "no_action": {"wrist_rmse": (0.224, 0.280), "gripper": (0.274, 0.258), "head_rmse": (0.254, 0.260),
                  "fdm": 0.490, "hw_r5": 0.039, "eh_r5": 0.390},
    "no_hw": {"wrist_rmse": (0.091, 0.117), "gripper": (0.082, 0.068), "head_rmse": (0.128, 0.130), "fdm": 0.515,
              "hw_r5": 0.046, "eh_r5": 0.137},
    "no_eh": {"wrist_rmse": (0.089, 0.115), "gripper": (0.080, 0.066), "head_rmse": (0.121, 0.122), "fdm": 0.488,
              "hw_r5": 0.200, "eh_r5": 0.328},
}
NAMES = {"full": "full", "dynamics_only": "dynamics-only", "no_action": "w/o L_U", "no_hw": "w/o L_HW",
         "no_eh": "w/o L_EH", **BASELINES}
COLUMN_NAMES = {"wrist_rmse": "wrist RMSE", "gripper": "gripper error", "head_rmse": "head RMSE", "fdm": "FDM",
                "hw_r5": "HW R@5", "eh_r5": "EH R@5"}
# What the paper's Stage 1 text says of a comparison (variant against full); every other cell of Table II is
# read from the table's numbers (:func:`table_relation`).
TEXT_RELATIONS = {
    ("dynamics_only", "fdm"): "better",  # "achieves the highest FDM score (0.589 versus 0.476)"
    ("dynamics_only", "wrist_rmse"): "worse",  # "but much higher wrist-action RMSE"
    ("dynamics_only", "hw_r5"): "worse",  # "action supervision improves ... head–wrist correspondence"
    ("no_action", "wrist_rmse"): "worse",  # "Removing L_U ... increases wrist RMSE"
    ("no_action", "hw_r5"): "worse",  # "... and reduces HW R@5 from 0.180 to 0.039"
    ("no_hw", "wrist_rmse"): "same",  # "Removing L_HW leaves wrist RMSE nearly unchanged"
    ("no_hw", "hw_r5"): "worse",  # "but reduces HW R@5 from 0.180 to 0.046"
    ("no_hw", "eh_r5"): "worse",  # "and EH R@5 from 0.448 to 0.137"
    ("no_eh", "eh_r5"): "worse",  # "Without L_EH, EH R@5 drops from 0.448 to 0.328"
    # "while the metrics evaluated within the UMI domain improve slightly" (the five UMI-domain columns)
    **{("no_eh", c): "no_worse" for c in ("wrist_rmse", "gripper", "head_rmse", "fdm", "hw_r5")},
}
PAPER_SAME = 0.10
"""A table-only cell whose paper difference is within this fraction of full's value counts as "same": the
text calls differences of at most 4 % of full's value "nearly unchanged" or "slight" and the smallest it
calls a change is 24 % (w/o L_EH's EH R@5 drop is 27 %, dynamics-only's FDM gain 24 %)."""


@dataclass(frozen=True)
class Claim:
    """One comparison of the study: ``variant`` against ``reference`` on ``column``.

    Attributes:
        text: the claim in words.
        variant: the variant (or ``full`` against a baseline).
        reference: ``full``, another variant, or a baseline (:data:`BASELINES`).
        column: a :data:`COLUMNS` key.
        relation: ``better`` | ``worse`` | ``same`` | ``no_worse`` — the variant relative to the reference.
        source: ``text`` (the paper's Stage 1 text says it), ``table`` (read from Table II's numbers) or
            ``baseline`` (a check of this study, not the paper's).
        paper: the paper's (variant, reference) values, right/left averaged; None for a baseline check.
    """

    text: str
    variant: str
    reference: str
    column: str
    relation: str
    source: str
    paper: tuple[float, float] | None = None


def paper_value(variant: str, column: str) -> float:
    """Table II's value of a cell (the mean of right and left for the action columns)."""
    v = PAPER_TABLE[variant][column]
    return float(np.mean(v)) if isinstance(v, tuple) else float(v)


def table_relation(variant: str, column: str, reference: str = "full") -> str:
    """The relation Table II's own numbers show: ``same`` within :data:`PAPER_SAME`, else the direction."""
    a, b = paper_value(variant, column), paper_value(reference, column)
    if abs(a - b) <= PAPER_SAME * abs(b):
        return "same"
    lower_better = COLUMNS[column][1]
    return "better" if (a < b) == lower_better else "worse"


def _claim_text(variant: str, reference: str, column: str, relation: str) -> str:
    lower_better = COLUMNS[column][1]
    word = {"better": "lower" if lower_better else "higher", "worse": "higher" if lower_better else "lower",
            "same": "unchanged", "no_worse": "no worse (improves slightly)"}[relation]
    return f"{NAMES[variant]}: {COLUMN_NAMES[column]} {word} against {NAMES[reference]}"


def table_ii_claims() -> tuple[Claim, ...]:
    """Every comparison of Table II.

    Each variant against full on each column, and dynamics-only's FDM against every other variant (the
    text's "highest FDM score").
    """
    out = []
    for variant in ("dynamics_only", "no_action", "no_hw", "no_eh"):
        for column in COLUMNS:
            text_says = TEXT_RELATIONS.get((variant, column))
            relation = text_says or table_relation(variant, column)
            out.append(Claim(_claim_text(variant, "full", column, relation), variant, "full", column, relation,
                             "text" if text_says else "table",
                             (paper_value(variant, column), paper_value("full", column))))
    for other in ("no_action", "no_hw", "no_eh"):
        out.append(Claim(_claim_text("dynamics_only", other, "fdm", "better"), "dynamics_only", other, "fdm",
                         "better", "text", (paper_value("dynamics_only", "fdm"), paper_value(other, "fdm"))))
    return tuple(out)


CLAIMS = table_ii_claims()
BASELINE_CLAIMS = tuple(Claim(_claim_text("full", b, c, "better"), "full", b, c, "better", "baseline")
                        for b in BASELINES for c in ACTION_COLUMNS)


@dataclass
class StudyConfig:
    """The Stage 1 ablation study (``umibridge study stage1-ablation --help``)."""

    out: Path = Path("outputs/study")
    """study folder (raw/, datasets/, features/, pairs/, filter/, runs/<variant>/seed<k>/, study_time.json)."""
    scale: str = "study"
    """synthetic world preset (``study``: ~180 UMI episodes, ~170 true pairs)."""
    world_seed: int = 0
    """seed of the world (fixed across the study)."""
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2, 3, 4])
    """training seeds (each also draws its held-out split); the paired tests need at least 2, and at 5 a
    one-sided test at alpha 0.05 can reject on a consistent difference of about one spread of the differences."""
    variants: list[str] = field(default_factory=lambda: list(VARIANTS))
    """Stage 1 variants to train."""
    preset: str = "cpu-small"
    """LAM size preset."""
    steps: int | None = None
    """LAM updates per run (None: the preset's)."""
    workers: int = 2
    """processes for synthesis and conversion."""
    threads: int = 1
    """CPU threads per training run (1: on a shared 2-core machine two threads ran a ``cpu-small`` update up to 17x
    slower than one, from oversubscription)."""
    results_md: Path = Path("docs/results/stage1_synthetic.md")
    """where the table and verdicts go."""
    eval_max_samples: int = 4000
    """held-out UMI samples per evaluation."""
    alpha: float = 0.05
    """level of every one-sided paired test (TOST: each of its two tests), per claim, uncorrected."""
    margin: float = 0.10
    """equivalence / non-inferiority margin as a fraction of the reference's mean (a "same" claim is reproduced
    when the paired 1 − 2 alpha interval of the difference lies inside ± margin × |reference mean|)."""
    pair_center: str = "episode_std"
    """`umibridge pair --center` on the study world. Its per-take relighting and exposure are offsets and gains that
    differ between the takes of a group, which the pair stage's default (``group``) leaves in: measured on the study
    world (seed 0, tiny encoder), ``group`` assigned 69 of 190 true pairs right and kept 19 pairs (8 true),
    ``episode`` 113 / 43 (34 true), ``episode_std`` 110 / 58 (48 true). docs/pairing.md, "The study world"."""
    train: bool = True
    """train (or extend) the runs short of the budget. False: train nothing; the page aggregates the variants whose
    every seed reached the budget and lists the runs still to train (a study continued later, reported now)."""
    pair_stride_s: float = 1.0
    """seconds between the anchors of a pair's D_EH^P samples (`umibridge pair --sample_stride_s`); it sets the EH
    pool. Anchors closer than the ±0.5 s hit tolerance share their hits, so a finer stride adds near-duplicates,
    not independent trials."""

    def __post_init__(self) -> None:
        self.out, self.results_md = Path(self.out), Path(self.results_md)
        unknown = sorted(set(self.variants) - set(VARIANTS))
        if unknown or "full" not in self.variants:
            raise ConfigError(f"variants must include 'full' and come from {list(VARIANTS)}; got {self.variants}")
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            raise ConfigError(f"seeds must be distinct and non-empty, got {self.seeds}")
        if self.preset not in PRESETS:
            raise ConfigError(f"preset must be one of {list(PRESETS)}, got {self.preset!r}")
        if self.workers < 1 or self.threads < 0:
            raise ConfigError("workers must be >= 1 and threads >= 0")
        from umibridge.pairing.config_pairing import CENTERINGS

        if self.pair_center not in CENTERINGS:
            raise ConfigError(f"pair_center must be one of {list(CENTERINGS)}, got {self.pair_center!r}")
        if not (0 < self.alpha < 0.5 and 0 < self.margin < 1 and self.pair_stride_s > 0):
            raise ConfigError("alpha must lie in (0, 0.5), margin in (0, 1) and pair_stride_s be > 0")


def prepare_world(cfg: StudyConfig) -> dict[str, Path]:
    """Synthesize, convert, encode, pair and filter the study's world (each step resumes or skips)."""
    out = cfg.out
    raw, datasets = out / "raw", out / "datasets"
    out.mkdir(parents=True, exist_ok=True)
    # The stages' output locks refuse a second holder; invocations side by side (disjoint --seeds) wait here
    # instead, and the later one finds every stage complete.
    with waiting_lock(out / "world.lock"):
        _prepare_stages(cfg, raw, datasets)
    return {"datasets": datasets, "features": out / "features", "pairs": out / "pairs", "filter": out / "filter"}


def _prepare_stages(cfg: StudyConfig, raw: Path, datasets: Path) -> None:
    from umibridge import converters
    from umibridge.converters.config_convert import (
        ALL_SOURCES_VCODEC,
        RAW_FOLDERS,
        ConvertConfig,
        ConvertExecutorConfig,
    )
    from umibridge.features import extract
    from umibridge.features.config_features import FeatureConfig
    from umibridge.filtering import activity
    from umibridge.filtering.config_filter import FilterConfig
    from umibridge.pairing import pairing
    from umibridge.pairing.config_pairing import PairConfig

    out = cfg.out
    synth.run(synth.SynthConfig(out=raw, scale=cfg.scale, seed=cfg.world_seed, overwrite=True,
                                executor=ExecutorConfig(workers=cfg.workers)))
    converters.run(ConvertConfig(src=raw, out=datasets, sources=list(RAW_FOLDERS), vcodec=ALL_SOURCES_VCODEC,
                                 executor=ConvertExecutorConfig(workers=cfg.workers)))
    extract.run(FeatureConfig(datasets=datasets, out=out / "features", model="tiny", progress=False))
    gt = raw / "ground_truth"
    pairing.run(PairConfig(datasets=datasets, features=out / "features", out=out / "pairs", ground_truth=gt,
                           sample_stride_s=cfg.pair_stride_s, center=cfg.pair_center))
    activity.run(FilterConfig(datasets=datasets, out=out / "filter", ground_truth=gt))


WORLD_INPUTS_FILE = "study_inputs.json"  # per run: the world inputs it was trained on (world_inputs)


def world_inputs(world: dict[str, Path]) -> dict[str, Any]:
    """What a run reads besides its own config: the pair and filter stages' completion manifests (their inputs'
    hashes, config hash and code version) and the feature store's fingerprint file.
    """
    out: dict[str, Any] = {}
    for stage in ("pairs", "filter"):
        manifest = read_json(world[stage] / "manifest.json")
        out[stage] = {k: manifest.get(k) for k in ("inputs", "config_hash", "code_version")}
    store = Path(world["features"]) / "feature_store.json"
    out["features"] = read_json(store) if store.is_file() else None
    return out


def _same_inputs(run: Path, inputs: dict[str, Any]) -> bool:
    """Whether ``run`` was trained on ``inputs`` (:func:`world_inputs`)."""
    return (run / WORLD_INPUTS_FILE).is_file() and read_json(run / WORLD_INPUTS_FILE) == inputs


def _trained_step(run: Path, inputs: dict[str, Any] | None = None) -> int:
    """Updates of a finished run's newest intact checkpoint (-1: no summary, no checkpoint loads, or the run was
    trained on other world inputs than ``inputs``: re-paired or re-filtered, it is trained again).
    """
    folder, _ = newest_intact(run / CHECKPOINTS, LAM_FILES)
    if folder is None or not (run / "summary.json").is_file():
        return -1
    if inputs is not None and not _same_inputs(run, inputs):
        return -1
    return int(read_json(folder / "state.json")["step"])


def target_steps(cfg: StudyConfig) -> int:
    """Updates every run of the study reaches: ``--steps``, else the LAM preset's."""
    return cfg.steps if cfg.steps is not None else int(PRESETS[cfg.preset]["steps"])


def train_config(cfg: StudyConfig, world: dict[str, Path], run: Path, variant: str, seed: int,
                 resume: bool) -> LamTrainConfig:
    """The training config of one (variant, seed) cell: the study's data, preset, schedule and threads."""
    return LamTrainConfig(features=str(world["features"]), datasets=world["datasets"], pairs=world["pairs"],
                          filter=world["filter"], out=run, preset=cfg.preset, variant=variant, seed=seed,
                          steps=target_steps(cfg), threads=cfg.threads, progress=False, resume=resume,
                          overwrite=not resume)  # a cell killed before its first checkpoint starts again


class WallClock:
    """The wall time of one invocation, saved to ``<out>/study_time.json`` beside every other invocation's.

    :meth:`tick` is called after the world and after each cell: an invocation killed mid-cell counts up to its
    last tick (the lost part is at most one cell's training, which the next invocation resumes). Invocations
    may run side by side on the same folder (other seeds): each tick merges this invocation's entry into the
    file under a lock (two of them once overwrote each other's), and :attr:`total` counts overlapping time once.
    """

    def __init__(self, out: Path) -> None:
        self.path = out / TIME_FILE
        started = dt.datetime.now(dt.UTC)
        self.entry: dict[str, Any] = {"started": started.isoformat(timespec="seconds"), "pid": os.getpid(),
                                      "seconds": 0.0}
        self.t0 = time.perf_counter()
        self.sessions: list[dict[str, Any]] = [*self._saved(), self.entry]

    def _saved(self) -> list[dict[str, Any]]:
        saved = read_json(self.path) if self.path.is_file() else {}
        mine = (self.entry["started"], self.entry["pid"])
        return [e for e in saved.get("sessions", []) if (e.get("started"), e.get("pid")) != mine]

    def tick(self) -> None:
        """Save this invocation's time so far (merged with what the other invocations saved)."""
        self.entry["seconds"] = round(time.perf_counter() - self.t0, 1)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with waiting_lock(self.path.with_suffix(".lock")):
            self.sessions = [*self._saved(), self.entry]
            atomic_write_json(self.path, {"sessions": self.sessions})

    @property
    def seconds(self) -> float:
        """Seconds of the current invocation at its last tick."""
        return float(self.entry["seconds"])

    @property
    def total(self) -> float:
        """Wall seconds covered by the invocations in this folder, this one included (overlaps counted once)."""
        spans = sorted((t := dt.datetime.fromisoformat(e["started"]).timestamp(), t + float(e["seconds"]))
                       for e in self.sessions)
        covered, reach = 0.0, -np.inf
        for begin, end in spans:
            covered += max(0.0, end - max(begin, reach))
            reach = max(reach, end)
        return covered


def run_study(cfg: StudyConfig, argv: list[str] | None = None) -> dict[str, Any]:
    """Run (or resume) every (variant, seed), evaluate each, write ``results_md``; returns the aggregate."""
    # Trainer and evaluator need torch (2.4 s of CPU to import, measured): not for `study --help`.
    from umibridge.lam import evaluate, train

    clock = WallClock(cfg.out)
    world = prepare_world(cfg)
    inputs = world_inputs(world)
    clock.tick()
    results: dict[str, list[dict[str, Any]]] = {}
    trained, pending = [], []
    steps = target_steps(cfg)
    for variant in cfg.variants:
        for seed in cfg.seeds:
            run = cfg.out / "runs" / variant / f"seed{seed}"
            step = _trained_step(run, inputs)
            if step > steps:
                raise ConfigError(f"{run} is trained to {step} updates, beyond this study's {steps}: a page mixes "
                                  f"no budgets; pass --steps {step} or move the run away")
            if step < steps and not cfg.train:
                pending.append({"variant": variant, "seed": seed, "step": max(step, 0)})
                continue
            if step < steps:  # absent (-1), killed, shorter or stale: train (a shorter run is extended)
                partial = _same_inputs(run, inputs) and newest_intact(run / CHECKPOINTS, LAM_FILES)[0] is not None
                run.mkdir(parents=True, exist_ok=True)
                atomic_write_json(run / WORLD_INPUTS_FILE, inputs)  # before training: a killed run resumes on them
                train.run(train_config(cfg, world, run, variant, seed, resume=partial))
                (run / "eval" / evaluate.EVAL_FILE).unlink(missing_ok=True)
                trained.append((variant, seed))
            if not (run / "eval" / evaluate.EVAL_FILE).is_file():
                evaluate.run(LamEvalConfig(run=run, max_samples=cfg.eval_max_samples))
            results.setdefault(variant, []).append(evaluate.read_eval(run / "eval"))
            clock.tick()
    # Paired tests need every seed of both sides: a variant with a run still to train is left out of the page.
    results = {v: r for v, r in results.items() if len(r) == len(cfg.seeds)}
    if "full" not in results:
        raise ConfigError(f"full has runs short of {steps} updates ({pending}); the page needs full's every seed "
                          "for the baselines: train them first (--train true)")
    summary = aggregate(results)
    summary["verdicts"] = verdicts(results, CLAIMS, cfg.margin, cfg.alpha)
    summary["baseline_verdicts"] = verdicts(results, BASELINE_CLAIMS, cfg.margin, cfg.alpha)
    summary["pools"] = pools(results, world)
    summary["trained"], summary["pending"] = trained, pending
    summary["curves"] = learning_curves(cfg.out, list(results), cfg.seeds)
    summary["curves_png"] = learning_curve_png(summary["curves"], cfg.results_md.with_name(
        cfg.results_md.stem + "_curves.png"))
    clock.tick()
    summary.update(seconds=clock.seconds, total_seconds=round(clock.total, 1), sessions=len(clock.sessions))
    cfg.results_md.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(cfg.results_md, results_markdown(cfg, summary, results, argv))
    return summary


# ----------------------------------------------------------------------------- statistics
def seed_values(results: dict[str, list[dict[str, Any]]], name: str, column: str) -> np.ndarray:
    """Per-seed values of a variant's (or a baseline's, from the ``full`` runs) column, in seed order."""
    if name in BASELINES:
        return np.array([_arms(r, name, BASELINE_ERRORS[column]) for r in results["full"]], dtype=np.float64)
    read, _ = COLUMNS[column]
    return np.array([float(read(r)) for r in results[name]], dtype=np.float64)


def aggregate(results: dict[str, list[dict[str, Any]]]) -> dict[str, Any]:
    """Mean and standard deviation over seeds of every column, per variant, and of the baselines' action columns."""
    columns: dict[str, dict[str, dict[str, float]]] = {}
    for variant in results:
        columns[variant] = {col: spread_over_seeds(seed_values(results, variant, col)) for col in COLUMNS}
    if "full" in results:
        for b in BASELINES:
            columns[b] = {col: spread_over_seeds(seed_values(results, b, col)) for col in ACTION_COLUMNS}
    return {"columns": columns}


TESTS = {"better": "one-sided paired t", "worse": "one-sided paired t", "same": "TOST (paired t)",
         "no_worse": "non-inferiority (paired t)"}


def decide(gain, relation: str, margin: float, alpha: float = 0.05) -> dict[str, Any]:
    """The verdict of one claim from its per-seed gains (positive: the variant is better than the reference).

    * ``better``: reproduced when H0 "gain ≤ 0" is rejected (one-sided paired t at ``alpha``), contradicted
      when "gain ≥ 0" is; ``worse`` the mirror.
    * ``same`` (TOST): reproduced when both "gain ≤ −margin" and "gain ≥ +margin" are rejected; contradicted
      when the gain is shown outside the margin ("gain ≤ +margin" or "gain ≥ −margin" rejected).
    * ``no_worse`` (non-inferiority): reproduced when "gain ≤ −margin" is rejected, contradicted when the
      variant is shown worse ("gain ≥ 0" rejected).

    Anything else, fewer than 2 seeds included, is ``inconclusive``. Equivalently: the 1 − 2·alpha interval of
    the mean gain (``ci``) lies on the claim's side of its threshold(s).

    Returns:
        ``{"verdict", "test", "p", "p_against", "sign_flip_p", "ci", "n"}``: ``p`` of the claim's
        test (TOST: the larger of its two), ``p_against`` of the test that would contradict it, and the exact
        sign-flip permutation p of the claim's test (distribution-free; at least 2^-n).
    """
    g = np.asarray(gain, dtype=np.float64)
    g = g[np.isfinite(g)]

    def t(null: float, greater: bool) -> float:
        return one_sided_t_p(g, null, greater)

    def flip(null: float, greater: bool) -> float:
        return sign_flip_p(g, null, greater)

    if relation == "better":
        p, p_against, sf = t(0.0, True), t(0.0, False), flip(0.0, True)
    elif relation == "worse":
        p, p_against, sf = t(0.0, False), t(0.0, True), flip(0.0, False)
    elif relation == "same":
        p = max(t(-margin, True), t(margin, False))
        p_against = min(t(margin, True), t(-margin, False))
        sf = max(flip(-margin, True), flip(margin, False))
    elif relation == "no_worse":
        p, p_against, sf = t(-margin, True), t(0.0, False), flip(-margin, True)
    else:
        raise ValueError(f"unknown relation {relation!r}")
    if len(g) < 2:
        verdict = "inconclusive"
    elif p_against < alpha:
        verdict = "contradicted"
    elif p < alpha:
        verdict = "reproduced"
    else:
        verdict = "inconclusive"
    return {"verdict": verdict, "test": TESTS[relation], "p": p, "p_against": p_against, "sign_flip_p": sf,
            "ci": mean_interval(g, 1 - 2 * alpha), "n": int(len(g))}


def _nanmean(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    return float(x.mean()) if len(x) else float("nan")


def verdicts(results: dict[str, list[dict[str, Any]]], claims: tuple[Claim, ...] = CLAIMS, margin: float = 0.10,
             alpha: float = 0.05) -> list[dict[str, Any]]:
    """Each claim whose two sides were run: its paired difference over seeds and :func:`decide`'s verdict.

    ``results`` holds each variant's evaluations in seed order, the same seeds for every variant (seed k of
    two variants: the same held-out split and batch stream). The difference is ``variant − reference`` in
    the column's units; the margin is ``margin × |reference mean|``.
    """
    out = []
    for c in claims:
        sides = [c.variant, "full" if c.reference in BASELINES else c.reference]
        if any(s not in results for s in sides):
            continue
        a, b = seed_values(results, c.variant, c.column), seed_values(results, c.reference, c.column)
        if len(a) != len(b):
            raise ValueError(f"{c.variant} and {c.reference} were evaluated on {len(a)} and {len(b)} seeds")
        d = a - b
        lower_better = COLUMNS[c.column][1]
        sign = -1.0 if lower_better else 1.0  # gain = sign × difference: > 0 when the variant is better
        ref_mean = _nanmean(b)
        abs_margin = margin * abs(ref_mean)
        result = decide(sign * d, c.relation, abs_margin, alpha)
        lo, hi = sorted(sign * x for x in result.pop("ci"))
        finite = d[np.isfinite(d)]
        out.append({"claim": c.text, "variant": c.variant, "reference": c.reference, "column": c.column,
                    "relation": c.relation, "source": c.source, "paper": c.paper,
                    "variant_mean": _nanmean(a), "reference_mean": ref_mean,
                    "diff_mean": float(finite.mean()) if len(finite) else float("nan"),
                    "diff_std": float(finite.std(ddof=1)) if len(finite) > 1 else float("nan"),
                    "diff_ci": [lo, hi], "margin": abs_margin if c.relation in ("same", "no_worse") else None,
                    **result})
    return out


def pools(results: dict[str, list[dict[str, Any]]], world: dict[str, Path] | None = None) -> dict[str, Any]:
    """The retrieval pools of the ``full`` evaluations per seed, and the world's paired samples in all."""
    runs = results.get("full") or next(iter(results.values()))
    out: dict[str, Any] = {
        "eh_pool": [int(r["eh"].get("pool", 0)) for r in runs],
        "eh_pairs": [int(r["eh"].get("pairs", 0)) for r in runs],
        "hw_pool": [[int(r["hw"][a].get("pool", 0)) for a in ARMS] for r in runs],
        "tolerance_s": runs[0].get("tolerance_s"),
    }
    if world is not None and world.get("pairs") is not None:
        from umibridge.pairing.paired_dataset import PairedDatasetError, read_paired_dataset

        try:
            paired = read_paired_dataset(world["pairs"])
            out["world_samples"] = len(paired)
            out["world_pairs"] = int(len(np.unique(paired.arrays["pair_id"])))
        except (PairedDatasetError, OSError):
            pass
    return out


# ----------------------------------------------------------------------------- learning curves
CURVE_TERMS = {"dyn_head": "L_dyn (UMI head)", "act_wrist": "L_U (wrist latent)"}
"""The logged terms the learning curves show: L_dyn(head) is trained by every variant, L_U by those that have it."""
LATE_FRACTION = 0.2
"""The plateau check compares the training objective of the last fifth of the updates with the fifth before it."""


def learning_curves(out: Path, variants: list[str], seeds: list[int]) -> dict[str, Any]:
    """Per variant, the logged training losses over updates (mean over seeds) and the plateau check.

    Reads each run's ``metrics.jsonl`` (one record per ``log_every`` updates, each the window's mean). For every
    term of :data:`CURVE_TERMS` and the UMI batches' objective ``total_umi`` the check is the relative change
    between the means over the last :data:`LATE_FRACTION` of the updates and over the fraction before it:
    a loss still falling shows a clearly negative change.

    Returns:
        ``{variant: {"steps": [...], "seeds": n, term: [...], "late_change": {term: float}}}`` over the ``n``
        seeds that logged; a variant whose runs logged nothing is left out.
    """
    curves: dict[str, Any] = {}
    for variant in variants:
        logs = []
        for seed in seeds:
            path = out / "runs" / variant / f"seed{seed}" / "metrics.jsonl"
            if path.is_file():
                logs.append({r["step"]: r for r in read_jsonl(path) if "total_umi" in r})
        steps = sorted(set.intersection(*(set(log) for log in logs))) if logs else []
        if not steps:
            continue
        curve: dict[str, Any] = {"steps": steps, "seeds": len(logs), "late_change": {}}
        for term in (*CURVE_TERMS, "total_umi"):
            if all(term in log[steps[0]] for log in logs):
                values = np.array([[log[s][term] for s in steps] for log in logs]).mean(0)
                curve[term] = [round(float(v), 5) for v in values]
                last = np.asarray(steps) > steps[-1] * (1 - LATE_FRACTION)
                before = (np.asarray(steps) > steps[-1] * (1 - 2 * LATE_FRACTION)) & ~last
                if last.any() and before.any():
                    ref = float(values[before].mean())
                    curve["late_change"][term] = round(float(values[last].mean()) / ref - 1, 4) if ref else None
        curves[variant] = curve
    return curves


def learning_curve_png(curves: dict[str, Any], path: Path) -> str | None:
    """The curves of :func:`learning_curves`, one panel per :data:`CURVE_TERMS` entry (log scale); None if empty."""
    if not curves:
        return None
    from umibridge.plotting import pyplot, save_png

    plt = pyplot()
    fig, axes = plt.subplots(1, len(CURVE_TERMS), figsize=(5 * len(CURVE_TERMS), 3.6))
    for ax, (term, title) in zip(np.atleast_1d(axes), CURVE_TERMS.items(), strict=True):
        for i, (variant, curve) in enumerate(curves.items()):  # one colour per variant in every panel
            if term in curve:
                ax.plot(curve["steps"], curve[term], label=variant, lw=1.2, color=f"C{i}")
        ax.set(title=f"{title}, mean over seeds", xlabel="update", yscale="log")
        ax.grid(alpha=0.3)
    fig.legend(*np.atleast_1d(axes)[0].get_legend_handles_labels(), loc="upper center", ncol=len(curves),
               fontsize=8, bbox_to_anchor=(0.5, 1.06))
    return save_png(fig, path)


def _curve_lines(curves: dict[str, Any], png: str | None) -> list[str]:
    if not curves:
        return []
    lines = ["## Learning curves", "",
             f"Training losses logged every few updates, mean over seeds. *Late change*: the mean over the last "
             f"{LATE_FRACTION:.0%} of the updates relative to the {LATE_FRACTION:.0%} before (negative: still "
             "falling; near 0: a plateau of the training objective, which need not be one of the held-out "
             "figures).", ""]
    if png:
        lines += [f"![learning curves]({Path(png).name})", ""]
    terms = [*CURVE_TERMS, "total_umi"]
    names = {**CURVE_TERMS, "total_umi": "UMI-batch objective"}
    lines += ["| variant | " + " | ".join(f"{names[t]} at the end | late change" for t in terms) + " |",
              "|---|" + "---|---|" * len(terms)]
    for variant, curve in curves.items():
        cells = []
        for t in terms:
            change = curve["late_change"].get(t)
            cells += [f"{curve[t][-1]:.4f}" if t in curve else "", f"{change:+.1%}" if change is not None else ""]
        lines.append(f"| {variant} | " + " | ".join(cells) + " |")
    return [*lines, ""]


# ----------------------------------------------------------------------------- the page
def _cell(c: dict[str, float] | None) -> str:
    return f"{c['mean']:.3f} ± {c['std']:.3f}" if c is not None and np.isfinite(c["mean"]) else ""


def _range(values: list[int]) -> str:
    return f"{min(values):,}" if min(values) == max(values) else f"{min(values):,}–{max(values):,}"


def _p(p: float) -> str:
    return "–" if not np.isfinite(p) else ("< 0.001" if p < 0.001 else f"{p:.3f}")


def _claim_rows(rows: list[dict[str, Any]], with_paper: bool) -> list[str]:
    head = ["claim", "source", "paper (variant / ref.)", "test", "variant", "reference",
            "Δ = variant − ref. (mean ± sd)", "interval of Δ", "margin", "p", "sign-flip p", "verdict"]
    if not with_paper:
        head = [h for h in head if h not in ("source", "paper (variant / ref.)")]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for v in rows:
        cells = [v["claim"]]
        if with_paper:
            cells += [v["source"], f"{v['paper'][0]:.3f} / {v['paper'][1]:.3f}" if v["paper"] else ""]
        lo, hi = v["diff_ci"]
        cells += [v["test"], f"{v['variant_mean']:.3f}", f"{v['reference_mean']:.3f}",
                  f"{v['diff_mean']:+.3f} ± {v['diff_std']:.3f}" if np.isfinite(v["diff_std"]) else
                  f"{v['diff_mean']:+.3f}",
                  f"[{lo:+.3f}, {hi:+.3f}]" if np.isfinite(lo) else "–",
                  f"± {v['margin']:.3f}" if v["margin"] is not None else "", _p(v["p"]), _p(v["sign_flip_p"]),
                  f"**{v['verdict']}**"]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def method_text(cfg: StudyConfig) -> list[str]:
    """How the page's verdicts are decided (the tests, their level and the margin, and why)."""
    level = 1 - 2 * cfg.alpha
    return [
        "## How the verdicts are decided", "",
        f"Seed k gives every variant the same held-out split, initialization and batch stream, so each "
        f"comparison is made on the {len(cfg.seeds)} per-seed paired differences Δ = variant − reference "
        "(the split-to-split spread, the larger part of a column's spread over seeds, cancels). Each test is a "
        "one-sample Student t-test on those differences (df = n − 1), one-sided, at α = "
        f"{cfg.alpha:g} per claim, without a correction for the number of claims (so about α of the true "
        "nulls come out as a finding by chance). The t-test rather than the sign-flip permutation test: "
        f"at n = {len(cfg.seeds)} the exact sign-flip test's smallest p is 2^-{len(cfg.seeds)} = "
        f"{2.0 ** -len(cfg.seeds):.3f}, so it rejects only when every seed agrees and cannot resolve a "
        "margin; its p is shown beside the t-test's as a distribution-free check.", "",
        "- **higher / lower** (a claimed difference): one-sided paired t-test. *Reproduced* when the "
        "difference is significant in the paper's direction, *contradicted* when it is significant in the "
        "other, else *inconclusive*.",
        "- **unchanged** (\"keeps\", \"nearly unchanged\"): equivalence test, TOST (two one-sided paired "
        f"t-tests against ± margin). *Reproduced* only when the {level:.0%} interval of Δ lies inside "
        "± margin; *contradicted* when Δ is shown outside it; a null difference with a wide interval is "
        "*inconclusive*, not reproduced.",
        "- **no worse** (\"improves slightly\"): non-inferiority test at the margin. *Reproduced* when the "
        "variant is shown better than reference − margin, *contradicted* when it is shown worse than the "
        "reference.", "",
        f"**Margin: ± {cfg.margin:.0%} of the reference's mean** (per column, in its own units). Rationale: "
        "in Table II the paper's text calls differences of at most 4 % of full's value \"nearly unchanged\" or "
        "\"slight\" (w/o L_HW wrist RMSE 0.5 %, w/o L_EH's UMI metrics 2–4 %), and the smallest difference "
        "it calls a change is 24 % (dynamics-only FDM +24 %, w/o L_EH EH R@5 −27 %); 10 % lies between. The "
        f"same {PAPER_SAME:.0%} decides the relation of the Table II cells the text does not discuss "
        "(source *table*): within it, *unchanged*; beyond it, the paper's direction. The interval column is "
        f"the {level:.0%} t-interval of Δ, the one whose bounds are the one-sided tests at α = {cfg.alpha:g}.",
        "",
    ]


def results_markdown(cfg: StudyConfig, summary: dict[str, Any], results: dict[str, list[dict[str, Any]]],
                     argv: list[str] | None) -> str:
    """The study's page: how it was run, the table (mean ± std over seeds), the tests and their verdicts."""
    cols, pool = summary["columns"], summary["pools"]
    eh_n = pool["eh_pool"]
    world_line = (f"; the world holds {pool['world_samples']:,} paired samples from {pool['world_pairs']} "
                  f"accepted pairs at one anchor per {cfg.pair_stride_s:g} s" if "world_samples" in pool else "")
    hw = " / ".join(_range([p[i] for p in pool["hw_pool"]]) for i in range(len(ARMS)))
    lines = [
        "# Stage 1 ablation on the synthetic world", "",
        "- command: `" + " ".join(["umibridge study stage1-ablation", *(argv or [])]) + "`",
        f"- world: preset `{cfg.scale}`, world seed {cfg.world_seed}; LAM preset `{cfg.preset}`, "
        f"steps {target_steps(cfg)}; training seeds {cfg.seeds}",
        f"- wall time: {summary['total_seconds']:.0f} s in all over {summary['sessions']} invocation(s) of the "
        f"study in this folder, time they ran side by side counted once (this one {summary['seconds']:.0f} s; "
        f"an interrupted invocation counts up to its last finished cell) on {platform.machine()} with "
        f"{os.cpu_count()} cores "
        f"({platform.processor() or platform.platform()}); Python {sys.version.split()[0]}",
        f"- EH pool per seed: n = {_range(eh_n)} held-out pair samples from {_range(pool['eh_pairs'])} "
        f"held-out pairs{world_line}; hit tolerance ±{pool['tolerance_s']} s. HW pool {hw} held-out instants "
        f"({' / '.join(ARMS)}).",
    ]
    if summary.get("pending"):
        runs = ", ".join(f"{p['variant']} seed {p['seed']} ({p['step']:,})" for p in summary["pending"])
        lines.append(f"- **Not finished** (`--train false`): runs short of {target_steps(cfg):,} updates, at the "
                     f"updates of their newest checkpoint: {runs}. A variant with any of them is left out of every "
                     "table; the study continues where they stopped.")
    if max(eh_n) < 1000:
        lines.append(
            f"- EH pool below the paper's n = 1,012: the pool is every D_EH^P sample of the held-out pairs, so "
            "the world's pairs and their clip lengths limit it. A finer anchor stride (`--pair_stride_s`) "
            f"multiplies n, but anchors closer than the ±{pool['tolerance_s']} s tolerance share their hits: "
            "near-duplicates that would narrow the Wilson interval without adding trials. A pool of 1,000 "
            "independent samples needs a world with several times the pairs (the verdicts below rest on the "
            "spread over seeds, not on the per-seed Wilson interval).")
    lines += [
        "", "Mean ± standard deviation over seeds; action errors z-scored by the training split (1.0 = the "
        "training mean); † = linear probe on the frozen latents. Wrist / head / gripper errors are the mean "
        "of both arms. The baselines see no latent: mean action predicts the training mean, task + phase "
        "regresses on the (task, episode-time bin) one-hot; the head column decodes the same arm chunk as the "
        "wrist column, so its baselines equal the wrist pose's.", "",
        "| variant | wrist RMSE ↓ | gripper ↓ | head RMSE ↓ | FDM ↑ | HW R@5 ↑ | EH R@5 ↑ |",
        "|---|---|---|---|---|---|---|",
    ]
    for variant in results:
        mark = "†" if not VARIANTS[variant][1] else ""
        lines.append(f"| {variant}{mark} | " + " | ".join(_cell(cols[variant][k]) for k in COLUMNS) + " |")
    for b, name in BASELINES.items():
        if b in cols:
            lines.append(f"| {name} (baseline) | " + " | ".join(_cell(cols[b].get(k)) for k in COLUMNS) + " |")
    lines += ["", *method_text(cfg), "## Every comparison of Table II", "",
              "Source *text*: the paper's Stage 1 text states it; *table*: read from Table II's numbers. Paper "
              "values are right/left averaged.", "", *_claim_rows(summary["verdicts"], True), ""]
    counts = {k: sum(v["verdict"] == k for v in summary["verdicts"])
              for k in ("reproduced", "contradicted", "inconclusive")}
    lines += [", ".join(f"{k}: {n}" for k, n in counts.items()) + f" (of {len(summary['verdicts'])}).", "",
              "## Against the baselines", "", "Does full beat a predictor that sees no latent? Same paired test "
              "(the baselines are fit on each seed's own split).", "",
              *_claim_rows(summary["baseline_verdicts"], False), "",
              *_curve_lines(summary.get("curves") or {}, summary.get("curves_png"))]
    return "\n".join(lines) + "\n" + _hand_written(cfg.results_md)


def _hand_written(page: Path) -> str:
    """The page's hand-written reading (from its ``## Reading`` heading on), kept when the study rewrites it."""
    text = page.read_text() if page.is_file() else ""
    at = text.find(READING_HEADING)
    return "\n" + text[at:] if at >= 0 else ""


def main(argv: list[str] | None = None) -> int:
    """CLI entry: ``umibridge study stage1-ablation [--out DIR] [--seeds [0,1,2,3,4]] ...`` (the options only)."""
    argv = list(argv or [])
    cfg = parse_config(StudyConfig, argv, prog="umibridge study stage1-ablation")
    summary = run_study(cfg, argv)
    for v in summary["verdicts"] + summary["baseline_verdicts"]:
        print(f"{v['verdict']:>13}: {v['claim']}")
    print(f"study: wrote {cfg.results_md} in {summary['seconds']:.0f} s ({summary['total_seconds']:.0f} s in all)")
    return 0
