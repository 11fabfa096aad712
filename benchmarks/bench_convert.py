"""Conversion throughput, encode-bound ratio and memory growth -> outputs/bench/convert.json.

* frames/s per source (workers=1, h264, 224x224, fresh staging);
* ratio = time to encode the SAME output frames alone (PyAV, the converter's own encoder options
  ``EpisodeVideoEncoder(...).options`` = LeRobot's streaming settings, one thread per camera as
  the converter runs them) / total conversion time (target >= 0.77);
* decode_only_s = time to load and decode those frames alone (the converter's own reader), so
  ``convert_s - encode_only_s - decode_only_s`` is what the pipeline adds on top;
* long_episode: the same figures for ONE 600-frame (20 s) Marvin episode, outside the headline
  ratio, to show the weight of the per-episode fixed costs on a realistic episode length;
* peak RSS of a conversion of 10 vs 50 HiFi-UMI episodes, each in its own subprocess
  (target growth < 10%).

Inputs are written by the real format writers (umibridge.formats), small enough for 2 cores.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
KIN_CFG = ROOT.parent / "shared" / "marvin" / "ccs_m6.MvKDCfg"
RES = "224x224"
VCODEC = "h264"


def _poses(n: int, t: np.ndarray, seed: int) -> np.ndarray:
    from umibridge.geometry import pos_rotvec_to_pose

    rng = np.random.default_rng(seed)
    a = rng.normal(size=(2, 3)) * 0.05
    return pos_rotvec_to_pose(np.array([0.3, 0.1, 0.2]) + a[0] * np.sin(t[:, None]) + a[1] * t[:, None],
                              np.array([0.1, 0.2, 0.3]) + 0.3 * np.sin(t[:, None] + seed))


def _image(h: int, w: int, i: int, seed: int) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w]
    img = np.stack([(xx * 3 + i * 5 + seed * 30) % 256, (yy * 2 + i * 3) % 256, ((xx + yy) // 2 + i) % 256], -1)
    return img.astype(np.uint8)


def write_umi(folder: Path, n_episodes: int, n_frames: int, size: int, seed: int = 0) -> None:
    from umibridge.formats.umi_zarr import UMI_FPS, UmiZarrWriter, write_umi_meta
    from umibridge.geometry import pose_to_pos_rotvec

    folder.mkdir(parents=True, exist_ok=True)
    with UmiZarrWriter(folder / "dataset.zarr.zip", total_frames=n_episodes * n_frames, image_size=(size, size)) as w:
        for e in range(n_episodes):
            t = np.arange(n_frames) / UMI_FPS
            for i in range(n_frames):
                w.write_frame([_image(size, size, i, c + e) for c in range(3)])
            low = {}
            for k in ("0", "1"):
                p, rv = pose_to_pos_rotvec(_poses(n_frames, t, seed + e * 2 + int(k)))
                low |= {f"robot{k}_eef_pos": p, f"robot{k}_eef_rot_axis_angle": rv,
                        f"robot{k}_gripper_width": 0.05 + 0.01 * np.sin(t),
                        f"robot{k}_demo_start_pose": np.zeros((n_frames, 6)),
                        f"robot{k}_demo_end_pose": np.zeros((n_frames, 6))}
            w.end_episode(low)
    write_umi_meta(folder / "dataset_meta.json", task="wipe the stain", task_name="stain_wiping", scene="scene00",
                   operator="op00", session=folder.name, episodes=[{"episode": e} for e in range(n_episodes)])


def write_egodex(folder: Path, n_clips: int, n_frames: int) -> None:
    from umibridge.formats.egodex import EGODEX_JOINTS, scaled_intrinsic, write_egodex_hdf5, write_egodex_mp4

    folder.mkdir(parents=True, exist_ok=True)
    t = np.arange(n_frames) / 30.0
    for c in range(n_clips):
        tf = {j: _poses(n_frames, t, k + c).astype(np.float32) for k, j in enumerate(["camera", *EGODEX_JOINTS])}
        write_egodex_hdf5(folder / f"{c}.hdf5", tf, scaled_intrinsic(640, 360),
                          {"llm_description": "pick the cup", "task": "pick", "session_name": "op00/scene00/s000"})
        write_egodex_mp4(folder / f"{c}.mp4", (_image(360, 640, i, c) for i in range(n_frames)))


def write_marvin(folder: Path, n_episodes: int, n_frames: int) -> None:
    import cv2

    from umibridge.formats.marvin_teleop import CameraCalibration, ImageStream, MarvinEpisode, write_marvin_episode
    from umibridge.io import sha256_file
    from umibridge.robots.marvin.kinematics import default_mounts, default_tool

    m = default_mounts()
    for e in range(n_episodes):
        head = (np.arange(n_frames) * 1e9 / 30).astype(np.int64)
        arm = (np.arange(int(n_frames / 30 * 200) + 4) * 1e9 / 200).astype(np.int64)
        q = np.concatenate([np.array([10, -30, 5, -60, 10, 20, 0.0]) + 5 * np.sin(arm[:, None] / 1e9)] * 2, 1)
        width = np.stack([40 + 10 * np.sin(arm / 1e9)] * 2, 1)

        def stream(s, head=head):
            return ImageStream(head, [cv2.imencode(".jpg", _image(224, 224, i, s))[1].reshape(-1)
                                      for i in range(n_frames)], 224, 224)

        cams = {c: CameraCalibration(np.eye(3), np.zeros(4), "pinhole" if c == "head" else "fisheye_kb4", np.eye(4))
                for c in ("head", "left_wrist", "right_wrist")}
        write_marvin_episode(folder / f"episode_{e:06d}.hdf5", MarvinEpisode(
            task="fold", task_name="fold", scene="scene00", operator="op00", session="s000", success=True, fps=30.0,
            kinematics_config=KIN_CFG.name, kinematics_config_sha256=sha256_file(KIN_CFG), arms_t=arm, qpos=q,
            grippers_t=arm, width=width, cmd_t=arm, qpos_cmd=q, width_cmd=width,
            images={"head": stream(0), "left_wrist": stream(1), "right_wrist": stream(2)}, cameras=cams,
            T_body_base=np.stack([m["left"], m["right"]]), T_flange_tcp=default_tool()))


def encode_alone(name: str, src: Path, out: Path) -> tuple[float, int, float]:
    """Seconds to encode the converter's own output frames with its own encoder options, frames, and
    seconds to load + decode them."""
    import av

    from umibridge.converters import make_config
    from umibridge.converters.base import get_converter
    from umibridge.converters.writer import EpisodeVideoEncoder

    conv = get_converter(name)
    cfg = make_config(name, src, out, resolution=RES, vcodec=VCODEC, kinematics_config=KIN_CFG)
    options = EpisodeVideoEncoder(cfg.fps, VCODEC, cfg.encoder_threads).options
    total, frames, decode = 0.0, 0, 0.0
    for i, ref in enumerate(conv.discover(cfg)):
        t0 = time.perf_counter()
        ep = conv.load(ref, cfg)
        per_cam: dict[str, list[np.ndarray]] = {}
        for imgs in ep.images():
            for k, v in imgs.items():
                per_cam.setdefault(k, []).append(v)
        decode += time.perf_counter() - t0
        frames += ep.n_frames

        def encode(key: str, imgs: list[np.ndarray], i: int = i) -> None:
            with av.open(str(out.parent / f"enc_{name}_{i}_{key}.mp4"), "w") as c:
                s = c.add_stream(VCODEC, rate=cfg.fps, options=options)
                s.pix_fmt, s.width, s.height = "yuv420p", imgs[0].shape[1], imgs[0].shape[0]
                for img in imgs:
                    for p in s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                        c.mux(p)
                for p in s.encode():
                    c.mux(p)

        t0 = time.perf_counter()
        threads = [threading.Thread(target=encode, args=(k, v)) for k, v in per_cam.items()]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
        total += time.perf_counter() - t0
    return total, frames, decode


def peak_rss_kib() -> int:
    """This process's own peak RSS (``VmHWM``).

    Not ``ru_maxrss``: Linux carries it across ``execve``, so a child forked from this 1.5 GB benchmark
    reported the PARENT's size (1547 MiB for both 10 and 50 episodes, measured).
    """
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1])
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def rss_child(n_episodes: int) -> None:
    """Subprocess body: convert ``n_episodes`` small UMI episodes in-process, print peak RSS (KiB)."""
    from umibridge.converters import convert_source

    with tempfile.TemporaryDirectory() as d:
        write_umi(Path(d) / "raw/wipe/s000", n_episodes, 40, 64)
        convert_source("hifi_umi", Path(d) / "raw", Path(d) / "out", resolution="64x64", vcodec=VCODEC)
    print(json.dumps({"episodes": n_episodes, "peak_rss_kib": peak_rss_kib()}))


def main() -> None:
    import torch

    from umibridge.converters import convert_source

    torch.set_num_threads(1)
    # one-time import costs (~6 s for LeRobot, ~0.4 s for scipy.spatial on first slerp) are not per-frame work
    import lerobot.datasets.aggregate  # noqa: F401
    import lerobot.datasets.lerobot_dataset  # noqa: F401
    import scipy.spatial.transform  # noqa: F401
    result: dict = {"resolution": RES, "vcodec": VCODEC, "workers": 1, "sources": {}}
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        write_umi(d / "raw/hifi_umi/wipe/s000", 4, 120, 224)
        write_egodex(d / "raw/egodex/part1/pick", 4, 60)
        if KIN_CFG.is_file():
            write_marvin(d / "raw/marvin/fold/s000", 3, 60)
            write_marvin(d / "raw/marvin_long/fold/s000", 1, 600)  # context only: one 20 s episode
        enc_total = conv_total = 0.0
        for name in ("hifi_umi", "egodex", "marvin", "marvin_long"):
            src = d / "raw" / name
            if not src.is_dir():
                continue
            source = name.removesuffix("_long")
            t0 = time.perf_counter()
            fig = convert_source(source, src, d / "out" / name, resolution=RES, vcodec=VCODEC,
                                 kinematics_config=KIN_CFG)
            seconds = time.perf_counter() - t0
            enc, frames, dec = encode_alone(source, src, d / "out" / name)
            assert frames == fig["frames"]
            figures = {"frames": frames, "episodes": fig["episodes"], "convert_s": round(seconds, 3),
                       "encode_only_s": round(enc, 3), "decode_only_s": round(dec, 3),
                       "frames_per_s": round(frames / seconds, 2), "ratio": round(enc / seconds, 3)}
            if name == source:
                enc_total, conv_total = enc_total + enc, conv_total + seconds
                result["sources"][name] = figures
            else:  # not in the headline ratio: shows what the per-episode fixed costs weigh on a real-length episode
                result["long_episode"] = {"source": source, **figures}
    result["ratio"] = round(enc_total / conv_total, 3)
    rss = {}
    for n in (10, 50):
        out = subprocess.run([sys.executable, __file__, "--rss-child", str(n)], check=True, capture_output=True,
                             text=True)
        rss[n] = json.loads(out.stdout.strip().splitlines()[-1])["peak_rss_kib"]
    result["peak_rss_mib"] = {str(n): round(v / 1024, 1) for n, v in rss.items()}
    result["rss_growth_10_to_50"] = round(rss[50] / rss[10] - 1.0, 4)
    path = ROOT / "outputs" / "bench" / "convert.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    print(f"convert: ratio={result['ratio']} (video encoding alone / whole conversion, same frames; "
          f"RSS growth 10->50 episodes {100 * result['rss_growth_10_to_50']:.1f}%)")


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--rss-child":
        rss_child(int(sys.argv[2]))
    else:
        main()
