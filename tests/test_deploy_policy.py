"""Closed-loop deployment of a LeRobot policy folder on the simulated Marvin (``umibridge deploy --policy DIR``)."""

from __future__ import annotations

import json

import pytest
import torch
from marvin_fixtures import record_fed_states, require_cfg, scripted_episode, write_dataset

from umibridge.config import ConfigError

CAMERAS = ("observation.images.head", "observation.images.left_wrist", "observation.images.right_wrist")


@pytest.fixture(scope="module")
def deploy_world(tmp_path_factory):
    """A one-episode Marvin dataset (the held-out demonstration) and a tiny SmolVLA folder exported from it."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_pre_post_processors

    from umibridge.policy.adapters import make_policy
    from umibridge.policy.export import save_policy_folder
    from umibridge.policy.tiny_smolvla import build_tiny_vlm, tiny_smolvla_config
    from umibridge.robots.marvin.config_marvin import MarvinRobotConfig
    from umibridge.robots.marvin.kinematics import MarvinKinematics

    root = tmp_path_factory.mktemp("deploy_policy")
    _, T, g = scripted_episode(MarvinKinematics(require_cfg()), MarvinRobotConfig().home_joints_deg, n=20)
    dataset = write_dataset(root / "marvin", T, g)
    torch.manual_seed(0)
    cfg = tiny_smolvla_config(build_tiny_vlm(root / "vlm", corpus=["test"]), CAMERAS)
    policy = make_policy("smolvla", cfg)
    stats = LeRobotDatasetMetadata("marvin", root=dataset).stats
    pre, post = make_pre_post_processors(cfg, dataset_stats=stats)
    return {"dataset": dataset, "policy": save_policy_folder(policy, root / "policy", pre, post)}


def test_policy_folder_runs_closed_loop_through_the_safety_layer(deploy_world, tmp_path):
    from umibridge.deploy import DeployConfig, run

    figures = run(DeployConfig(policy=str(deploy_world["policy"]), dataset=deploy_world["dataset"], episode=0,
                               steps=6, dry_run=True))
    assert figures["steps"] == 6 and not figures["soft_stopped"]
    ident = figures["policy"]
    assert ident["type"] == "smolvla" and ident["path"] == str(deploy_world["policy"])
    assert len(ident["model_sha256"]) == 16 and ident["task"] == "test" and ident["mean_inference_ms"] > 0
    # An untrained policy's actions are arbitrary: whatever the gate rejected is counted, nothing crashed,
    # and the executed trajectory is compared with the demonstration.
    assert isinstance(figures["safety_events"], dict)
    assert figures["mean_tracking_error_m"] >= 0 and figures["final_tracking_error_m"] >= 0
    assert figures["control_rate_hz"] > 0 and figures["loop_rate_hz_achieved"] > 0
    assert json.dumps(figures)  # the demo writes them into its JSON report as they are


def test_deploy_feeds_the_state_convention_the_folder_records(deploy_world, tmp_path, monkeypatch):
    """A folder trained with ``--data.state absolute`` (its ``umibridge.json``) gets the TCP pose as its state."""
    import shutil

    import numpy as np

    from umibridge.deploy import DeployConfig, DeployError, run
    from umibridge.deploy.policies import ReplayPolicy
    from umibridge.geometry import pose_to_pose9d
    from umibridge.schema import POLICY_META_FILE

    folder = tmp_path / "absolute"
    shutil.copytree(deploy_world["policy"], folder)
    (folder / POLICY_META_FILE).write_text('{"state": "absolute"}')
    fed = record_fed_states(monkeypatch)
    run(DeployConfig(policy=str(folder), dataset=deploy_world["dataset"], episode=0, steps=2, dry_run=True))
    start = ReplayPolicy.from_dataset(deploy_world["dataset"], 0).start_poses()
    np.testing.assert_allclose(fed[0][:9], pose_to_pose9d(start["left"]), atol=1e-3)
    np.testing.assert_allclose(fed[0][10:19], pose_to_pose9d(start["right"]), atol=1e-3)
    (folder / POLICY_META_FILE).write_text('{"state": "sideways"}')
    with pytest.raises(DeployError, match="state must be one of"):
        run(DeployConfig(policy=str(folder), dataset=deploy_world["dataset"], episode=0, steps=2, dry_run=True))


def test_cli_takes_a_policy_folder_and_needs_the_demonstration(deploy_world, tmp_path, capsys):
    from umibridge.deploy import DeployConfig
    from umibridge.deploy.cli import main

    rc = main([f"--policy={deploy_world['policy']}", f"--dataset={deploy_world['dataset']}", "--episode=0",
               "--robot.type=marvin", "--dry-run", "--steps=3", f"--robot.calibration_dir={tmp_path}"])
    assert rc == 0
    out = capsys.readouterr().out
    assert '"steps": 3' in out and '"model_sha256"' in out
    with pytest.raises(SystemExit) as e:
        main([f"--policy={deploy_world['policy']}", "--robot.type=marvin", "--dry-run"])
    assert e.value.code == 2 and "--dataset" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main([f"--policy={tmp_path}", "--robot.type=marvin", "--dry-run"])
    assert e.value.code == 2 and "policy folder" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="--steps must be >= 1"):
        DeployConfig(policy=str(deploy_world["policy"]), dataset=deploy_world["dataset"], steps=0)


def test_a_policy_that_does_not_fit_the_marvin_is_named(deploy_world, tmp_path):
    import shutil

    from umibridge.deploy import DeployError, LeRobotPolicy

    bad = tmp_path / "bad"
    shutil.copytree(deploy_world["policy"], bad)
    cfg = json.loads((bad / "config.json").read_text())
    cfg["input_features"]["observation.images.top"] = cfg["input_features"].pop("observation.images.head")
    (bad / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(DeployError, match="cameras"):
        LeRobotPolicy(bad, task="test")


def test_a_real_folder_missing_any_of_its_files_is_one_line_naming_it(deploy_world, tmp_path, capsys):
    """Every file save_pretrained wrote is needed: without it deploy says which, before LeRobot loads anything
    (was: FileNotFoundError tracebacks, or HFValidationError / LocalEntryNotFoundError from a Hub lookup)."""
    import shutil

    from umibridge import cli
    from umibridge.deploy.policies import check_policy_folder

    assert check_policy_folder(deploy_world["policy"]) == deploy_world["policy"]
    names = sorted(p.name for p in deploy_world["policy"].iterdir())
    # LeRobot 0.7 also saves the tokenizer step's tokenizer into the folder (an "artifact" of the step)
    assert len(names) == 7 and any("normalizer" in n for n in names) and "tokenizer" in names, names
    for name in names:
        bad = tmp_path / name
        shutil.copytree(deploy_world["policy"], bad)
        shutil.rmtree(bad / name) if (bad / name).is_dir() else (bad / name).unlink()
        argv = ["deploy", f"--policy={bad}", f"--dataset={deploy_world['dataset']}", "--robot.type=marvin",
                "--dry-run", "--steps=2", f"--robot.calibration_dir={tmp_path / 'calib'}"]
        try:
            rc = cli.main(argv)
        except SystemExit as e:  # config.json: parse_config's own one line
            rc = e.code
        err = capsys.readouterr().err
        lines = err.strip().splitlines()
        assert rc == 2 and "Traceback" not in err and len(lines) == 1 and name in lines[0], err


@pytest.mark.parametrize("damage", ["config_torn", "config_unknown_type", "weights_truncated", "processor_torn"])
def test_a_policy_folder_with_a_corrupt_file_is_one_line_naming_it(deploy_world, tmp_path, capsys, damage):
    """Present but unreadable: a torn config, an unknown policy type, truncated weights, a torn processor file."""
    import json
    import shutil

    from umibridge import cli

    bad = tmp_path / "policy"
    shutil.copytree(deploy_world["policy"], bad)
    if damage == "config_torn":
        name = "config.json"
        (bad / name).write_text('{"type": "smol')
    elif damage == "config_unknown_type":
        name = "config.json"
        cfg = json.loads((bad / name).read_text())
        (bad / name).write_text(json.dumps({**cfg, "type": "no_such_policy"}))
    elif damage == "weights_truncated":
        name = "model.safetensors"
        data = (bad / name).read_bytes()
        (bad / name).write_bytes(data[: len(data) // 2])
    else:
        name = "policy_preprocessor.json"
        (bad / name).write_text("{")
    argv = ["deploy", f"--policy={bad}", f"--dataset={deploy_world['dataset']}", "--robot.type=marvin",
            "--dry-run", "--steps=2", f"--robot.calibration_dir={tmp_path / 'calib'}"]
    rc = cli.main(argv)
    err = capsys.readouterr().err
    lines = [line for line in err.strip().splitlines() if not line.startswith("WARNING")]
    assert rc == 2 and "Traceback" not in err and len(lines) == 1 and name in lines[0], err
