"""A hand-built tiny raw world for the converter tests (written by the real format writers).

Used when ``umibridge.synth`` is not importable, and by the corruption tests (which damage
copies of these files). Each builder returns the ground truth it wrote, in the toolkit's
conventions, so tests can check states/actions/poses against it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from umibridge.geometry import make_pose, pos_rotvec_to_pose, rotvec_to_matrix
from umibridge.robots.marvin.kinematics import default_kinematics_config

KIN_CFG = default_kinematics_config()
# Both encoder paths of writer.EpisodeVideoEncoder: a thread per camera / encoded in the feeding thread (INLINE_CODECS).
VCODECS = ("h264", "libsvtav1")
CONVERT_RES = "64x64"  # output resolution of the converter tests (the shared `converted_world` fixture)


def smooth_poses(n: int, t: np.ndarray, seed: int, scale: float = 0.05) -> np.ndarray:
    rng = np.random.default_rng(seed)
    a, w = rng.normal(size=(2, 3)) * scale, rng.uniform(0.5, 1.5, size=3)
    pos = np.array([0.3, 0.1, 0.2]) + a[0] * np.sin(w * t[:, None]) + a[1] * t[:, None]
    rv = np.array([0.1, 0.2, 0.3]) + 0.3 * np.sin(w * t[:, None] + 1.0)
    return pos_rotvec_to_pose(pos, rv)


def frame_image(h: int, w: int, i: int, seed: int) -> np.ndarray:
    img = np.zeros((h, w, 3), np.uint8)
    img[..., 0] = (i * 9 + seed * 40) % 256
    img[..., 1] = np.linspace(0, 255, w, dtype=np.uint8)[None]
    img[..., 2] = np.linspace(0, 255, h, dtype=np.uint8)[:, None]
    return img


def write_egodex_clip(folder: Path, stem: int, n: int = 20, seed: int = 0, session: str = "op01/scene01/s001",
                      old_description: bool = False) -> dict:
    from umibridge.formats.egodex import EGODEX_JOINTS, scaled_intrinsic, write_egodex_hdf5, write_egodex_mp4

    folder.mkdir(parents=True, exist_ok=True)
    t = np.arange(n) / 30.0
    tf = {j: smooth_poses(n, t, seed + k, 0.02).astype(np.float32) for k, j in enumerate(["camera", *EGODEX_JOINTS])}
    attrs = {"task": folder.name, "environment": "scene01", "session_name": session, "object": "cup",
             "llm_type": "reversible", "which_llm_description": "2", "llm_description": "put the cup down",
             "llm_description2": "pick the cup up"}
    if old_description:
        attrs = {"description": "old style text", "task": folder.name}
    write_egodex_hdf5(folder / f"{stem}.hdf5", tf, scaled_intrinsic(96, 54), attrs,
                      confidences={j: np.full(n, 0.9, np.float32) for j in EGODEX_JOINTS})
    write_egodex_mp4(folder / f"{stem}.mp4", (frame_image(54, 96, i, seed) for i in range(n)))
    return {"transforms": tf, "n": n}


def write_umi_session(folder: Path, lengths=(24, 30), seed: int = 0) -> dict:
    from umibridge.formats.umi_zarr import UmiZarrWriter, write_umi_meta

    folder.mkdir(parents=True, exist_ok=True)
    truth = []
    with UmiZarrWriter(folder / "dataset.zarr.zip", total_frames=sum(lengths), image_size=(64, 64)) as w:
        for e, n in enumerate(lengths):
            t = np.arange(n) / (60000 / 1001)
            T = {"right": smooth_poses(n, t, seed + 10 * e), "left": smooth_poses(n, t, seed + 10 * e + 1)}
            g = {"right": 0.05 + 0.02 * np.sin(t), "left": 0.06 + 0.01 * np.cos(t)}
            for i in range(n):
                w.write_frame([frame_image(64, 64, i, c) for c in range(3)])
            low = {}
            for k, arm in (("0", "right"), ("1", "left")):
                from umibridge.geometry import pose_to_pos_rotvec

                p, rv = pose_to_pos_rotvec(T[arm])
                low |= {f"robot{k}_eef_pos": p, f"robot{k}_eef_rot_axis_angle": rv, f"robot{k}_gripper_width": g[arm],
                        f"robot{k}_demo_start_pose": np.zeros((n, 6)), f"robot{k}_demo_end_pose": np.zeros((n, 6))}
            w.end_episode(low)
            truth.append({"T": T, "g": g, "t": t})
    write_umi_meta(folder / "dataset_meta.json", task="wipe the stain", task_name=folder.parent.name, scene="scene01",
                   operator="op01", session=folder.name,
                   episodes=[{"episode": e, "take": f"take{e:03d}"} for e in range(len(lengths))])
    return {"episodes": truth}


def write_marvin_file(path: Path, n_head: int = 15, seed: int = 0, arm_hz: float = 100.0) -> dict:
    import cv2

    from umibridge.formats.marvin_teleop import CameraCalibration, ImageStream, MarvinEpisode, write_marvin_episode
    from umibridge.io import sha256_file
    from umibridge.robots.marvin.kinematics import default_mounts, default_tool

    rng = np.random.default_rng(seed)
    head_ns = (np.arange(n_head) * 1e9 / 30).astype(np.int64) + 2_000_000
    dur = head_ns[-1] / 1e9 + 0.05
    arm_ns = (np.arange(int(dur * arm_hz) + 2) * 1e9 / arm_hz).astype(np.int64)
    ta = arm_ns / 1e9
    base = np.array([10, -30, 5, -60, 10, 20, 0], float)
    qpos = np.concatenate([base + 5 * np.sin(ta[:, None] * rng.uniform(1, 2, 7)),
                           base * [-1, 1, -1, 1, -1, 1, 1] + 5 * np.cos(ta[:, None])], -1)
    g_ns = (np.arange(int(dur * 50) + 2) * 1e9 / 50).astype(np.int64)
    width = np.stack([40 + 10 * np.sin(g_ns / 1e9), 50 + 5 * np.cos(g_ns / 1e9)], -1)

    def stream(n, ns, s):
        jp = [cv2.imencode(".jpg", frame_image(48, 64, i, s))[1].reshape(-1) for i in range(n)]
        return ImageStream(ns, jp, 64, 48)

    wrist_ns = head_ns + 3_000_000
    cams = {c: CameraCalibration(np.eye(3), np.zeros(4), "pinhole" if c == "head" else "fisheye_kb4", np.eye(4))
            for c in ("head", "left_wrist", "right_wrist")}
    m = default_mounts()
    ep = MarvinEpisode(
        task="fold the towel", task_name="towel_folding", scene="scene01", operator="op01", session="s001",
        success=True, fps=30.0, kinematics_config=KIN_CFG.name, kinematics_config_sha256=sha256_file(KIN_CFG),
        arms_t=arm_ns, qpos=qpos, grippers_t=g_ns, width=width, cmd_t=arm_ns, qpos_cmd=qpos,
        width_cmd=np.interp(arm_ns, g_ns, width[:, 0])[:, None].repeat(2, 1),
        images={"head": stream(n_head, head_ns, 0), "left_wrist": stream(n_head, wrist_ns, 1),
                "right_wrist": stream(n_head, wrist_ns, 2)},
        cameras=cams, T_body_base=np.stack([m["left"], m["right"]]), T_flange_tcp=default_tool(),
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    write_marvin_episode(path, ep)
    return {"head_ns": head_ns, "arm_ns": arm_ns, "qpos": qpos, "g_ns": g_ns, "width": width}


def build_world(raw: Path, n_ego: int = 2, umi_lengths=(24, 30), n_marvin: int = 2) -> dict:
    truth = {"egodex": {}, "hifi_umi": {}, "marvin": {}}
    for i in range(n_ego):
        truth["egodex"][f"egodex:part1/pick_place/{i}"] = write_egodex_clip(raw / "egodex/part1/pick_place", i, seed=i)
    s = write_umi_session(raw / "hifi_umi/stain_wiping/s001", umi_lengths)
    for k, e in enumerate(s["episodes"]):
        truth["hifi_umi"][f"hifi_umi:stain_wiping/s001#{k}"] = e
    if KIN_CFG.is_file():
        for i in range(n_marvin):
            name = f"marvin/towel_folding/s001/episode_{i:06d}"
            truth["marvin"][f"marvin:{name[len('marvin/'):]}"] = write_marvin_file(raw / f"{name}.hdf5", seed=i)
    return truth


__all__ = ["KIN_CFG", "build_world", "make_pose", "rotvec_to_matrix"]
