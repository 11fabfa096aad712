"""Feature extraction and cache-read throughput on CPU (ViT-S/14-sized random-weight Dinov2, 224x224).

Writes two files:

* ``outputs/bench/features.json``: ratio = end-to-end frames/s (PyAV decode -> preprocess -> model ->
  shard write, through ``extract_shard``) / model-only frames/s (preprocess + model on pre-decoded
  uint8 tensors, same batch size). Target >= 0.9: decoding and writing hide behind the model.
* ``outputs/bench/feature_reads.json``: ratio = random (t, t+Δ) pair samples/s from the cache
  (``FeatureStore.sample_pairs``, full patch grids, fp16) / the same pairs from the LeRobot dataset
  (``LeRobotDataset`` decode of both frames, torchcodec where FFmpeg's libraries load, else pyav,
  + the encoder). Target >= 10. Also GB/s read.

Both arms of each ratio run in this process on the same model, data and batch size: >= 2 s of work
per arm, 5 interleaved rounds, the median round ratio (benchmarks/timing.py). End to end runs the model
on the same frames plus the decode and the write, so a ratio above 1.05 is impossible and fails the bench.
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from timing import check, compare  # noqa: E402  (benchmarks/timing.py: the bench contract)

from umibridge.features.cache import ShardKey  # noqa: E402
from umibridge.features.encoder import DinoEncoder  # noqa: E402
from umibridge.features.engine import extract_shard  # noqa: E402
from umibridge.features.source import DatasetVideos, decode_episode  # noqa: E402
from umibridge.features.store import FeatureStore  # noqa: E402
from umibridge.lerobot_compat import default_video_backend  # noqa: E402

OUT = REPO / "outputs" / "bench"
# The reader a LeRobot user gets: torchcodec where FFmpeg's libraries load (LeRobot's own default),
# else PyAV, whose LeRobot path reopens the video for every frame (docs/policy.md: 3 ms per open).
BASELINE_VIDEO_BACKEND = default_video_backend()
FPS, EPISODES, FRAMES, BATCH, DELTA_S = 10, 2, 24, 8, 1.0
BASELINE_PAIRS, CACHE_BATCH = 4, 64
MAX_END_TO_END_RATIO = 1.05  # end to end does the model-only work and more; 5 % for timer noise


def make_dataset(root: Path) -> Path:
    """A 224x224 h264 LeRobot dataset with textured, moving frames (so decoding does real work)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from umibridge.schema import manipulation_features

    ds = LeRobotDataset.create(
        repo_id="local/bench",
        fps=FPS,
        root=root,
        robot_type="umi",
        use_videos=True,
        vcodec="h264",
        features=manipulation_features(resolution=(224, 224), cameras=("head",)),
    )
    rng = np.random.default_rng(0)
    texture = rng.integers(0, 256, (448, 448, 3), dtype=np.uint8)
    zeros = {
        k: np.zeros(n, np.float32) for k, n in (("observation.state", 20), ("observation.ee_pose", 18), ("action", 20))
    }
    for ep in range(EPISODES):
        for i in range(FRAMES):
            y, x = (7 * i + 50 * ep) % 224, (5 * i) % 224
            ds.add_frame({"task": "bench", "observation.images.head": texture[y : y + 224, x : x + 224], **zeros})
        ds.save_episode()
    ds.finalize()
    return root


def model_only(encoder: DinoEncoder, frames: np.ndarray) -> None:
    """Preprocess + model + fp16 cast on pre-decoded uint8 frames."""
    for s in range(0, len(frames), BATCH):
        cls_tok, grid = encoder.encode(encoder.preprocess(torch.from_numpy(frames[s : s + BATCH])), "full")
        cls_tok.half().numpy(), grid.half().numpy()


def end_to_end(encoder: DinoEncoder, videos: DatasetVideos, out: Path) -> tuple[float, dict]:
    key = ShardKey("bench", "-", "head", (0, EPISODES - 1), encoder.identity.encoder_id, "-", "-", "fp16")
    _, times = extract_shard(
        encoder,
        videos.episodes["head"],
        out / "shard.safetensors",
        key,
        pool="full",
        dtype="fp16",
        batch_size=BATCH,
        decode_workers=1,
        queue_batches=2,
    )
    return times.frames / times.wall, times.figures()


def write_store(videos: DatasetVideos, out: Path) -> Path:
    """A real cache of the bench dataset through the stage (same preset and seed, so the same weights)."""
    from umibridge.features import extract
    from umibridge.features.config_features import FeatureConfig

    extract.run(
        FeatureConfig(
            dataset=videos.root,
            out=out,
            model="random-vit-s14",
            pool="full",
            dtype="fp16",
            batch_size=BATCH,
            decode_workers=1,
            progress=False,
        )
    )
    return out


