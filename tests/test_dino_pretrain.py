"""DINO pretraining of the small encoder (umibridge.features.dino_pretrain): exact resume, the exported folder
as a local Dinov2 with its own cache key and provenance, the refusals, the probe, and the CLI's help."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import math
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from umibridge.config import InputError
from umibridge.features import dino_pretrain as dp
from umibridge.features.encoder import DinoEncoder

TINY = dict(hidden_size=16, num_hidden_layers=1, num_attention_heads=2, image_size=28, global_size=28,
            local_size=14, n_local_crops=2, out_dim=32, head_hidden=16, head_bottleneck=8, batch_size=4,
            warmup_steps=1, freeze_last_layer_steps=1, progress=False, log_every=1, checkpoint_every=100)


@pytest.fixture(autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _frames(n: int = 12, side: int = 32) -> torch.Tensor:
    g = torch.Generator().manual_seed(1)
    return (torch.rand(n, side, side, 3, generator=g) * 255).to(torch.uint8)


def _cfg(out: Path, **kw) -> dp.DinoPretrainConfig:
    return dp.DinoPretrainConfig(out=out, **{"steps": 4, **TINY, **kw})


def test_resume_is_exact(tmp_path):
    """2 updates + checkpoint + resume 2 updates == 4 uninterrupted: every tensor (weights, optimiser, centre, RNG)."""
    frames = _frames()
    whole = dp.run(_cfg(tmp_path / "whole"), frames=frames)
    first = dp.run(_cfg(tmp_path / "split", stop_at=2), frames=frames)
    assert first["step"] == 2 and not first["finished"]
    assert not (tmp_path / "split" / "model.safetensors").exists()  # only a finished run is exported
    second = dp.run(_cfg(tmp_path / "split", resume=True), frames=frames)
    assert whole["step"] == second["step"] == 4 and second["finished"]
    a = load_file(str(dp.checkpoint_path(tmp_path / "whole", 4)))
    b = load_file(str(dp.checkpoint_path(tmp_path / "split", 4)))
    assert a.keys() == b.keys() and any(k.startswith("optim.") for k in a) and "rng.generator" in a
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert load_file(str(tmp_path / "whole" / "model.safetensors")).keys() == \
        load_file(str(tmp_path / "split" / "model.safetensors")).keys()
    for k, v in load_file(str(tmp_path / "whole" / "model.safetensors")).items():
        assert torch.equal(v, load_file(str(tmp_path / "split" / "model.safetensors"))[k]), k
    steps = [json.loads(ln)["step"] for ln in (tmp_path / "split" / "metrics.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3, 4]
    # the run trained: the teacher moved away from the initial weights
    init = dp.build_backbone(_cfg(tmp_path / "x")).state_dict()
    assert any(not torch.equal(init[k], v) for k, v in
               load_file(str(tmp_path / "whole" / "model.safetensors")).items() if k in init)


def test_out_and_resume_refusals(tmp_path):
    frames = _frames()
    dp.run(_cfg(tmp_path / "r", stop_at=1), frames=frames)
    with pytest.raises(InputError, match="holds a run"):
        dp.run(_cfg(tmp_path / "r"), frames=frames)
    with pytest.raises(InputError, match="lr differ"):
        dp.run(_cfg(tmp_path / "r", resume=True, lr=1.0), frames=frames)
    with pytest.raises(InputError, match="no checkpoint"):
        dp.run(_cfg(tmp_path / "empty", resume=True), frames=frames)
    assert dp.run(_cfg(tmp_path / "r", overwrite=True, stop_at=1), frames=frames)["step"] == 1


def test_export_is_a_local_dinov2_with_its_own_key(tmp_path):
    """The exported folder loads through the stock frozen-encoder path; its identity (encoder id, weights sha256,
    hence every shard key) differs from the random tiny one, and it carries the provenance label."""
    dp.run(_cfg(tmp_path / "enc", steps=2), frames=_frames())
    cfg = json.loads((tmp_path / "enc" / "config.json").read_text())
    assert cfg["model_type"] == "dinov2" and cfg["umibridge_provenance"] == dp.PROVENANCE
    assert "auto_map" not in cfg  # stock class, no remote code
    enc = DinoEncoder.load(str(tmp_path / "enc"), offline=True)
    tiny = DinoEncoder.load("tiny")
    assert enc.identity.provenance == dp.PROVENANCE and enc.identity.to_dict()["provenance"] == dp.PROVENANCE
    assert "provenance" not in tiny.identity.to_dict()  # other encoders' records are unchanged
    assert enc.identity.weights_sha256 != tiny.identity.weights_sha256
    assert enc.identity.encoder_id != tiny.identity.encoder_id
    cls, grid = enc(_frames(2, 224).numpy(), pool="4x4")
    assert cls.shape == (2, 16) and grid.shape == (2, 4, 4, 16)


def test_frames_features_and_probe_on_the_tiny_world(tiny_datasets, tiny_features, tmp_path):
    """Pretrain on the converted datasets' videos, extract with ``--model <folder>`` into a cache whose index says
    where the weights come from and whose shard keys differ from the random tiny cache's; then the probe runs on it."""
    from umibridge.features import extract
    from umibridge.features.config_features import FeatureConfig

    out = tmp_path / "enc"
    summary = dp.run(_cfg(out, datasets=tiny_datasets["datasets"], cameras=["head"], frame_stride=15,
                          max_frames=40, frame_size=48, steps=1))
    assert 0 < summary["frames"] <= 40 and all(k.endswith("/head") for k in summary["frames_per_source"])
    feats = tmp_path / "features"
    extract.run(FeatureConfig(datasets=tiny_datasets["datasets"], out=feats, model=str(out), cameras=["head"],
                              keep_fps=10, image_size=56, offline=True, progress=False))
    index = json.loads((feats / "feature_store.json").read_text())
    assert index["encoder"]["provenance"] == dp.PROVENANCE
    tiny_index = json.loads((tiny_features / "feature_store.json").read_text())
    digests = lambda ix: {s["key_digest"] for s in ix["shards"]}  # noqa: E731
    assert not digests(index) & digests(tiny_index)
    result = dp.probe(dp.ProbeConfig(features=feats, datasets=tiny_datasets["datasets"],
                                     ground_truth=tiny_datasets["raw"] / "ground_truth"))
    assert {"hands", "task"} <= set(result["mean"])
    assert all(k.split("/")[1] == "head" for k in result["scores"])


