"""The synthetic world: raw trees reopen with plain readers and match docs/formats/raw_layouts.md."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import h5py
import numpy as np
import pytest

from umibridge.config import ConfigError
from umibridge.executors import ExecutorConfig
from umibridge.formats.egodex import EGODEX_JOINTS
from umibridge.synth import GroundTruthError, SynthConfig, SynthError, read_ground_truth, run
from umibridge.synth.world import marvin_config_path

pytestmark = pytest.mark.slow


@pytest.fixture(scope="session")
def raw(tiny_raw) -> Path:
    return tiny_raw  # the shared tiny world (tests/conftest.py)


@pytest.fixture(scope="session")
def index(raw) -> list[dict]:
    return read_ground_truth(raw).episodes


def _gt(raw: Path, rec: dict) -> dict[str, np.ndarray]:
    return read_ground_truth(raw).arrays(rec)


def _synth(out: Path, scale: str = "tiny", seed: int = 0, workers: int = 1, **kw) -> dict:
    return run(SynthConfig(out=out, scale=scale, seed=seed, executor=ExecutorConfig(workers=workers), **kw))


def test_manifest_and_counts(raw, index):
    m = json.loads((raw / "synth_manifest.json").read_text())
    assert m["preset"] == "tiny" and m["seed"] == 0
    for source in ("egodex", "hifi_umi", "marvin"):
        recs = [r for r in index if r["source"] == source]
        if source == "marvin" and marvin_config_path() is None:
            continue
        assert recs and m["sources"][source]["episodes"] == len(recs)
        assert m["sources"][source]["frames"] == sum(r["n_frames"] for r in recs)
    assert (raw / "synth_contact_sheet.png").stat().st_size > 10_000
    assert not list(raw.rglob("*.partial"))


def test_egodex_layout(raw, index):
    import av

    recs = [r for r in index if r["source"] == "egodex"]
    has_conf, has_old = set(), set()
    for rec in recs:
        h5 = raw / rec["path"]
        with h5py.File(h5, "r") as f:
            assert set(f["transforms"]) == {"camera", *EGODEX_JOINTS} and len(f["transforms"]) == 69
            n = f["transforms/camera"].shape[0]
            for k in f["transforms"]:
                assert f[f"transforms/{k}"].dtype == np.float32 and f[f"transforms/{k}"].shape == (n, 4, 4)
            K = f["camera/intrinsic"][()]
            assert K.dtype == np.float32 and K.shape == (3, 3)
            has_conf.add("confidences" in f)
            if "confidences" in f:
                assert len(f["confidences"]) == 68 and f["confidences/leftHand"].shape == (n,)
            has_old.add("description" in f.attrs)
            assert f.attrs["session_name"].count("/") == 2 and f.attrs["task"] == h5.parent.name
            R = f["transforms/rightHand"][:, :3, :3].astype(np.float64)
            np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-5)
        with av.open(str(h5.with_suffix(".mp4"))) as c:
            frames = list(c.decode(video=0))
        assert len(frames) == n == rec["n_frames"]
        assert frames[0].width / frames[0].height == pytest.approx(16 / 9) and K[0, 2] == frames[0].width / 2
    assert has_conf == {True, False} and has_old == {True, False}


def test_umi_layout(raw, index):
    import zarr

    from umibridge.formats.umi_zarr import register_jpegxl

    register_jpegxl()
    zips = sorted(raw.glob("hifi_umi/*/*/dataset.zarr.zip"))
    assert zips
    for zp in zips:
        meta = json.loads((zp.parent / "dataset_meta.json").read_text())
        assert meta["camera_roles"]["camera2_rgb"] == "head" and meta["robot_roles"]["robot0"] == "right"
        with zarr.storage.ZipStore(zp, mode="r") as store:
            root = zarr.open_group(store, mode="r")
            ends = root["meta/episode_ends"][:]
            assert ends.dtype == np.int64 and len(meta["episodes"]) == len(ends)
            n = int(ends[-1])
            for i in range(3):
                cam = root[f"data/camera{i}_rgb"]
                assert cam.dtype == np.uint8 and cam.shape == (n, 224, 224, 3) and cam.chunks == (1, 224, 224, 3)
                assert cam[0].std() > 10  # a rendered frame, not a blank one
            for k in range(2):
                for key, d in (("eef_pos", 3), ("eef_rot_axis_angle", 3), ("gripper_width", 1)):
                    a = root[f"data/robot{k}_{key}"]
                    assert a.dtype == np.float32 and a.shape == (n, d)
                for key in ("demo_start_pose", "demo_end_pose"):
                    assert root[f"data/robot{k}_{key}"].shape == (n, 6)
            recs = [r for r in index if r["path"] == str(zp.relative_to(raw))]
            lengths = [r["n_frames"] for r in sorted(recs, key=lambda r: r["episode"])]
            assert lengths == np.diff(ends, prepend=0).tolist()
            gt = _gt(raw, recs[0])
            np.testing.assert_allclose(root["data/robot0_eef_pos"][: ends[0]], gt["T_right"][:, :3, 3], atol=1e-6)
            np.testing.assert_allclose(root["data/robot1_gripper_width"][: ends[0], 0], gt["gripper"][:, 0], atol=1e-6)


def test_marvin_fk_reproduces_ground_truth(raw, index):
    cfg = marvin_config_path()
    if cfg is None:
        pytest.skip("Marvin kinematics config not available")
    from umibridge.formats.marvin_teleop import read_marvin_episode
    from umibridge.geometry import geodesic_distance_np
    from umibridge.robots.marvin.kinematics import MarvinKinematics

    kin = MarvinKinematics(cfg)
    recs = [r for r in index if r["source"] == "marvin"]
    assert recs
    for rec in recs:
        ep = read_marvin_episode(raw / rec["path"])
        gt = _gt(raw, rec)
        assert len(ep.images["head"].timestamp_ns) == rec["n_frames"]
        assert ep.images["left_wrist"].decode(0).shape == (224, 224, 3)
        rates = {k: 1e9 / np.median(np.diff(t)) for k, t in
                 (("arm", ep.arms_t), ("grip", ep.grippers_t), ("cam", ep.images["head"].timestamp_ns))}
        assert rates["arm"] > rates["grip"] > rates["cam"] > 25
        for j, arm in enumerate(("left", "right")):
            q = np.deg2rad(ep.qpos[:, 7 * j: 7 * j + 7])
            lim = kin.limits[arm]
            assert (q >= lim.lower).all() and (q <= lim.upper).all()
            T = kin.fk_batch(arm, q[::7])
            T_gt = gt[f"arm_T_{arm}"][::7]
            assert np.abs(T[:, :3, 3] - T_gt[:, :3, 3]).max() < 1e-3
            assert np.rad2deg(geodesic_distance_np(T[:, :3, :3], T_gt[:, :3, :3])).max() < 0.1


def test_robot_demonstrations_complete_their_task(raw, index):
    """Only episode 1 keeps an arm still, and on a one-arm task: a robot demo never leaves half a task undone."""
    idle = {r["episode_id"]: r["idle_arms"] for r in index if r["source"] == "marvin"}
    assert idle == {"marvin:cup_placement/s300/episode_000000": [],
                    "marvin:stain_wiping/s300/episode_000001": ["left"]}


def test_corrective_wobble_leaves_the_script_and_meets_it_at_every_grasp_and_release():
    """``robot_corrections_m``: the robot's path deviates from its script and comes back; grasps stay exact."""
    import dataclasses

    from umibridge.robots.marvin.kinematics import MarvinKinematics
    from umibridge.synth.config_synth import PRESETS
    from umibridge.synth.world import plan_world, robot_episode_take

    kin = MarvinKinematics(marvin_config_path())
    plain_preset = PRESETS["tiny"]
    wobbly_preset = dataclasses.replace(plain_preset, robot_corrections_m=0.01)
    plain = robot_episode_take(plan_world(plain_preset, 0)["marvin"][0], plain_preset, kin)[0].plan
    wobbly = robot_episode_take(plan_world(wobbly_preset, 0)["marvin"][0], wobbly_preset, kin)[0].plan
    assert [o.T.tolist() for o in wobbly.objects] == [o.T.tolist() for o in plain.objects]  # the same layout
    u = np.linspace(0.0, plain.duration, 2000)
    for arm in ("left", "right"):
        off = wobbly.arms[arm].sample(u)[0][:, :3, 3] - plain.arms[arm].sample(u)[0][:, :3, 3]
        assert np.abs(off[:, 2]).max() == 0.0  # horizontal only: heights above the table stay the script's
        assert 0.003 < np.sqrt((off[:, :2] ** 2).mean()) < 0.015 and np.abs(off).max() < 0.04
        assert np.abs(np.diff(off, axis=0)).max() < 2e-4  # smooth: < 0.2 mm per 1/200 of the take
        marks = [t for t, kind, _ in plain.arms[arm].events if kind in ("grasp", "release")] + [0.0, plain.duration]
        marks = np.array(marks)
        assert np.abs(wobbly.arms[arm].sample(marks)[0] - plain.arms[arm].sample(marks)[0]).max() < 1e-12