def main() -> int:
    torch.manual_seed(0)
    OUT.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        videos = DatasetVideos.open(make_dataset(tmp / "bench"))
        encoder = DinoEncoder.load("random-vit-s14")
        frames = np.concatenate([f for ep in videos.episodes["head"] for _, f in decode_episode(ep, chunk=BATCH)])
        rounds = iter(range(10**6))
        stages: dict = {}

        def e2e() -> float:
            nonlocal stages
            _, stages = end_to_end(encoder, videos, tmp / f"e2e{next(rounds)}")
            return len(frames)

        timed = compare(ours=e2e, baseline=lambda: (model_only(encoder, frames), len(frames))[1])
        ratio = check(timed["ratio"], high=MAX_END_TO_END_RATIO, why="end to end includes the model-only work")
        features = {
            **timed,
            "ratio": ratio,
            "end_to_end_frames_per_s": timed["ours_throughput"]["median"],
            "model_only_frames_per_s": timed["baseline_throughput"]["median"],
            "stages_last_end_to_end": stages,
            "model": encoder.identity.encoder_id,
            "image_size": 224,
            "batch_size": BATCH,
            "frames": len(frames),
            "pool": "full",
            "dtype": "fp16",
            "torch_threads": torch.get_num_threads(),
            "device": "cpu",
        }

        store = FeatureStore.open(write_store(videos, tmp / "store"))
        rng = np.random.default_rng(0)
        sample_bytes = 0

        def cache_batch() -> float:
            nonlocal sample_bytes
            batch = store.sample_pairs(CACHE_BATCH, DELTA_S, kind="pooled", rng=rng)
            np.add(batch.first, batch.second, dtype=np.float32)  # touch every byte, as a trainer would
            sample_bytes = batch.first[0].nbytes * 2
            return CACHE_BATCH

        probe = store.sample_pairs(BASELINE_PAIRS, DELTA_S, kind="pooled", rng=np.random.default_rng(1))
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        ds = LeRobotDataset("local/bench", root=videos.root, video_backend=BASELINE_VIDEO_BACKEND)
        read_timed = compare(ours=cache_batch,
                             baseline=lambda: lerobot_pairs(ds, encoder, probe.episode_index, probe.frame_index))
        best_cache = read_timed["ours_throughput"]["median"]
        reads = {
            **read_timed,
            "ratio": check(read_timed["ratio"], low=1.0, why="the cache read is a subset of the baseline's work"),
            "cache_pairs_per_s": best_cache,
            "lerobot_decode_encode_pairs_per_s": read_timed["baseline_throughput"]["median"],
            "cache_gb_per_s": best_cache * sample_bytes / 1e9,
            "bytes_per_pair": sample_bytes,
            "delta_s": DELTA_S,
            "kind": "pooled (full 16x16 grid)",
            "dtype": "fp16",
            "cache_batch": CACHE_BATCH,
            "baseline_pairs": BASELINE_PAIRS,
            "note": "cache read from the warm page cache (a freshly written shard)",
            "baseline_video_backend": BASELINE_VIDEO_BACKEND,
        }
    (OUT / "feature_reads.json").write_text(json.dumps(reads, indent=2) + "\n")
    (OUT / "features.json").write_text(json.dumps(features, indent=2) + "\n")
    print(
        f"feature_reads: ratio={reads['ratio']:.1f} (cache (t, t+Δ) pairs/s over LeRobot decode + encoder pairs/s; "
        f"{reads['cache_gb_per_s']:.2f} GB/s)"
    )
    print(f"features: ratio={ratio:.3f} (end-to-end frames/s over model-only frames/s, {encoder.identity.encoder_id})")
    return 0


def lerobot_pairs(ds, encoder: DinoEncoder, episodes: np.ndarray, frames: np.ndarray) -> int:
    """The usual way: LeRobotDataset items at t and t+Δ (its video decode), then the encoder; returns the pairs."""
    step = int(DELTA_S * FPS)
    for ep, t in zip(episodes, frames, strict=True):
        start = ds.meta.episodes[int(ep)]["dataset_from_index"]
        pair = torch.stack(
            [ds[start + int(t)]["observation.images.head"], ds[start + int(t) + step]["observation.images.head"]]
        )
        encoder.encode(encoder.preprocess((pair.permute(0, 2, 3, 1) * 255).round().to(torch.uint8)), "full")
    return len(episodes)


if __name__ == "__main__":
    sys.exit(main())
