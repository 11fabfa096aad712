"""``umibridge study stage1-ablation``: the five Stage 1 variants × seeds on one synthetic world, as Table II.

One command runs the whole study and is resumable at every level: the world (``synth`` keeps an
unchanged world), its datasets, features, pairs and masks (each stage skips finished work), and each
(variant, seed) run — a run whose checkpoint reached its steps and whose ``eval/eval.json`` exists is
not trained or evaluated again. Every variant trains on the same data, schedule and feature cache;
seed ``k`` sets both the held-out split and the initialization, so the spread over seeds is the
split-to-split plus training noise. A difference smaller than the larger of the two variants' spreads
is reported as none ("within noise").
"""

from __future__ import annotations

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
from umibridge.io import atomic_write_text, read_json
from umibridge.lam.checkpoint import CHECKPOINTS, LAM_FILES, newest_intact
from umibridge.lam.config_eval import LamEvalConfig
from umibridge.lam.config_lam import VARIANTS, LamTrainConfig
from umibridge.lam.metrics import spread_over_seeds

READING_HEADING = "## Reading"  # the results page's hand-written part starts here and survives a re-run
COLUMNS = {  # column -> (how to read it from an eval.json, lower is better)
    "wrist_rmse": (lambda r: np.mean([r["actions"][a]["wrist"]["pose_rmse"] for a in ARMS]), True),
    "gripper": (lambda r: np.mean([r["actions"][a]["wrist"]["gripper_rmse"] for a in ARMS]), True),
    "head_rmse": (lambda r: np.mean([r["actions"][a]["head"]["pose_rmse"] for a in ARMS]), True),
    "fdm": (lambda r: r["fdm"]["score"], False),
    "hw_r5": (lambda r: r["hw"]["r_at_5"], False),
    "eh_r5": (lambda r: r["eh"]["r_at_5"], False),
}
# The paper's qualitative findings (Table II): (claim, variant, column, relation to `full`).
# "worse"/"better" compare against full; "same" holds when the difference is within noise.
ORDERINGS = (
    ("full beats dynamics-only on wrist action RMSE", "dynamics_only", "wrist_rmse", "worse"),
    ("dynamics-only has the higher FDM score", "dynamics_only", "fdm", "better"),
    ("w/o L_U has worse action RMSE", "no_action", "wrist_rmse", "worse"),
    ("w/o L_U has worse HW R@5", "no_action", "hw_r5", "worse"),
    ("w/o L_HW keeps action RMSE", "no_hw", "wrist_rmse", "same"),
    ("w/o L_HW loses HW R@5", "no_hw", "hw_r5", "worse"),
    ("w/o L_HW loses EH R@5", "no_hw", "eh_r5", "worse"),
    ("w/o L_EH loses EH R@5", "no_eh", "eh_r5", "worse"),
    ("w/o L_EH keeps UMI wrist RMSE (or improves it)", "no_eh", "wrist_rmse", "same_or_better"),
)


@dataclass
class StudyConfig:
    """The Stage 1 ablation study (``umibridge study stage1-ablation --help``)."""

    out: Path = Path("outputs/study")
    """study folder (raw/, datasets/, features/, pairs/, filter/, runs/<variant>/seed<k>/)."""
    scale: str = "study"
    """synthetic world preset (``study``: ~180 UMI episodes, ~170 true pairs)."""
    world_seed: int = 0
    """seed of the world (fixed across the study)."""
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    """training seeds (each also draws its held-out split)."""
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

    def __post_init__(self) -> None:
        self.out, self.results_md = Path(self.out), Path(self.results_md)
        unknown = sorted(set(self.variants) - set(VARIANTS))
        if unknown or "full" not in self.variants:
            raise ConfigError(f"variants must include 'full' and come from {list(VARIANTS)}; got {self.variants}")
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            raise ConfigError(f"seeds must be distinct and non-empty, got {self.seeds}")
        if self.workers < 1 or self.threads < 0:
            raise ConfigError("workers must be >= 1 and threads >= 0")


def prepare_world(cfg: StudyConfig) -> dict[str, Path]:
    """Synthesize, convert, encode, pair and filter the study's world (each step resumes or skips)."""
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
    raw, datasets = out / "raw", out / "datasets"
    synth.run(synth.SynthConfig(out=raw, scale=cfg.scale, seed=cfg.world_seed, overwrite=True,
                                executor=ExecutorConfig(workers=cfg.workers)))
    converters.run(ConvertConfig(src=raw, out=datasets, sources=list(RAW_FOLDERS), vcodec=ALL_SOURCES_VCODEC,
                                 executor=ConvertExecutorConfig(workers=cfg.workers)))
    extract.run(FeatureConfig(datasets=datasets, out=out / "features", model="tiny", progress=False))
    gt = raw / "ground_truth"
    pairing.run(PairConfig(datasets=datasets, features=out / "features", out=out / "pairs", ground_truth=gt))
    activity.run(FilterConfig(datasets=datasets, out=out / "filter", ground_truth=gt))
    return {"datasets": datasets, "features": out / "features", "pairs": out / "pairs", "filter": out / "filter"}


