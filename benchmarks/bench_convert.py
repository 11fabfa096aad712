"""Conversion throughput, encode-bound ratio and memory growth -> outputs/bench/convert.json.

Inputs are written by the real format writers (umibridge.formats) at realistic episode lengths:
EgoDex 9 s (its mean clip: 829 h over 338 k episodes, docs/formats/public_sources.md), HiFi-UMI 10 s, Marvin
teleop 20 s; :data:`EPISODES` episodes per source, 224x224 output, three cameras where the source has them.

* ``encode_only_s``: the SAME output frames (loaded and decoded once, before any timing) encoded
  alone with the converter's own encoder options (``EpisodeVideoEncoder(...).options`` = LeRobot's
  streaming settings), the cameras encoding in parallel (one thread each), one episode at a time;
  ``ratio = encode_only_s / convert_s`` (target >= 0.77).
* ``decode_only_s``: loading and decoding the source frames alone (the converter's own reader).
  ``ceiling`` is the ratio a pipeline with ZERO overhead would reach on this machine: encode and
  source decode perfectly spread over its cores, ``encode_only_s / max(encode_only_s, (encode CPU
  + decode CPU) / cores)``. Where the source decode costs as much CPU as the encode (JPEG-XL), the
  target is out of reach of any converter on 2 cores; ``of_ceiling = ratio / ceiling`` is what the
  pipeline itself loses, split into ``extra_cpu_s`` (CPU beyond the encode and decode alone: the
  unit's video decode check, LeRobot's bookkeeping, the assembly) and ``cores_busy`` (CPU / wall).
* The headline ``ratio`` is the converter's defaults (libsvtav1, 1 worker) over the three sources
  together, under the bench contract (benchmarks/timing.py): a round of each arm converts (or
  encodes) every source, >= 2 s, 5 interleaved rounds, the median round ratio; per-source figures
  are medians over the rounds. The conversion encodes the same frames with the same options and
  does more, so a ratio above 1.05 (or an ``of_ceiling`` above 1.05) is impossible and fails.
* The other configurations (each codec: ``libsvtav1``, the converter's and LeRobot's default, and
  ``h264``, the demo's; 1 worker and 2 = this machine's cores) run once, as diagnostics.
* The peers a user would pick instead, on the same episodes and codec (libsvtav1): LeRobot's own
  ``add_frame`` / ``save_episode`` / ``finalize`` path fed by the converter's own loader, once with its
  defaults (frames written as PNG by the image writer, encoded at ``save_episode``) and once with
  ``streaming_encoding=True``, each run once; the faster of the two is then timed against our
  conversion under the contract, and ``peer_ratio`` = its time / ours (above 1: ours is faster). The
  peers do none of the unit checks, manifests or resumability, so they are a lower bound on the work.
* Peak RSS of a conversion of 10 vs 50 HiFi-UMI episodes, each in its own subprocess (target
  growth < 10%).

Sized for about 10 minutes on 2 quiet cores (the contract's rounds are most of it). Marvin at its real
camera size (1280x720, decoded at reduced JPEG scale) is ``bench_jpeg_scale.py``; where the conversion's
CPU beyond the encode and decode goes, and the ``of_ceiling`` it allows, is ``convert_overheads.py``.
"""

from __future__ import annotations

import itertools
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from statistics import median

import numpy as np
from timing import check, compare  # benchmarks/timing.py: the bench contract

from umibridge.robots.marvin.kinematics import packaged_kinematics_config

ROOT = Path(__file__).resolve().parents[1]
KIN_CFG = packaged_kinematics_config()
RES = "224x224"
VCODECS = ("libsvtav1", "h264")  # the converter's default first: it gives the headline ratio
WORKERS = (1, 2)
HEADLINE = ("libsvtav1", 1)  # the converter's defaults: LeRobot's codec, one worker
# 2 episodes per source: a round of the conversion arm is ~13 s and of LeRobot's streaming path ~40 s,
# which keeps the contract's 5 interleaved rounds of both comparisons near 10 minutes on 2 cores.
EPISODES = 2
MAX_RATIO = 1.05  # the conversion encodes the same frames with the same options, and does more
SECONDS = {"egodex": 9.0, "hifi_umi": 10.0, "marvin": 20.0}  # episode lengths (see the module docstring)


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


