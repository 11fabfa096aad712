"""``umibridge demo``: the main job end to end on the embedded synthetic world.

synth (raw data in the real source formats) -> convert (LeRobot v3) -> features (DINOv2
cache) -> pair / filter -> train -> evaluate -> deploy (closed loop in simulation). Every
stage writes its figures under its own key of ``OUT/report.json`` and ``OUT/report.md``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from umibridge import converters, synth
from umibridge.config import ConfigError, parse_config
from umibridge.converters.config_convert import ALL_SOURCES_VCODEC, RAW_FOLDERS, ConvertConfig, ConvertExecutorConfig
from umibridge.executors import ExecutorConfig
from umibridge.report import update_report

SCALES = ("tiny", "small", "stage2", "full")


@dataclass
class DemoConfig:
    """Demo settings (``umibridge demo --help``)."""

    out: Path = Path("outputs/demo")  # everything the demo writes goes under this folder
    scale: str = "small"  # synthetic world preset: tiny | small | stage2 (the Stage 2 study's world) | full
    seed: int = 0  # the whole demo is deterministic given the seed
    workers: int = 2  # local datatrove workers for conversion and extraction
    deploy_steps: int = 60  # closed-loop control steps of the final simulated deployment
    success_rollouts: int = 1  # rollouts per task of the trained policy in the simulator (task success)
    lam_steps: int = 300  # Stage 1 updates of the cpu-small LAM (docs/lam.md: timing on 2 cores)
    policy_steps: int = 60  # Stage 2 updates of the tiny SmolVLA, batch 4 (docs/policy.md: timing on 2 cores)

    def __post_init__(self) -> None:
        if self.scale not in SCALES:
            raise ConfigError(f"unknown scale {self.scale!r}; choose one of {SCALES}")
        if self.lam_steps < 1 or self.policy_steps < 1:
            raise ConfigError("lam_steps and policy_steps must be >= 1")
        if self.workers < 1 or self.success_rollouts < 1:
            raise ConfigError("workers and success_rollouts must be >= 1")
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

    update_report(report, "synth", stage("synth", synth.run, synth.SynthConfig(
        out=raw, scale=cfg.scale, seed=cfg.seed, overwrite=True, contact_sheet=out / synth.CONTACT_SHEET,
        executor=ExecutorConfig(workers=cfg.workers))))

    update_report(report, "convert", stage("convert", converters.run, ConvertConfig(
        src=raw, out=datasets, sources=list(RAW_FOLDERS), vcodec=ALL_SOURCES_VCODEC,
        executor=ConvertExecutorConfig(workers=cfg.workers))))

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

    # Stages 1 and 2 import torch and LeRobot (seconds), which `umibridge demo --help` should not pay.
    from umibridge.lam import evaluate as lam_evaluate
    from umibridge.lam import train as lam_train
    from umibridge.lam.config_eval import LamEvalConfig
    from umibridge.lam.config_lam import LamTrainConfig
    from umibridge.policy import train as policy_train

    # Stage 1. One thread: the cpu-small matmuls are too small to split, and on a busy 2-core box two threads
    # ran 7 s per update against 0.4 s for one (measured).
    update_report(report, "lam", stage("train", lam_train.run, LamTrainConfig(
        features=str(features), datasets=datasets, pairs=out / "pairs", filter=out / "filter", out=out / "lam",
        preset="cpu-small", variant="full", seed=cfg.seed, steps=cfg.lam_steps, threads=1, progress=False,
        overwrite=True)))  # the world above was regenerated: a previous demo's runs are stale
    # Table II of the trained LAM on its held-out UMI episodes.
    update_report(report, "evaluate", stage("evaluate", lam_evaluate.run, LamEvalConfig(run=out / "lam")))
    # Stage 2: the tiny SmolVLA post-trained with the Stage 1 teacher just trained.
    trained = stage("policy", policy_train.run, _policy_config(cfg, out, datasets, features))
    update_report(report, "policy", trained)

    from umibridge import deploy  # imports LeRobot (seconds): `umibridge demo --help` does not pay for it

    # That policy, in closed loop on the simulated Marvin, from the held-out Marvin episode it never saw.
    deployed = stage("deploy", deploy.run, deploy.DeployConfig(
        policy=str(trained["policy"]), dataset=datasets / "marvin", episode=trained["held_out"]["robot"]["episodes"][0],
        steps=cfg.deploy_steps, dry_run=True))
    # ... and its task success over a few rollouts per task from held-out scenes (umibridge evaluate-policy)
    from umibridge.deploy.config_evaluate import EvaluatePolicyConfig
    from umibridge.deploy.evaluate import evaluate

    success = stage("evaluate-policy", evaluate, EvaluatePolicyConfig(
        policy=str(trained["policy"]), out=out / "evaluate_policy", rollouts=cfg.success_rollouts,
        rollouts_per_shard=1, executor=ExecutorConfig(workers=cfg.workers), progress=False, overwrite=True))
    deployed["success"] = {"overall": success["overall"], "rollouts_per_minute": success["rollouts_per_minute"],
                           **{task: {k: t[k] for k in ("successes", "n", "rate", "wilson95")}
                              for task, t in success["tasks"].items()}}
    deployed["success_safety_events"] = success["safety_events"]
    if success["contact_sheet"]:
        deployed["contact_sheet"] = success["contact_sheet"]
    update_report(report, "deploy", deployed)

    update_report(report, "demo", {"scale": cfg.scale, "seed": cfg.seed, "seconds_per_stage": timings,
                                   "total_seconds": round(sum(timings.values()), 2)})
    print(f"== demo: wrote {report} and {report.with_suffix('.md')}")
    return read_json(report)


def _policy_config(cfg: DemoConfig, out: Path, datasets: Path, features: Path):
    """``pipelines/policy_demo.yaml`` for the demo's folders: Ours on hifi_umi + marvin, batch 4, the last Marvin
    episode held out for deployment, the λ warm-up / ramp at 5 % / 3 % of the run (as 3k / 2k of 60k), lr 1e-3.
    """
    # torch-bound, like the stages above (not for `umibridge demo --help`).
    from umibridge.policy.config_policy import PolicyTrainConfig
    from umibridge.policy.config_study import TINY_POLICY_LR
    from umibridge.policy.data import MixtureConfig
    from umibridge.policy.regularizer import RegularizerConfig

    steps = cfg.policy_steps
    data = MixtureConfig(datasets=datasets, features=features, filter=out / "filter", feature_kind="pooled",
                         seed=cfg.seed, robot_held_out=1)
    regularizer = RegularizerConfig(head_width=64, warmup_steps=max(1, steps * 5 // 100),
                                    ramp_steps=max(1, steps * 3 // 100))
    return PolicyTrainConfig(out=out / "policy", teacher=out / "lam", data=data, regularizer=regularizer,
                             steps=steps, batch_size=4, lr=TINY_POLICY_LR, save_every=steps, seed=cfg.seed,
                             overwrite=True)


def main(argv: list[str]) -> int:
    """CLI entry: ``umibridge demo [--scale small] [--out outputs/demo]``."""
    run_demo(parse_config(DemoConfig, argv, prog="umibridge demo"))
    return 0