def _trained_step(run: Path) -> int:
    """Updates of a finished run's newest intact checkpoint (-1: no summary or no checkpoint loads)."""
    folder, _ = newest_intact(run / CHECKPOINTS, LAM_FILES)
    if folder is None or not (run / "summary.json").is_file():
        return -1
    return int(read_json(folder / "state.json")["step"])


def train_config(cfg: StudyConfig, world: dict[str, Path], run: Path, variant: str, seed: int,
                 resume: bool) -> LamTrainConfig:
    """The training config of one (variant, seed) cell: the study's data, preset, schedule and threads."""
    return LamTrainConfig(features=str(world["features"]), datasets=world["datasets"], pairs=world["pairs"],
                          filter=world["filter"], out=run, preset=cfg.preset, variant=variant, seed=seed,
                          steps=cfg.steps, threads=cfg.threads, progress=False, resume=resume,
                          overwrite=not resume)  # a cell killed before its first checkpoint starts again


def run_study(cfg: StudyConfig, argv: list[str] | None = None) -> dict[str, Any]:
    """Run (or resume) every (variant, seed), evaluate each, write ``results_md``; returns the aggregate."""
    # Trainer and evaluator need torch (2.4 s of CPU to import, measured): not for `study --help`.
    from umibridge.lam import evaluate, train

    t0 = time.perf_counter()
    world = prepare_world(cfg)
    results: dict[str, list[dict[str, Any]]] = {}
    for variant in cfg.variants:
        for seed in cfg.seeds:
            run = cfg.out / "runs" / variant / f"seed{seed}"
            step = _trained_step(run)
            if step < 0 or (cfg.steps is not None and step < cfg.steps):  # absent, killed or shorter: (re)train
                partial = newest_intact(run / CHECKPOINTS, LAM_FILES)[0] is not None
                train.run(train_config(cfg, world, run, variant, seed, resume=partial))
                (run / "eval" / evaluate.EVAL_FILE).unlink(missing_ok=True)
            if not (run / "eval" / evaluate.EVAL_FILE).is_file():
                evaluate.run(LamEvalConfig(run=run, max_samples=cfg.eval_max_samples))
            results.setdefault(variant, []).append(evaluate.read_eval(run / "eval"))
    summary = aggregate(results)
    summary["verdicts"] = verdicts(summary["columns"], results)
    summary["seconds"] = round(time.perf_counter() - t0, 1)
    cfg.results_md.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(cfg.results_md, results_markdown(cfg, summary, results, argv))
    return summary


def aggregate(results: dict[str, list[dict[str, Any]]]) -> dict[str, Any]:
    """Mean and standard deviation over seeds of every column, per variant."""
    columns: dict[str, dict[str, dict[str, float]]] = {}
    for variant, runs in results.items():
        columns[variant] = {}
        for col, (read, _) in COLUMNS.items():
            columns[variant][col] = spread_over_seeds([float(read(r)) for r in runs])
    return {"columns": columns}


def _verdict(relation: str, diff: float, lower_better: bool, noise: float) -> str:
    """One ordering's verdict for a difference ``variant - full`` against its noise."""
    better = -diff if lower_better else diff  # > 0: the variant is better than full
    if not np.isfinite(diff):
        return "not measurable"
    if abs(diff) <= noise:
        return "reproduced" if relation in ("same", "same_or_better") else "within noise"
    if relation == "worse":
        return "reproduced" if better < 0 else "not reproduced"
    if relation in ("better", "same_or_better"):
        return "reproduced" if better > 0 else "not reproduced"
    return "not reproduced"  # "same", but the difference is larger than the noise


def verdicts(columns: dict[str, dict[str, dict[str, float]]],
             results: dict[str, list[dict[str, Any]]] | None = None) -> list[dict[str, Any]]:
    """Each of the paper's orderings: ``reproduced``, ``not reproduced`` or ``within noise``.

    ``verdict`` compares the two variants' means against the larger of their spreads over seeds. With
    ``results`` (runs in seed order, the same seeds for every variant), ``paired_verdict`` compares the
    mean of the per-seed differences against their own spread: seed k gives both variants the same
    held-out split and data order, so the split-to-split spread, which dominates the first rule on a
    world of this size, cancels out.
    """
    out = []
    for claim, variant, col, relation in ORDERINGS:
        if variant not in columns or "full" not in columns:
            continue
        a, f = columns[variant][col], columns["full"][col]
        read, lower_better = COLUMNS[col]
        noise = max(a["std"], f["std"])
        row = {"claim": claim, "variant": variant, "column": col, "variant_mean": a["mean"],
               "full_mean": f["mean"], "noise": noise,
               "verdict": _verdict(relation, a["mean"] - f["mean"], lower_better, noise)}
        if results is not None and len(results[variant]) == len(results["full"]) > 1:
            pairs = zip(results[variant], results["full"], strict=True)
            d = np.array([float(read(r)) - float(read(q)) for r, q in pairs])
            row.update(paired_mean=float(d.mean()), paired_std=float(d.std(ddof=1)),
                       paired_verdict=_verdict(relation, float(d.mean()), lower_better, float(d.std(ddof=1))))
        out.append(row)
    return out


