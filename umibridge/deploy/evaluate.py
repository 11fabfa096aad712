"""``umibridge evaluate-policy``: closed-loop task success on the simulated Marvin, the paper's Stage 2 metric.

Each rollout starts the simulated Marvin at its home pose in a held-out evaluation scene
(:func:`umibridge.synth.evaluation.evaluation_scene`), gives the policy the task's instruction, and
runs observe -> act ticks at the robot's 30 Hz through the same safety gate and IK as ``deploy``,
while the tabletop's objects are grasped, carried and put down (:mod:`umibridge.synth.tabletop`). A
rollout succeeds when the task's predicate holds (at its first successful tick, or at the horizon).

Speed: a LeRobot policy executes the first ``n_action_steps`` of each predicted chunk, as LeRobot's own
``select_action`` does, and the cameras are rendered only at the ticks where it reads them (once per
chunk), only the views it reads. Rollouts are sharded over the executor (one process per shard, each
loading the policy once); every finished rollout is a file under ``rollouts/``, so a rerun of the same
command skips what is done.

Outputs (``--out``): ``evaluation.json`` (per task: successes, rate, Wilson 95 % interval; safety events;
control and loop rates; rollouts per minute), ``rollouts.jsonl`` (one line per rollout),
``contact_sheet.png`` (the head view of one success and one failure over time) and ``run.json`` (what
was evaluated: a folder holding another evaluation is refused unless ``--overwrite``).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from umibridge import __version__ as CODE_VERSION
from umibridge.config import InputError, parse_config
from umibridge.deploy.closed_loop import start_joints
from umibridge.deploy.config_evaluate import SCRIPTED, EvaluatePolicyConfig
from umibridge.deploy.policies import DeployError, LeRobotPolicy, ReplayPolicy, check_policy_folder
from umibridge.executors import make_executor
from umibridge.io import (
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    config_hash,
    read_json,
    sha256_file,
    sha256_tree,
)
from umibridge.lam.metrics import wilson_interval
from umibridge.robots.marvin.kinematics import MarvinKinematics
from umibridge.robots.marvin.marvin import MarvinRobot, MarvinSafetyStop
from umibridge.synth.evaluation import (
    TASK_IDS,
    EvaluationScene,
    EvaluationSceneError,
    evaluation_scene,
    recorded_scene,
    world_marvin_episodes,
)
from umibridge.synth.tabletop import TabletopSim
from umibridge.synth.world import MANIFEST

log = logging.getLogger(__name__)

RUN_FILE = "run.json"
ROLLOUTS_DIR = "rollouts"
SUMMARY_FILE = "evaluation.json"
JSONL_FILE = "rollouts.jsonl"
CONTACT_SHEET = "contact_sheet.png"
SNAPSHOT_EVERY_S = 1.0  # the contact sheet's frames: the head view once per second of the rollout
SHEET_FRAMES = 8


class EvaluationError(InputError):
    """The evaluation cannot go on (an output folder holding another evaluation)."""


# ---- policies ------------------------------------------------------------------------------------
class ScriptedPolicy:
    """The world's scripted demonstration of each scene, replayed: reads no observation."""

    views: tuple[str, ...] = ()
    state = "relative"

    def __init__(self) -> None:
        self._replay: ReplayPolicy | None = None

    def begin(self, scene: EvaluationScene) -> None:
        """Load the scene's scripted actions."""
        cols = scene.scripted_columns()
        self._replay = ReplayPolicy(cols["action"], cols["observation.ee_pose"], scene.instruction)

    def needs_observation(self) -> bool:
        """Never: the script is open loop."""
        return False

    def select_action(self, observation: dict) -> dict[str, float]:
        """The scripted action of this tick (the last one repeats: hold still)."""
        return self._replay.select_action(observation)

    def identity(self) -> dict[str, Any]:
        """What ran."""
        return {"type": SCRIPTED, "path": SCRIPTED}


