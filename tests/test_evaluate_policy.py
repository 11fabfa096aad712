"""``umibridge evaluate-policy``: rollouts over the executor, resume, refusals, outputs, a LeRobot policy folder."""

from __future__ import annotations

import json

import numpy as np
import pytest

from umibridge.config import ConfigError


def test_config_refuses_what_it_cannot_evaluate(tmp_path):
    from umibridge.deploy.config_evaluate import EvaluatePolicyConfig

    with pytest.raises(ConfigError, match="required"):
        EvaluatePolicyConfig()
    with pytest.raises(ConfigError, match="does not exist"):
        EvaluatePolicyConfig(policy=str(tmp_path / "nope"))
    with pytest.raises(ConfigError, match="recorded episode"):
        EvaluatePolicyConfig(policy=f"replay:{tmp_path}#0")
    with pytest.raises(ConfigError, match="task"):
        EvaluatePolicyConfig(policy="scripted", tasks=["juggling"])
    with pytest.raises(ConfigError, match="give --world too"):
        EvaluatePolicyConfig(policy="scripted", episodes=[0])
    with pytest.raises(ConfigError, match="distinct"):
        EvaluatePolicyConfig(policy="scripted", world=tmp_path, episodes=[0, 0])
    robot = EvaluatePolicyConfig(policy="scripted").robot
    robot.backend = "sdk"  # a real robot has no simulated objects to judge
    with pytest.raises(ConfigError, match="simulator only"):
        EvaluatePolicyConfig(policy="scripted", robot=robot)


def test_scripted_rollouts_succeed_resume_and_refuse_another_evaluation(tmp_path, capsys):
    from umibridge.deploy import evaluate as ev

    out = tmp_path / "eval"
    argv = ["--policy", "scripted", "--tasks", "[shirt_folding]", "--rollouts", "2", "--rollouts_per_shard", "1",
            "--out", str(out), "--executor.workers", "1", "--render_size", "48", "--progress", "false"]
    assert ev.main(argv) == 0
    printed = capsys.readouterr().out
    assert "shirt_folding: 2/2 = 100 %" in printed
    summary = json.loads((out / "evaluation.json").read_text())
    task = summary["tasks"]["shirt_folding"]
    assert task["successes"] == task["n"] == 2 and task["wilson95"][0] > 0.3 and task["wilson95"][1] == 1.0
    assert summary["policy"] == {"type": "scripted"} and summary["horizon_s"]["shirt_folding"] == 21.0
    lines = (out / "rollouts.jsonl").read_text().splitlines()
    assert [json.loads(x)["index"] for x in lines] == [0, 1]
    assert (out / "contact_sheet.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert summary["rollouts_run"] == 2 and summary["resumed_rollouts"] == 0 and summary["rollouts_per_minute"] > 0
    stamps = {p: p.stat().st_mtime_ns for p in (out / "rollouts").rglob("*.json")}
    assert ev.main(argv) == 0  # resumed: nothing rolled out again
    assert {p: p.stat().st_mtime_ns for p in (out / "rollouts").rglob("*.json")} == stamps
    resumed = json.loads((out / "evaluation.json").read_text())
    # the rate stays the one of the call that rolled out, not 2 rollouts over this call's milliseconds
    assert resumed["rollouts_run"] == 0 and resumed["resumed_rollouts"] == 2
    assert resumed["rollouts_per_minute"] == summary["rollouts_per_minute"] and resumed["hash"] == summary["hash"]
    (out / "rollouts" / "shirt_folding" / "0001.json").unlink()  # one lost: rolled out again, the rate over it alone
    assert ev.main(argv) == 0
    partial = json.loads((out / "evaluation.json").read_text())
    assert partial["rollouts_run"] == 1 and partial["resumed_rollouts"] == 1
    assert partial["tasks"]["shirt_folding"]["successes"] == 2
    with pytest.raises(ev.EvaluationError, match="another evaluation"):
        ev.main([*argv[:-2], "--seed", "1", "--progress", "false"])


@pytest.mark.parametrize("state", ["relative", "absolute"])
def test_a_lerobot_policy_folder_is_rolled_out_chunk_by_chunk(tmp_path, monkeypatch, state):
    """A tiny SmolVLA folder: one inference per ``n_action_steps`` ticks, its failure recorded with a reason, fed
    the state convention its folder records (absolute: the TCP pose where the scene starts)."""
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_pre_post_processors
    from marvin_fixtures import record_fed_states, require_cfg, scripted_episode, write_dataset

    from umibridge.deploy.config_evaluate import EvaluatePolicyConfig
    from umibridge.deploy.evaluate import evaluate
    from umibridge.executors import ExecutorConfig
    from umibridge.geometry import ARM_ORDER, pose_to_pose9d
    from umibridge.policy.adapters import make_policy
    from umibridge.policy.export import save_policy_folder
    from umibridge.policy.tiny_smolvla import build_tiny_vlm, tiny_smolvla_config
    from umibridge.robots.marvin.config_marvin import MarvinRobotConfig
    from umibridge.robots.marvin.kinematics import MarvinKinematics
    from umibridge.synth.evaluation import evaluation_scene

    _, T, g = scripted_episode(MarvinKinematics(require_cfg()), MarvinRobotConfig().home_joints_deg, n=20)
    dataset = write_dataset(tmp_path / "marvin", T, g)
    torch.manual_seed(0)
    cameras = ("observation.images.head", "observation.images.left_wrist", "observation.images.right_wrist")
    cfg = tiny_smolvla_config(build_tiny_vlm(tmp_path / "vlm", corpus=["test"]), cameras)
    policy = make_policy("smolvla", cfg)
    pre, post = make_pre_post_processors(cfg, dataset_stats=LeRobotDatasetMetadata("marvin", root=dataset).stats)
    folder = save_policy_folder(policy, tmp_path / "policy", pre, post, state=state)
    fed = record_fed_states(monkeypatch)
    summary = evaluate(EvaluatePolicyConfig(policy=str(folder), out=tmp_path / "eval", tasks=["cup_placement"],
                                            rollouts=1, max_seconds=1.0, render_size=64,
                                            executor=ExecutorConfig(workers=1), progress=False))
    record = json.loads((tmp_path / "eval/rollouts.jsonl").read_text())
    assert summary["policy"]["path"] == str(folder) and len(summary["policy"]["model_sha256"]) == 64
    assert record["ticks"] == record["horizon_ticks"] == 30 and not record["success"] and record["reason"]
    assert record["inferences"] == 30 // cfg.n_action_steps  # the chunk is executed, not re-predicted per tick
    assert summary["tasks"]["cup_placement"]["n"] == 1 and summary["loop_rate_hz"] > 0
    start_tcp, _ = evaluation_scene("cup_placement", 0, 0, MarvinKinematics(require_cfg())).start()
    first = {a: fed[0][10 * i:10 * i + 9] for i, a in enumerate(ARM_ORDER)}
    for arm in ARM_ORDER:
        expected = pose_to_pose9d(start_tcp[arm]) if state == "absolute" else pose_to_pose9d(np.eye(4))
        np.testing.assert_allclose(first[arm], expected, atol=1e-3)
