"""``umibridge study stage1-ablation``: aggregation, the verdict rules, and a resumable run on the tiny world."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from lam_fixtures import SMALL_MODEL  # noqa: I001 - sibling test helpers

from umibridge.lam import study


def _columns(**cells):
    base = {"wrist_rmse": (0.2, 0.01), "gripper": (0.2, 0.01), "head_rmse": (0.3, 0.01), "fdm": (0.5, 0.01),
            "hw_r5": (0.4, 0.02), "eh_r5": (0.5, 0.02)}
    out = {}
    for variant, overrides in cells.items():
        c = {**base, **overrides}
        out[variant] = {k: {"mean": m, "std": s, "n": 3} for k, (m, s) in c.items()}
    return out


def test_verdicts_follow_the_noise_rule():
    cols = _columns(full={}, dynamics_only={"wrist_rmse": (0.6, 0.05), "fdm": (0.505, 0.01)},
                    no_hw={"wrist_rmse": (0.205, 0.01), "hw_r5": (0.1, 0.02), "eh_r5": (0.6, 0.02)})
    got = {(v["variant"], v["column"]): v["verdict"] for v in study.verdicts(cols)}
    assert got[("dynamics_only", "wrist_rmse")] == "reproduced"  # far worse than full
    assert got[("dynamics_only", "fdm")] == "within noise"  # +0.005 with a spread of 0.01
    assert got[("no_hw", "wrist_rmse")] == "reproduced"  # "keeps": within noise counts
    assert got[("no_hw", "hw_r5")] == "reproduced"
    assert got[("no_hw", "eh_r5")] == "not reproduced"  # better, not worse
    assert ("no_action", "wrist_rmse") not in got  # a variant that was not run gets no verdict


def test_paired_verdict_sees_a_consistent_difference_the_spread_over_splits_hides():
    def run(wrist):  # an eval.json with what the columns read; only the wrist error differs
        errors = {"pose_rmse": wrist, "gripper_rmse": 0.3}
        return {"actions": {arm: {"wrist": errors, "head": errors} for arm in ("left", "right")},
                "fdm": {"score": 0.5}, "hw": {"r_at_5": 0.1}, "eh": {"r_at_5": 0.3}}

    full, worse = [0.66, 0.72, 0.87], [0.70, 0.75, 0.90]  # +0.03 to +0.04 on every split
    results = {"full": [run(w) for w in full], "dynamics_only": [run(w) for w in worse]}
    cols = _columns(full={"wrist_rmse": (np.mean(full), np.std(full, ddof=1))},
                    dynamics_only={"wrist_rmse": (np.mean(worse), np.std(worse, ddof=1))})
    row = next(v for v in study.verdicts(cols, results) if v["column"] == "wrist_rmse")
    assert row["verdict"] == "within noise"  # 0.033 against a split-to-split spread of ~0.1
    assert row["paired_mean"] == pytest.approx(0.0333, abs=1e-3)
    assert row["paired_verdict"] == "reproduced"


def test_config_rejects_studies_without_full_or_with_unknown_variants():
    with pytest.raises(Exception, match="full"):
        study.StudyConfig(variants=["no_hw"])
    with pytest.raises(Exception, match="from"):
        study.StudyConfig(variants=["full", "no_vq"])


def test_study_runs_every_cell_then_resumes_without_training(lam_world, tmp_path, monkeypatch):
    monkeypatch.setattr(study, "prepare_world", lambda cfg: lam_world)
    real_config = study.train_config
    calls = []

    def small_config(*args, **kw):
        cfg = real_config(*args, **kw)
        calls.append(cfg.variant)
        return dataclasses.replace(cfg, **SMALL_MODEL, batch_size=4, warmup_steps=1, align_start=0, val_fraction=0.5,
                                   log_every=1)

    monkeypatch.setattr(study, "train_config", small_config)
    cfg = study.StudyConfig(out=tmp_path / "study", variants=["full", "dynamics_only"], seeds=[0], steps=3,
                            workers=1, results_md=tmp_path / "stage1.md", eval_max_samples=100)
    summary = study.run_study(cfg, ["--steps", "3"])
    assert sorted(calls) == ["dynamics_only", "full"]
    assert set(summary["columns"]) == {"full", "dynamics_only"}
    page = (tmp_path / "stage1.md").read_text()
    assert "| dynamics_only† |" in page and "The paper's orderings" in page and "--steps 3" in page
    study.run_study(cfg)  # every cell is finished: nothing is trained or evaluated again
    assert len(calls) == 2