def write_marvin(folder: Path, n_episodes: int, n_frames: int, hw: tuple[int, int] = (224, 224), image=_image,
                 jpeg_quality: int = 95) -> None:
    """Marvin teleop episodes of three ``hw`` JPEG cameras; ``image(h, w, i, camera)`` draws frame ``i``."""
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
            quality = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality]
            return ImageStream(head, [cv2.imencode(".jpg", image(*hw, i, s), quality)[1].reshape(-1)
                                      for i in range(n_frames)], hw[1], hw[0])

        cams = {c: CameraCalibration(np.eye(3), np.zeros(4), "pinhole" if c == "head" else "fisheye_kb4", np.eye(4))
                for c in ("head", "left_wrist", "right_wrist")}
        write_marvin_episode(folder / f"episode_{e:06d}.hdf5", MarvinEpisode(
            task="fold", task_name="fold", scene="scene00", operator="op00", session="s000", success=True, fps=30.0,
            kinematics_config=KIN_CFG.name, kinematics_config_sha256=sha256_file(KIN_CFG), arms_t=arm, qpos=q,
            grippers_t=arm, width=width, cmd_t=arm, qpos_cmd=q, width_cmd=width,
            images={"head": stream(0), "left_wrist": stream(1), "right_wrist": stream(2)}, cameras=cams,
            T_body_base=np.stack([m["left"], m["right"]]), T_flange_tcp=default_tool()))


def source_options(name: str) -> dict[str, Path]:
    """Options only some converters have (each converter refuses an option it does not know)."""
    return {"kinematics_config": KIN_CFG} if name == "marvin" else {}


def cpu_s() -> float:
    """CPU seconds of this process (every thread) and of its waited-for children (2-worker runs)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def load_frames(name: str, src: Path, vcodec: str) -> tuple[list[dict[str, list[np.ndarray]]], dict[str, float]]:
    """The converter's output frames per episode and camera, through its own loader and decoder.

    Returns:
        The frames, and ``{decode_s, decode_cpu_s, frames}``: wall and CPU seconds (all threads) of
        the load + decode alone.
    """
    from umibridge.converters import make_config
    from umibridge.converters.registry import get_converter

    conv = get_converter(name)
    cfg = make_config(name, src, src.parent / "unused", resolution=RES, vcodec=vcodec, **source_options(name))
    episodes: list[dict[str, list[np.ndarray]]] = []
    fig = dict.fromkeys(("decode_s", "decode_cpu_s", "frames"), 0.0)
    for ref in conv.discover(cfg):
        t0, c0 = time.perf_counter(), cpu_s()
        ep = conv.load(ref, cfg)
        per_cam: dict[str, list[np.ndarray]] = {}
        for imgs in ep.images():
            for k, v in imgs.items():
                per_cam.setdefault(k, []).append(v)
        fig["decode_s"] += time.perf_counter() - t0
        fig["decode_cpu_s"] += cpu_s() - c0
        fig["frames"] += ep.n_frames
        episodes.append(per_cam)
    return episodes, fig


def encode_frames(name: str, src: Path, episodes: list[dict[str, list[np.ndarray]]], out: Path, vcodec: str
                  ) -> dict[str, float]:
    """Encode decoded frames with the converter's own encoder options, one episode at a time.

    Returns:
        ``{encode_s, encode_cpu_s, frames}``: wall and CPU seconds (all threads) of the encode.
    """
    import av

    from umibridge.converters import make_config
    from umibridge.converters.writer import EpisodeVideoEncoder
    from umibridge.lerobot_compat import rgb_encoder_config

    av.logging.set_level(av.logging.WARNING)
    cfg = make_config(name, src, out, resolution=RES, vcodec=vcodec, **source_options(name))
    options = EpisodeVideoEncoder(cfg.fps, rgb_encoder_config(vcodec), cfg.encoder_threads).options
    fig = dict.fromkeys(("encode_s", "encode_cpu_s", "frames"), 0.0)
    out.mkdir(parents=True, exist_ok=True)
    errors: list[BaseException] = []
    for i, per_cam in enumerate(episodes):

        def encode(key: str, imgs: list[np.ndarray], i: int = i) -> None:
            try:
                mp4 = out / f"{i}_{key.replace('/', '_')}.mp4"
                with av.open(str(mp4), "w", options={"movflags": "faststart"}) as c:  # as the writer
                    s = c.add_stream(vcodec, rate=cfg.fps, options=options)
                    s.pix_fmt, s.width, s.height = "yuv420p", imgs[0].shape[1], imgs[0].shape[0]
                    for img in imgs:
                        for p in s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                            c.mux(p)
                    for p in s.encode():
                        c.mux(p)
            except BaseException as e:  # noqa: BLE001 - re-raised below: a failed encode must not look fast
                errors.append(e)

        t0, c0 = time.perf_counter(), cpu_s()
        threads = [threading.Thread(target=encode, args=(k, v)) for k, v in per_cam.items()]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
        if errors:
            raise RuntimeError(f"encode alone failed: {errors[0]!r}") from errors[0]
        fig["encode_s"] += time.perf_counter() - t0
        fig["encode_cpu_s"] += cpu_s() - c0
        fig["frames"] += len(next(iter(per_cam.values())))
    return fig


def lerobot_peer(name: str, src: Path, out: Path, vcodec: str, streaming: bool) -> tuple[int, float]:
    """Convert with LeRobot's own writer path, fed by our loader; returns (frames, wall seconds)."""
    from lerobot.configs.video import RGBEncoderConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from umibridge.converters import make_config
    from umibridge.converters.registry import get_converter

    conv = get_converter(name)
    cfg = make_config(name, src, out, resolution=RES, vcodec=vcodec, **source_options(name))
    t0 = time.perf_counter()
    ds = LeRobotDataset.create(repo_id=f"local/peer_{name}", fps=cfg.fps, features=conv.features(cfg), root=out,
                               robot_type=conv.robot_type, use_videos=True,
                               rgb_encoder=RGBEncoderConfig(vcodec=vcodec), streaming_encoding=streaming)
    frames = 0
    for ref in conv.discover(cfg):
        ep = conv.load(ref, cfg)
        for i, imgs in enumerate(ep.images()):
            ds.add_frame({"task": ep.task, **{k: v[i] for k, v in ep.columns.items()}, **imgs})
        ds.save_episode()
        frames += ep.n_frames
    ds.finalize()
    return frames, time.perf_counter() - t0


