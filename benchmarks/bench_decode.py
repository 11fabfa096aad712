"""The features stage's decode on CPU: PyAV (``features.source.decode_episode``) vs torchcodec.

Writes ``outputs/bench/decode.json``: frames/s of each arm decoding every frame of every episode of a
224x224 h264 LeRobot dataset to RGB uint8, one thread each (the stage runs one decode thread per
episode, beside the model). The bench contract (benchmarks/timing.py): >= 2 s of work per arm, 5
interleaved rounds, min / median / max frames/s per arm and the median round ratio torchcodec / PyAV;
the record also says whether the two decoded the same pixels. Both arms run FFmpeg's own h264
decoder on one thread and only the wrapper around it differs, so a ratio outside
``PLAUSIBLE_RATIO`` means one arm skipped or repeated work and fails the bench. torchcodec needs
FFmpeg's shared libraries: without them the record says so and holds PyAV's frames/s alone.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from timing import check, compare, measure  # noqa: E402  (benchmarks/timing.py: the bench contract)

from umibridge.features.source import DatasetVideos, decode_episode  # noqa: E402
from umibridge.io import atomic_write_json  # noqa: E402

OUT = REPO / "outputs" / "bench"
FPS, EPISODES, FRAMES = 30, 4, 150
PLAUSIBLE_RATIO = (0.25, 4.0)  # same decoder, same thread count: the wrappers differ by far less than 4x


def make_dataset(root: Path) -> Path:
    """A 224x224 h264 LeRobot dataset of textured, moving frames (so decoding does real work)."""
    from lerobot.configs.video import RGBEncoderConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from umibridge.schema import manipulation_features

    ds = LeRobotDataset.create(repo_id="local/bench_decode", fps=FPS, root=root, robot_type="umi", use_videos=True,
                               rgb_encoder=RGBEncoderConfig(vcodec="h264"),
                               features=manipulation_features(resolution=(224, 224), cameras=("head",)))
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


def main() -> int:  # noqa: D103
    import torch

    torch.set_num_threads(1)
    record: dict = {"frames_per_pass": EPISODES * FRAMES, "resolution": "224x224", "codec": "h264"}
    with tempfile.TemporaryDirectory() as tmp:
        videos = DatasetVideos.open(make_dataset(Path(tmp) / "ds"))
        decoded = {"pyav": pyav_arm(videos)}
        try:
            decoded["torchcodec"] = torchcodec_arm(videos)
        except Exception as e:  # noqa: BLE001 - no FFmpeg shared libraries: record why, keep the PyAV figure
            record["torchcodec_unavailable"] = f"{type(e).__name__}: {str(e).splitlines()[0][:200]}"

        def frames_of(arm):
            return lambda: sum(len(f) for f in arm(videos))

        if "torchcodec" in decoded:
            timed = compare(ours=frames_of(torchcodec_arm), baseline=frames_of(pyav_arm))
            record |= {**timed, "ratio": check(timed["ratio"], *PLAUSIBLE_RATIO, why="same decoder, one thread each"),
                       "ratio_means": "median over 5 interleaved rounds of torchcodec frames/s over PyAV frames/s",
                       "pyav_frames_per_s": timed["baseline_throughput"],
                       "torchcodec_frames_per_s": timed["ours_throughput"]}
        else:
            record["pyav_frames_per_s"] = measure(frames_of(pyav_arm))["throughput"]
    if "torchcodec" in decoded:
        a, b = np.concatenate(decoded["pyav"]), np.concatenate(decoded["torchcodec"])
        diff = np.abs(a.astype(np.int16) - b.astype(np.int16)) if a.shape == b.shape else None
        record["same_pixels"] = bool(diff is not None and diff.max() == 0)
        record["max_abs_pixel_diff"] = None if diff is None else int(diff.max())
    OUT.mkdir(parents=True, exist_ok=True)
    atomic_write_json(OUT / "decode.json", record)
    if "ratio" in record:
        print(f"  PyAV {record['pyav_frames_per_s']['median']:.1f} frames/s, torchcodec "
              f"{record['torchcodec_frames_per_s']['median']:.1f} frames/s, same pixels {record['same_pixels']}")
        print(f"decode: ratio={record['ratio']:.3f} (torchcodec frames/s over PyAV frames/s, 224x224 h264, one thread)")
    else:
        print(f"decode: ratio=n/a (torchcodec unavailable: {record['torchcodec_unavailable']}; PyAV "
              f"{record['pyav_frames_per_s']['median']:.1f} frames/s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
