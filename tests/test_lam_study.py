"""``umibridge study stage1-ablation``: the paired tests and verdicts, the claim list, and a resumable tiny run."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from lam_fixtures import SMALL_MODEL  # noqa: I001 - sibling test helpers
from scipy import stats

from umibridge.config import ConfigError
from umibridge.lam import metrics, study
from umibridge.lam.config_lam import VARIANTS


# ----------------------------------------------------------------------------- the tests themselves
def test_one_sided_t_matches_scipy_and_sign_flip_is_exact():
    x = np.array([0.03, 0.05, -0.01, 0.04, 0.02])
    for greater in (True, False):
        want = stats.ttest_1samp(x, 0.01, alternative="greater" if greater else "less").pvalue
        assert metrics.one_sided_t_p(x, 0.01, greater) == pytest.approx(want)
    assert metrics.sign_flip_p(np.ones(5) * 0.1) == pytest.approx(1 / 32)  # every seed agrees: the floor 2^-5
    assert metrics.sign_flip_p(np.ones(5) * 0.1, greater=False) == 1.0
    assert np.isnan(metrics.one_sided_t_p([0.1])) and np.isnan(metrics.sign_flip_p([0.1]))
    lo, hi = metrics.mean_interval(x, 0.90)
    assert lo < x.mean() < hi
    assert metrics.one_sided_t_p(x, lo, True) == pytest.approx(0.05)  # the 90 % bound is the 5 % one-sided test


def test_a_clearly_better_pair_is_reproduced_and_its_reverse_contradicted():
    gain = np.array([0.031, 0.028, 0.035, 0.030, 0.026])  # better on every seed, by ~6 spreads
    assert study.decide(gain, "better", margin=0.01)["verdict"] == "reproduced"
    assert study.decide(gain, "worse", margin=0.01)["verdict"] == "contradicted"
    row = study.decide(gain, "better", margin=0.01)
    assert row["test"] == "one-sided paired t" and row["p"] < 0.001 and row["sign_flip_p"] == pytest.approx(1 / 32)


def test_tost_calls_a_pair_within_the_margin_equivalent():
    gain = np.array([0.004, -0.003, 0.002, 0.000, -0.002])  # |Δ| ≤ 0.004, margin 0.02
    row = study.decide(gain, "same", margin=0.02)
    assert row["verdict"] == "reproduced" and row["test"] == "TOST (paired t)"
    assert -0.02 < row["ci"][0] < row["ci"][1] < 0.02
    # Non-inferiority at the same margin holds too; a one-sided "better" claim does not.
    assert study.decide(gain, "no_worse", margin=0.02)["verdict"] == "reproduced"
    assert study.decide(gain, "better", margin=0.02)["verdict"] == "inconclusive"


def test_a_noisy_pair_is_inconclusive_not_reproduced():
    gain = np.array([0.09, -0.12, 0.05, -0.07, 0.04])  # mean ~0, spread ~0.09: nothing can be told apart
    for relation in ("better", "worse", "same", "no_worse"):
        assert study.decide(gain, relation, margin=0.02)["verdict"] == "inconclusive", relation
    # The old noise rule called any |mean| within the spread "reproduced" for a "keeps" claim: TOST does not.
    assert study.decide(gain, "same", margin=0.02)["p"] > 0.05


def test_a_difference_beyond_the_margin_contradicts_same_and_a_worse_variant_contradicts_no_worse():
    gain = np.array([-0.10, -0.12, -0.09, -0.11, -0.10])  # clearly worse, far beyond a 0.02 margin
    assert study.decide(gain, "same", margin=0.02)["verdict"] == "contradicted"
    assert study.decide(gain, "no_worse", margin=0.02)["verdict"] == "contradicted"
    assert study.decide(-gain, "same", margin=0.02)["verdict"] == "contradicted"  # far better is not "same" either
    assert study.decide(-gain, "no_worse", margin=0.02)["verdict"] == "reproduced"


def test_one_seed_decides_nothing():
    for relation in ("better", "same"):
        assert study.decide([0.5], relation, margin=0.01)["verdict"] == "inconclusive"


# ----------------------------------------------------------------------------- the claims
def test_the_claim_list_holds_every_table_ii_comparison():
    cells = {(c.variant, c.reference, c.column) for c in study.CLAIMS}
    for variant in VARIANTS:
        if variant != "full":
            for column in study.COLUMNS:
                assert (variant, "full", column) in cells, (variant, column)
    for other in ("no_action", "no_hw", "no_eh"):  # "achieves the highest FDM score"
        assert ("dynamics_only", other, "fdm") in cells
    assert len(study.CLAIMS) == 4 * len(study.COLUMNS) + 3
    rel = {(c.variant, c.reference, c.column): (c.relation, c.source) for c in study.CLAIMS}
    assert rel[("dynamics_only", "full", "fdm")] == ("better", "text")
    assert rel[("no_hw", "full", "wrist_rmse")] == ("same", "text")
    assert rel[("no_eh", "full", "wrist_rmse")] == ("no_worse", "text")
    assert rel[("no_hw", "full", "eh_r5")] == ("worse", "text")
    # The cells the text does not discuss, from Table II's numbers: those that went against the last run are in.
    assert rel[("dynamics_only", "full", "eh_r5")] == ("worse", "table")  # 0.309 vs 0.448
    assert rel[("no_action", "full", "eh_r5")] == ("worse", "table")  # 0.390 vs 0.448 (-13 %)
    assert rel[("no_hw", "full", "fdm")] == ("same", "table")  # 0.515 vs 0.476 (+8 %, within 10 %)
    for c in study.CLAIMS:
        assert c.paper is not None and c.paper[1] == pytest.approx(study.paper_value(c.reference, c.column))
    assert {(c.reference, c.column) for c in study.BASELINE_CLAIMS} == {
        (b, col) for b in study.BASELINES for col in study.ACTION_COLUMNS}


def _run(wrist=0.7, gripper=0.3, head=0.75, fdm=0.6, hw=0.1, eh=0.3, task_phase=(0.8, 0.9), mean=(0.85, 1.0)):
    """An eval.json with what the study reads (both arms alike)."""
    def errors(pose, grip):
        return {"pose_rmse": pose, "gripper_rmse": grip}

    arm = {"wrist": errors(wrist, gripper), "head": errors(head, gripper), "task_phase": errors(*task_phase),
           "mean_action": errors(*mean)}
    return {"actions": {a: arm for a in ("left", "right")}, "fdm": {"score": fdm},
            "hw": {"r_at_5": hw, "left": {"pool": 300}, "right": {"pool": 320}},
            "eh": {"r_at_5": eh, "pool": 160, "pairs": 37}, "tolerance_s": 0.5}


def test_verdicts_pair_seeds_and_cover_the_baselines_on_every_action_column():
    full = [0.66, 0.72, 0.87, 0.70, 0.78]  # a split-to-split spread of ~0.08
    results = {"full": [_run(wrist=w, head=w + 0.02, task_phase=(w + 0.05, 0.9)) for w in full],
               "dynamics_only": [_run(wrist=w + 0.03 + 0.003 * k, eh=0.33) for k, w in enumerate(full)],
               "no_hw": [_run(wrist=w + 0.002 * (-1) ** k) for k, w in enumerate(full)]}
    rows = {(v["variant"], v["reference"], v["column"]): v for v in study.verdicts(results)}
    wrist = rows[("dynamics_only", "full", "wrist_rmse")]
    assert wrist["diff_mean"] == pytest.approx(0.036, abs=1e-3)  # +0.03 to +0.042 on every split
    assert wrist["verdict"] == "reproduced"  # hidden by the spread over splits, seen by the pairing
    assert rows[("dynamics_only", "full", "eh_r5")]["verdict"] == "contradicted"  # 0.33 > 0.30 on every seed
    assert rows[("no_hw", "full", "wrist_rmse")]["verdict"] == "reproduced"  # ±0.002 within 10 % of ~0.75
    assert rows[("no_hw", "full", "wrist_rmse")]["margin"] == pytest.approx(0.1 * np.mean(full))
    assert ("no_action", "full", "wrist_rmse") not in rows  # a variant that was not run gets no verdict
    assert not any(r[1] == "no_action" for r in rows)  # nor a claim against it
    base = {(v["reference"], v["column"]): v["verdict"]
            for v in study.verdicts(results, study.BASELINE_CLAIMS)}
    assert base[("task_phase", "wrist_rmse")] == "reproduced"  # full is 0.05 below task + phase on every seed
    assert base[("task_phase", "head_rmse")] == "reproduced"
    assert base[("task_phase", "gripper")] == "reproduced"  # 0.3 against 0.9
    cols = study.aggregate(results)["columns"]
    assert set(cols["task_phase"]) == set(study.ACTION_COLUMNS) and cols["mean_action"]["gripper"]["mean"] == 1.0


# ----------------------------------------------------------------------------- the command
def test_config_defaults_and_checks():
    cfg = study.StudyConfig()
    assert len(cfg.seeds) >= 5 and cfg.alpha == 0.05 and cfg.margin == 0.10
    with pytest.raises(Exception, match="full"):
        study.StudyConfig(variants=["no_hw"])
    with pytest.raises(Exception, match="from"):
        study.StudyConfig(variants=["full", "no_vq"])
    with pytest.raises(Exception, match="alpha"):
        study.StudyConfig(alpha=0.7)
    with pytest.raises(Exception, match="preset"):
        study.StudyConfig(preset="huge")
    assert study.target_steps(cfg) == 6000 and study.target_steps(study.StudyConfig(steps=40)) == 40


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
    assert set(summary["columns"]) == {"full", "dynamics_only", "mean_action", "task_phase"}
    assert {v["verdict"] for v in summary["verdicts"]} == {"inconclusive"}  # one seed decides nothing
    assert len(summary["verdicts"]) == len(study.COLUMNS) and len(summary["baseline_verdicts"]) == 6
    page = (tmp_path / "stage1.md").read_text()
    for text in ("| dynamics_only† |", "| task + phase (baseline) |", "How the verdicts are decided",
                 "Every comparison of Table II", "Against the baselines", "--steps 3", "EH pool per seed"):
        assert text in page, text
    assert "## Learning curves" in page and (tmp_path / "stage1_curves.png").is_file()
    assert set(summary["curves"]) == {"full", "dynamics_only"} and summary["curves"]["full"]["steps"][-1] == 3
    assert "act_wrist" in summary["curves"]["full"] and "act_wrist" not in summary["curves"]["dynamics_only"]
    (tmp_path / "stage1.md").write_text(page + "\n## Reading\n\nkept by hand\n")
    again = study.run_study(cfg)  # every cell is finished: nothing is trained or evaluated again
    assert len(calls) == 2 and again["trained"] == []
    assert again["sessions"] == 2 and again["total_seconds"] >= summary["total_seconds"]
    page = (tmp_path / "stage1.md").read_text()
    assert "over 2 invocation(s)" in page and page.endswith("kept by hand\n")
    with pytest.raises(ConfigError, match="full has runs short of 5"):  # no baselines without full
        study.run_study(dataclasses.replace(cfg, steps=5, train=False))
    study.run_study(dataclasses.replace(cfg, steps=5, variants=["full"]))  # a longer budget extends a finished run
    report = study.run_study(dataclasses.replace(cfg, steps=5, train=False))  # reported before the rest is trained
    assert len(calls) == 3 and report["trained"] == []
    assert report["pending"] == [{"variant": "dynamics_only", "seed": 0, "step": 3}]
    assert set(report["columns"]) == {"full", "mean_action", "task_phase"}
    assert "**Not finished** (`--train false`)" in (tmp_path / "stage1.md").read_text()
    longer = study.run_study(dataclasses.replace(cfg, steps=5))
    assert sorted(calls) == ["dynamics_only", "dynamics_only", "full", "full"]
    assert longer["trained"] == [("dynamics_only", 0)] and longer["pending"] == []
    assert longer["curves"]["full"]["steps"][-1] == 5 and longer["curves"]["dynamics_only"]["steps"][-1] == 5
    with pytest.raises(ConfigError, match="beyond this study's 3"):  # a page never mixes budgets
        study.run_study(cfg)


def test_learning_curves_average_the_seeds_and_flag_a_loss_still_falling(tmp_path):
    """Mean over seeds on the steps every seed logged; late change = last fifth over the fifth before it."""
    from umibridge.io import append_jsonl

    def log(variant, seed, loss):
        for step in range(10, 101, 10):
            append_jsonl(tmp_path / "runs" / variant / f"seed{seed}" / "metrics.jsonl",
                         {"step": step, "total_umi": loss(step), "dyn_head": loss(step), "lr": 1e-3})
        append_jsonl(tmp_path / "runs" / variant / f"seed{seed}" / "metrics.jsonl", {"step": 105, "dyn_ego": 1.0})

    log("full", 0, lambda s: 1.0 if s <= 60 else 0.5)  # flat over the last 40 %
    log("full", 1, lambda s: 3.0 if s <= 60 else 1.5)
    log("no_hw", 0, lambda s: 100.0 / s)  # still falling
    curves = study.learning_curves(tmp_path, ["full", "no_hw", "no_eh"], [0, 1])
    assert set(curves) == {"full", "no_hw"}  # no_eh logged nothing
    assert curves["full"]["seeds"] == 2 and curves["no_hw"]["seeds"] == 1  # no_hw's seed 1 has no log
    assert curves["full"]["steps"] == list(range(10, 101, 10)) and curves["full"]["dyn_head"][-1] == 1.0
    assert curves["full"]["late_change"] == {"dyn_head": 0.0, "total_umi": 0.0}
    falling = study.learning_curves(tmp_path, ["no_hw"], [0])["no_hw"]["late_change"]["total_umi"]
    assert falling == pytest.approx((100 / 90 + 100 / 100) / (100 / 70 + 100 / 80) - 1, abs=1e-4) and falling < -0.1
    assert study.learning_curve_png(curves, tmp_path / "curves.png") == str(tmp_path / "curves.png")
    assert study.learning_curve_png({}, tmp_path / "none.png") is None


def test_wall_clocks_side_by_side_keep_each_other_and_count_overlap_once(tmp_path, monkeypatch):
    """Two invocations on one folder (other seeds): neither overwrites the other's entry; overlap counts once."""
    import json

    (tmp_path / study.TIME_FILE).write_text(json.dumps({"sessions": [
        {"started": "2026-12-25T10:00:00+00:00", "seconds": 600.0},  # an earlier invocation (no pid: older file)
        {"started": "2026-12-25T10:05:00+00:00", "seconds": 600.0, "pid": 1}]}))  # overlapping it by 5 min
    first, second = study.WallClock(tmp_path), study.WallClock(tmp_path)
    second.entry["pid"] = first.entry["pid"] + 1  # another process started in the same second
    first.tick()
    second.tick()
    first.tick()
    saved = json.loads((tmp_path / study.TIME_FILE).read_text())["sessions"]
    assert len(saved) == 4 and len(first.sessions) == 4
    # 10:00-10:15 once (not 20 min), plus the two new ones, which overlap each other
    assert 900.0 <= first.total <= 900.0 + max(first.seconds, second.seconds) + 1.0


def test_invocations_side_by_side_prepare_the_world_one_at_a_time(tmp_path, monkeypatch):
    import threading
    import time

    spans = []

    def slow_stages(cfg, raw, datasets):
        start = time.monotonic()
        time.sleep(0.3)
        spans.append((start, time.monotonic()))

    monkeypatch.setattr(study, "_prepare_stages", slow_stages)
    cfg = study.StudyConfig(out=tmp_path / "study")
    threads = [threading.Thread(target=study.prepare_world, args=(cfg,)) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    (a0, a1), (b0, b1) = sorted(spans)
    assert a1 <= b0  # the second waited for the first (the stages' own locks would have refused it)
