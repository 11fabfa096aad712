"""The ``features`` stage: plan shards, run them as datatrove tasks, write ``feature_store.json`` last.

Resumable by content: every planned shard has an explicit :class:`~umibridge.features.cache.ShardKey`;
a shard whose manifest carries the same key digest and whose bytes still match its sha256 is
skipped, anything else (missing, stale, truncated, corrupted) is recomputed, and only those shards
become datatrove tasks. The datatrove ``logging_dir`` is named after that exact task list, so its
rank-keyed completion markers can never be reused for a different set of shards
(docs/engineering.md, "Executors").
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from umibridge.cards import load_template, render_template
from umibridge.executors import make_executor
from umibridge.features.cache import (
    CODE_VERSION,
    SHARD_FORMAT_VERSION,
    STORE_FORMAT,
    STORE_INDEX,
    ShardKey,
    episodes_content_hash,
    manifest_path,
    shard_stem,
    valid_manifest,
)
from umibridge.features.config_features import FeatureConfig
from umibridge.features.encoder import DinoEncoder, parse_pool
from umibridge.features.engine import StageTimes, extract_shard
from umibridge.features.source import DatasetVideos, EpisodeVideo
from umibridge.io import (
    atomic_write_json,
    atomic_write_text,
    config_hash,
    dataset_folders,
    read_json,
    remove_orphan_partials,
)

_ENCODERS: dict[tuple, DinoEncoder] = {}  # one model per process, shared by the shards it runs


@dataclass(frozen=True)
class ShardPlan:
    """One shard to produce: a (dataset, camera, episode range) and its key."""

    dataset_root: str
    dataset: str
    camera: str
    episodes: tuple[EpisodeVideo, ...]  # where the frames live, so a worker never re-reads the episodes index
    stride: int
    dataset_fps: float
    rel_path: str
    key: ShardKey


def get_encoder(cfg: FeatureConfig, device: str | None = None) -> DinoEncoder:
    """The process's encoder for ``cfg`` (built once, then reused by every shard of the process)."""
    device = device or cfg.resolved_device()
    spec = (cfg.model, cfg.seed, cfg.preprocessing(), device, cfg.resolved_precision(), cfg.offline, cfg.hf_cache_dir)
    if spec not in _ENCODERS:
        _ENCODERS[spec] = DinoEncoder.load(
            cfg.model,
            preprocessing=cfg.preprocessing(),
            device=device,
            precision=cfg.resolved_precision(),
            seed=cfg.seed,
            offline=cfg.offline,
            cache_dir=cfg.hf_cache_dir,
        )
    return _ENCODERS[spec]


def dataset_roots(cfg: FeatureConfig) -> list[Path]:
    """``--dataset`` plus every LeRobot dataset folder directly under ``--datasets``, sorted by name."""
    roots = [Path(cfg.dataset)] if cfg.dataset is not None else []
    if cfg.datasets is not None:
        roots += dataset_folders(cfg.datasets)
    return roots


def plan_shards(cfg: FeatureConfig, encoder: DinoEncoder) -> list[ShardPlan]:
    """Every shard the config asks for, with its key (cheap: demuxes, never decodes, memoised)."""
    ident = encoder.identity
    parse_pool(cfg.pool, ident.grid)  # fail before any work if the pool does not fit this model's grid
    plans = []
    for root in dataset_roots(cfg):
        videos = DatasetVideos.open(root)
        stride = videos.stride(cfg.keep_fps)
        chash = config_hash({**cfg.output_hash_fields(), "stride": stride})
        cameras = [c for c in videos.cameras if cfg.cameras is None or c in cfg.cameras]
        for cam in cameras:
            hashes = videos.episode_hashes(cam, memo_path=Path(cfg.out) / ".hashes" / f"{videos.name}.{cam}.json")
            eps = videos.episodes[cam]
            for i in range(0, len(eps), cfg.episodes_per_shard):
                group = eps[i : i + cfg.episodes_per_shard]
                content = episodes_content_hash([hashes[e.episode_index] for e in group])
                first, last = group[0].episode_index, group[-1].episode_index
                key = ShardKey(
                    dataset=videos.name,
                    dataset_hash=content,
                    camera=cam,
                    episodes=(first, last),
                    encoder_id=ident.encoder_id,
                    weights_sha256=ident.weights_sha256,
                    config_hash=chash,
                    dtype=cfg.dtype,
                )
                plans.append(
                    ShardPlan(
                        dataset_root=str(root),
                        dataset=videos.name,
                        camera=cam,
                        episodes=tuple(group),
                        stride=stride,
                        dataset_fps=videos.fps,
                        rel_path=f"{videos.name}/{cam}/{shard_stem(first, last)}.safetensors",
                        key=key,
                    )
                )
    return plans


