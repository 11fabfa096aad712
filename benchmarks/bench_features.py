"""Feature extraction and cache-read throughput on CPU (ViT-S/14-sized random-weight Dinov2, 224x224).

Writes two files:

* ``outputs/bench/features.json``: ratio = end-to-end frames per CPU second (PyAV decode -> preprocess
  -> model -> shard write, through ``extract_shard``) / model-only frames per CPU second (preprocess +
  model on pre-decoded uint8 tensors, same batch size), torch on one thread. Target >= 0.9: decoding
  and writing cost at most ~10 % of the model. ``wall_ratio`` is the same per wall second: with a
  core to spare, how much of that cost the engine's threads hide.
* ``outputs/bench/feature_reads.json``: ratio = random (t, t+Δ) pair samples/s from the cache
  (``FeatureStore.sample_pairs``, full patch grids, fp16) / the same pairs from the LeRobot dataset
  (``LeRobotDataset`` decode of both frames, torchcodec where FFmpeg's libraries load, else pyav,
  + the encoder). Target >= 10. Also GB/s read.

Both arms of each ratio run in this process on the same model, data and batch size: >= 2 s of work
per arm, 5 interleaved rounds (11 for the features ratio), the median round ratio (benchmarks/timing.py).
End to end runs the model on the same frames plus the decode and the write, so a features ratio above
1.05 (beyond the measurement's noise, below) is impossible and fails the bench.

Why the features ratio is timed in small, alternating calls: with one whole-dataset call per arm per
round (48 frames, 5.7-18 s a call on a shared 2-core box at load 2 to 7), whatever else ran on the box
during one arm's call did not run during the other's; the per-round ratios spread from 0.53 to 1.50 and
a median came out at an impossible 1.196, which stopped `make bench`. Each call is now one episode (16
frames, 2 batches: the decode of the second still overlaps the model on the first), and each round
alternates the arms SLICES times in ABBA order, so both see the same load (with 24-frame episodes the
rounds spread from 0.66 to 1.04, median 0.986, but took 19-64 s per arm at that load: 9 min in all).
That was not enough: per wall second, with torch on 2 threads on the 2 shared cores, the rounds still
spread from 0.93 to 1.056 (median 1.002, two rounds at the bound), and per CPU second from 0.93 to
1.08: a torch thread waits, spinning, for its preempted sibling. On one torch thread nothing spins, and
the CPU seconds of this process are the work of both arms whatever else shares the cores, so the ratio
is per CPU second (as bench_policy_overhead's; the other benches run torch on one thread too), where
end to end cannot beat the model alone. Pinning the arms to one core would add nothing: they already
share one process, affinity mask and thread pool, and CPU seconds do not count the time others take.
Even so, on that box (a 2-vCPU KVM guest) one call's CPU seconds jump by up to 13 % now and then (5
rounds of 4 slices: rounds 0.99 to 1.16, median 1.036), while the true cost of end to end over the model
is ~2 % (measured: 16 frames decoded in 37-80 ms and written in 2 ms beside 3.0-3.4 s of the model).
Hence many short rounds (each baseline, ours, ours, baseline) and their median, which a burst in one
round does not move; and still (11 rounds: 0.94 to 1.14, median 1.014, its standard error 0.033) a
median can pass 1.05 by noise alone, so only a median above 1.05 by more than NOISE_Z standard errors
of the median (from the rounds' spread, ``ratio_standard_error``) is impossible: 1.08 to 1.14 on that
box, ~1.06 where the rounds agree to within 1 %. A real fault (end to end skipping frames, timing the
wrong thing) lands far above it.
"""

from __future__ import annotations