def _cell(c: dict[str, float]) -> str:
    return f"{c['mean']:.3f} ± {c['std']:.3f}" if np.isfinite(c["mean"]) else "–"


def results_markdown(cfg: StudyConfig, summary: dict[str, Any], results: dict[str, list[dict[str, Any]]],
                     argv: list[str] | None) -> str:
    """The study's page: how it was run, the table (mean ± std over seeds), the verdicts."""
    cols = summary["columns"]
    first = next(iter(results.values()))[0]
    pools = f"HW pool {first['hw']['left'].get('pool', 0)} / {first['hw']['right'].get('pool', 0)} (left / right), " \
            f"EH pool n = {first['eh'].get('pool', 0)}, tolerance ±{first['tolerance_s']} s"
    lines = [
        "# Stage 1 ablation on the synthetic world", "",
        f"- command: `umibridge study stage1-ablation {' '.join(argv or [])}`".rstrip(),
        f"- world: preset `{cfg.scale}`, world seed {cfg.world_seed}; LAM preset `{cfg.preset}`, "
        f"steps {cfg.steps or 'preset default'}; training seeds {cfg.seeds}",
        f"- wall time: {summary['seconds']:.0f} s on {platform.machine()} with {os.cpu_count()} cores "
        f"({platform.processor() or platform.platform()}); Python {sys.version.split()[0]}",
        f"- pools (seed {cfg.seeds[0]}): {pools}", "",
        "Mean ± standard deviation over seeds; action errors z-scored by the training split (1.0 = the "
        "training mean); † = linear probe on the frozen latents. Wrist / head / gripper errors are the mean "
        "of both arms.", "",
        "| variant | wrist RMSE ↓ | gripper ↓ | head RMSE ↓ | FDM ↑ | HW R@5 ↑ | EH R@5 ↑ |",
        "|---|---|---|---|---|---|---|",
    ]
    for variant, c in cols.items():
        mark = "†" if not VARIANTS[variant][1] else ""
        lines.append(f"| {variant}{mark} | " + " | ".join(_cell(c[k]) for k in COLUMNS) + " |")
    base = {k: np.mean([r["actions"][a][k]["pose_rmse"] for r in results["full"] for a in ARMS])
            for k in ("mean_action", "task_phase")}
    lines += [f"| mean action (baseline) | {base['mean_action']:.3f} | | | | | |",
              f"| task + phase (baseline) | {base['task_phase']:.3f} | | | | | |", "",
              "## The paper's orderings", "",
              "Verdict: the difference of the means against the larger spread over seeds. Paired: the mean ± std "
              "of the per-seed differences (variant − full; seed k gives both the same split and data order).", "",
              "| claim | variant | full | verdict | paired difference | paired verdict |", "|---|---|---|---|---|---|"]
    for v in summary["verdicts"]:
        paired = (f"{v['paired_mean']:+.3f} ± {v['paired_std']:.3f} | {v['paired_verdict']}"
                  if "paired_mean" in v else "– | –")
        lines.append(f"| {v['claim']} | {v['variant_mean']:.3f} | {v['full_mean']:.3f} | {v['verdict']} "
                     f"(noise {v['noise']:.3f}) | {paired} |")
    return "\n".join(lines) + "\n" + _hand_written(cfg.results_md)


def _hand_written(page: Path) -> str:
    """The page's hand-written reading (from its ``## Reading`` heading on), kept when the study rewrites it."""
    text = page.read_text() if page.is_file() else ""
    at = text.find(READING_HEADING)
    return "\n" + text[at:] if at >= 0 else ""


def main(argv: list[str] | None = None) -> int:
    """CLI entry: ``umibridge study stage1-ablation [--out DIR] [--seeds [0,1,2]] ...`` (the options only)."""
    argv = list(argv or [])
    cfg = parse_config(StudyConfig, argv, prog="umibridge study stage1-ablation")
    summary = run_study(cfg, argv)
    for v in summary["verdicts"]:
        print(f"{v['verdict']:>15}: {v['claim']}")
    print(f"study: wrote {cfg.results_md} in {summary['seconds']:.0f} s")
    return 0
