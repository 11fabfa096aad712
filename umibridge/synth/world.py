"""``run``: plan sessions, render every episode in the three raw formats, write the ground truth.

Session design: a PAIRING session is one operator doing one task in one scene,
first bare-handed (EgoDex, ``egodex/paired``) then with the UMI gripper (HiFi-UMI); take k of
both sides shares take k's object layout, while the UMI side runs 1.2-1.6x slower with a
non-uniform speed ripple (:class:`~umibridge.synth.tasks.TimeWarp`), so DTW has work to do.
Some sessions have one extra unmatched take on one side. DISTRACTOR sessions share a pairing
session's scene and task label but another operator, on one side only: same label, not a pair.
UNPAIRED EgoDex clips (``egodex/part1``) come from other scenes. Marvin episodes use real
pymarvin IK of the same kind of scripted TCP paths.

A preset's :class:`~umibridge.synth.config_synth.Nuisances` (on only in ``study``) are drawn from
their own random streams after the plan, so a world without them draws exactly what it always did:
per operator a head motion, height and look; per recording side of a session the UMI side's relit
scene, glove and sleeve; per episode and view a camera look (docs/lam.md "The study world's nuisances").
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from umibridge import __version__ as CODE_VERSION
from umibridge.config import InputError
from umibridge.executors import cpu_start_method, make_executor
from umibridge.formats.egodex import EGODEX_FPS
from umibridge.formats.umi_zarr import UMI_FPS, write_umi_meta
from umibridge.io import atomic_path, atomic_write_bytes, atomic_write_json, read_json, sha256_file, sha256_tree
from umibridge.robots.marvin.kinematics import IKFailure, MarvinKinematics, default_kinematics_config
from umibridge.synth import embodiment as emb
from umibridge.synth import sources as src
from umibridge.synth.camera import SensorLook
from umibridge.synth.config_synth import PRESETS, Nuisances, ScalePreset, SynthConfig
from umibridge.synth.ground_truth import GroundTruthError, read_ground_truth
from umibridge.synth.scene import DISTRACTOR_NAMES, SceneStyle
from umibridge.synth.tasks import TASKS, OperatorStyle, PathWobble, TimeWarp, plan_task, sample_layout

PAIR_TASKS = ("cup_placement", "stain_wiping", "snack_placement", "produce_sorting", "shirt_folding")
MANIFEST = "synth_manifest.json"
CONTACT_SHEET = "synth_contact_sheet.png"
JOBS_DIR = ".jobs"  # per-job records inside the temporary world, merged and deleted before the commit
IK_ATTEMPTS = 24  # probed: 3/8 to 8/8 random layouts per task are reachable along the whole path
ROBOT_MIN_TEMPO = 0.8  # teleoperated robots move slower than hands: keeps joint speeds realistic
# Robot episodes are slowed down until their peaks stay below these (well under the deploy safety caps
# of 1.5 rad/s and 0.5 m/s): at tempo 0.8 the stain-wiping script reached 4.1 rad/s and 0.72 m/s, which a
# replay on the real robot must reject. The joint cap sits under what the arms are configured to reach,
# velocity_ratio 30 % of the 3.14 rad/s joint limit = 0.94 rad/s: at 1.2 rad/s the simulated arms fell
# behind their commands by over 2 cm (re-anchored relative actions, then TCP-speed rejections) about once
# per scripted rollout, and a policy trained on such episodes asks for motions the arm cannot make.
ROBOT_MAX_JOINT_SPEED = 0.8  # rad/s
ROBOT_MAX_TCP_SPEED = 0.3  # m/s


def fit_robot_speed(kin, take, warp: TimeWarp) -> TimeWarp:
    """Slow ``warp`` down so the robot's peak joint and TCP speeds stay under the limits above."""
    hz = src.ARM_HZ  # the joint stream's rate: the branch-flip check in the IK is per sample at this rate
    t = np.arange(0.0, warp.total, 1.0 / hz)
    arms = take.plan.sample(warp.inverse(t))
    q = src.solve_marvin_joints(kin, arms)
    joint = max(float((np.abs(np.diff(q[a], axis=0)) * hz).max(initial=0.0)) for a in q)
    tcp = max(float((np.linalg.norm(np.diff(arms[a][0][:, :3, 3], axis=0), axis=1) * hz).max(initial=0.0))
              for a in arms)
    factor = max(joint / ROBOT_MAX_JOINT_SPEED, tcp / ROBOT_MAX_TCP_SPEED)
    if factor <= 1.0:
        return warp
    return dataclasses.replace(warp, scale=warp.scale * factor * 1.05)  # 5 % headroom for the 150 Hz stream