class LoadedPolicy:
    """A LeRobot policy folder, told each scene's instruction; its flow-matching noise seeded per rollout."""

    def __init__(self, path: Path, device: str) -> None:
        self.inner = LeRobotPolicy(path, task="", device=device)
        self.views = self.inner.views
        self.state = self.inner.state

    def begin(self, scene: EvaluationScene) -> None:
        """A new episode with the scene's instruction; the noise seeded by the scene (every policy draws the same)."""
        import torch

        # str hashes are salted per process: the seed comes from the scene's numbers, the same in every worker
        torch.manual_seed(int(np.random.SeedSequence([scene.seed, TASK_IDS[scene.task], scene.index])
                              .generate_state(1)[0]))
        self.inner.reset(task=scene.instruction)

    def needs_observation(self) -> bool:
        """Whether this tick starts a new chunk."""
        return self.inner.needs_observation()

    def select_action(self, observation: dict) -> dict[str, float]:
        """The next action of the current chunk."""
        return self.inner.select_action(observation)

    def identity(self) -> dict[str, Any]:
        """Folder, type, weights hash."""
        return self.inner.identity()


def load_policy(cfg: EvaluatePolicyConfig) -> ScriptedPolicy | LoadedPolicy:
    """The policy ``cfg.policy`` names."""
    return ScriptedPolicy() if cfg.policy_path is None else LoadedPolicy(cfg.policy_path, cfg.device)


# ---- one rollout ---------------------------------------------------------------------------------
def rollout(policy, scene: EvaluationScene, cfg: EvaluatePolicyConfig, kinematics: MarvinKinematics,
            snapshots: bool = True) -> tuple[dict[str, Any], list[np.ndarray]]:
    """Run ``policy`` in ``scene`` on the simulated Marvin; returns its record and head-view snapshots.

    ``policy`` is a :class:`ScriptedPolicy` or :class:`LoadedPolicy` (``views``, ``state``, ``begin``,
    ``needs_observation``, ``select_action``); the robot reports the state it was trained on.

    The record: ``task``, ``index``, ``seed``, ``success``, ``reason`` (the predicate's), ``ticks``,
    ``first_success_tick``, ``horizon_ticks``, ``events`` (grasps and releases), ``safety_events`` (by reason),
    ``soft_stopped``, ``inferences``, ``wall_s``, ``wiped_fraction``.
    """
    robot_cfg = dataclasses.replace(cfg.robot, backend="sim", state=policy.state)  # the state it was trained on
    size = cfg.render_size or robot_cfg.image_shape("head")[0]
    views = tuple(dict.fromkeys((*policy.views, "head"))) if snapshots else policy.views
    sim = TabletopSim(scene.task, objects=scene.objects, style=scene.style, size=size, views=views or None)
    start_tcp, start_width = scene.start()
    try:  # the arms start where the scene's demonstration starts
        start = start_joints(kinematics, start_tcp, robot_cfg.home_joints_deg)
    except DeployError as e:
        raise EvaluationSceneError(f"{scene.task} scene {scene.index}: {e}") from e
    robot = MarvinRobot(robot_cfg, start_joints=start, start_gripper=start_width, kinematics=kinematics,
                        sim_cameras=sim)
    policy.begin(scene)
    every = max(1, int(round(SNAPSHOT_EVERY_S * robot_cfg.control_rate_hz)))
    horizon = scene.horizon_ticks
    if cfg.max_seconds is not None:
        horizon = min(horizon, max(1, int(round(cfg.max_seconds * robot_cfg.control_rate_hz))))
    frames: list[np.ndarray] = []
    first_success, inferences, stopped, ticks = None, 0, False, 0
    t0 = time.perf_counter()
    robot.connect()
    try:
        for tick in range(horizon):
            reads = policy.needs_observation()
            snap = snapshots and tick % every == 0
            obs = robot.get_observation(images=reads or snap)
            if snap:
                frames.append(obs["head"])
            ok, _ = sim.state.success()
            if ok:
                first_success = tick
                if cfg.stop_on_success:
                    break
            inferences += int(reads)
            robot.send_action(policy.select_action(obs))
            ticks = tick + 1
        if snapshots:  # the final state (a stopped rollout keeps its last snapshot)
            frames.append(robot.get_observation(images=True)["head"])
    except MarvinSafetyStop as e:
        log.warning("rollout %s #%d ended by a soft stop: %s", scene.task, scene.index, e)
        stopped = True
    finally:
        if robot.is_connected:
            robot.disconnect()
    success, reason = sim.state.success()
    record = {
        "task": scene.task, "index": scene.index, "seed": scene.seed, "success": bool(success), "reason": reason,
        "ticks": ticks, "first_success_tick": first_success, "horizon_ticks": horizon,
        "events": [list(e) for e in sim.state.events],
        "safety_events": {k: v for k, v in robot.safety_log.counts().items() if k != "soft_stop"},
        "soft_stopped": stopped, "inferences": inferences, "wall_s": round(time.perf_counter() - t0, 3),
        "wiped_fraction": round(sim.state.wiped_fraction, 3),
    }
    return record, frames