def peer_figures(sources: list[str], d: Path, convert_round) -> dict:
    """Both LeRobot peer paths once, then the faster one against our conversion under the contract."""
    attempts = itertools.count()

    def peer_round(streaming: bool) -> tuple[dict[str, float], int]:
        seconds, frames = {}, 0
        for name in sources:
            got, seconds[name] = lerobot_peer(name, d / "raw" / name, d / f"peer-{next(attempts)}" / name,
                                              "libsvtav1", streaming=streaming)
            frames += got
        return seconds, frames

    once = {arm: peer_round(arm == "lerobot_streaming")[0] for arm in ("lerobot_default", "lerobot_streaming")}
    faster = min(once, key=lambda arm: sum(once[arm].values()))
    timed = compare(ours=convert_round, baseline=lambda: peer_round(faster == "lerobot_streaming")[1], calls=1)
    return {"once_s": {arm: {n: round(v, 3) for n, v in once[arm].items()} for arm in once}, "faster": faster,
            "peer_ratio": check(timed["ratio"], why="a positive time ratio"), "contract": timed}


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
    from umibridge import converters
    from umibridge.converters import make_config

    with tempfile.TemporaryDirectory() as d:
        write_umi(Path(d) / "raw/wipe/s000", n_episodes, 40, 64)
        converters.run(make_config("hifi_umi", Path(d) / "raw", Path(d) / "out", resolution="64x64", vcodec="h264"))
    print(json.dumps({"episodes": n_episodes, "peak_rss_kib": peak_rss_kib()}))


def write_inputs(raw: Path) -> list[str]:
    """The raw trees of every source; returns the sources written."""
    from umibridge.formats.umi_zarr import UMI_FPS

    write_umi(raw / "hifi_umi/wipe/s000", EPISODES, int(round(SECONDS["hifi_umi"] * UMI_FPS)), 224)
    write_egodex(raw / "egodex/part1/pick", EPISODES, int(SECONDS["egodex"] * 30))
    write_marvin(raw / "marvin/fold/s000", EPISODES, int(SECONDS["marvin"] * 30))
    return ["hifi_umi", "egodex", "marvin"]