def test_a_recorded_robot_episode_is_redrawn_as_an_evaluation_scene(raw, tmp_path, capsys):
    """``evaluate-policy --world``: each recorded episode replayed from its own layout succeeds; other code refused."""
    import shutil

    from umibridge.deploy import evaluate as ev
    from umibridge.robots.marvin.kinematics import MarvinKinematics
    from umibridge.synth.evaluation import EvaluationSceneError, recorded_scene

    out = tmp_path / "eval"
    argv = ["--policy", "scripted", "--world", str(raw), "--tasks", "[cup_placement, stain_wiping, shirt_folding]",
            "--out", str(out), "--executor.workers", "1", "--render_size", "48", "--progress", "false"]
    assert ev.main(argv) == 0
    summary = json.loads((out / "evaluation.json").read_text())
    assert summary["scenes"] == f"recorded episodes of {raw}"
    assert {t: (v["successes"], v["n"]) for t, v in summary["tasks"].items()} == {"cup_placement": (1, 1),
                                                                                  "stain_wiping": (1, 1)}
    assert [json.loads(x)["index"] for x in (out / "rollouts.jsonl").read_text().splitlines()] == [0, 1]
    with pytest.raises(ev.EvaluationError, match="no Marvin episode"):
        ev.main([*argv, "--episodes", "[7]", "--overwrite", "true"])

    # a world whose recorded path this code does not redraw (here: its ground truth moved by 1 cm)
    other = tmp_path / "other"
    shutil.copytree(raw / "ground_truth", other / "ground_truth")
    shutil.copy(raw / "synth_manifest.json", other)
    row = next(r for r in read_ground_truth(other).episodes if r["episode_id"].endswith("_000000"))
    arrays = read_ground_truth(other).arrays(row)
    arrays["T_right"][:, 0, 3] += 0.01
    np.savez(other / "ground_truth" / row["arrays"], **arrays)
    kin = MarvinKinematics(marvin_config_path())
    with pytest.raises(EvaluationSceneError, match="leaves its recorded TCP path by 10.0 mm"):
        recorded_scene(other, 0, kin)
    # a world drawn before a preset field existed is redrawn (the field's default); one with other values is not
    shutil.copytree(raw / "ground_truth", other / "ground_truth", dirs_exist_ok=True)
    manifest = json.loads((raw / "synth_manifest.json").read_text())
    del manifest["identity"]["preset_values"]["robot_corrections_m"]
    (other / "synth_manifest.json").write_text(json.dumps(manifest))
    assert recorded_scene(other, 0, kin).task == "cup_placement"
    manifest["identity"]["preset_values"]["marvin_episodes"] = 5
    (other / "synth_manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(EvaluationSceneError, match=r"other values of the 'tiny' preset .*\(marvin_episodes\)"):
        recorded_scene(other, 0, kin)


def test_a_rollout_starts_where_its_recorded_episode_starts(raw, monkeypatch):
    """The arms start at the episode's first pose and gripper openings, not at the home pose.

    A recorded episode starts at its operator's wrist yaw habit; started at home, every relative action
    is turned by that yaw and the wrist views look elsewhere (a policy memorising one episode failed it).
    """
    from umibridge.deploy import evaluate as ev
    from umibridge.deploy.config_evaluate import EvaluatePolicyConfig
    from umibridge.geometry import ARM_ORDER, geodesic_distance_np
    from umibridge.robots.marvin.kinematics import MarvinKinematics
    from umibridge.synth.evaluation import recorded_scene

    kin = MarvinKinematics(marvin_config_path())
    scene = recorded_scene(raw, 0, kin)
    start_tcp, start_width = scene.start()
    cfg = EvaluatePolicyConfig(policy="scripted", world=raw, render_size=32, max_seconds=0.1, progress=False)
    home = np.deg2rad(np.asarray(cfg.robot.home_joints_deg, dtype=np.float64))
    yaw_off_home = max(float(geodesic_distance_np(kin.fk(a, q)[:3, :3], start_tcp[a][:3, :3]))
                       for a, q in (("left", home[:7]), ("right", home[7:])))
    assert yaw_off_home > np.deg2rad(0.5)  # the operator's yaw habit: home would be a different start
    robots = []

    class Spy(ev.MarvinRobot):
        def connect(self, calibrate: bool = True) -> None:
            super().connect(calibrate)
            robots.append((self.measured_tcp(), dict(self.controller.read().gripper)))

    monkeypatch.setattr(ev, "MarvinRobot", Spy)
    ev.rollout(ev.ScriptedPolicy(), scene, cfg, kin, snapshots=False)
    (tcp, width), = robots
    for a in ARM_ORDER:
        assert np.linalg.norm(tcp[a][:3, 3] - start_tcp[a][:3, 3]) < 1e-3
        assert geodesic_distance_np(tcp[a][:3, :3], start_tcp[a][:3, :3]) < np.deg2rad(0.05)
        assert width[a] == pytest.approx(start_width[a])


def test_marvin_cameras_come_from_the_robot_renderer(raw, index):
    """Synth episodes carry RobotSceneRenderer's calibrations and JPEGs, as the teleop recorder does."""
    if marvin_config_path() is None:
        pytest.skip("Marvin kinematics config not available")
    from umibridge.formats.marvin_teleop import ImageStream, encode_jpeg, read_marvin_episode
    from umibridge.synth.render import RobotSceneRenderer

    rec = next(r for r in index if r["source"] == "marvin")
    ep = read_marvin_episode(raw / rec["path"])
    ref = RobotSceneRenderer().calibrations(ep.T_flange_tcp)
    assert list(ep.cameras) == list(ref) == ["head", "left_wrist", "right_wrist"]
    for role, cal in ref.items():
        got = ep.cameras[role]
        assert got.model == cal.model and got.mount == ("body" if role == "head" else "flange")
        for key in ("K", "dist", "T_mount_cam"):
            np.testing.assert_array_equal(getattr(got, key), getattr(cal, key))
    img = np.zeros((32, 32, 3), np.uint8)
    img[..., 0], img[16:, :, 2] = 230, 120  # RGB, not BGR: red everywhere, blue in the lower half
    back = ImageStream(np.array([0]), [encode_jpeg(img)], 32, 32).decode(0).astype(int)
    assert np.abs(back[:12] - img[:12]).max() <= 8 and np.abs(back[20:] - img[20:]).max() <= 8  # off the edge


def test_pairs_reference_episodes_and_are_monotonic(raw, index):
    truth = read_ground_truth(raw / "ground_truth")  # the RAW folder or its ground_truth folder alike
    pairs = truth.pairs
    assert pairs and pairs == json.loads((raw / "ground_truth/pairs.json").read_text())
    for p in pairs:
        ego, umi = truth.episode(p["ego"]), truth.episode(p["umi"])
        assert (ego["operator"], ego["scene"], ego["task"]) == (umi["operator"], umi["scene"], umi["task"])
        corr = truth.ego_to_umi_frame(p)
        assert corr.shape == (ego["n_frames"],) and np.all(np.diff(corr) > 0)
        assert corr[-1] <= umi["n_frames"] - 1 and umi["n_frames"] / umi["fps"] > 1.15 * ego["n_frames"] / 30
    paired = {p["ego"] for p in pairs} | {p["umi"] for p in pairs}
    distractors = [r for r in index if r["kind"] == "distractor"]
    assert distractors and not paired & {r["episode_id"] for r in distractors}
    assert any(r["idle_arms"] for r in index)


def _array_digest(raw: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(raw.glob("ground_truth/**/*.npz")):
        with np.load(p, allow_pickle=False) as z:
            for k in sorted(z.files):
                h.update(k.encode() + z[k].tobytes())
    for p in sorted(raw.glob("**/*.hdf5")):
        with h5py.File(p, "r") as f:
            f.visititems(lambda name, obj: h.update(name.encode() + (
                obj[()].tobytes() if isinstance(obj, h5py.Dataset) and obj.dtype.kind != "O" else b"")))
    return h.hexdigest()


def test_deterministic_by_seed(raw, tmp_path, monkeypatch):
    import umibridge.synth.config_synth as cfg
    import umibridge.synth.world as world

    # A smaller preset for the rerun: the same generator, fewer episodes (keeps the test file fast).
    small = cfg.ScalePreset(pair_sessions=1, takes=(1, 1), extra_take_prob=0.0, unpaired_ego=0,
                            distractor_sessions=0, marvin_episodes=1, idle_prob=0.0, tempo=0.3)
    monkeypatch.setitem(world.PRESETS, "test", small)
    monkeypatch.setitem(cfg.PRESETS, "test", small)
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    _synth(a, scale="test", seed=3, workers=1)
    _synth(b, scale="test", seed=3, workers=2)
    _synth(c, scale="test", seed=4, workers=2)
    assert _array_digest(a) == _array_digest(b) != _array_digest(c)
    assert _tree_digest(a) == _tree_digest(b)  # every file: parallel rendering changes no byte
    mtimes = {p: p.stat().st_mtime_ns for p in b.rglob("*")}
    kept = _synth(b, scale="test", seed=3, overwrite=True, workers=2)
    assert kept["unchanged"] and {p: p.stat().st_mtime_ns for p in b.rglob("*")} == mtimes
    (b / read_ground_truth(b).episodes[0]["path"]).unlink()  # a damaged world is drawn again
    assert not _synth(b, scale="test", seed=3, overwrite=True, workers=1).get("unchanged")
    assert _tree_digest(a) == _tree_digest(b)


def _tree_digest(raw: Path) -> dict[str, str]:
    """sha256 of every file; a zip by its members' bytes (zip entries carry their write time)."""
    out = {}
    for p in sorted(raw.rglob("*")):
        if p.is_dir() or p.name == "synth_manifest.json":  # the manifest records the run's seconds
            continue
        if p.suffix == ".zip":
            with zipfile.ZipFile(p) as z:
                out[str(p.relative_to(raw))] = hashlib.sha256(b"".join(
                    n.encode() + z.read(n) for n in sorted(z.namelist()))).hexdigest()
        else:
            out[str(p.relative_to(raw))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def test_bad_input_touches_nothing(tmp_path, monkeypatch):
    import umibridge.synth.config_synth as cfg
    import umibridge.synth.world as world
    from umibridge.synth.cli import main

    # the contact-sheet rerun below needs a world, not a big one: one UMI session, no robot episode
    small = cfg.ScalePreset(pair_sessions=1, takes=(1, 1), extra_take_prob=0.0, unpaired_ego=0,
                            distractor_sessions=0, marvin_episodes=0, idle_prob=0.0, tempo=0.3)
    monkeypatch.setitem(world.PRESETS, "test", small)
    monkeypatch.setitem(cfg.PRESETS, "test", small)

    with pytest.raises(ConfigError, match="unknown preset"):
        SynthConfig(out=tmp_path / "x", scale="huge")
    with pytest.raises(ConfigError, match="workers and cpus_per_task must be >= 1"):
        SynthConfig(out=tmp_path / "x", executor=ExecutorConfig(workers=0))
    assert not (tmp_path / "x").exists()
    occupied = tmp_path / "occupied"
    occupied.mkdir()
    (occupied / "keep.txt").write_text("mine")
    with pytest.raises(SynthError, match="not empty"):
        _synth(occupied)
    with pytest.raises(SynthError, match="not a synth output"):
        _synth(occupied, overwrite=True)
    assert [p.name for p in occupied.iterdir()] == ["keep.txt"]
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    with pytest.raises(SynthError, match="cannot write"):
        _synth(a_file / "raw")
    with pytest.raises(SynthError, match="cannot write"):
        _synth(tmp_path / "fresh", contact_sheet=a_file / "sheet.png")
    assert a_file.read_text() == "" and not (tmp_path / "fresh").exists()
    old_sheet = tmp_path / "sheet.png"  # a second `make demo`: the last run's contact sheet is replaced
    old_sheet.write_bytes(b"last run's")
    _synth(tmp_path / "again", scale="test", contact_sheet=old_sheet)
    assert old_sheet.read_bytes().startswith(b"\x89PNG")
    with pytest.raises(GroundTruthError, match="lacks index.json, pairs.json"):
        read_ground_truth(occupied)
    assert main(["--scale", "tiny", "--out", str(occupied)]) == 2
    with pytest.raises(SystemExit) as e:
        main(["--scale", "huge", "--out", str(tmp_path / "y")])
    assert e.value.code == 2 and not (tmp_path / "y").exists()


def test_robot_renderer_views():
    from umibridge.synth.render import T_BODY_TABLE, RobotSceneRenderer
    from umibridge.synth.tasks import HOME, tcp_pose

    r = RobotSceneRenderer(task="snack_placement", seed=1)
    views = r.render({a: T_BODY_TABLE @ tcp_pose(HOME[a], 0.0) for a in HOME}, {"left": 0.08, "right": 0.02}, t=0.5)
    assert set(views) == {"head", "left_wrist", "right_wrist"}
    for img in views.values():
        assert img.shape == (224, 224, 3) and img.dtype == np.uint8 and img.std() > 10


def test_fisheye_matches_opencv():
    import cv2

    from umibridge.synth.camera import wrist_fisheye

    cam = wrist_fisheye()
    rng = np.random.default_rng(0)
    P = np.concatenate([rng.uniform(-0.3, 0.3, (50, 2)), rng.uniform(0.05, 0.5, (50, 1))], 1)
    ours, valid = cam.project(P)
    ref, _ = cv2.fisheye.projectPoints(P[:, None], np.zeros(3), np.zeros(3), cam.K, cam.D)
    assert valid.all()
    np.testing.assert_allclose(ours, ref[:, 0], atol=1e-6)


@pytest.mark.parametrize("task", ["cup_placement", "snack_placement", "stain_wiping", "produce_sorting",
                                  "shirt_folding"])
def test_scripted_wrists_rotate_observably(task):
    """Every task turns an active wrist by >= 0.2 rad within the Stage 1 interval (1 s), never back and forth."""
    from umibridge.synth.tasks import OperatorStyle, plan_task, sample_layout

    rng = np.random.default_rng(7)
    plan = plan_task(task, sample_layout(task, rng), OperatorStyle(), rng)
    u = np.arange(0.0, plan.duration - 1.0, 0.05)
    turns = []
    for arm in plan.arms.values():
        R0, R1 = arm.sample(u)[0][:, :3, :3], arm.sample(u + 1.0)[0][:, :3, :3]
        cos = (np.einsum("nji,nji->n", R0, R1) - 1.0) / 2.0
        turns.append(np.arccos(np.clip(cos, -1.0, 1.0)).max())
        yaw = np.array([k.yaw for k in arm.keys])
        step = np.diff(yaw)
        # consecutive keyframes 0.35 s apart never reverse the turn (the wipe turns steadily)
        dt = np.diff([k.t for k in arm.keys])
        short = (dt[1:] < 0.5) & (dt[:-1] < 0.5)
        assert not np.any(short & (step[1:] * step[:-1] < -1e-9)), yaw
    assert max(turns) >= 0.2, turns


def test_grasp_yaw_follows_an_oriented_object():
    from umibridge.synth.tasks import MAX_GRASP_YAW, SceneObject, _flat, grasp_yaw

    rng = np.random.default_rng(0)
    for yaw, want in [(0.3, 0.3), (-0.5, -0.5), (np.pi - 0.2, -0.2), (1.2, MAX_GRASP_YAW)]:
        box = SceneObject("snack", "snack", (0.05, 0.035, 0.03), (1, 1, 1), _flat(0.0, 0.0, yaw))
        assert grasp_yaw(box, rng) == pytest.approx(want)


# ----------------------------------------------------------------------------- the study world's nuisances
TINY_HUMAN_DIGEST = "c3505d42fe116b8918d348baa267423d3cd44adbaf24c92fa70391aa0335eda7"
""":func:`_human_digest` of the tiny world at seed 0 before the nuisances existed (issue 35). Change it only
when the human side of the world is changed on purpose."""


def _human_digest(raw: Path) -> str:
    """sha256 of the EgoDex and UMI side of a world: ground-truth arrays, EgoDex hdf5s, UMI zip members, index rows."""
    h = hashlib.sha256()
    rows = [r for r in read_ground_truth(raw).episodes if r["source"] != "marvin"]  # robot: not this pin's business
    for r in rows:
        with np.load(raw / "ground_truth" / r["arrays"], allow_pickle=False) as z:
            for k in sorted(z.files):
                h.update(k.encode() + z[k].tobytes())
    for p in sorted(raw.glob("egodex/**/*.hdf5")):
        with h5py.File(p, "r") as f:
            f.visititems(lambda name, obj: h.update(name.encode() + (
                obj[()].tobytes() if isinstance(obj, h5py.Dataset) and obj.dtype.kind != "O" else b"")))
    for p in sorted(raw.glob("hifi_umi/**/*.zip")):
        with zipfile.ZipFile(p) as z:
            for n in sorted(z.namelist()):
                h.update(n.encode() + z.read(n))
    h.update(json.dumps(rows, sort_keys=True).encode())
    return h.hexdigest()


PIN_SIMD = ("X86_V4", "AVX512_ICL", "AVX512_SPR")
"""numpy's dispatch targets above the one :data:`TINY_HUMAN_DIGEST` was recorded with (X86_V3: AVX2, FMA3)."""


def test_default_worlds_are_unchanged_by_the_nuisances(raw, tmp_path):
    """Nuisances off (every preset but ``study``): the tiny world's human side is byte for byte as before.

    The pin is of float bits, and numpy's AVX-512 kernels (sin, exp, ...) round some results differently in the last
    place from its AVX2 ones: on an AVX-512 host the digest differed, and with numpy's AVX-512 targets disabled it
    was the pin again (measured). Where this process's world differs, the world is drawn once more in a subprocess
    with numpy's dispatch capped at AVX2 and OpenBLAS on its Haswell kernels, what the pin was recorded with.
    """
    from numpy._core._multiarray_umath import __cpu_features__

    assert not any("nuisance" in r for r in read_ground_truth(raw).episodes)
    if _human_digest(raw) == TINY_HUMAN_DIGEST:
        return
    if not __cpu_features__.get("X86_V3"):
        pytest.skip("the pin is of numpy's AVX2 kernels' float bits, and this CPU lacks AVX2")
    above = [f for f in PIN_SIMD if __cpu_features__.get(f)]
    assert above, "the tiny world's human side differs from the pin on numpy's AVX2 kernels, its own"
    env = {**os.environ, "NPY_DISABLE_CPU_FEATURES": " ".join(above), "OPENBLAS_CORETYPE": "Haswell"}
    out = tmp_path / "raw"
    subprocess.run([sys.executable, "-m", "umibridge.cli", "synth", "--scale", "tiny", "--seed", "0", "--out",
                    str(out)], env=env, check=True, capture_output=True, timeout=600)
    assert _human_digest(out) == TINY_HUMAN_DIGEST


def test_only_the_study_preset_has_nuisances():
    from umibridge.synth.config_synth import PRESETS, STUDY_NUISANCES, Nuisances
    from umibridge.synth.world import plan_world

    assert {name for name, p in PRESETS.items() if p.nuisance.active} == {"study"}
    assert PRESETS["study"].nuisance == STUDY_NUISANCES and not Nuisances().active
    assert not any("side_takes" in s for s in plan_world(PRESETS["tiny"], 0)["sessions"])


def test_the_corrective_preset_is_the_stage2_robot_episodes_with_a_wobble():
    """``stage2_corrective`` draws the ``stage2`` world's robot episodes (same plan), only executed with corrections."""
    import dataclasses

    from umibridge.synth.config_synth import PRESETS
    from umibridge.synth.world import plan_world

    corrective, stage2 = PRESETS["stage2_corrective"], PRESETS["stage2"]
    assert {name for name, p in PRESETS.items() if p.robot_corrections_m > 0} == {"stage2_corrective"}
    assert corrective == dataclasses.replace(stage2, pair_sessions=0, unpaired_ego=0, distractor_sessions=0,
                                             robot_corrections_m=0.01)
    def robot_plan(preset):  # each episode's draws, its random stream by state (a Generator compares by identity)
        return [{**e, "rng": e["rng"].bit_generator.state} for e in plan_world(preset, 0)["marvin"]]

    assert robot_plan(corrective) == robot_plan(stage2)


def test_study_nuisances_are_per_operator_and_per_side():
    import dataclasses

    from umibridge.synth import sources as src
    from umibridge.synth.config_synth import PRESETS, STUDY_NUISANCES
    from umibridge.synth.world import plan_world

    preset = dataclasses.replace(PRESETS["tiny"], pair_sessions=4, nuisance=STUDY_NUISANCES)
    plain = plan_world(PRESETS["tiny"], 0)["sessions"]
    study = plan_world(preset, 0)["sessions"]
    assert study[0]["takes"][0].plan.duration == plain[0]["takes"][0].plan.duration  # the same scripts
    assert study[0]["takes"][0].style.ball_speed == pytest.approx(1.6 * plain[0]["takes"][0].style.ball_speed)
    traits = {}
    for sess in study:
        ego, umi = sess["side_takes"]["ego"], sess["side_takes"]["umi"]
        assert set(ego) == set(sess["ego"]) and set(umi) == set(sess["umi"])
        for take in [*ego.values(), *umi.values()]:
            traits.setdefault(sess["operator"], take.nuisance["operator_traits"])
            assert take.nuisance["operator_traits"] == traits[sess["operator"]]  # one operator, one head
        for j in set(ego) & set(umi):
            e, u = ego[j], umi[j]
            assert e.head == dataclasses.replace(u.head, glance_phase=e.head.glance_phase)
            assert e.style.background != u.style.background and e.style.ball_speed == u.style.ball_speed
            assert e.colors != u.colors and set(u.looks) == {"right_wrist", "left_wrist", "head"}
            assert u.looks["right_wrist"].blur > 0 and u.looks["head"].blur == 0 and set(e.looks) == {"head"}
            t = np.linspace(0, 5, 50)
            dev = [np.linalg.norm(src._head_pose(e, x)[:3, 3] - src._head_pose(dataclasses.replace(e, head=None), x)
                                  [:3, 3]) for x in t]
            assert max(dev) > 0.005  # the operator's own head motion on top of the common sway
    assert len({json.dumps(v, sort_keys=True) for v in traits.values()}) == len(traits) > 1


def test_sensor_look():
    from umibridge.synth.camera import SensorLook

    img = np.random.default_rng(0).integers(0, 256, (32, 48, 3), dtype=np.uint8)
    assert np.array_equal(SensorLook().apply(img, 0.3, 7), img)  # the identity look changes no byte
    look = SensorLook(gain=1.2, white_balance=(1.0, 0.9, 1.1), drift=0.1, drift_hz=0.2, blur=1.0, noise=5.0, seed=3)
    a, b = look.apply(img, 1.0, 4), look.apply(img, 1.0, 5)
    assert np.array_equal(a, look.apply(img, 1.0, 4)) and not np.array_equal(a, b)  # noise by (seed, frame)
    assert look.gain_at(np.array([0.0, 1.25]))[1] == pytest.approx(1.2 * 1.1)
    assert json.loads(json.dumps(look.record()))["white_balance"] == [1.0, 0.9, 1.1]


def test_study_world_records_its_nuisances(tmp_path, monkeypatch):
    """A one-session world with the study's nuisances: every episode's ground truth names them."""
    import dataclasses

    import umibridge.synth.config_synth as cfg
    import umibridge.synth.world as world

    preset = cfg.ScalePreset(pair_sessions=1, takes=(1, 1), extra_take_prob=0.0, unpaired_ego=0,
                             distractor_sessions=0, marvin_episodes=0, idle_prob=0.0, tempo=0.3,
                             nuisance=cfg.STUDY_NUISANCES)
    monkeypatch.setitem(world.PRESETS, "test_study", preset)
    monkeypatch.setitem(cfg.PRESETS, "test_study", preset)
    out = tmp_path / "raw"
    _synth(out, scale="test_study", seed=0)
    truth = read_ground_truth(out)
    rows = {r["source"]: r for r in truth.episodes}
    assert set(rows) == {"egodex", "hifi_umi"}
    ego, umi = rows["egodex"], rows["hifi_umi"]
    assert ego["nuisance"]["side"] == "ego" and umi["nuisance"]["side"] == "umi"
    assert ego["nuisance"]["operator_traits"] == umi["nuisance"]["operator_traits"]
    assert umi["nuisance"]["scene_relight"] and ego["nuisance"]["scene_relight"] is None
    assert set(umi["nuisance"]["views"]) == {"right_wrist", "left_wrist", "head"}
    assert umi["nuisance"]["head"]["amp"] == ego["nuisance"]["head"]["amp"] > 0
    for row, views in ((ego, ["head"]), (umi, ["right_wrist", "left_wrist", "head"])):
        a = truth.arrays(row)
        n = row["n_frames"]
        assert a["T_head"].shape == (n, 4, 4) and a["head_deviation"].shape == (n, 6)
        assert a["exposure_gain"].shape == (n, len(views)) and a["exposure_views"].tolist() == views
        assert np.ptp(a["exposure_gain"], 0).max() > 0  # auto-exposure drifts
    with h5py.File(out / ego["path"], "r") as f:  # the head camera the EgoDex file records is the swaying one
        np.testing.assert_allclose(f["transforms/camera"][()], truth.arrays(ego)["T_head"], atol=1e-5)
    assert dataclasses.asdict(preset)["nuisance"]["head_sway"] == 0.03
