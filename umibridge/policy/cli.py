"""``umibridge train-policy``: Stage 2 post-training (see :mod:`umibridge.policy.train`).

Examples::

    umibridge train-policy --config_path pipelines/policy_ours.yaml --teacher outputs/demo/lam/checkpoint
    torchrun --nproc_per_node 2 -m umibridge.cli train-policy --config_path pipelines/policy_ours.yaml
"""

from __future__ import annotations

import json
import logging
import sys
import time
from pathlib import Path
from typing import Any

from umibridge.config import parse_config
from umibridge.policy.data import MixtureConfig
from umibridge.policy.regularizer import RegularizerConfig
from umibridge.policy.train import PolicyTrainConfig, train_policy


def demo_config(out: Path, datasets: Path, features: Path, filter_dir: Path, teacher: Path, steps: int,
                batch_size: int, seed: int = 0) -> PolicyTrainConfig:
    """``pipelines/policy_demo.yaml`` for the demo's folders: Ours on hifi_umi + marvin, the last Marvin
    episode held out for deployment, the λ warm-up/ramp at 5 % / 3 % of the run (3k / 2k of 60k).
    """
    data = MixtureConfig(datasets=datasets, features=features, filter=filter_dir, feature_kind="pooled",
                         seed=seed, robot_held_out=1)
    regularizer = RegularizerConfig(head_width=64, warmup_steps=max(1, steps * 5 // 100),
                                    ramp_steps=max(1, steps * 3 // 100))
    return PolicyTrainConfig(out=out, teacher=teacher, data=data, regularizer=regularizer, steps=steps,
                             batch_size=batch_size, save_every=steps, seed=seed)


def train_policy_report(cfg: PolicyTrainConfig, report: str | Path | None) -> dict[str, Any]:
    """Train, then write the run's figures under the report's ``policy`` key; returns the summary."""
    from umibridge.report import update_report

    t0 = time.perf_counter()
    summary = train_policy(cfg)
    if not summary:  # a rank other than 0 of a torchrun job: rank 0 reports
        return summary
    figures = {k: summary[k] for k in ("steps", "steps_per_s", "final", "policy", "policy_type", "regularizer",
                                       "held_out", "losses_png")}
    figures["seconds"] = round(time.perf_counter() - t0, 2)
    figures["batch_size"] = cfg.batch_size
    update_report(report, "policy", figures)
    return summary


def main(argv: list[str] | None = None) -> int:
    """Parse a :class:`PolicyTrainConfig` (draccus; ``--config_path`` loads a preset) and train."""
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    cfg = parse_config(PolicyTrainConfig, list(sys.argv[1:] if argv is None else argv), prog="umibridge train-policy")
    summary = train_policy_report(cfg, cfg.report)
    if summary:
        print(json.dumps({k: v for k, v in summary.items() if k != "config"}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