def zero_overhead_s(alone: dict[str, float], cores: int) -> float:
    """Wall time of a converter with zero overhead: the encode alone, or the encode and source decode CPU
    spread perfectly over ``cores``, whichever is longer (``alone``: encode_s, encode_cpu_s, decode_cpu_s)."""
    return max(alone["encode_s"], (alone["encode_cpu_s"] + alone["decode_cpu_s"]) / cores)


def source_figures(frames: int, convert_s: float, convert_cpu_s: float, alone: dict[str, float], cores: int
                   ) -> dict[str, float]:
    """Throughput, ratio and the zero-overhead ceiling of one (source, codec, workers) run.

    ``extra_cpu_s`` (the conversion's CPU beyond the encode and the source decode alone) and
    ``cores_busy`` (its CPU over its wall time) split what the pipeline loses against the ceiling
    into work added and cores left idle.
    """
    ceiling = alone["encode_s"] / zero_overhead_s(alone, cores)
    ratio = alone["encode_s"] / convert_s
    return {"frames": frames, "convert_s": round(convert_s, 3), "frames_per_s": round(frames / convert_s, 1),
            "convert_cpu_s": round(convert_cpu_s, 3), "cores_busy": round(convert_cpu_s / convert_s, 2),
            "extra_cpu_s": round(convert_cpu_s - alone["encode_cpu_s"] - alone["decode_cpu_s"], 3),
            "encode_only_s": round(alone["encode_s"], 3), "encode_cpu_s": round(alone["encode_cpu_s"], 3),
            "decode_only_s": round(alone["decode_s"], 3), "decode_cpu_s": round(alone["decode_cpu_s"], 3),
            "ratio": round(ratio, 3), "ceiling": round(ceiling, 3), "of_ceiling": round(ratio / ceiling, 3)}


def headline_figures(sources: list[str], d: Path, convert, cores: int) -> tuple[dict, dict, object]:
    """The headline run under the contract; returns (run figures, encode-alone figures, its convert round)."""
    frames, decode = {}, {}
    for name in sources:
        frames[name], decode[name] = load_frames(name, d / "raw" / name, HEADLINE[0])
    attempts = itertools.count()
    rounds: dict[str, list[dict]] = {"convert": [], "alone": []}

    def convert_round() -> int:
        got = {name: convert(name, *HEADLINE) for name in sources}
        rounds["convert"].append(got)
        return sum(f for f, _, _ in got.values())

    def alone_round() -> int:
        got = {name: encode_frames(name, d / "raw" / name, frames[name], d / f"alone-{next(attempts)}" / name,
                                   HEADLINE[0])
               for name in sources}
        rounds["alone"].append(got)
        return int(sum(f["frames"] for f in got.values()))

    convert_round()  # warm-up of both arms (allocators, page cache, first-use imports): not timed
    alone_round()
    for kept in rounds.values():
        kept.clear()
    timed = compare(ours=convert_round, baseline=alone_round, calls=1)
    ratio = check(timed["ratio"], high=MAX_RATIO, why="the conversion encodes the same frames and does more")
    run: dict = {"sources": {}, "repeats": timed["repeats"], "contract": timed}
    alone = {}
    for name in sources:
        alone[name] = {**decode[name], **{k: median(r[name][k] for r in rounds["alone"])
                                          for k in ("encode_s", "encode_cpu_s")}}
        frames_n = rounds["convert"][0][name][0]
        assert frames_n == alone[name]["frames"], (frames_n, alone[name]["frames"])
        convert_s = median(r[name][1] for r in rounds["convert"])
        convert_cpu = median(r[name][2] for r in rounds["convert"])
        run["sources"][name] = source_figures(frames_n, convert_s, convert_cpu, alone[name], cores)
    run["ratio"] = round(ratio, 3)
    return run, alone, convert_round