# ---- shards, resume ------------------------------------------------------------------------------
def planned_rollouts(cfg: EvaluatePolicyConfig) -> list[tuple[str, int]]:
    """Every (task, scene index) of the evaluation, task by task (with ``--world``: its episode numbers).

    Raises:
        EvaluationError: ``--world`` is no synthetic world, lacks a chosen episode, or has none of ``--tasks``.
    """
    if cfg.world is None:
        return [(task, i) for task in cfg.tasks for i in range(cfg.rollouts)]
    try:
        recorded = world_marvin_episodes(cfg.world)
    except EvaluationSceneError as e:
        raise EvaluationError(str(e)) from None
    missing = [e for e in cfg.episodes if e not in recorded]
    if missing:
        raise EvaluationError(f"--world {cfg.world} has no Marvin episode {missing}; it has 0..{max(recorded)}")
    chosen = cfg.episodes or sorted(recorded)
    plan = [(task, e) for task in cfg.tasks for e in chosen if recorded[e] == task]
    if not plan:
        raise EvaluationError(f"--world {cfg.world}: none of episodes {chosen} is of the tasks {cfg.tasks}")
    return plan


def make_scene(cfg: EvaluatePolicyConfig, task: str, index: int, kinematics: MarvinKinematics) -> EvaluationScene:
    """Scene ``index`` of ``task``: a held-out evaluation scene, or with ``--world`` its recorded episode ``index``."""
    if cfg.world is None:
        return evaluation_scene(task, index, cfg.seed, kinematics)
    return recorded_scene(cfg.world, index, kinematics)


def record_path(out: Path, task: str, index: int) -> Path:
    """``rollouts/<task>/<index>.json``: one finished rollout."""
    return out / ROLLOUTS_DIR / task / f"{index:04d}.json"


def identity(cfg: EvaluatePolicyConfig) -> dict[str, Any]:
    """What a rollout's result depends on; a rerun resumes only an evaluation of the same identity."""
    if cfg.policy_path is None:
        policy: dict[str, Any] = {"type": SCRIPTED}
    else:
        check_policy_folder(cfg.policy_path)
        policy = {"path": str(cfg.policy_path), "model_sha256": sha256_file(cfg.policy_path / "model.safetensors")}
    world = None if cfg.world is None else {"path": str(cfg.world),
                                            "manifest_sha256": sha256_file(cfg.world / MANIFEST)}
    settings = {"seed": cfg.seed, "world": world, "render_size": cfg.render_size,
                "stop_on_success": cfg.stop_on_success, "max_seconds": cfg.max_seconds,
                "robot": config_hash(dataclasses.asdict(cfg.robot)), "code_version": CODE_VERSION,
                "code": _code_fingerprint()}
    return {"policy": policy, **settings, "hash": config_hash({"policy": policy, **settings})}


def _code_fingerprint() -> str:
    """sha256 of the sources a rollout's outcome depends on: the world and its object model, the robot, the loop."""
    pkg = Path(__file__).resolve().parent.parent
    files = [*(pkg / "synth").glob("*.py"), *(pkg / "robots" / "marvin").glob("*.py"), *(pkg / "deploy").glob("*.py")]
    return sha256_tree(sorted(files))


class _RolloutShard:
    """The datatrove step: rank ``r`` runs the ``r``-th group of rollouts, skipping those already recorded."""

    def __init__(self, cfg: EvaluatePolicyConfig) -> None:
        self.cfg = cfg

    def __call__(self, data, rank: int = 0, world_size: int = 1):
        import torch

        cfg = self.cfg
        torch.set_num_threads(cfg.threads)
        todo = [(t, i) for t, i in shard_of(cfg, rank) if not record_path(cfg.out, t, i).is_file()]
        if todo:
            kin = MarvinKinematics(cfg.robot.kinematics_config)
            policy = load_policy(cfg)
            for task, index in todo:
                record, frames = rollout(policy, make_scene(cfg, task, index, kin), cfg, kin)
                path = record_path(cfg.out, task, index)
                atomic_write_bytes(path.with_suffix(".png"), _strip_png(frames))
                atomic_write_json(path, record)  # last: its presence says the rollout is done
        yield from data or ()