def run_shard(cfg: FeatureConfig, plan: ShardPlan) -> dict[str, Any]:
    """Compute one shard unless it is already valid; returns its manifest."""
    path = Path(cfg.out) / plan.rel_path
    manifest = valid_manifest(path, plan.key)
    if manifest is not None:
        return manifest
    manifest, times = extract_shard(
        get_encoder(cfg),
        list(plan.episodes),
        path,
        plan.key,
        pool=cfg.pool,
        dtype=cfg.dtype,
        stride=plan.stride,
        batch_size=cfg.batch_size,
        decode_workers=cfg.decode_workers,
        queue_batches=cfg.queue_batches,
        progress=cfg.progress,
        record={"dataset": plan.dataset, "camera": plan.camera, "dataset_fps": plan.dataset_fps},
    )
    # Timings ride along in the manifest (not part of the key) so the driver can sum them across processes.
    manifest["timing"] = {
        k: getattr(times, k) for k in ("frames", "decode", "preprocess", "model", "write", "wall", "bytes")
    }
    atomic_write_json(manifest_path(path), manifest)
    return manifest


class FeatureShardStep:
    """datatrove pipeline step: rank ``r`` of ``world_size`` computes ``plans[r::world_size]``.

    A plain callable (datatrove calls ``step(data, rank, world_size)``), so it pickles with the config.
    """

    name = "DINOv2 feature shards"

    def __init__(self, cfg: FeatureConfig, plans: list[ShardPlan]) -> None:
        self.cfg, self.plans = cfg, plans

    def __call__(self, data=None, rank: int = 0, world_size: int = 1):
        """Run this rank's shards; passes ``data`` through."""
        for plan in self.plans[rank::world_size]:
            run_shard(self.cfg, plan)
        return data


def run(cfg: FeatureConfig) -> dict[str, Any]:
    """Plan, compute the missing or invalid shards, write the store index and the card (the stage).

    Returns:
        The figures: encoder, pooling, shards computed and skipped, frames, bytes, seconds and the
        per-stage throughput of the shards computed. With ``--executor.kind slurm`` the shards are
        only submitted: the figures count them, and a re-run when the jobs finish writes the index.

    Raises:
        FeatureSourceError: a dataset whose videos cannot be read as asked.
        EncoderError: a model or pooling that cannot be built.
    """
    t0 = time.perf_counter()
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    remove_orphan_partials(out)  # shards a killed run left half-written
    remote = cfg.executor.kind != "local"
    # Remote tasks run on GPUs: the driver only needs the identity (weights checksum), so keep it on CPU.
    encoder = get_encoder(cfg, device="cpu" if remote else None)
    plans = plan_shards(cfg, encoder)
    todo = [p for p in plans if valid_manifest(out / p.rel_path, p.key) is None]
    if todo:
        tag = hashlib.sha256("".join(p.key.digest() for p in todo).encode()).hexdigest()[:12]
        logging_dir = out / "logs" / f"datatrove-{tag}"
        make_executor(cfg.executor, [FeatureShardStep(cfg, todo)], len(todo), logging_dir,
                      job_name="umibridge-features").run()
    if cfg.executor.kind == "slurm":
        figures = {"submitted_shards": len(todo), "shards": len(plans), "note": "re-run when the jobs finish"}
        return figures
    index = write_store_index(cfg, encoder, plans)
    computed = StageTimes()
    for p in todo:
        timing = read_json(manifest_path(out / p.rel_path)).get("timing", {})
        computed.add(StageTimes(**timing))
    figures = {
        "encoder_id": encoder.identity.encoder_id,
        "pool": cfg.pool,
        "dtype": cfg.dtype,
        "shards": len(plans),
        "shards_computed": len(todo),
        "shards_skipped": len(plans) - len(todo),
        "frames": index["frames"],
        "bytes": index["bytes"],
        "bytes_per_frame": index["bytes_per_frame"],
        "seconds": round(time.perf_counter() - t0, 3),
        "stages": computed.figures(),
        "store": str(out / STORE_INDEX),
    }
    return figures


