"""``umibridge demo``: the main job end to end on the embedded synthetic world.

synth (raw data in the real source formats) -> convert (LeRobot v3) -> features (DINOv2
cache) -> pair / filter -> train -> evaluate -> deploy (closed loop in simulation). Every
stage writes its figures under its own key of ``OUT/report.json`` and ``OUT/report.md``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from umibridge.config import ConfigError, parse_config
from umibridge.report import update_report

SCALES = ("tiny", "small", "full")


@dataclass
class DemoConfig:
    """Demo settings (``umibridge demo --help``)."""

    out: Path = Path("outputs/demo")  # everything the demo writes goes under this folder
    scale: str = "small"  # synthetic world preset: tiny | small | full
    seed: int = 0  # the whole demo is deterministic given the seed
    workers: int = 2  # local datatrove workers for conversion and extraction
    deploy_steps: int = 60  # closed-loop control steps of the final simulated deployment
    lam_steps: int = 300  # Stage 1 updates of the cpu-small LAM (docs/lam.md: timing on 2 cores)
    policy_steps: int = 60  # Stage 2 updates of the tiny SmolVLA, batch 4 (docs/policy.md: timing on 2 cores)

    def __post_init__(self) -> None:
        if self.scale not in SCALES:
            raise ConfigError(f"unknown scale {self.scale!r}; choose one of {SCALES}")
        if self.lam_steps < 1 or self.policy_steps < 1:
            raise ConfigError("lam_steps and policy_steps must be >= 1")
        if self.workers < 1:
            raise ConfigError("workers must be >= 1")
        self.out = Path(self.out)


def run_demo(cfg: DemoConfig) -> dict:
    """Run every stage in order; returns the final report."""
    from umibridge.io import read_json

    out = cfg.out
    out.mkdir(parents=True, exist_ok=True)
    report = out / "report.json"
    for stale in (report, report.with_suffix(".md")):
        stale.unlink(missing_ok=True)
    raw, datasets, features = out / "raw", out / "datasets", out / "features"
    timings: dict[str, float] = {}

    def stage(name: str, fn, *args, **kwargs):
        t0 = time.perf_counter()
        print(f"== demo: {name}", flush=True)
        result = fn(*args, **kwargs)
        timings[name] = round(time.perf_counter() - t0, 2)
        return result

    from umibridge.synth import generate

    stage("synth", generate, raw, scale=cfg.scale, seed=cfg.seed, overwrite=True, report=report, workers=cfg.workers)

    from umibridge.converters import convert_all

    stage("convert", convert_all, raw, datasets, workers=cfg.workers, report=report)

    from umibridge.features import extract
    from umibridge.features.config_features import FeatureConfig

    update_report(report, "features", stage("features", extract.run,
                                            FeatureConfig(datasets=datasets, out=features, model="tiny")))

    from umibridge.filtering import activity
    from umibridge.filtering.config_filter import FilterConfig
    from umibridge.pairing import pairing
    from umibridge.pairing.config_pairing import PairConfig

    gt = raw / "ground_truth"
    update_report(report, "pair", stage("pair", pairing.run,
                                        PairConfig(datasets=datasets, features=features, out=out / "pairs",
                                                   ground_truth=gt)))
    update_report(report, "filter", stage("filter", activity.run,
                                          FilterConfig(datasets=datasets, out=out / "filter", ground_truth=gt)))

    from umibridge.lam.cli import train_lam

    # Stage 1 (writes the report's ``lam`` key). One thread: the cpu-small matmuls are too small to split,
    # and on a busy 2-core box two threads ran 7 s per update against 0.4 s for one (measured).
    stage("train", train_lam, features, datasets, out / "pairs", out / "filter", out / "lam", report=report,
          preset="cpu-small", variant="full", seed=cfg.seed, steps=cfg.lam_steps, threads=1, progress=False)

    from umibridge.lam.cli_eval import eval_lam

    # Table II of the trained LAM on its held-out UMI episodes (writes the report's ``evaluate`` key).
    stage("evaluate", eval_lam, out / "lam", report=report)

    from umibridge.policy.cli import demo_config, train_policy_report

    # Stage 2 (report key ``policy``): the tiny SmolVLA post-trained with the Stage 1 teacher just trained.
    policy_cfg = demo_config(out / "policy", datasets, features, out / "filter", out / "lam", cfg.policy_steps,
                             batch_size=4, seed=cfg.seed)
    trained = stage("policy", train_policy_report, policy_cfg, report)

    from umibridge.deploy import run_deploy

    # That policy, in closed loop on the simulated Marvin, from the held-out Marvin episode it never saw.
    stage("deploy", run_deploy, datasets / "marvin", episode=trained["held_out"]["robot"]["episodes"][0],
          steps=cfg.deploy_steps, dry_run=True, report=report, policy_path=trained["policy"])

    update_report(report, "demo", {"scale": cfg.scale, "seed": cfg.seed, "seconds_per_stage": timings,
                                   "total_seconds": round(sum(timings.values()), 2)})
    print(f"== demo: wrote {report} and {report.with_suffix('.md')}")
    return read_json(report)


def main(argv: list[str]) -> int:
    """CLI entry: ``umibridge demo [--scale small] [--out outputs/demo]``."""
    run_demo(parse_config(DemoConfig, argv, prog="umibridge demo"))
    return 0
