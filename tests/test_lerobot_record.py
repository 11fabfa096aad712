"""The simulated Marvin under LeRobot 0.7.1's own console scripts (``--robot.type=marvin --robot.backend=sim``).

Each script runs as a user runs it: ``.venv/bin/lerobot-*`` in a subprocess, the plugin found by
``register_third_party_plugins``. The robot is built by ``make_robot_from_config`` with the config's
defaults, so the sim backend renders its own cameras (``default_sim_cameras``).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from marvin_fixtures import tiny_policy_folder

from umibridge.schema import CAMERA_ROLES, image_key

BIN = Path(sys.executable).parent
SIM = ["--robot.type=marvin", "--robot.backend=sim"]
REPO_ID = "local/marvin_test"  # the fixture dataset's repo id (marvin_fixtures.write_dataset)


def lerobot(script: str, *args: str, cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    """Run ``.venv/bin/<script> args`` offline; stdout and stderr together in ``.stdout``."""
    exe = BIN / script
    if not exe.is_file():
        pytest.skip(f"{exe} is not installed")
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "TOKENIZERS_PARALLELISM": "false"}
    return subprocess.run([str(exe), *args], cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                          text=True, timeout=timeout, check=False)


@pytest.fixture(scope="module")
def record_world(tmp_path_factory) -> dict[str, Path]:
    """A one-episode Marvin dataset (20 frames, written by LeRobot) and a tiny SmolVLA folder fit to it."""
    return tiny_policy_folder(tmp_path_factory.mktemp("lerobot_record"))


def test_make_robot_from_config_connects_the_sim_with_its_defaults():
    from lerobot.robots.utils import make_robot_from_config

    from umibridge.robots.marvin.config_marvin import MarvinRobotConfig
    from umibridge.robots.marvin.marvin import MarvinCameraError, MarvinRobot

    robot = make_robot_from_config(MarvinRobotConfig(backend="sim", image_size=(64, 64)))
    assert isinstance(robot, MarvinRobot)
    robot.connect()
    try:
        obs = robot.get_observation()
        for role in CAMERA_ROLES:
            assert obs[role].shape == robot.observation_features[role] == (64, 64, 3)
            assert obs[role].dtype == np.uint8 and obs[role].std() > 0  # a rendered scene, not a blank frame
        assert set(robot.camera_calibrations()) == set(CAMERA_ROLES)
    finally:
        robot.disconnect()
    with pytest.raises(MarvinCameraError, match="square"):
        MarvinRobot(MarvinRobotConfig(backend="sim", image_size=(48, 64))).connect()


def test_lerobot_replay_plays_an_episode_on_the_sim(record_world, tmp_path):
    safety = tmp_path / "safety.jsonl"
    r = lerobot("lerobot-replay", *SIM, f"--robot.safety_log={safety}", f"--dataset.repo_id={REPO_ID}",
                f"--dataset.root={record_world['dataset']}", "--dataset.episode=0", "--play_sounds=false",
                cwd=tmp_path)
    assert r.returncode == 0, r.stdout[-4000:]
    events = [json.loads(line) for line in safety.read_text().splitlines()]
    # Every one of the 20 recorded actions went through the safety gate and reached the controller;
    # the only event is the soft stop of disconnect().
    assert [e["reason"] for e in events] == ["soft_stop"], events
    assert events[0]["step"] == 20 and events[0]["detail"] == {"cause": "disconnect"}


def test_lerobot_calibrate_says_the_marvin_needs_none(tmp_path):
    r = lerobot("lerobot-calibrate", *SIM, cwd=tmp_path)
    assert r.returncode == 0, r.stdout[-4000:]
    assert "nothing to calibrate (calibration not applicable" in r.stdout
    assert not list(tmp_path.iterdir())  # nothing written


def test_lerobot_rollout_records_a_policy_episode(record_world, tmp_path):
    """LeRobot 0.7.1's policy recording (``lerobot-record --policy.path`` is gone; its successor is rollout).

    Known to fail on 0.7.1, by decision (docs/policy.md): ``lerobot/rollout/context.py``,
    ``build_rollout_context`` lines 575-589, keeps a float observation / action feature only if its key ends
    in ``.pos`` or ``.vel`` (every key only for LeRobot's own ``SimRobot``), so the Marvin's ``left.dx`` ..
    ``right.gripper`` state and action are dropped and SmolVLA raises ``KeyError: 'observation.state'``.
    The Marvin keeps its names: to LeRobot ``.pos`` is an absolute position target that rollout sends back
    as an action (``return_to_initial_position`` between episodes, position hold), and the Marvin's state is
    a per-tick relative pose, its action a pose relative to the commanded base. The test xfails on exactly
    that error and fails on anything else; once LeRobot keeps the state it checks the recorded episode.
    """
    root = tmp_path / "rollout"
    r = lerobot("lerobot-rollout", "--strategy.type=episodic", *SIM, "--robot.image_size=[64,64]",
                f"--policy.path={record_world['policy']}", "--device=cpu", "--dataset.repo_id=local/rollout_marvin",
                f"--dataset.root={root}", "--dataset.single_task=test", "--dataset.num_episodes=1",
                "--dataset.episode_time_s=1", "--dataset.reset_time_s=0", "--dataset.push_to_hub=false",
                "--dataset.rgb_encoder.vcodec=h264", "--display_data=false", "--play_sounds=false", cwd=tmp_path)
    if r.returncode != 0 and "KeyError: 'observation.state'" in r.stdout:
        pytest.xfail("LeRobot 0.7.1 build_rollout_context (lerobot/rollout/context.py:575-589) drops float "
                     "state/action keys not ending in .pos/.vel; the Marvin's relative left.dx..right.gripper "
                     "are not positions (docs/policy.md)")
    assert r.returncode == 0, r.stdout[-4000:]
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("local/rollout_marvin", root=root)
    assert ds.num_episodes == 1 and ds.num_frames > 0
    assert {image_key(c) for c in CAMERA_ROLES} <= set(ds.meta.video_keys)


def test_the_upstream_rule_that_drops_the_marvin_keys_is_still_there():
    """Pins the xfail above to its cause: if LeRobot changes the rule, this fails and the decision is revisited."""
    import inspect

    from lerobot.rollout.context import build_rollout_context

    from umibridge.robots.marvin.marvin import VECTOR_KEYS

    source = inspect.getsource(build_rollout_context)
    assert "keep_all = isinstance(robot, SimRobot)" in source
    assert source.count('keep_all or k.endswith((".pos", ".vel"))') == 2  # observation state and action
    assert not [k for k in VECTOR_KEYS if k.endswith((".pos", ".vel"))]  # every Marvin state/action key dropped