def write_store_index(cfg: FeatureConfig, encoder: DinoEncoder, plans: list[ShardPlan]) -> dict[str, Any]:
    """Write ``feature_store.json`` (from the shard manifests, all of which must be current) and README.md."""
    out = Path(cfg.out)
    shards, datasets = [], {}
    for p in plans:
        manifest = read_json(manifest_path(out / p.rel_path))
        if manifest.get("key_digest") != p.key.digest():
            raise RuntimeError(f"{p.rel_path}: shard is not current after extraction")
        manifest.pop("timing", None)
        shards.append({"path": p.rel_path, **manifest})
        cams = datasets.setdefault(p.dataset, {"fps": p.dataset_fps, "cameras": {}})["cameras"]
        cam = cams.setdefault(
            p.camera, {"fps": p.dataset_fps / p.stride, "stride": p.stride, "episodes": 0, "frames": 0}
        )
        cam["episodes"] += len(p.episodes)
        cam["frames"] += sum(e["row_end"] - e["row_start"] for e in manifest["episodes"])
    ident = encoder.identity
    side = parse_pool(cfg.pool, ident.grid)
    frames = sum(c["frames"] for d in datasets.values() for c in d["cameras"].values())
    total = sum(s["bytes"] for s in shards)
    index = {
        "format": STORE_FORMAT,
        "format_version": SHARD_FORMAT_VERSION,
        "code_version": CODE_VERSION,
        "encoder": ident.to_dict(),
        "random_weights": ident.encoder_id.startswith("umibridge/"),
        "pool": cfg.pool,
        "pooled_shape": None if side is None else [side, side, ident.hidden_size],
        "hidden_size": ident.hidden_size,
        "dtype": cfg.dtype,
        "datasets": datasets,
        "frames": frames,
        "bytes": total,
        "bytes_per_frame": round(total / frames, 1) if frames else 0,
        "shards": shards,
    }
    atomic_write_json(out / STORE_INDEX, index)
    atomic_write_text(out / "README.md", render_card(index))
    return index


def render_card(index: dict[str, Any]) -> str:
    """README.md of a cache folder from the ``feature_shards`` card template (``{{ name }}`` placeholders)."""
    rows = [
        f"| {name} | {cam} | {c['episodes']} | {c['frames']} | {c['fps']:g} |"
        for name, d in index["datasets"].items()
        for cam, c in d["cameras"].items()
    ]
    enc = index["encoder"]
    values = {
        "encoder_id": enc["encoder_id"],
        "weights_sha256": enc["weights_sha256"],
        "random_note": (
            "**Random weights** (a test/demo encoder): these are NOT DINOv2 features."
            if index["random_weights"]
            else f"**{enc['provenance']}**: these are NOT Meta's DINOv2 features." if enc.get("provenance")
            else "Pretrained DINOv2 weights."
        ),
        "pool": index["pool"],
        "pooled_shape": json.dumps(index["pooled_shape"]),
        "dtype": index["dtype"],
        "precision": enc["precision"],
        "image_size": enc["preprocessing"]["image_size"],
        "resize": enc["preprocessing"]["resize"],
        "frames": index["frames"],
        "shards": len(index["shards"]),
        "bytes": index["bytes"],
        "bytes_per_frame": index["bytes_per_frame"],
        "table": "\n".join(["| dataset | camera | episodes | frames | fps kept |", "|---|---|---|---|---|", *rows]),
    }
    return render_template(load_template("feature_shards"), values)