def shard_of(cfg: EvaluatePolicyConfig, rank: int) -> list[tuple[str, int]]:
    """The rollouts of executor task ``rank`` (consecutive groups of ``rollouts_per_shard``)."""
    every = planned_rollouts(cfg)
    return every[rank * cfg.rollouts_per_shard:(rank + 1) * cfg.rollouts_per_shard]


def _strip_png(frames: list[np.ndarray]) -> bytes:
    """Up to :data:`SHEET_FRAMES` evenly spaced snapshots side by side (PNG)."""
    import cv2

    if not frames:
        frames = [np.zeros((64, 64, 3), np.uint8)]
    picks = np.unique(np.linspace(0, len(frames) - 1, min(SHEET_FRAMES, len(frames))).round().astype(int))
    strip = np.concatenate([frames[i] for i in picks], axis=1)
    ok, buf = cv2.imencode(".png", cv2.cvtColor(strip, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError("PNG encoding of a rollout strip failed")
    return buf.tobytes()


def _prepare_out(cfg: EvaluatePolicyConfig, ident: dict[str, Any], redo_other: bool) -> None:
    run_file = cfg.out / RUN_FILE
    if run_file.is_file():
        old = read_json(run_file)
        if old.get("hash") != ident["hash"]:
            if redo_other:
                log.info("%s holds rollouts of other code, settings or weights: rolling out again", cfg.out)
            elif not cfg.overwrite:
                raise EvaluationError(f"{cfg.out} holds another evaluation ({old.get('policy')}, seed "
                                      f"{old.get('seed')}); give another --out, or --overwrite true to start again")
            shutil.rmtree(cfg.out / ROLLOUTS_DIR, ignore_errors=True)
            shutil.rmtree(cfg.out / "logs", ignore_errors=True)
    elif (cfg.out / ROLLOUTS_DIR).exists() and not cfg.overwrite:
        raise EvaluationError(f"{cfg.out}/{ROLLOUTS_DIR} exists without {RUN_FILE}: not an evaluation this command "
                              "can resume; give another --out or --overwrite true")
    elif cfg.overwrite:
        shutil.rmtree(cfg.out / ROLLOUTS_DIR, ignore_errors=True)
        shutil.rmtree(cfg.out / "logs", ignore_errors=True)
    atomic_write_json(run_file, ident)


def _progress(cfg: EvaluatePolicyConfig, total: int, stop: threading.Event) -> None:
    """A progress bar of finished rollouts, counted from their record files (the workers are other processes)."""
    from tqdm import tqdm

    done = lambda: sum(1 for t, i in planned_rollouts(cfg) if record_path(cfg.out, t, i).is_file())  # noqa: E731
    with tqdm(total=total, initial=done(), desc="evaluate-policy: rollouts", disable=None) as bar:
        while not stop.wait(1.0):
            bar.update(done() - bar.n)
        bar.update(done() - bar.n)


# ---- the evaluation ------------------------------------------------------------------------------
def evaluate(cfg: EvaluatePolicyConfig, redo_other: bool = False) -> dict[str, Any]:
    """Run (or resume) every rollout and write the evaluation's outputs.

    Args:
        cfg: the evaluation.
        redo_other: a ``cfg.out`` holding another evaluation (other code, settings or weights) is started
            again instead of refused (``study stage2``: the trained run is kept, its stale rollouts redone).

    Returns:
        The ``evaluation.json`` content: ``policy``, ``tasks`` (per task ``n``, ``successes``, ``rate``,
        ``wilson95``, ``safety_events``, ``mean_ticks``), ``overall``, ``safety_events``, ``control_rate_hz``,
        ``loop_rate_hz`` (simulated ticks per second of rollout wall time, per worker), ``rollouts_per_minute``
        (over the rollouts this call ran; a call that only resumed finished ones keeps the rate of the call
        that ran them), ``rollouts_run`` and ``resumed_rollouts`` (this call's and those found recorded),
        ``wall_s`` (this call), ``hash`` (the evaluation's identity), and the paths of ``rollouts.jsonl``
        and ``contact_sheet.png``.

    Raises:
        EvaluationError: ``cfg.out`` holds another evaluation (and not ``redo_other``).
        umibridge.deploy.policies.DeployError: the policy folder is incomplete or does not fit the Marvin.
    """
    plan = planned_rollouts(cfg)  # a bad --world / --episodes is named before anything loads
    ident = identity(cfg)
    if cfg.policy_path is not None:
        LeRobotPolicy(cfg.policy_path, task="", device="cpu")  # fails here, named, before any worker starts
    cfg.out.mkdir(parents=True, exist_ok=True)
    _prepare_out(cfg, ident, redo_other)
    todo = [(t, i) for t, i in plan if not record_path(cfg.out, t, i).is_file()]
    n_shards = -(-len(plan) // cfg.rollouts_per_shard)
    t0 = time.perf_counter()
    stop = threading.Event()
    bar = threading.Thread(target=_progress, args=(cfg, len(plan), stop), daemon=True) if cfg.progress else None
    if bar is not None:
        bar.start()
    try:
        # one logging folder per identity, sharding and set of rollouts left to do: datatrove's completion
        # markers skip the shards finished in this folder, and a record lost after its shard completed makes
        # a new set, so it is rolled out again (each shard skips the rollouts already recorded)
        logs = cfg.out / "logs" / f"{ident['hash'][:12]}_{config_hash([plan, cfg.rollouts_per_shard, todo])[:12]}"
        make_executor(cfg.executor, [_RolloutShard(cfg)], tasks=n_shards, logging_dir=logs,
                      job_name="umibridge-evaluate").run()
    finally:
        stop.set()
        if bar is not None:
            bar.join()
    records = [read_json(record_path(cfg.out, t, i)) for t, i in plan if record_path(cfg.out, t, i).is_file()]
    missing = len(plan) - len(records)
    if missing:
        raise EvaluationError(f"{missing} of {len(plan)} rollouts have no record after the run (see {logs}); "
                              "run the same command again to resume them")
    return write_outputs(cfg, ident, records, time.perf_counter() - t0, ran=len(todo))


def summarize(records: list[dict[str, Any]], tasks: list[str]) -> dict[str, Any]:
    """Per task and overall: successes, rate and Wilson 95 % interval; safety events; mean ticks."""
    out: dict[str, Any] = {}
    for task in tasks:
        rows = [r for r in records if r["task"] == task]
        k, n = sum(r["success"] for r in rows), len(rows)
        lo, hi = wilson_interval(k, n)
        safety: dict[str, int] = {}
        for r in rows:
            for reason, count in r["safety_events"].items():
                safety[reason] = safety.get(reason, 0) + count
        out[task] = {"n": n, "successes": k, "rate": k / n if n else 0.0, "wilson95": [round(lo, 4), round(hi, 4)],
                     "safety_events": safety, "soft_stops": sum(r["soft_stopped"] for r in rows),
                     "mean_ticks": round(float(np.mean([r["ticks"] for r in rows])), 1) if rows else None}
    return out


def write_outputs(cfg: EvaluatePolicyConfig, ident: dict[str, Any], records: list[dict[str, Any]],
                  wall_s: float, ran: int) -> dict[str, Any]:
    """``rollouts.jsonl``, ``contact_sheet.png`` and ``evaluation.json`` from the rollout records.

    Args:
        cfg: the evaluation.
        ident: its identity (:func:`identity`).
        records: every planned rollout's record.
        wall_s: this call's wall time.
        ran: how many of ``records`` this call rolled out; the rest were resumed.
    """
    tasks = [t for t in cfg.tasks if any(r["task"] == t for r in records)]  # --world: the tasks it has episodes of
    per_task = summarize(records, tasks)
    k, n = sum(r["success"] for r in records), len(records)
    lo, hi = wilson_interval(k, n)
    safety: dict[str, int] = {}
    for t in per_task.values():
        for reason, count in t["safety_events"].items():
            safety[reason] = safety.get(reason, 0) + count
    rollout_s = sum(r["wall_s"] for r in records)
    if ran:
        per_minute = round(60.0 * ran / wall_s, 2) if wall_s > 0 else None
    else:  # nothing rolled out now: a rate over this call's seconds would be absurd (283,772/min was written)
        previous = read_json(cfg.out / SUMMARY_FILE) if (cfg.out / SUMMARY_FILE).is_file() else {}
        per_minute = previous.get("rollouts_per_minute") if previous.get("hash") == ident["hash"] else None
    atomic_write_text(cfg.out / JSONL_FILE, "".join(json.dumps(r, sort_keys=True) + "\n" for r in records))
    sheet = write_contact_sheet(cfg.out, records)
    summary = {
        "policy": ident["policy"], "seed": cfg.seed,
        "scenes": "held-out evaluation scenes" if cfg.world is None else f"recorded episodes of {cfg.world}",
        "tasks": per_task,
        "overall": {"n": n, "successes": k, "rate": k / n if n else 0.0, "wilson95": [round(lo, 4), round(hi, 4)]},
        "safety_events": safety, "soft_stops": sum(r["soft_stopped"] for r in records),
        "control_rate_hz": cfg.robot.control_rate_hz,
        "loop_rate_hz": round(sum(r["ticks"] for r in records) / rollout_s, 1) if rollout_s else None,
        "rollouts_per_minute": per_minute, "rollouts_run": ran, "resumed_rollouts": n - ran,
        "wall_s": round(wall_s, 1), "hash": ident["hash"],
        "workers": cfg.executor.workers,
        "horizon_s": {t: next(r["horizon_ticks"] for r in records if r["task"] == t) / cfg.robot.control_rate_hz
                      for t in tasks},
        "rollouts_jsonl": str(cfg.out / JSONL_FILE), "contact_sheet": str(sheet) if sheet else None,
    }
    atomic_write_json(cfg.out / SUMMARY_FILE, summary)
    return summary


def write_contact_sheet(out: Path, records: list[dict[str, Any]]) -> Path | None:
    """The head view over time of the first success and the first failure, labelled (PNG)."""
    import cv2

    rows = []
    for want, label in ((True, "success"), (False, "failure")):
        r = next((r for r in records if r["success"] is want), None)
        if r is None:
            continue
        strip = cv2.imread(str(record_path(out, r["task"], r["index"]).with_suffix(".png")), cv2.IMREAD_COLOR)
        if strip is None:
            continue
        banner = np.full((26, strip.shape[1], 3), 255, np.uint8)
        text = f"{label}: {r['task']} #{r['index']} ({r['ticks']} ticks) - {r['reason']}"[:150]
        cv2.putText(banner, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        rows.append((banner, strip))
    if not rows:
        return None
    width = max(s.shape[1] for _, s in rows)
    pad = lambda im: np.pad(im, ((0, 0), (0, width - im.shape[1]), (0, 0)), constant_values=255)  # noqa: E731
    sheet = np.concatenate([pad(x) for pair in rows for x in pair], axis=0)
    ok, buf = cv2.imencode(".png", sheet)
    if not ok:
        raise RuntimeError("PNG encoding of the contact sheet failed")
    path = out / CONTACT_SHEET
    atomic_write_bytes(path, buf.tobytes())
    return path


def main(argv: list[str] | None = None) -> int:
    """CLI entry: ``umibridge evaluate-policy --policy DIR|scripted [--tasks [...]] [--rollouts 20] [--out DIR]``."""
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("umibridge.robots.marvin.safety").setLevel(logging.ERROR)  # counted in the summary instead
    cfg = parse_config(EvaluatePolicyConfig, list(sys.argv[1:] if argv is None else argv),
                       prog="umibridge evaluate-policy")
    summary = evaluate(cfg)
    for task, t in summary["tasks"].items():
        lo, hi = t["wilson95"]
        print(f"{task:>16}: {t['successes']}/{t['n']} = {100 * t['rate']:.0f} % "
              f"(95 % CI {100 * lo:.0f}-{100 * hi:.0f} %)")
    o = summary["overall"]
    print(f"evaluate-policy: {o['successes']}/{o['n']} successes, {summary['rollouts_per_minute']} rollouts/min; "
          f"wrote {cfg.out / SUMMARY_FILE}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
