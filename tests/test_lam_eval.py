"""``umibridge eval-lam`` on tiny trained runs: every Table II column, the † probe rows, the reused split."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from lam_fixtures import config  # noqa: I001 - sibling test helpers

from umibridge.lam import evaluate, train
from umibridge.lam.cli_eval import main as eval_main
from umibridge.lam.config_eval import LamEvalConfig
from umibridge.lam.evaluate import SplitMismatchError, table_markdown


@pytest.fixture(scope="module")
def runs(lam_world, tmp_path_factory):
    root = tmp_path_factory.mktemp("lam_runs")
    out = {}
    for variant in ("full", "dynamics_only"):
        figures = train.run(config(lam_world, root / variant, variant=variant, steps=6, val_fraction=0.5))
        out[variant] = root / variant
        out[f"{variant}_figures"] = figures
    return out


def result_of(cfg: LamEvalConfig) -> dict:
    """Evaluate, and read the full result back from ``eval.json``."""
    evaluate.run(cfg)
    return evaluate.read_eval(cfg.out)


def test_every_column_is_reported_and_within_range(runs):
    result = result_of(LamEvalConfig(run=runs["full"], max_samples=200, probe_samples=200))
    assert result["samples"] > 0 and result["actions"]["left"]["source"] == "decoder"
    for arm in ("left", "right"):
        a = result["actions"][arm]
        for key in ("wrist", "head", "wrist_probe", "head_probe", "mean_action", "task_phase",
                    "wrist_feature_probe"):
            assert np.isfinite(a[key]["pose_rmse"]) or a[key]["n"] == 0
        assert a["wrist_feature_probe"]["ridge"] in evaluate.FEATURE_PROBE_RIDGES
        hw = result["hw"][arm]
        if hw["pool"]:
            assert 0.0 <= hw["recall"]["5"] <= 1.0 and hw["recall"]["20"] >= hw["recall"]["1"]
    assert -1.0 <= result["fdm"]["score"] <= 1.0
    eh = result["eh"]
    if eh["pool"]:
        assert eh["ci95"][0] <= eh["r_at_5"] <= eh["ci95"][1]
    out = runs["full"] / "eval"
    assert json.loads((out / "eval.json").read_text())["variant"] == "full"
    assert (out / "recall.png").stat().st_size > 0
    table = (out / "table.md").read_text()
    assert table.splitlines()[0].startswith("| Variant | Wrist RMSE") and "task + phase (baseline)" in table
    assert "input-feature probe (reference)" in table
    # the fixture's tiny encoder (32-d features) under a model with token grid 2: [f_t, Δf] on 2x2 tokens
    assert result["feature_probe"] == {"grid": 2, "inputs": 2 * 2 * 2 * 32}


@pytest.mark.parametrize("grid, dim, token_grid, expected", [
    (16, 32, 4, 4),  # cpu-small on the tiny encoder: the IDM's own 4x4 tokens, 1,024 inputs
    (16, 768, 16, 2),  # paper: ViT-B's 768-d grid, 4x4 would be 24,576 inputs; 2x2 gives 6,144
    (16, 32, 2, 2),  # never finer than the model reads
    (6, 4096, 6, 1),  # too wide for any grid: the mean feature
])
def test_the_feature_probe_grid_is_bounded(grid, dim, token_grid, expected):
    g = evaluate.feature_probe_grid(grid, dim, token_grid)
    assert g == expected and grid % g == 0


def test_variants_without_l_u_are_read_by_a_linear_probe(runs):
    full = result_of(LamEvalConfig(run=runs["full"], max_samples=200, probe_samples=200))
    dyn = result_of(LamEvalConfig(run=runs["dynamics_only"], max_samples=200, probe_samples=200))
    assert dyn["actions"]["left"]["source"] == "probe"
    assert dyn["actions"]["left"]["wrist"] == dyn["actions"]["left"]["wrist_probe"]
    table = table_markdown([full, dyn])
    assert "| dynamics_only† |" in table and "| full |" in table
    assert full["held_out_episodes"] == dyn["held_out_episodes"]  # same seed and data: the same split


def test_the_split_is_written_once_and_a_different_one_is_refused(runs, tmp_path):
    cfg = LamEvalConfig(run=runs["full"], out=tmp_path / "eval", max_samples=50, probe_samples=50)
    evaluate.run(cfg)
    split_path = runs["full"] / "split.json"
    split = json.loads(split_path.read_text())
    assert split["held_out"] and not set(split["held_out"]) & set(split["train"])
    tampered = {**split, "held_out": split["train"][:1], "train": split["held_out"] + split["train"][1:]}
    split_path.write_text(json.dumps(tampered))
    try:
        with pytest.raises(SplitMismatchError):
            evaluate.run(cfg)
        assert eval_main(["--run", str(runs["full"]), "--out", str(tmp_path / "cli")]) == 2
    finally:
        split_path.write_text(json.dumps(split))


def test_the_trainers_held_out_errors_are_the_tables_columns(runs, tmp_path):
    """One held-out evaluator: train-lam's end-of-run figures equal eval-lam's at the same sample counts."""
    table = evaluate.run(LamEvalConfig(run=runs["full"], out=tmp_path / "eval"))
    trained = runs["full_figures"]
    columns = [k for k in table if k.startswith(("wrist_rmse_", "gripper_", "head_rmse_", "mean_action_wrist_rmse_"))]
    assert len(columns) == 8
    for k in columns:
        assert trained[f"held_out_{k}"] == table[k] or (np.isnan(table[k]) and np.isnan(trained[f"held_out_{k}"]))
    assert trained["held_out_samples"] == table["samples"]


def test_the_recall_figure_names_its_lines_and_says_when_chance_is_above_the_model(tmp_path, monkeypatch):
    import matplotlib.pyplot as plt

    figs = []
    monkeypatch.setattr(plt, "close", figs.append)  # save_png closes the figure it wrote: keep it to read
    curve = {str(k): min(1.0, 0.3 + 0.08 * k) for k in evaluate.RECALL_KS}
    result = {"variant": "full", "tolerance_s": 0.5,
              "hw": {"left": {"pool": 12, "recall": curve, "chance": {"1": 0.45, "5": 0.948, "10": 1.0}},
                     "right": {"pool": 400, "recall": curve, "chance": {"1": 0.01, "5": 0.05, "10": 0.1}}},
              "eh": {"pool": 0, "r_at_5": float("nan")}}
    assert evaluate.below_chance(result["hw"]["left"]) == [1, 5, 10]
    assert evaluate.below_chance(result["hw"]["right"]) == []
    path = evaluate.plot_recall(result, tmp_path / "recall.png")
    assert Path(path).stat().st_size > 0
    (ax,) = figs[0].axes
    assert "R@k" in ax.get_title() and "full" in ax.get_title()
    assert ax.get_xlabel() and ax.get_ylabel()
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert any(label.startswith("chance") for label in labels)
    assert any("left arm" in label and "n=12" in label for label in labels)
    texts = " ".join(t.get_text() for t in ax.texts)
    assert "below chance" in texts and "left arm" in texts and "right arm" not in texts
    assert "0.95" in texts  # the chance level the model's R@5 does not beat
