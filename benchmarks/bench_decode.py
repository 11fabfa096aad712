"""The features stage's decode on CPU: PyAV (``features.source.decode_episode``) vs torchcodec.

Writes ``outputs/bench/decode.json``: frames/s of each arm decoding every frame of every episode of a
224x224 h264 LeRobot dataset to RGB uint8, one thread each (the stage runs one decode thread per
episode, beside the model). The arms alternate, ``REPEATS`` times, each with >= 2 s of work; the
record holds min/median/max per arm, the median ratio torchcodec/PyAV, and whether the two decoded
the same pixels. torchcodec needs FFmpeg's shared libraries: without them the record says so.
"""

from __future__ import annotations

import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from umibridge.features.source import DatasetVideos, decode_episode  # noqa: E402
from umibridge.io import atomic_write_json  # noqa: E402

OUT = REPO / "outputs" / "bench"
FPS, EPISODES, FRAMES, REPEATS = 30, 4, 150, 5


def make_dataset(root: Path) -> Path:
    """A 224x224 h264 LeRobot dataset of textured, moving frames (so decoding does real work)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from umibridge.schema import manipulation_features

    ds = LeRobotDataset.create(repo_id="local/bench_decode", fps=FPS, root=root, robot_type="umi", use_videos=True,
                               vcodec="h264", features=manipulation_features(resolution=(224, 224), cameras=("head",)))
    texture = np.random.default_rng(0).integers(0, 256, (448, 448, 3), dtype=np.uint8)
    zeros = {k: np.zeros(n, np.float32) for k, n in (("observation.state", 20), ("observation.ee_pose", 18),
                                                      ("action", 20))}
    for ep in range(EPISODES):
        for i in range(FRAMES):
            y, x = (7 * i + 50 * ep) % 224, (5 * i) % 224
            ds.add_frame({"task": "bench", "observation.images.head": texture[y: y + 224, x: x + 224], **zeros})
        ds.save_episode()
    ds.finalize()
    return root


def pyav_arm(videos: DatasetVideos) -> list[np.ndarray]:
    """Every episode through the stage's own decoder."""
    return [np.concatenate([f for _, f in decode_episode(ep)]) for ep in videos.episodes["head"]]


def torchcodec_arm(videos: DatasetVideos) -> list[np.ndarray]:
    """Every episode through torchcodec: one decoder per mp4, the episode's frames in order."""
    from torchcodec.decoders import VideoDecoder

    decoders: dict[Path, VideoDecoder] = {}
    out = []
    for ep in videos.episodes["head"]:
        if ep.video_path not in decoders:
            decoders[ep.video_path] = VideoDecoder(str(ep.video_path), dimension_order="NHWC", num_ffmpeg_threads=1)
        # by frame index, as LeRobot's torchcodec path does: by time, from_timestamp + i / fps can round
        # to just below a frame's pts and return the frame before it (measured: 2 of 40 frames)
        first = round(ep.from_timestamp * ep.fps)
        indices = (first + ep.kept_frames(1)).tolist()
        out.append(decoders[ep.video_path].get_frames_at(indices=indices).data.numpy())
    return out


def timed(arm, videos: DatasetVideos) -> tuple[float, list[np.ndarray]]:
    """frames/s of one pass (repeated until it has run >= 2 s)."""
    t0, n, frames = time.perf_counter(), 0, []
    while time.perf_counter() - t0 < 2.0:
        frames = arm(videos)
        n += sum(len(f) for f in frames)
    return n / (time.perf_counter() - t0), frames


def main() -> int:  # noqa: D103
    import torch

    torch.set_num_threads(1)
    record: dict = {"frames_per_pass": EPISODES * FRAMES, "resolution": "224x224", "codec": "h264"}
    with tempfile.TemporaryDirectory() as tmp:
        videos = DatasetVideos.open(make_dataset(Path(tmp) / "ds"))
        try:
            torchcodec_arm(videos)
        except Exception as e:  # noqa: BLE001 - no FFmpeg shared libraries: record why, keep the PyAV figure
            record["torchcodec_unavailable"] = f"{type(e).__name__}: {str(e).splitlines()[0][:200]}"
        rates: dict[str, list[float]] = {"pyav": [], "torchcodec": []}
        arms = {"pyav": pyav_arm} | ({} if "torchcodec_unavailable" in record else {"torchcodec": torchcodec_arm})
        decoded = {}
        for _ in range(REPEATS):
            for name, arm in arms.items():
                rate, decoded[name] = timed(arm, videos)
                rates[name].append(rate)
    for name, r in rates.items():
        if r:
            record[name] = {"frames_per_s_min": round(min(r), 1), "frames_per_s_median": round(statistics.median(r), 1),
                            "frames_per_s_max": round(max(r), 1)}
    if "torchcodec" in decoded:
        a, b = np.concatenate(decoded["pyav"]), np.concatenate(decoded["torchcodec"])
        diff = np.abs(a.astype(np.int16) - b.astype(np.int16))
        record["same_pixels"] = bool(a.shape == b.shape and diff.max() == 0)
        record["max_abs_pixel_diff"] = int(diff.max()) if a.shape == b.shape else None
        record["ratio_torchcodec_over_pyav"] = round(statistics.median(rates["torchcodec"])
                                                     / statistics.median(rates["pyav"]), 3)
    OUT.mkdir(parents=True, exist_ok=True)
    atomic_write_json(OUT / "decode.json", record)
    print(json.dumps(record, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