import itertools
import json
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from timing import check, compare, median_standard_error  # noqa: E402  (benchmarks/timing.py: the bench contract)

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
FPS, EPISODES, FRAMES, BATCH, DELTA_S = 10, 4, 16, 8, 1.0  # a call of an arm: one episode, 2 batches
BASELINE_PAIRS, CACHE_BATCH = 4, 64
MAX_END_TO_END_RATIO = 1.05  # end to end does the model-only work and more; 5 % for timer noise
SLICES = 2  # alternations of the two feature arms per round (a call: one episode)
FEATURE_REPEATS = 11  # rounds of the features comparison: its median ignores up to 5 burst-hit rounds
FEATURE_THREADS = 1  # torch threads of the features comparison (see the module docstring)
NOISE_Z = 2.0  # standard errors of the median above MAX_END_TO_END_RATIO before a ratio is impossible


def make_dataset(root: Path) -> Path:
    """A 224x224 h264 LeRobot dataset with textured, moving frames (so decoding does real work)."""
    from lerobot.configs.video import RGBEncoderConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from umibridge.schema import manipulation_features

    ds = LeRobotDataset.create(
        repo_id="local/bench",
        fps=FPS,
        root=root,
        robot_type="umi",
        use_videos=True,
        rgb_encoder=RGBEncoderConfig(vcodec="h264"),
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


def end_to_end(encoder: DinoEncoder, episode, out: Path) -> tuple[float, dict]:
    """One episode's shard through the stage's engine: decode -> preprocess -> model -> shard write."""
    i = episode.episode_index
    key = ShardKey("bench", "-", "head", (i, i), encoder.identity.encoder_id, "-", "-", "fp16")
    _, times = extract_shard(
        encoder,
        [episode],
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
        episodes = videos.episodes["head"]
        decoded = [np.concatenate([f for _, f in decode_episode(ep, chunk=BATCH)]) for ep in episodes]
        frames = np.concatenate(decoded)
        e2e_calls, model_calls = itertools.count(), itertools.count()  # each arm cycles through the episodes
        stages: dict = {}

        def e2e() -> float:
            nonlocal stages
            n = next(e2e_calls)
            out = tmp / "e2e"
            shutil.rmtree(out, ignore_errors=True)  # the previous call's shard (5 MB): < 1 ms of this arm
            _, stages = end_to_end(encoder, episodes[n % len(episodes)], out)
            return len(decoded[n % len(episodes)])

        def model() -> float:
            ep_frames = decoded[next(model_calls) % len(episodes)]
            model_only(encoder, ep_frames)
            return len(ep_frames)

        threads = torch.get_num_threads()
        torch.set_num_threads(FEATURE_THREADS)
        try:
            timed = compare(ours=e2e, baseline=model, repeats=FEATURE_REPEATS, slices=SLICES, clock="cpu")
        finally:
            torch.set_num_threads(threads)  # the cache-read comparison below runs as before
        se = median_standard_error(timed["ratios"])
        impossible_above = MAX_END_TO_END_RATIO + NOISE_Z * se
        ratio = check(timed["ratio"], high=impossible_above,
                      why=f"per CPU second, end to end does the model-only work and more ({MAX_END_TO_END_RATIO} + "
                          f"{NOISE_Z} x the median's standard error {se:.3f})")
        features = {
            **timed,
            "ratio": ratio,
            "ratio_standard_error": se,
            "impossible_above": impossible_above,
            "end_to_end_frames_per_s": timed["ours_throughput"]["median"],
            "model_only_frames_per_s": timed["baseline_throughput"]["median"],
            "stages_last_end_to_end": stages,
            "model": encoder.identity.encoder_id,
            "image_size": 224,
            "batch_size": BATCH,
            "frames": len(frames),
            "frames_per_call": [len(d) for d in decoded],
            "pool": "full",
            "dtype": "fp16",
            "torch_threads": FEATURE_THREADS,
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
    print(f"features: ratio={ratio:.3f} (end-to-end frames per CPU second over model-only frames per CPU second, "
          f"1 torch thread, {features['model']}; per wall second {timed['wall_ratio']:.3f})")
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
