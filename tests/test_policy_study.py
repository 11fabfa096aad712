"""``umibridge study stage2`` on the tiny world: the table, resume, and the held-out action error metric."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from umibridge.config import ConfigError, parse_config
from umibridge.deploy import evaluate as evaluate_module
from umibridge.executors import ExecutorConfig
from umibridge.geometry import IDENTITY_ROT6D, arm_slices, matrix_to_rot6d, rotvec_to_matrix
from umibridge.policy import study
from umibridge.policy.config_policy import PolicyTrainConfig
from umibridge.policy.config_study import Stage2StudyConfig

LEFT, RIGHT = arm_slices("left"), arm_slices("right")


def still_chunks(n: int, horizon: int, rng: np.random.Generator) -> np.ndarray:
    """``(n, horizon, 20)`` recorded-like chunks: small random translations, no rotation, random grippers."""
    chunks = np.zeros((n, horizon, 20))
    for s in (LEFT, RIGHT):
        chunks[..., s.pos] = rng.normal(0, 0.004, (n, horizon, 3))
        chunks[..., s.rot6d] = IDENTITY_ROT6D
        chunks[..., s.gripper] = rng.uniform(0.0, 0.08, (n, horizon, 1))
    return chunks


def test_metric_is_zero_for_the_recorded_actions_and_matches_a_hand_computation():
    rng = np.random.default_rng(0)
    true = still_chunks(4, 3, rng)
    normalizer = study.fit_normalizer(still_chunks(50, 1, rng)[:, 0])
    exact = study.action_errors(true.copy(), true, normalizer)  # a policy that outputs the recorded actions
    for arm in ("left", "right"):
        assert all(exact[arm][k] == pytest.approx(0.0, abs=1e-9) for k in study.PHYSICAL | study.NORMALISED)
        assert exact[arm]["n"] == 4

    pred = true.copy()
    pred[:, 0, LEFT.pos.start] += 0.01  # 1 cm off on the first step: the integrated path stays 1 cm off
    pred[:, 0, RIGHT.rot6d] = matrix_to_rot6d(rotvec_to_matrix(np.array([0.0, 0.0, np.radians(10.0)])))
    pred[:, 0, RIGHT.pos] = 0.0  # the turn must not move the right arm's later positions: no translation
    true[:, :, RIGHT.pos] = 0.0
    pred[:, :, RIGHT.pos] = 0.0
    pred[..., RIGHT.gripper] += 0.002
    errors = study.action_errors(pred, true, normalizer)
    assert errors["left"]["pos_m"] == pytest.approx(0.01)
    assert errors["left"]["rot_deg"] == pytest.approx(0.0, abs=1e-6)
    assert errors["left"]["gripper_m"] == pytest.approx(0.0, abs=1e-12)
    assert errors["right"]["pos_m"] == pytest.approx(0.0, abs=1e-12)
    assert errors["right"]["rot_deg"] == pytest.approx(10.0)  # held for every step of the chunk
    assert errors["right"]["gripper_m"] == pytest.approx(0.002)
    # normalised: one of the 3 steps x 9 pose dimensions is off by 1 cm / the pooled Δp spread
    dp_std = normalizer["left"].std[0]
    assert errors["left"]["pose_rmse"] == pytest.approx(0.01 / dp_std / np.sqrt(27))
    assert errors["right"]["gripper_rmse"] == pytest.approx(0.002 / normalizer["right"].std[9])


def test_config_validation_and_preset_overrides(tmp_path):
    with pytest.raises(ConfigError, match="arms"):
        Stage2StudyConfig(arms=["robot_only", "nope"])
    with pytest.raises(ConfigError, match="held_out_episodes"):
        Stage2StudyConfig(held_out_episodes=0)
    with pytest.raises(ConfigError, match="presets not found"):
        Stage2StudyConfig(presets=tmp_path)
    cfg = Stage2StudyConfig(world=tmp_path / "w", out=tmp_path / "s", steps=100)
    assert cfg.teacher == tmp_path / "w/lam" and cfg.dynamics_only_teacher == tmp_path / "s/lam_dynamics_only"
    ours = study.train_args(cfg, "ours", 1, resume=False)
    flag = {k: v for k, v in zip(ours[::2], ours[1::2], strict=True)}
    # the preset's 3k / 2k of 60k, applied to 100 updates
    assert flag["--regularizer.warmup_steps"] == "5" and flag["--regularizer.ramp_steps"] == "3"
    assert flag["--teacher"] == str(tmp_path / "w/lam") and flag["--seed"] == flag["--data.seed"] == "1"
    dyn = study.train_args(cfg, "dynamics_only_teacher", 0, resume=False)
    assert dyn[dyn.index("--teacher") + 1] == str(tmp_path / "s/lam_dynamics_only")
    assert "--teacher" not in study.train_args(cfg, "robot_only", 0, resume=False)
    assert flag["--save_every"] == "100"  # checkpoint_every is capped at the run's length
    assert study.train_args(dataclasses.replace(cfg, checkpoint_every=30), "ours", 1, False)[
        ours.index("--save_every") + 1] == "30"
    with pytest.raises(ConfigError, match="checkpoint_every"):
        Stage2StudyConfig(checkpoint_every=0)
    # every run reads the world's frame store (the same batches as decoding), unless told to decode
    assert flag["--frame_store"] == str(tmp_path / "w/frame_store")
    assert "--frame_store" not in study.train_args(Stage2StudyConfig(decode_videos=True), "ours", 0, resume=False)
    with pytest.raises(ConfigError, match="exclusive"):
        Stage2StudyConfig(decode_videos=True, frame_store=tmp_path)
    assert flag["--lr"] == "0.001"  # every arm the same peak LR, the tiny policy's (not SmolVLA's preset 1e-4)
    assert "--lr" not in study.train_args(Stage2StudyConfig(lr=None), "robot_only", 0, resume=False)
    with pytest.raises(ConfigError, match="lr must be > 0"):
        Stage2StudyConfig(lr=0.0)
    # the absolute state (the default): every arm; the co-training arms map UMI poses by the table pose
    assert "--data.state" not in study.train_args(dataclasses.replace(cfg, state="relative"), "ours", 0, False)
    absolute = cfg  # the study's default
    for arm, mapped in (("ours", True), ("robot_only", False)):
        args = study.train_args(absolute, arm, 0, resume=False)
        train_cfg = parse_config(PolicyTrainConfig, args, "train-policy")
        assert train_cfg.data.state == "absolute"
        assert train_cfg.data.umi_frame_in_robot == ([0.42, 0.0, -0.47, 0.0, 0.0, 0.0] if mapped else None)
    with pytest.raises(ConfigError, match="state must be one of"):
        Stage2StudyConfig(state="table")
    # --scale fills what is not given; a given flag wins
    gpu = Stage2StudyConfig(scale="gpu", seeds=[4])
    assert (gpu.steps, gpu.batch_size, gpu.seeds, gpu.device) == (10000, 64, [4], "cuda")
    cpu = Stage2StudyConfig()
    assert (cpu.steps, cpu.batch_size, cpu.seeds, cpu.device, cpu.state) == (8000, 16, [0, 1], "cpu", "absolute")
    with pytest.raises(ConfigError, match="unknown scale"):
        Stage2StudyConfig(scale="tpu")


def test_study_writes_the_table_and_resume_skips_finished_runs(policy_world, tmp_path, monkeypatch):
    world = policy_world
    cfg = Stage2StudyConfig(world=tmp_path, datasets=world["datasets"], features=world["features"],
                            filter=world["filter"], out=tmp_path / "study", arms=["robot_only", "naive_cotraining"],
                            seeds=[0], steps=2, batch_size=2, held_out_episodes=1, eval_frames=4,
                            results_md=tmp_path / "results/stage2.md", rollouts=1,
                            rollout_tasks=["produce_sorting"], max_rollout_s=0.5,
                            executor=ExecutorConfig(workers=2))
    summary = study.run(cfg, ["--steps", "2"])  # the two runs train side by side, one process each
    assert len(list((cfg.out / "logs").glob("train_*/completions/*"))) == 2
    page = cfg.results_md.read_text()
    assert "## Task success in closed loop" in page and "| Ours > Naive Co-training |" in page
    for arm in ("robot_only", "naive_cotraining"):  # both rolled out in the same held-out scene
        cell = summary["success"][arm]["produce_sorting"]
        assert cell["n"] == 1 and cell["successes"] == 0  # two updates from random weights
    claims = {c["claim"]: c for c in summary["claims"]}
    assert claims["Ours > Naive Co-training"]["verdict"] == "not run"
    for row in ("| robot_only |", "| naive_cotraining |", "| *mean action* |", "| *hold still* |",
                "| *repeat last motion* |"):
        assert row in page
    assert "umibridge study stage2 --steps 2" in page
    spent = summary["compute"]  # what the page's runs cost: 2 runs of 2 updates, one rollout each
    assert spent["runs"] == 2 and spent["rollouts"] == 2 and spent["train_s"] > 0
    assert spent["rollout_worker_s"] > 0 and "h of rollout worker time (2 rollouts)" in page
    assert cfg.results_md.with_suffix(".png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert summary["held_out"] == [1] and summary["frames"] == 4
    for arm in ("left", "right"):
        cell = summary["table"]["robot_only"][arm]["pos_m"]
        assert np.isfinite(cell["mean"]) and cell["n"] == 1
    evaluated = study.run_dir(cfg, "robot_only", 0) / study.EVAL_FILE
    stamp = evaluated.stat().st_mtime_ns

    def no_training(*args, **kwargs):
        raise AssertionError("a finished run was trained again")

    monkeypatch.setattr(study.policy_train, "run", no_training)
    monkeypatch.setattr(study, "predict_chunks", no_training)
    again = study.run(cfg)
    assert evaluated.stat().st_mtime_ns == stamp
    assert again["table"] == summary["table"]
    # --train false: the finished runs are reported, an untrained arm is named, nothing trains
    partial = study.run(dataclasses.replace(cfg, arms=["robot_only", "naive_cotraining", "ours"], train=False))
    assert partial["untrained"] == ["ours seed 0"] and partial["table"] == summary["table"]
    assert "not trained yet (`--train false`): ours seed 0" in cfg.results_md.read_text()
    with pytest.raises(study.StudyError, match="nothing to report"):
        study.run(dataclasses.replace(cfg, arms=["ours"], train=False))

    # Rollouts recorded by other code are redone, without training again (evaluate-policy alone refuses them).
    rollout = study.run_dir(cfg, "robot_only", 0) / study.SUCCESS_DIR / "rollouts/produce_sorting/0000.json"
    recorded = rollout.stat().st_mtime_ns
    monkeypatch.setattr(evaluate_module, "_code_fingerprint", lambda: "other code")
    rerolled = study.run(cfg)
    assert rollout.stat().st_mtime_ns != recorded and evaluated.stat().st_mtime_ns == stamp
    assert rerolled["success"]["robot_only"]["produce_sorting"]["n"] == 1


def test_one_seed_gets_no_offline_verdict():
    def row(value: float, n: int) -> dict:
        cell = {"mean": value, "std": 0.01 if n > 1 else 0.0, "n": n}
        return {arm: {study.HEADLINE: cell} for arm in ("left", "right")}

    one = study.comparisons({"ours": row(0.23, 1), "naive_cotraining": row(0.25, 1)}, ["ours", "naive_cotraining"])
    assert one[0]["verdict"] == "one seed: no spread"
    two = study.comparisons({"ours": row(0.23, 2), "naive_cotraining": row(0.25, 2)}, ["ours", "naive_cotraining"])
    assert two[0]["verdict"] == "ours lower"
    assert study._cell({"mean": 0.5, "std": 0.0, "n": 1}) == "0.5"


def _records(arm_rates: dict[str, list[int]], task: str = "stain_wiping", seeds=(0, 1)) -> dict:
    """Rollout records: per arm, the success (0/1) of scene i for every training seed."""
    return {arm: [{"task": task, "index": i, "train_seed": s, "success": bool(x)} for s in seeds
                  for i, x in enumerate(outcomes)] for arm, outcomes in arm_rates.items()}


def test_success_tables_pool_seeds_and_weigh_tasks_equally():
    records = _records({"ours": [1] * 10 + [0] * 10})
    records["ours"] += [{**r, "task": "produce_sorting", "success": True} for r in records["ours"]]
    table = study.success_table(records)["ours"]
    assert table["stain_wiping"]["successes"] == 20 and table["stain_wiping"]["n"] == 40
    assert table["stain_wiping"]["rate"] == 0.5 and table["stain_wiping"]["per_seed"] == [0.5, 0.5]
    lo, hi = table["stain_wiping"]["wilson95"]
    assert 0.34 < lo < 0.5 < hi < 0.66
    assert table["mean"]["rate"] == 0.75 and table["mean"]["n"] == 80
    # a table's Mean is an arm's only over exactly that table's tasks: not UMI-only's transfer mean in the main table
    records["umi_only"] = [{**r, "task": "cup_placement"} for r in records["ours"][:20]]
    page = "\n".join(study._success_table(study.success_table(records), ["umi_only", "ours"],
                                          ["stain_wiping", "produce_sorting", "mean"]))
    assert "| mean | — | 75 % (60/80)" in page


def test_paired_comparison_decides_by_discordant_scenes():
    clear = _records({"ours": [1] * 18 + [0] * 2, "naive_cotraining": [1] * 8 + [0] * 12})
    c = study.paired_comparison(clear, "ours", "naive_cotraining", ("stain_wiping",))
    assert c["difference"] == pytest.approx(0.5) and c["only_a"] == 20 and c["only_b"] == 0
    assert c["p_value"] < 1e-5 and c["verdict"] == "better" and c["pairs"] == 40
    # 16 discordant scenes, 8 each way
    close = _records({"ours": [1] * 10 + [0] * 10, "naive_cotraining": [0] * 4 + [1] * 10 + [0] * 6})
    assert study.paired_comparison(close, "ours", "naive_cotraining", ("stain_wiping",))["verdict"] == "within noise"
    # At the floor: 5 discordant scenes, all for Ours, cannot reach p < 0.05 (2 * 0.5**5 = 0.0625); 6 can.
    assert study.MIN_DISCORDANT == 6
    floor = _records({"ours": [1] * 5 + [0] * 15, "naive_cotraining": [0] * 20}, seeds=(0,))
    c = study.paired_comparison(floor, "ours", "naive_cotraining", ("stain_wiping",))
    assert c["only_a"] == 5 and c["p_value"] == pytest.approx(0.0625) and c["verdict"] == "undecidable"
    reading = " ".join(study.floor_reading(study.success_table(floor), study.claim_verdicts(floor)))
    assert "1 undecidable" in reading and "ours, succeeds in 5 of 20" in reading and "floor" in reading
    six = _records({"ours": [1] * 6 + [0] * 14, "naive_cotraining": [0] * 20}, seeds=(0,))
    assert study.paired_comparison(six, "ours", "naive_cotraining", ("stain_wiping",))["verdict"] == "better"
    worse = study.paired_comparison(clear, "naive_cotraining", "ours", ("stain_wiping",))
    assert worse["verdict"] == "worse" and worse["difference"] == pytest.approx(-0.5)
    assert study.paired_comparison(clear, "ours", "robot_only", ("stain_wiping",)) is None
    verdicts = {c["claim"]: c["verdict"] for c in study.claim_verdicts(clear)}
    assert verdicts["Ours > Naive Co-training"] == "better" and verdicts["Ours > UMI-only, transfer"] == "not run"
    assert len(verdicts) == len(study.CLAIMS)


def test_an_interrupted_run_resumes_from_its_last_checkpoint(policy_world, tmp_path, monkeypatch):
    world = policy_world
    cfg = Stage2StudyConfig(world=tmp_path, datasets=world["datasets"], features=world["features"],
                            filter=world["filter"], out=tmp_path / "study", arms=["robot_only"], seeds=[0],
                            steps=2, checkpoint_every=1, batch_size=2, held_out_episodes=1, rollouts=0)
    run = study.run_dir(cfg, "robot_only", 0)
    train_args = study.train_args
    # the first attempt is cut after its first update's checkpoint, as a kill would leave it
    monkeypatch.setattr(study, "train_args", lambda *a, **k: [*train_args(*a, **k), "--stop_at", "1"])
    study.train_run(cfg, "robot_only", 0)
    assert study.trained_steps(run) == 1 and study.resumable(run, cfg.steps) and not study.is_trained(run, 2)
    first = (run / "metrics.jsonl").read_text().splitlines()
    resumed = []

    def recording(cfg, arm, seed, resume):
        resumed.append(resume)
        return train_args(cfg, arm, seed, resume)

    monkeypatch.setattr(study, "train_args", recording)
    study.train_run(cfg, "robot_only", 0)
    assert resumed == [True] and study.is_trained(run, 2)
    records = (run / "metrics.jsonl").read_text().splitlines()
    assert len(records) == 2 and records[0] == first[0]  # update 0 kept, not trained again


def test_a_longer_run_in_the_folder_is_refused(tmp_path):
    import json

    import torch
    from safetensors.torch import save_file

    cfg = Stage2StudyConfig(out=tmp_path, arms=["robot_only"], seeds=[0], steps=2)
    step = study.run_dir(cfg, "robot_only", 0) / "checkpoints/step_000005"
    step.mkdir(parents=True)
    for name in ("model", "optimizer", "rng"):
        save_file({"x": torch.zeros(1)}, str(step / f"{name}.safetensors"))
    (step / "training_state.json").write_text(json.dumps({"step": 5, "config": {"steps": 5}}))
    (step.parent / "last.json").write_text("")  # an emptied pointer: the newest intact checkpoint counts
    with pytest.raises(study.StudyError, match="5 updates"):
        study.train_run(cfg, "robot_only", 0)
