"""Stage 1 training throughput: fed from the feature cache vs decoding video and encoding online (CPU).

Writes ``outputs/bench/lam_input.json``: ratio = LAM training steps/s fed by the mixture sampler
from the feature cache (memory-mapped fp16 patch grids) / steps/s of the same model, batch and
optimizer step fed the way UniVLA-style LAMs train: ``LeRobotDataset`` items at t and t+Δ for the
three UMI cameras (LeRobot's decode: torchcodec where FFmpeg's libraries load, else pyav; the
JSON names it), then the frozen DINOv2 encoder online. Target >= 10 with the
tiny encoder; the ViT-B/14-sized encoder with the ``paper`` LAM is reported beside it.

Both arms run in this process on the same dataset, model, batch and samples, under the bench
contract (benchmarks/timing.py: >= 2 s of steps per arm, 5 interleaved rounds, min / median / max
steps/s, the median round ratio). Both arms take the same training step; the cache arm reads
memory-mapped features where the other decodes and encodes, so a ratio below 1 is impossible and
fails the run.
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

from umibridge.features.encoder import DinoEncoder  # noqa: E402
from umibridge.features.store import FeatureStore  # noqa: E402
from umibridge.filtering.activity_masks import ActivityMasks  # noqa: E402
from umibridge.lam.config_lam import PRESETS  # noqa: E402
from umibridge.lam.model import LamModelConfig, LatentActionModel, parameter_count  # noqa: E402
from umibridge.lam.sampling import UMI_CAMERAS, MixtureSampler, PoseTable, SamplerConfig  # noqa: E402
from umibridge.lerobot_compat import default_video_backend  # noqa: E402
from umibridge.schema import image_key, manipulation_features  # noqa: E402

OUT = REPO / "outputs" / "bench"
# The reader a LeRobot user gets: torchcodec where FFmpeg's libraries load (LeRobot's own default),
# else PyAV, whose LeRobot path reopens the video for every frame (docs/policy.md: 3 ms per open).
BASELINE_VIDEO_BACKEND = default_video_backend()
FPS, EPISODES, FRAMES, DELTA_S = 10, 2, 20, 1.0
ARMS = [  # (encoder, LAM preset, batch): the demo's tiny encoder, and the paper-size pair
    ("tiny", "cpu-small", 16),
    ("random-vit-b14", "paper", 2),
]


def make_dataset(root: Path) -> Path:
    """A 224x224 h264 UMI dataset (three cameras) with textured, moving frames and a moving end effector."""
    from lerobot.configs.video import RGBEncoderConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset.create(repo_id="local/bench_lam", fps=FPS, root=root, robot_type="umi", use_videos=True,
                               rgb_encoder=RGBEncoderConfig(vcodec="h264"),
                               features=manipulation_features(resolution=(224, 224)))
    rng = np.random.default_rng(0)
    texture = rng.integers(0, 256, (448, 448, 3), dtype=np.uint8)
    for ep in range(EPISODES):
        for i in range(FRAMES):
            pose = np.tile([0.01 * i, 0.0, 0.02 * ep, 1, 0, 0, 0, 1, 0], 2).astype(np.float32)
            state = np.tile([0, 0, 0, 1, 0, 0, 0, 1, 0, 0.05], 2).astype(np.float32)
            frame = {"task": "bench", "observation.ee_pose": pose, "observation.state": state, "action": state}
            for c, cam in enumerate(UMI_CAMERAS):
                y, x = (7 * i + 50 * ep + 31 * c) % 224, (5 * i + 17 * c) % 224
                frame[image_key(cam)] = texture[y : y + 224, x : x + 224]
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    return root


def build_cache(dataset: Path, out: Path, model: str) -> FeatureStore:
    """The real feature stage on the bench dataset (same preset and seed as the online encoder)."""
    from umibridge.features import extract
    from umibridge.features.config_features import FeatureConfig

    extract.run(FeatureConfig(dataset=dataset, out=out, model=model, pool="full", dtype="fp16", progress=False))
    return FeatureStore.open(out)


def build_sampler(store: FeatureStore, dataset: Path, masks: ActivityMasks, tmp: Path, batch: int) -> MixtureSampler:
    return MixtureSampler(store=store, cfg=SamplerConfig(delta_s=DELTA_S, batch_size=batch, weights=(1, 0, 0)),
                          umi_dataset=dataset.name, ego_dataset=None, poses=PoseTable.open(dataset, tmp / "cache"),
                          masks=masks)


def train_step(model, optimizer, features: dict, actions: np.ndarray, mask: np.ndarray) -> None:
    terms = model("umi", features, torch.from_numpy(actions), torch.from_numpy(mask))
    optimizer.zero_grad(set_to_none=True)
    terms["total"].backward()
    optimizer.step()


def from_cache(model, optimizer, sampler: MixtureSampler) -> float:
    """One training step with a batch from the cache; returns the work done (1 step)."""
    b = next(sampler)
    feats = {v: (torch.from_numpy(x), torch.from_numpy(y)) for v, (x, y) in b.features.items()}
    train_step(model, optimizer, feats, b.actions, b.arm_mask)
    return 1.0


def from_video(model, optimizer, sampler: MixtureSampler, ds, encoder: DinoEncoder) -> float:
    """One training step with the same samples decoded from the LeRobot videos and encoded online."""
    step_frames = int(DELTA_S * FPS)
    b = next(sampler)
    _, eps, t = sampler.locate(sampler.umi, b.index)
    starts = [ds.meta.episodes[int(e)]["dataset_from_index"] + int(f) for e, f in zip(eps, t, strict=True)]
    items = [(ds[s], ds[s + step_frames]) for s in starts]
    feats = {}
    with torch.no_grad():
        for cam in UMI_CAMERAS:
            pair = []
            for which in range(2):
                frames = torch.stack([it[which][image_key(cam)] for it in items])
                pix = encoder.preprocess((frames.permute(0, 2, 3, 1) * 255).round().to(torch.uint8))
                pair.append(encoder.encode(pix, "full")[1].float())
            feats[cam] = tuple(pair)
    train_step(model, optimizer, feats, b.actions, b.arm_mask)
    return 1.0


def bench_arm(dataset: Path, masks: ActivityMasks, tmp: Path, encoder_name: str, preset: str, batch: int) -> dict:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    store = build_cache(dataset, tmp / f"features_{encoder_name}", encoder_name)
    encoder = DinoEncoder.load(encoder_name)
    n, _, d = store.index["pooled_shape"]
    p = PRESETS[preset]
    torch.manual_seed(0)
    model = LatentActionModel(LamModelConfig(feature_dim=d, grid=n, token_grid=p["token_grid"], width=p["width"],
                                             latent_dim=p["latent_dim"], idm_layers=p["idm_layers"],
                                             fdm_layers=p["fdm_layers"], heads=p["heads"]))
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4)
    ds = LeRobotDataset("local/bench_lam", root=dataset, video_backend=BASELINE_VIDEO_BACKEND)
    cache_sampler = build_sampler(store, dataset, masks, tmp, batch)
    video_sampler = build_sampler(store, dataset, masks, tmp, batch)
    timed = compare(ours=lambda: from_cache(model, optimizer, cache_sampler),
                    baseline=lambda: from_video(model, optimizer, video_sampler, ds, encoder))
    ratio = check(timed["ratio"], low=1.0, why="both arms take the same step; only the cache arm skips decode + encode")
    return {**timed, "encoder": encoder.identity.encoder_id, "preset": preset, "batch": batch,
            "baseline_video_backend": BASELINE_VIDEO_BACKEND,
            "lam_parameters": parameter_count(model)["total"], "cache_steps_per_s": timed["ours_throughput"],
            "video_steps_per_s": timed["baseline_throughput"], "ratio": ratio}


def write_result(arms: list[dict]) -> dict:
    result = {"ratio": arms[0]["ratio"], "ratio_means": "median over 5 interleaved rounds of cache steps/s over "
              "video+encoder steps/s (benchmarks/timing.py)", "threads": torch.get_num_threads(), "device": "cpu",
              "arms": arms}
    (OUT / "lam_input.json").write_text(json.dumps(result, indent=2) + "\n")
    return result


def main() -> int:
    from umibridge.filtering import activity
    from umibridge.filtering.config_filter import FilterConfig

    OUT.mkdir(parents=True, exist_ok=True)
    # One thread, as the trainer runs cpu-small on CPU: two threads on a busy 2-core box made a cpu-small
    # update 17x slower (7 s against 0.4 s, measured), which would measure the scheduler, not the input.
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        dataset = make_dataset(tmp / "datasets" / "bench_lam")
        activity.run(FilterConfig(datasets=tmp / "datasets", out=tmp / "filter", threshold_m=0.0))
        masks = ActivityMasks(tmp / "filter")
        arms: list[dict] = []
        for arm in ARMS:
            arms.append(bench_arm(dataset, masks, tmp, *arm))
            write_result(arms)  # after each arm: the paper-size arm takes minutes on CPU
            print(f"  {arm[0]} + {arm[1]}: cache {arms[-1]['cache_steps_per_s']['median']:.3g} steps/s, video + "
                  f"encoder {arms[-1]['video_steps_per_s']['median']:.3g} steps/s, ratio {arms[-1]['ratio']:.1f}",
                  flush=True)
    result = write_result(arms)
    paper = arms[1]
    print(f"  paper-size: {paper['encoder']} + {paper['preset']} LAM ({paper['lam_parameters']:,} params), batch "
          f"{paper['batch']}: ratio {paper['ratio']:.1f}")
    print(f"lam_input: ratio={result['ratio']:.1f} (Stage 1 steps/s from the feature cache over steps/s decoding "
          f"LeRobot video + the tiny encoder online, batch {arms[0]['batch']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