def main() -> None:
    import torch

    from umibridge import converters
    from umibridge.converters import ConvertExecutorConfig, make_config

    torch.set_num_threads(1)
    # one-time import costs (~6 s for LeRobot, ~0.4 s for scipy.spatial on first slerp) are not per-frame work
    import lerobot.datasets.aggregate  # noqa: F401
    import lerobot.datasets.lerobot_dataset  # noqa: F401
    import scipy.spatial.transform  # noqa: F401

    cores = len(os.sched_getaffinity(0))
    result: dict = {"resolution": RES, "episodes_per_source": EPISODES, "episode_seconds": SECONDS, "cores": cores,
                    "headline": {"vcodec": HEADLINE[0], "workers": HEADLINE[1]}, "runs": {}}
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        sources = write_inputs(d / "raw")
        attempts = itertools.count()

        def convert(name: str, vcodec: str, workers: int) -> tuple[int, float, float]:
            out = d / f"out-{next(attempts)}" / name  # a fresh staging folder every time
            t0, c0 = time.perf_counter(), cpu_s()
            fig = converters.run(make_config(name, d / "raw" / name, out, resolution=RES, vcodec=vcodec,
                                             executor=ConvertExecutorConfig(workers=workers),
                                             **source_options(name)))
            return fig["frames"], time.perf_counter() - t0, cpu_s() - c0

        head, alone_head, convert_round = headline_figures(sources, d, convert, cores)
        result["runs"][f"{HEADLINE[0]}/workers={HEADLINE[1]}"] = head
        for vcodec in VCODECS:  # the diagnostics: every other (codec, workers), once
            alone = alone_head if vcodec == HEADLINE[0] else {}
            for name in sources if vcodec != HEADLINE[0] else ():
                frames, decode = load_frames(name, d / "raw" / name, vcodec)
                alone[name] = {**decode, **encode_frames(name, d / "raw" / name, frames, d / f"alone-{vcodec}" / name,
                                                         vcodec)}
            for workers in WORKERS:
                if (vcodec, workers) == HEADLINE:
                    continue
                run: dict = {"sources": {}, "repeats": 1}
                for name in sources:
                    frames, seconds, cpu = convert(name, vcodec, workers)
                    assert frames == alone[name]["frames"], (frames, alone[name]["frames"])
                    run["sources"][name] = source_figures(frames, seconds, cpu, alone[name], cores)
                total = {k: sum(v[k] for v in run["sources"].values()) for k in ("convert_s", "encode_only_s")}
                run["ratio"] = round(total["encode_only_s"] / total["convert_s"], 3)
                result["runs"][f"{vcodec}/workers={workers}"] = run
        result["peers"] = peer_figures(sources, d, convert_round)
    result["ratio"] = head["ratio"]
    result["peer_ratio"] = round(result["peers"]["peer_ratio"], 3)
    zero_overhead = (sum(v["encode_only_s"] for v in head["sources"].values())
                     / sum(v["encode_only_s"] / v["ceiling"] for v in head["sources"].values()))
    result["of_ceiling"] = round(check(head["ratio"] / zero_overhead, high=MAX_RATIO,
                                       why="no pipeline beats its zero-overhead ceiling"), 3)
    result["of_ceiling_target"] = 0.9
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
    for key, run in result["runs"].items():
        per = ", ".join(f"{n} {v['ratio']} (ceiling {v['ceiling']}, {v['extra_cpu_s']:+} CPU-s, "
                        f"{v['cores_busy']} cores busy)" for n, v in run["sources"].items())
        print(f"  {key}: ratio {run['ratio']}: {per}")
    growth = 100 * result["rss_growth_10_to_50"]
    contract = head["contract"]
    print(f"  headline rounds {min(contract['ratios']):.3f}-{max(contract['ratios']):.3f}; peers once (s): "
          f"{json.dumps(result['peers']['once_s'])}; {result['peers']['faster']} time / ours {result['peer_ratio']}")
    print(f"convert: ratio={result['ratio']} (video encoding alone / whole conversion, same frames, "
          f"{HEADLINE[0]}, {HEADLINE[1]} workers; of ceiling {result['of_ceiling']}; LeRobot peer time / ours "
          f"{result['peer_ratio']}; RSS growth 10->50 episodes {growth:.1f}%)")


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--rss-child":
        rss_child(int(sys.argv[2]))
    else:
        main()
