"""Reading Stage 2 training samples: from the frame store (``train-policy --frame_store``) vs decoding the videos.

Writes ``outputs/bench/frame_store.json``: samples/s of :class:`~umibridge.policy.data.Stage2Dataset`
reading random samples of a 3-camera 224x224 h264 LeRobot robot dataset with the tiny SmolVLA's
50-step action chunk, one thread each. The baseline decodes each sample's three frames (LeRobot's
reader, torchcodec where it loads); ours reads them from the store at the policy's 64 px. Both
arms assemble the same LeRobot item otherwise (Arrow rows, the action chunk and its padding, the
task), so the ratio is what decoding costs against a memory-mapped read. The bench contract
(benchmarks/timing.py): >= 2 s per arm and round, 5 interleaved rounds, min / median / max, the
median ratio, which must lie in ``PLAUSIBLE_RATIO``; the record also says whether every checked
frame is the policy's resize of the decoded one, to the bit. The store's one-time build is timed
beside it (frames/s).
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from timing import check, compare  # noqa: E402  (benchmarks/timing.py: the bench contract)

from umibridge.io import atomic_write_json  # noqa: E402

OUT = REPO / "outputs" / "bench"
FPS, EPISODES, FRAMES, BATCH = 30, 4, 150, 16
CAMERAS = ("head", "left_wrist", "right_wrist")
CHUNK = list(range(50))  # the tiny SmolVLA's action chunk (chunk_size 50)
# Ours still gathers the Arrow rows and the action chunk; the baseline decodes 3 frames per sample on top of that.
# Slower than decoding means the store decoded too; over 200x would mean an arm skipped the item.
PLAUSIBLE_RATIO = (1.0, 200.0)


def make_dataset(root: Path) -> Path:
    """A 3-camera 224x224 h264 robot dataset of textured, moving frames (so decoding does real work)."""
    from lerobot.configs.video import RGBEncoderConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from umibridge.schema import image_key, manipulation_features

    ds = LeRobotDataset.create(repo_id="local/marvin", fps=FPS, root=root / "marvin", robot_type="marvin",
                               use_videos=True, rgb_encoder=RGBEncoderConfig(vcodec="h264"),
                               features=manipulation_features(resolution=(224, 224), cameras=CAMERAS))
    rng = np.random.default_rng(0)
    textures = [rng.integers(0, 256, (448, 448, 3), dtype=np.uint8) for _ in CAMERAS]
    for ep in range(EPISODES):
        for i in range(FRAMES):
            y, x = (7 * i + 50 * ep) % 224, (5 * i) % 224
            row = {k: rng.normal(size=n).astype(np.float32) for k, n in (("observation.state", 20),
                                                                        ("observation.ee_pose", 18), ("action", 20))}
            ds.add_frame({"task": "bench", **row,
                          **{image_key(c): t[y: y + 224, x: x + 224] for c, t in zip(CAMERAS, textures, strict=True)}})
        ds.save_episode()
    ds.finalize()
    return root


def main() -> int:  # noqa: D103
    import torch

    from umibridge.policy.data import MixtureConfig, Stage2Dataset
    from umibridge.policy.frame_store import PolicyImageResize

    torch.set_num_threads(1)
    resize = PolicyImageResize("smolvla", 64, 64)
    with tempfile.TemporaryDirectory() as tmp:
        datasets = make_dataset(Path(tmp) / "datasets")
        mixture = MixtureConfig(datasets=datasets, umi_weight=0.0)
        decoded = Stage2Dataset(mixture, action_delta_indices=CHUNK)
        t0 = time.perf_counter()
        stored = Stage2Dataset(mixture, action_delta_indices=CHUNK, frame_store=Path(tmp) / "frames",
                               image_resize=resize)
        build_s = time.perf_counter() - t0
        rng = np.random.default_rng(0)
        cameras = decoded.datasets["robot"].meta.video_keys
        same = all(torch.equal(resize(decoded[i][c][None])[0], stored[i][c])
                   for i in rng.integers(0, len(decoded), 8).tolist() for c in cameras)

        def batches(dataset):
            def one_batch() -> int:
                for i in rng.integers(0, len(dataset), BATCH).tolist():
                    dataset[i]
                return BATCH
            return one_batch

        timed = compare(ours=batches(stored), baseline=batches(decoded))
    record = {**timed, "ratio": check(timed["ratio"], *PLAUSIBLE_RATIO, why="the same item, less decoding"),
              "ratio_means": "median over 5 interleaved rounds of samples/s from the store over samples/s decoding",
              "decode_samples_per_s": timed["baseline_throughput"], "store_samples_per_s": timed["ours_throughput"],
              "same_frames": same, "frames": EPISODES * FRAMES, "cameras": len(cameras), "resolution": "224x224 h264",
              "policy_size": f"{resize.height}x{resize.width}", "build_seconds": round(build_s, 2),
              "build_frames_per_s": round(EPISODES * FRAMES * len(cameras) / build_s, 1)}
    OUT.mkdir(parents=True, exist_ok=True)
    atomic_write_json(OUT / "frame_store.json", record)
    print(f"  decoding {record['decode_samples_per_s']['median']:.1f} samples/s, store "
          f"{record['store_samples_per_s']['median']:.1f} samples/s, same frames {same}; build "
          f"{record['build_frames_per_s']:.0f} frames/s")
    print(f"frame_store: ratio={record['ratio']:.3f} (samples/s from the frame store over decoding, 3 cameras "
          "224x224 h264 -> 64 px, one thread)")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