class SynthError(InputError, RuntimeError):
    """The output cannot take the world (unwritable, occupied, or not a synth output); nothing was touched."""


def marvin_config_path() -> Path:
    """The CCS-M6 kinematics config (:func:`default_kinematics_config`: the packaged one unless overridden)."""
    return default_kinematics_config()


def _check_output(out: Path, overwrite: bool, contact_sheet: Path | None) -> None:
    if out.exists() and not out.is_dir():
        raise SynthError(f"output {out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()):
        if not overwrite:
            raise SynthError(f"output {out} is not empty; pass --overwrite to replace it")
        if not (out / MANIFEST).is_file():
            raise SynthError(f"output {out} is not a synth output (no {MANIFEST}); refusing to replace it")
    for target in [out] + ([contact_sheet] if contact_sheet is not None else []):
        anc = target.parent  # both are replaced atomically: a temporary beside them, then a rename
        while not anc.exists():
            anc = anc.parent
        if not anc.is_dir() or not os.access(anc, os.W_OK | os.X_OK):
            raise SynthError(f"cannot write under {anc} (for {target})")


class _ContactSheet:
    """Collects three frames (20/50/80 % of the first episode) per (source, view)."""

    FRACTIONS = (0.2, 0.5, 0.8)

    def __init__(self) -> None:
        self.tiles: dict[tuple[str, str], list[np.ndarray]] = {}
        self.want: dict[tuple[str, str], set[int]] = {}

    def hook(self, n_frames: int):
        want = {int(f * (n_frames - 1)) for f in self.FRACTIONS}

        def sample(source: str, view: str, i: int, img: np.ndarray) -> None:
            key = (source, view)
            if key in self.want and self.want[key] is not want:
                return
            self.want[key] = want
            if i in want:
                self.tiles.setdefault(key, []).append(img)

        return sample

    def png(self) -> bytes:
        rows = []
        for (source, view), imgs in self.tiles.items():
            tiles = [cv2.resize(im, (int(round(im.shape[1] * 224 / im.shape[0])), 224)) for im in imgs]
            label = np.full((224, 150, 3), 245, np.uint8)
            cv2.putText(label, source, (6, 100), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (20, 20, 20), 1, cv2.LINE_AA)
            cv2.putText(label, view, (6, 130), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (60, 60, 160), 1, cv2.LINE_AA)
            rows.append(np.concatenate([label, *tiles], 1))
        width = max(r.shape[1] for r in rows)
        rows = [np.pad(r, ((0, 2), (0, width - r.shape[1]), (0, 0)), constant_values=255) for r in rows]
        ok, buf = cv2.imencode(".png", np.concatenate(rows, 0)[..., ::-1])
        assert ok
        return buf.tobytes()


def _rng(seed: int, *key: int) -> np.random.Generator:
    return np.random.default_rng([seed, *key])


def _umi_warp(duration: float, rng: np.random.Generator) -> TimeWarp:
    return TimeWarp(duration, float(rng.uniform(1.2, 1.6)), float(rng.uniform(0.2, 0.4)), int(rng.integers(1, 3)),
                    float(rng.uniform(0, 2 * np.pi)))


def _ego_warp(duration: float, rng: np.random.Generator) -> TimeWarp:
    return TimeWarp(duration, 1.0, float(rng.uniform(0.0, 0.15)), 1, float(rng.uniform(0, 2 * np.pi)))


def _take(task: str, style: SceneStyle, op: OperatorStyle, preset: ScalePreset, rng: np.random.Generator,
          name: str, force_idle: bool = False) -> src.Take:
    objects = sample_layout(task, rng)
    idle = None
    if force_idle or rng.random() < preset.idle_prob:
        # cup placement and wiping need only the right hand; elsewhere the idle arm's part is left undone
        idle = "left" if task in ("cup_placement", "stain_wiping") or rng.random() < 0.5 else "right"
    plan = plan_task(task, objects, OperatorStyle(op.tempo * preset.tempo, op.approach, op.yaw_bias), rng, idle)
    return src.Take(plan, style, name, float(rng.uniform(0, 2 * np.pi)))


def _style(scene: str, rng: np.random.Generator, preset: ScalePreset) -> SceneStyle:
    """A human-side scene: sampled, its distractors sped up by the preset's ``distractor_motion``."""
    return SceneStyle.sample(scene, rng).with_motion(preset.nuisance.distractor_motion)


def _operator_traits(nz: Nuisances, seed: int, operator: str) -> dict[str, float | int]:
    """One operator's own head motion, height and look, the same in every session of theirs."""
    rng = _rng(seed, 6, int(operator.removeprefix("op")))
    u = rng.uniform
    return {"sway": float(u(0.3, 1.7)), "hz": float(u(0.6, 1.8)), "glance": float(u(0.0, 1.0)),
            "glance_period": float(u(2.5, 6.0)), "height": float(u(-1, 1) * nz.operator_height),
            "lean": float(u(-0.5, 0.5) * nz.operator_height), "skin": int(rng.integers(len(emb.SKIN_TONES))),
            "sleeve": int(rng.integers(len(emb.SLEEVES)))}


def _sensor_look(nz: Nuisances, rng: np.random.Generator, wrist: bool) -> SensorLook:
    """One view's camera look for one episode (every value drawn, whichever nuisances are on)."""
    stops, wb = rng.uniform(-1, 1), 1.0 + nz.white_balance * rng.uniform(-1, 1, 3)
    drift, drift_hz, phase = rng.uniform(0, 0.25) * nz.exposure, rng.uniform(0.05, 0.3), rng.uniform(0, 2 * np.pi)
    blur, noise, seed = rng.uniform(0.35, 1.0), rng.uniform(0.5, 1.0), int(rng.integers(1 << 31))
    return SensorLook(gain=float(2.0 ** (stops * nz.exposure)), white_balance=tuple(float(v) for v in wb),
                      drift=float(drift), drift_hz=float(drift_hz), drift_phase=float(phase),
                      blur=float(blur * nz.wrist_blur) if wrist else 0.0,
                      noise=float(noise * nz.sensor_noise * (1.0 if wrist else 0.4)), seed=seed)


def _plan_nuisance(sess: dict[str, Any], nz: Nuisances, seed: int, n: int) -> None:
    """The session's takes as each side records them (``sess["side_takes"][side][j]``), with their nuisances."""
    rng = _rng(seed, 5, n)
    op = _operator_traits(nz, seed, sess["operator"])
    g = nz.side_gap
    relight = {"gain": float(1.0 + g * rng.uniform(-1, 1)), "tint": (1.0 + 0.5 * g * rng.uniform(-1, 1, 3)).tolist(),
               "wall_shift": (0.4 * g * rng.uniform(-1, 1, 3)).tolist()}
    glove, umi_sleeve = int(rng.integers(len(emb.GLOVES))), int(rng.integers(1, len(emb.SLEEVES)))
    looks_on = any((nz.exposure, nz.white_balance, nz.wrist_blur, nz.sensor_noise))
    head_on = any((nz.head_sway, nz.head_glance, nz.operator_height))
    sleeve = {"ego": emb.SLEEVES[op["sleeve"]], "umi": emb.SLEEVES[(op["sleeve"] + umi_sleeve) % len(emb.SLEEVES)]}
    hand = {"ego": emb.SKIN_TONES[op["skin"]], "umi": emb.GLOVES[glove]}
    sess["side_takes"] = {}
    for side in ("ego", "umi"):
        views = ["head"] if side == "ego" else ["right_wrist", "left_wrist", "head"]
        colors = {emb.SKIN: hand[side], emb.SLEEVE["left"]: sleeve[side]} if nz.appearance else None
        out = {}
        for j in sess[side]:
            take = sess["takes"][j]
            glance_phase = float(rng.uniform(0, 2 * np.pi))
            looks = {v: _sensor_look(nz, rng, v.endswith("wrist")) for v in views}
            head = src.HeadMotion(nz.head_sway * op["sway"], op["hz"], nz.head_glance * op["glance"],
                                  op["glance_period"], glance_phase, op["height"], op["lean"])
            style = take.style
            if side == "umi" and g > 0:
                style = style.relit(relight["gain"], np.array(relight["tint"]), np.array(relight["wall_shift"]))
            record = {"side": side, "operator_traits": op, "distractor_motion": nz.distractor_motion,
                      "scene_relight": relight if side == "umi" and g > 0 else None,
                      "hand_color": list(hand[side]) if nz.appearance else None,
                      "sleeve_color": list(sleeve[side]) if nz.appearance else None}
            out[j] = dataclasses.replace(take, style=style, head=head if head_on else None,
                                         looks=looks if looks_on else None, colors=colors, nuisance=record)
        sess["side_takes"][side] = out


def _side_take(sess: dict[str, Any], side: str, j: int) -> src.Take:
    """Take ``j`` of ``sess`` as ``side`` ("ego" | "umi") records it (with its nuisances, if any)."""
    return sess.get("side_takes", {}).get(side, {}).get(j, sess["takes"][j])


def plan_world(preset: ScalePreset, seed: int) -> dict[str, list[dict[str, Any]]]:
    """Session plans (labels, takes and which side each take goes to) - cheap, no rendering."""
    sessions = []
    n_scene = 0
    for s in range(preset.pair_sessions):
        rng = _rng(seed, 1, s)
        task = PAIR_TASKS[s % len(PAIR_TASKS)]
        scene, op = f"scene{n_scene:02d}", f"op{s % 4:02d}"
        n_scene += 1
        style, opst = _style(scene, rng, preset), OperatorStyle.sample(rng)
        k = int(rng.integers(preset.takes[0], preset.takes[1] + 1))
        # Every world has idle-arm takes: take 1 of the first session keeps one arm still.
        takes = [_take(task, style, opst, preset, rng, f"take{j:03d}", force_idle=(s == 0 and j == 1))
                 for j in range(k + 1)]
        ego, umi = list(range(k)), list(range(k))
        if rng.random() < preset.extra_take_prob:
            (ego if rng.random() < 0.5 else umi).append(k)
        sessions.append({"kind": "pair", "task": task, "scene": scene, "operator": op, "session": f"s{s:03d}",
                         "takes": takes, "ego": ego, "umi": umi, "rng": rng})
    for d in range(preset.distractor_sessions):
        base = sessions[d % len(sessions)] if sessions else None
        rng = _rng(seed, 2, d)
        task = base["task"] if base else PAIR_TASKS[d % len(PAIR_TASKS)]
        scene = base["scene"] if base else f"scene{n_scene:02d}"
        style = base["takes"][0].style if base else _style(scene, rng, preset)
        opst = OperatorStyle.sample(rng)
        takes = [_take(task, style, opst, preset, rng, f"take{j:03d}") for j in range(2)]
        side = "ego" if d % 2 == 0 else "umi"
        sessions.append({"kind": "distractor", "task": task, "scene": scene, "operator": f"op{10 + d:02d}",
                         "session": f"s{100 + d:03d}", "takes": takes, "ego": [0, 1] if side == "ego" else [],
                         "umi": [0, 1] if side == "umi" else [], "rng": rng})
    unpaired = []
    for i in range(preset.unpaired_ego):
        rng = _rng(seed, 3, i)
        task = PAIR_TASKS[(i + 2) % len(PAIR_TASKS)]
        scene = f"scene{50 + i:02d}"
        take = _take(task, _style(scene, rng, preset), OperatorStyle.sample(rng), preset, rng, "take000")
        unpaired.append({"kind": "unpaired", "task": task, "scene": scene, "operator": f"op{20 + i % 5:02d}",
                         "session": f"s{200 + i:03d}", "takes": [take], "ego": [0], "umi": [], "rng": rng})
    marvin = []
    for i in range(preset.marvin_episodes):
        rng = _rng(seed, 4, i)
        task = PAIR_TASKS[i % len(PAIR_TASKS)]
        scene = f"scene{80 + i // 4:02d}"
        marvin.append({"task": task, "scene": scene, "operator": "teleop00", "session": f"s{300 + i // 4:03d}",
                       "style": SceneStyle.sample(scene, rng), "rng": rng, "episode": i})
    if preset.nuisance.active:  # after everything else, from their own streams: the plan above is unchanged
        for n, sess in enumerate(sessions + unpaired):
            _plan_nuisance(sess, preset.nuisance, seed, n)
    return {"sessions": sessions + unpaired, "marvin": marvin}


def _code_fingerprint() -> str:
    """sha256 of the generator's own sources: any edit to how the world is drawn invalidates a cached world."""
    pkg = Path(__file__).resolve().parent.parent
    files = sorted([*(pkg / "synth").glob("*.py"), *(pkg / "formats").glob("*.py")])
    return sha256_tree(files)


def _world_identity(scale: str, preset: ScalePreset, seed: int) -> dict[str, Any]:
    """What the world's bytes depend on: the preset's values, the seed, the generator and the robot config."""
    identity = {"preset": scale, "preset_values": dataclasses.asdict(preset), "seed": seed,
                "code_sha256": _code_fingerprint(), "marvin_config_sha256": sha256_file(marvin_config_path())}
    return json.loads(json.dumps(identity))  # as the manifest will read back (tuples become lists)


def _unchanged_world(out: Path, identity: dict[str, Any]) -> dict[str, Any] | None:
    """The manifest of an intact world at ``out`` drawn from the same identity, else None."""
    try:
        manifest = read_json(out / MANIFEST)
        truth = read_ground_truth(out)
    except (OSError, ValueError, GroundTruthError):
        return None
    if manifest.get("identity") != identity:
        return None
    if not all((out / e["path"]).is_file() and (truth.root / e["arrays"]).is_file() for e in truth.episodes):
        return None
    return manifest


@dataclasses.dataclass(frozen=True)
class _Job:
    """One unit of rendering: a session (its EgoDex takes and its UMI zip) or one Marvin episode.

    ``ego`` holds what the sequential order decides for each EgoDex take: its file number within
    (part, task), and whether it carries the old annotation or no confidences.
    """

    kind: str  # "session" | "marvin"
    item: int  # index into plan_world's "sessions" or "marvin" list
    ego: tuple[tuple[int, int, bool, bool], ...] = ()  # (take j, file number i, old attrs, with confidences)


def _plan_jobs(world: dict[str, list[dict[str, Any]]]) -> list[_Job]:
    jobs, ego_counter, n_ego = [], {}, 0
    for s_i, sess in enumerate(world["sessions"]):
        part = "part1" if sess["kind"] == "unpaired" else "paired"
        ego = []
        for j in sess["ego"]:
            i = ego_counter.get((part, sess["task"]), 0)
            ego_counter[(part, sess["task"])] = i + 1
            ego.append((j, i, n_ego % 4 == 3, n_ego % 3 != 2))
            n_ego += 1
        jobs.append(_Job("session", s_i, tuple(ego)))
    return jobs + [_Job("marvin", m_i) for m_i in range(len(world["marvin"]))]


class _RenderStep:
    """The datatrove step: rank ``r`` renders job ``r`` into the shared temporary world folder.

    Each rank re-plans the world from the seed (cheap, no rendering) rather than receiving it, so a
    rank's bytes depend on nothing but (preset, seed, job) and the output equals a sequential run.
    Its records go to ``.jobs/<rank>.json`` (+ contact-sheet tiles), merged by :func:`run` in job order.
    """

    def __init__(self, tmp: Path, preset: ScalePreset, seed: int) -> None:
        self.tmp, self.preset, self.seed = tmp, preset, seed

    def __call__(self, data, rank: int = 0, world_size: int = 1):
        world = plan_world(self.preset, self.seed)
        jobs = _plan_jobs(world)
        result = _render_job(jobs[rank], world, self.tmp, self.preset)
        tiles = result.pop("tiles")
        jobs_dir = self.tmp / JOBS_DIR
        _save_npz(jobs_dir / f"{rank:05d}.npz", {f"{k[0]}|{k[1]}|{n}": im for k, ims in tiles.items()
                                                  for n, im in enumerate(ims)})
        atomic_write_json(jobs_dir / f"{rank:05d}.json", result)
        yield from data or ()


def robot_episode_take(m: dict[str, Any], preset: ScalePreset, kin: MarvinKinematics,
                       write=None) -> tuple[src.Take, TimeWarp, Any]:
    """Marvin episode ``m`` of :func:`plan_world`: its take (layout, script) and robot timing, drawn from its stream.

    A fresh layout is drawn whenever the Marvin's IK cannot follow the path, in :func:`fit_robot_speed` or in
    ``write(take, warp)`` (the episode's writer, run inside the same attempt). Called without ``write`` on a fresh
    plan it redraws the take the world recorded (``umibridge evaluate-policy --world``), unless the writer's own IK
    failed on an earlier attempt: the caller compares the result with the ground truth.

    Returns:
        ``(take, warp, write(take, warp))`` (the last None without ``write``).

    Raises:
        RuntimeError: no reachable layout in :data:`IK_ATTEMPTS` draws.
    """
    rng = m["rng"]
    # A robot demonstration completes its task: an idle arm would leave half of a two-arm task undone under
    # the same instruction (measured on the stage2 world with idle_prob 0.2: 8 of its 12 shirt folds and 7
    # of its 12 produce sorts did), which no closed-loop policy can learn to succeed from. Episode 1 still
    # keeps its left arm still (stain wiping needs only the right), for the activity filter on robot data.
    robot_preset = dataclasses.replace(preset, tempo=max(preset.tempo, ROBOT_MIN_TEMPO), idle_prob=0.0)
    errors = []
    for _attempt in range(IK_ATTEMPTS):  # a fresh layout when IK cannot follow the path
        take = _take(m["task"], m["style"], OperatorStyle.sample(rng), robot_preset, rng, "take000",
                     force_idle=m["episode"] == 1)
        warp = TimeWarp(take.plan.duration, float(rng.uniform(1.0, 1.3)))
        if preset.robot_corrections_m > 0:  # drawn only then: worlds without corrections keep their bytes
            plan = take.plan
            arms = {a: plan.arms[a] if a in plan.idle_arms else dataclasses.replace(
                plan.arms[a], wobble=PathWobble.sample(preset.robot_corrections_m, plan.arms[a].events,
                                                        plan.duration, rng)) for a in plan.arms}
            take = dataclasses.replace(take, plan=dataclasses.replace(plan, arms=arms))
        try:
            warp = fit_robot_speed(kin, take, warp)
            return take, warp, write(take, warp) if write is not None else None
        except IKFailure as e:
            errors.append(str(e))
    raise RuntimeError(f"no reachable layout for Marvin episode {m['episode']} after {IK_ATTEMPTS} "
                       f"tries: {errors[-3:]}")


def _render_job(job: _Job, world: dict[str, list[dict[str, Any]]], tmp: Path, preset: ScalePreset) -> dict[str, Any]:
    """Render one job into ``tmp``; returns its ground-truth index rows, pairs and contact-sheet tiles."""
    sheet = _ContactSheet()
    gt_dir = tmp / "ground_truth"
    index, pairs = [], []

    def record(source, episode_id, path, episode, labels, gt, fps, take=None):
        name = episode_id.replace(":", "_").replace("/", "_").replace("#", "_") + ".npz"
        arrays = {k: v for k, v in gt.items() if k != "idle_arms"}
        arrays["distractor_names"] = np.array(DISTRACTOR_NAMES)
        _save_npz(gt_dir / "arrays" / name, arrays)
        index.append({"source": source, "episode_id": episode_id, "path": path, "episode": episode,
                      "task": labels["task"], "scene": labels["scene"], "operator": labels["operator"],
                      "session": labels["session"], "idle_arms": gt["idle_arms"], "n_frames": len(gt["t"]),
                      "fps": fps, "arrays": f"arrays/{name}", "kind": labels.get("kind", "")})
        if take is not None and take.nuisance is not None:
            index[-1]["nuisance"] = src.nuisance_record(take)

    if job.kind == "session":
        sess = world["sessions"][job.item]
        rng, task = sess["rng"], sess["task"]
        spec = TASKS[task]
        labels = {k: sess[k] for k in ("task", "scene", "operator", "session", "kind")}
        ego_warps = {j: _ego_warp(sess["takes"][j].plan.duration, rng) for j in sess["ego"]}
        umi_warps = {j: _umi_warp(sess["takes"][j].plan.duration, rng) for j in sess["umi"]}
        ego_ids = {}
        T_world = src.world_frame(rng)  # one ARKit origin per recording session
        part = "part1" if sess["kind"] == "unpaired" else "paired"
        for j, i, old, with_confidences in job.ego:
            take = _side_take(sess, "ego", j)
            folder = tmp / "egodex" / part / task
            folder.mkdir(parents=True, exist_ok=True)
            warp = ego_warps[j]
            gt = src.write_egodex(folder / f"{i}.hdf5", folder / f"{i}.mp4", take, warp,
                                  size=preset.ego_size, attrs=_ego_attrs(spec, sess, take.take, old=old),
                                  T_world_table=T_world, with_confidences=with_confidences, rng=rng,
                                  sample=sheet.hook(src.n_frames(warp, EGODEX_FPS)))
            eid = f"egodex:{part}/{task}/{i}"
            ego_ids[j] = eid
            record("egodex", eid, f"egodex/{part}/{task}/{i}.hdf5", None, labels, gt, EGODEX_FPS, take)
        if sess["umi"]:
            rel = f"hifi_umi/{task}/{sess['session']}"
            (tmp / rel).mkdir(parents=True, exist_ok=True)
            takes = [(_side_take(sess, "umi", j), umi_warps[j]) for j in sess["umi"]]
            gts = src.write_umi_session(tmp / rel / "dataset.zarr.zip", takes,
                                        sample=sheet.hook(src.n_frames(takes[0][1], UMI_FPS)))
            write_umi_meta(tmp / rel / "dataset_meta.json", task=spec.instruction, task_name=task,
                           scene=sess["scene"], operator=sess["operator"], session=sess["session"],
                           episodes=[{"episode": e, "take": sess["takes"][j].take}
                                     for e, j in enumerate(sess["umi"])])
            for e, (j, gt) in enumerate(zip(sess["umi"], gts, strict=True)):
                uid = f"hifi_umi:{task}/{sess['session']}#{e}"
                record("hifi_umi", uid, f"{rel}/dataset.zarr.zip", e, labels, gt, UMI_FPS, takes[e][0])
                if sess["kind"] == "pair" and j in ego_ids:
                    n_ego_frames = src.n_frames(ego_warps[j], EGODEX_FPS)
                    u = ego_warps[j].inverse(np.arange(n_ego_frames) / EGODEX_FPS)
                    corr = np.clip(umi_warps[j](u) * UMI_FPS, 0, len(gt["t"]) - 1)
                    pairs.append({"ego": ego_ids[j], "umi": uid, "take": sess["takes"][j].take,
                                  "speed_ratio": umi_warps[j].scale, "ego_to_umi_frame": corr.tolist()})
    else:
        kin = MarvinKinematics(marvin_config_path())
        m = world["marvin"][job.item]
        rng = m["rng"]
        labels = {"task": m["task"], "scene": m["scene"], "operator": m["operator"], "session": m["session"],
                  "kind": "robot"}
        rel = f"marvin/{m['task']}/{m['session']}/episode_{m['episode']:06d}.hdf5"
        (tmp / rel).parent.mkdir(parents=True, exist_ok=True)

        def write(take: src.Take, warp: TimeWarp) -> dict[str, Any]:
            return src.write_marvin(tmp / rel, take, warp, kin, labels, rng,
                                    sample=sheet.hook(src.n_frames(warp, src.CAMERA_HZ)))

        gt = robot_episode_take(m, preset, kin, write)[2]
        record("marvin", f"marvin:{m['task']}/{m['session']}/episode_{m['episode']:06d}", rel, None, labels,
               gt, src.CAMERA_HZ)
    return {"index": index, "pairs": pairs, "tiles": sheet.tiles}


def _read_job(jobs_dir: Path, rank: int) -> tuple[dict[str, Any], dict[tuple[str, str], list[np.ndarray]]]:
    result = read_json(jobs_dir / f"{rank:05d}.json")
    tiles: dict[tuple[str, str], list[np.ndarray]] = {}
    with np.load(jobs_dir / f"{rank:05d}.npz", allow_pickle=False) as z:
        for name in sorted(z.files, key=lambda n: int(n.rsplit("|", 1)[1])):
            source, view, _ = name.split("|")
            tiles.setdefault((source, view), []).append(z[name])
    return result, tiles


def run(cfg: SynthConfig) -> dict[str, Any]:
    """Write the synthetic world to ``cfg.out`` (see docs/formats/raw_layouts.md) and return its figures.

    Sessions and Marvin episodes render in parallel, one datatrove task each (``cfg.executor``; locally a
    forked process, ``cfg.executor.workers`` at a time); the world is byte-identical for any worker count.
    A world already at ``out`` drawn from the same preset values, seed, generator code and robot config
    is kept as it is (unless ``cfg.regenerate``).

    Returns:
        Figures: episodes and frames per source, pairs, sessions, workers, seconds, frames/s, the
        contact sheet's path (``cfg.contact_sheet`` when given), and ``unchanged`` when the world was kept.

    Raises:
        SynthError: unwritable path, or a non-empty ``out`` without ``overwrite``; raised before anything
            is written.
    """
    t0 = time.perf_counter()
    out, contact_sheet = cfg.out, cfg.contact_sheet
    preset = PRESETS[cfg.scale]
    identity = _world_identity(cfg.scale, preset, cfg.seed)
    kept = None if cfg.regenerate else _unchanged_world(out, identity)
    if kept is None:
        _check_output(out, cfg.overwrite, contact_sheet)
        figures, png = _render_world(cfg, preset, identity, t0)
    else:
        figures = {k: kept[k] for k in ("scale", "seed", "sources", "pairs", "sessions", "workers",
                                         "render_seconds", "frames_per_s")}
        figures["contact_sheet"] = str(contact_sheet or out / CONTACT_SHEET)
        figures["unchanged"] = True  # nothing rendered: the same world was already there
        kept_sheet = out / CONTACT_SHEET
        same = Path(figures["contact_sheet"]).resolve() == kept_sheet.resolve()
        png = None if same or not kept_sheet.is_file() else kept_sheet.read_bytes()
    if png is not None:
        atomic_write_bytes(Path(figures["contact_sheet"]), png)
    figures["seconds"] = round(time.perf_counter() - t0, 2)
    return figures


def _render_world(cfg: SynthConfig, preset: ScalePreset, identity: dict[str, Any],
                  t0: float) -> tuple[dict[str, Any], bytes]:
    """Render into a temporary world and commit it to ``cfg.out``; returns the figures and the contact sheet PNG."""
    out, seed = cfg.out, cfg.seed
    world = plan_world(preset, seed)
    jobs = _plan_jobs(world)
    with atomic_path(out) as tmp:
        (tmp / "ground_truth" / "arrays").mkdir(parents=True)
        jobs_dir = tmp / JOBS_DIR
        step = _RenderStep(tmp, preset, seed)
        workers = min(cfg.executor.workers, len(jobs))
        start = cpu_start_method() if workers > 1 else "forkserver"
        make_executor(cfg.executor, [step], tasks=len(jobs), logging_dir=jobs_dir / "logs",
                      start_method=start).run()
        index, pairs, pair_arrays = [], [], {}
        sheet = _ContactSheet()
        for rank in range(len(jobs)):
            result, tiles = _read_job(jobs_dir, rank)
            index += result["index"]
            for p in result["pairs"]:  # pair keys follow the sequential order of the jobs
                key = f"pair_{len(pairs):04d}"
                pair_arrays[key] = np.asarray(p.pop("ego_to_umi_frame"), dtype=np.float64)
                pairs.append({"ego": p["ego"], "umi": p["umi"], "ego_to_umi_frame": f"pairs.npz:{key}",
                              "take": p["take"], "speed_ratio": p["speed_ratio"]})
            for key, ims in tiles.items():
                sheet.tiles.setdefault(key, ims)  # the first episode of each (source, view), as sequentially
        shutil.rmtree(jobs_dir)
        gt_dir = tmp / "ground_truth"
        _save_npz(gt_dir / "pairs.npz", pair_arrays)
        atomic_write_json(gt_dir / "index.json", index)
        atomic_write_json(gt_dir / "pairs.json", pairs)
        counts = {s: {"episodes": 0, "frames": 0} for s in ("egodex", "hifi_umi", "marvin")}
        for e in index:
            counts[e["source"]]["episodes"] += 1
            counts[e["source"]]["frames"] += e["n_frames"]
        render_s = time.perf_counter() - t0
        n_frames = sum(c["frames"] for c in counts.values())
        figures = {
            "scale": cfg.scale, "seed": seed, "sources": counts, "pairs": len(pairs),
            "sessions": sum(1 for s in world["sessions"] if s["kind"] != "unpaired"),
            "workers": workers, "render_seconds": round(render_s, 2),
            "frames_per_s": round(n_frames / render_s, 1),
            "contact_sheet": str(cfg.contact_sheet or out / CONTACT_SHEET),
        }
        png = sheet.png()
        atomic_write_bytes(tmp / CONTACT_SHEET, png)
        atomic_write_json(tmp / MANIFEST, {"format": "umibridge.synth_manifest", "code_version": CODE_VERSION,
                                           "preset": cfg.scale, "preset_values": identity["preset_values"],
                                           "identity": identity, **figures})
        if out.exists() and cfg.overwrite:
            shutil.rmtree(out)
    return figures, png


def _save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez(f, **arrays)


def _ego_attrs(spec, sess, take: str, old: bool) -> dict[str, str]:
    attrs = {"task": spec.name, "environment": sess["scene"], "object": spec.objects,
             "session_name": f"{sess['operator']}/{sess['scene']}/{sess['session']}", "take": take}
    if old:  # older annotator versions: `description` only (docs/formats/public_sources.md, EgoDex)
        attrs["description"] = spec.instruction
    else:
        attrs.update({"llm_type": "reversible" if spec.name != "stain_wiping" else "standard",
                      "llm_description": spec.instruction, "llm_description2": spec.reverse_instruction,
                      "which_llm_description": "1"})
    return attrs