@pytest.mark.parametrize("argv, cls", [(["--help"], dp.DinoPretrainConfig), (["probe", "--help"], dp.ProbeConfig)])
def test_help_lists_every_field_with_its_docstring(argv, cls):
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out), pytest.raises(SystemExit):
        dp.main(argv)
    text = out.getvalue()
    for f in dataclasses.fields(cls):
        assert f"--{f.name}" in text, f.name
    assert "def " not in text and "self." not in text
    assert "gradient-norm clip" in text or "ridge alpha" not in text


def test_the_dino_loss_moves_the_student_and_the_teacher_follows_only_by_its_ema(tmp_path):
    """DINO's update rule: gradients reach every student part but the frozen prototypes; the teacher gets none
    and becomes m * teacher + (1 - m) * student after the step."""
    trainer = dp.Trainer(_cfg(tmp_path / "run", freeze_last_layer_steps=2), _frames())
    trainer.step()  # update 0 is the lr warm-up's zero
    before_s = {k: v.clone() for k, v in trainer.student.state_dict().items()}
    before_t = {k: v.clone() for k, v in trainer.teacher.state_dict().items()}
    m = trainer.schedules(1)["momentum"]
    assert trainer.schedules(1)["lr"] > 0
    trainer.step()
    after_s, after_t = trainer.student.state_dict(), trainer.teacher.state_dict()
    assert all(p.grad is None for p in trainer.teacher.parameters())
    moved = {k for k in before_s if not torch.equal(before_s[k], after_s[k])}
    assert any(k.startswith("backbone.") for k in moved) and any(k.startswith("head.") for k in moved)
    assert not [k for k in moved if "prototypes" in k]  # frozen for the first update, as DINO does
    for k in before_t:
        if after_t[k].is_floating_point():
            torch.testing.assert_close(after_t[k], m * before_t[k] + (1 - m) * after_s[k])


def test_sinkhorn_targets_spread_the_batch_evenly_over_the_prototypes():
    """Collapse (every sample on one prototype) is what the teacher targets must not allow: from logits that
    all favour prototype 0, ``ema``'s first targets follow them and Sinkhorn-Knopp's give each prototype 1/K
    of the batch, each row still a distribution."""
    torch.manual_seed(0)
    logits = torch.randn(64, 16) * 0.1
    logits[:, 0] += 3.0
    q_ema = dp.DinoLoss(16, 0.1, 0.9).teacher_probabilities(logits, 0.04)
    assert q_ema[:, 0].mean() > 0.99
    for iterations, tolerance in ((3, 0.02), (30, 1e-4)):  # DINOv2's 3 nearly, more iterations exactly
        sk = dp.DinoLoss(16, 0.1, 0.9, centering="sinkhorn", sinkhorn_iterations=iterations)
        q_sk = sk.teacher_probabilities(logits, 0.04)
        torch.testing.assert_close(q_sk.sum(1), torch.ones(64))
        torch.testing.assert_close(q_sk.mean(0), torch.full((16,), 1 / 16), atol=tolerance, rtol=0)
    with pytest.raises(Exception, match="centering"):
        dp.DinoPretrainConfig(centering="kmeans")


def test_a_sinkhorn_run_trains_with_its_batch_spread_over_the_prototypes(tmp_path):
    trainer = dp.Trainer(_cfg(tmp_path / "run", centering="sinkhorn"), _frames())
    records = [trainer.step() for _ in range(3)]
    assert all(math.isfinite(r["loss"]) for r in records)
    assert records[-1]["teacher_batch_entropy"] > 0.9 * math.log(trainer.cfg.out_dim)
