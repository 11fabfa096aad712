"""Both trainers against a hostile user: old runs, damaged checkpoints, NaN, mismatched inputs, changed settings.

Stage 1 (``train-lam``, ``eval-lam``) and Stage 2 (``train-policy``) on the tiny world. A user error ends in
one line on stderr and exit 2 (no traceback); an old run is never cut or mixed with a new one; a resume
reads the newest checkpoint that loads and logs exactly what an uninterrupted run logs.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import pytest
import torch
from lam_fixtures import SMALL_MODEL, config  # noqa: I001 - sibling test helpers
from safetensors.torch import load_file, save_file
from test_policy import TinyLam

from umibridge import cli
from umibridge.config import ConfigError
from umibridge.executors import output_lock, output_lock_path
from umibridge.features.store import FeatureStore
from umibridge.io import atomic_write_json, read_json, read_jsonl
from umibridge.lam import train
from umibridge.lam.checkpoint import ConfigChangedError, NonFiniteError, latest_checkpoint
from umibridge.lam.model import LamModelConfig, LatentActionModel


@pytest.fixture(autouse=True)
def _no_debug(monkeypatch):
    monkeypatch.delenv("UMIBRIDGE_DEBUG", raising=False)


def run_cli(argv: list[str], capsys) -> tuple[int, str]:
    """``umibridge ARGV``: exit status and stderr."""
    try:
        rc = cli.main(argv)
    except SystemExit as e:
        rc = e.code
    return rc, capsys.readouterr().err


def one_line_error(rc: int, err: str, *named: str) -> str:
    """Exit 2, one line on stderr naming ``named``, no traceback; returns the line."""
    assert rc == 2, err
    assert "Traceback" not in err, err
    lines = [line for line in err.strip().splitlines() if "skipping damaged" not in line]  # warnings aside
    assert len(lines) == 1, err
    for text in named:
        assert text in lines[0], lines[0]
    return lines[0]


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` by relative path (what a refusal must leave untouched)."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def metrics(out: Path) -> list[dict]:
    """The run's metrics records without the wall-clock field."""
    return [{k: v for k, v in r.items() if k != "seconds"} for r in read_jsonl(out / "metrics.jsonl")]


def model_bytes(out: Path, step: int) -> bytes:
    return (out / f"checkpoints/step_{step:07d}/model.safetensors").read_bytes()


def truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def lam_argv(world, out: Path, **kw) -> list[str]:
    """``umibridge train-lam`` flags of :func:`lam_fixtures.config` (overrides in ``kw``)."""
    flags = {"features": world["features"], "datasets": world["datasets"], "pairs": world["pairs"],
             "filter": world["filter"], "out": out, "steps": 4, "batch_size": 4, "warmup_steps": 1, "align_start": 0,
             "log_every": 1, "checkpoint_every": 2, "progress": "false", "threads": 1, **SMALL_MODEL, **kw}
    return ["train-lam", *[f"--{k}={v}" for k, v in flags.items()]]


@pytest.fixture(scope="module")
def lam_run(lam_world, tmp_path_factory) -> Path:
    """A finished 4-update run: checkpoints at 2 and 4, a record per update. Copy it before changing it."""
    out = tmp_path_factory.mktemp("hardening") / "lam"
    train.run(config(lam_world, out))
    return out


def copy_run(src: Path, dest: Path) -> Path:
    shutil.copytree(src, dest)
    return dest


# ----------------------------------------------------------------------------- 1. an old run is never cut
def test_lam_refuses_an_existing_run_and_overwrite_replaces_it(lam_world, lam_run, tmp_path, capsys):
    out = copy_run(lam_run, tmp_path / "run")
    before = snapshot(out)
    rc, err = run_cli(lam_argv(lam_world, out, steps=2), capsys)
    one_line_error(rc, err, "RunExists", str(out), "--resume", "--overwrite")
    assert snapshot(out) == before  # nothing touched: 4 records, checkpoints 2 and 4
    rc, err = run_cli(lam_argv(lam_world, out, steps=2, overwrite="true"), capsys)
    assert rc == 0, err
    assert [r["step"] for r in metrics(out)] == [1, 2]
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["latest.json", "step_0000002"]
    assert read_json(out / "checkpoints/latest.json")["step"] == 2 and read_json(out / "summary.json")["steps"] == 2
    with pytest.raises(ConfigError, match="exclusive"):
        config(lam_world, out, resume=True, overwrite=True)


@pytest.mark.parametrize("trainer", ["lam", "policy"])
def test_a_second_trainer_on_one_out_is_refused_before_it_writes(trainer, lam_world, policy_world, lam_run,
                                                                 tmp_path, capsys):
    """Study invocations with overlapping --seeds had two trainers interleave one run's checkpoints."""
    out = copy_run(lam_run, tmp_path / "run") if trainer == "lam" else tmp_path / "run"
    before = snapshot(out) if out.exists() else {}
    argv = (lam_argv(lam_world, out, steps=6, resume="true") if trainer == "lam"
            else policy_argv(policy_world, out, **{"regularizer.enabled": "false"}))
    with output_lock(output_lock_path(out)):  # the first trainer, still running
        rc, err = run_cli(argv, capsys)
    assert rc == 1 and "Traceback" not in err and "held by another run" in err, err
    assert (snapshot(out) if out.exists() else {}) == before


def test_lam_resume_without_a_checkpoint_refuses(lam_world, tmp_path, capsys):
    (tmp_path / "run").mkdir()
    rc, err = run_cli(lam_argv(lam_world, tmp_path / "run", resume="true"), capsys)
    one_line_error(rc, err, "CheckpointError", "holds no checkpoint")
    assert list((tmp_path / "run").iterdir()) == []


# ----------------------------------------------------------------------------- 2. resume logs what one run logs
def test_lam_resume_logs_the_uninterrupted_metrics(lam_world, tmp_path):
    """The checkpoint interval (2) does not divide the log interval (3): a window is open at the checkpoint."""
    kw = {"steps": 6, "log_every": 3, "checkpoint_every": 2}
    train.run(config(lam_world, tmp_path / "full", **kw))
    train.run(config(lam_world, tmp_path / "split", stop_at=4, **kw))
    assert [r["step"] for r in metrics(tmp_path / "split")] == [3]  # no record off the grid at the stop
    figures = train.run(config(lam_world, tmp_path / "split", resume=True, **kw))
    assert metrics(tmp_path / "split") == metrics(tmp_path / "full")
    assert [r["step"] for r in metrics(tmp_path / "full")] == [3, 6]
    assert model_bytes(tmp_path / "split", 6) == model_bytes(tmp_path / "full", 6)
    assert figures["steps_this_run"] == 2


# ----------------------------------------------------------------------------- 3. damaged checkpoints
@pytest.mark.parametrize("damage, resumes_at", [
    ("truncated_model", 2), ("empty_latest_json", 4), ("deleted_latest_folder", 2), ("empty_state_json", 2)])
def test_lam_resume_skips_damaged_checkpoints(lam_world, lam_run, tmp_path, damage, resumes_at):
    out = copy_run(lam_run, tmp_path / "run")
    step4 = out / "checkpoints/step_0000004"
    {"truncated_model": lambda: truncate(step4 / "model.safetensors"),
     "empty_latest_json": lambda: (out / "checkpoints/latest.json").write_text(""),
     "deleted_latest_folder": lambda: shutil.rmtree(step4),
     "empty_state_json": lambda: (step4 / "state.json").write_text("")}[damage]()
    resume = train.prepare_out(config(lam_world, out, resume=True), out)
    assert resume.folder.name == f"step_{resumes_at:07d}"
    assert latest_checkpoint(out) == resume.folder  # eval-lam and the teacher read the same one
    if damage == "truncated_model":  # the whole resume: from step 2, bit for bit the uninterrupted run
        figures = train.run(config(lam_world, out, resume=True))
        assert figures["steps_this_run"] == 2 and model_bytes(out, 4) == model_bytes(lam_run, 4)
        assert metrics(out) == metrics(lam_run)
        assert read_json(out / "summary.json")["resumed"]["skipped"][0].startswith("step_0000004: model.safetensors")


def test_lam_resume_with_no_intact_checkpoint_refuses(lam_world, lam_run, tmp_path, capsys):
    out = copy_run(lam_run, tmp_path / "run")
    truncate(out / "checkpoints/step_0000004/model.safetensors")
    (out / "checkpoints/step_0000002/state.json").write_text("")
    before = snapshot(out)
    rc, err = run_cli(lam_argv(lam_world, out, resume="true"), capsys)
    one_line_error(rc, err, "CheckpointError", "step_0000004", "step_0000002", "--overwrite")
    assert snapshot(out) == before
    rc, err = run_cli(["eval-lam", "--run", str(out)], capsys)
    one_line_error(rc, err, "CheckpointError")


# ----------------------------------------------------------------------------- 4. NaN anywhere stops the run
def _poison_shard(features: Path, dataset: str, camera: str, episode: int, kind: str) -> None:
    """NaN into one row of a shard, with the index's size and sha256 updated to match (as a rebuild would)."""
    index = read_json(features / "feature_store.json")
    shard = next(s for s in index["shards"] if s["dataset"] == dataset and s["camera"] == camera
                 and episode in [e["episode_index"] for e in s["episodes"]])
    path = features / shard["path"]
    tensors = load_file(str(path))
    row = next(e["row_start"] for e in shard["episodes"] if e["episode_index"] == episode) + 1
    tensors[kind][row] = float("nan")
    save_file(tensors, str(path))
    shard["bytes"], shard["sha256"] = path.stat().st_size, hashlib.sha256(path.read_bytes()).hexdigest()
    atomic_write_json(features / "feature_store.json", index)


def test_lam_nan_features_are_named_at_load(lam_world, tmp_path, capsys):
    features = tmp_path / "features"
    shutil.copytree(lam_world["features"], features)
    _poison_shard(features, "hifi_umi", "left_wrist", 1, "pooled")
    rc, err = run_cli(lam_argv(lam_world, tmp_path / "run", features=features), capsys)
    one_line_error(rc, err, "NonFiniteError", "hifi_umi/left_wrist episode 1", "frames [3]")
    assert not (tmp_path / "run/checkpoints").exists()


def test_lam_nan_loss_stops_at_its_update(lam_world, tmp_path, monkeypatch):
    forward = LatentActionModel.forward
    calls = []

    def nan_on_the_third(self, *args, **kwargs):
        terms = forward(self, *args, **kwargs)
        calls.append(1)
        return {**terms, "total": terms["total"] * float("nan")} if len(calls) == 3 else terms

    monkeypatch.setattr(LatentActionModel, "forward", nan_on_the_third)
    with pytest.raises(NonFiniteError, match="update 3 .*total=nan"):
        train.run(config(lam_world, tmp_path / "run"))
    assert [p.name for p in (tmp_path / "run/checkpoints").glob("step_*")] == ["step_0000002"]
    assert [r["step"] for r in metrics(tmp_path / "run")] == [1, 2]


def test_eval_lam_of_a_nan_model_is_refused(lam_run, tmp_path, capsys):
    out = copy_run(lam_run, tmp_path / "run")
    path = out / "checkpoints/step_0000004/model.safetensors"
    weights = load_file(str(path))
    name = next(k for k in sorted(weights) if weights[k].is_floating_point())
    weights[name] = torch.full_like(weights[name], float("nan"))
    save_file(weights, str(path))
    rc, err = run_cli(["eval-lam", "--run", str(out)], capsys)
    one_line_error(rc, err, "NonFiniteError", name)
    assert not (out / "eval").exists()


# ----------------------------------------------------------------------------- 5. the inputs must match
def test_lam_features_of_other_datasets_are_refused(lam_world, tmp_path, capsys):
    datasets = tmp_path / "datasets"
    shutil.copytree(lam_world["datasets"] / "hifi_umi", datasets / "hifi_umi")
    identity = datasets / "hifi_umi/meta/umibridge/episodes.jsonl"
    rows = [json.loads(line) for line in identity.read_text().splitlines()]
    rows[0]["source_sha256"] = "0" * 64  # another recording under the same episode index
    identity.write_text("".join(json.dumps(r) + "\n" for r in rows))
    rc, err = run_cli(lam_argv(lam_world, tmp_path / "run", datasets=datasets), capsys)
    one_line_error(rc, err, "DatasetMismatchError", str(datasets / "hifi_umi"), "another hifi_umi")


def test_lam_missing_features_folder_is_one_line_not_a_hub_lookup(lam_world, tmp_path, capsys):
    rc, err = run_cli(lam_argv(lam_world, tmp_path / "run", features="/no/such/dir"), capsys)
    line = one_line_error(rc, err, "/no/such/dir", "does not exist")
    assert "HFValidationError" not in line


# ----------------------------------------------------------------------------- 7. changed settings on resume
@pytest.mark.parametrize("change, named", [({"batch_size": 2}, "batch_size 4 -> 2"), ({"lr": 0.3}, "lr "),
                                           ({"variant": "no_eh"}, "variant 'full' -> 'no_eh'")])
def test_lam_resume_refuses_changed_settings(lam_world, lam_run, tmp_path, capsys, change, named):
    out = copy_run(lam_run, tmp_path / "run")
    before = snapshot(out)
    rc, err = run_cli(lam_argv(lam_world, out, resume="true", **change), capsys)
    one_line_error(rc, err, "ConfigChangedError", named)
    assert snapshot(out) == before


def test_lam_resume_may_extend_the_run_and_records_it(lam_world, lam_run, tmp_path):
    out = copy_run(lam_run, tmp_path / "run")
    with pytest.raises(ConfigChangedError, match="below the step 4"):
        train.run(config(lam_world, out, resume=True, steps=3))
    train.run(config(lam_world, out, resume=True, steps=5, log_every=5))
    summary = read_json(out / "summary.json")
    assert summary["resumed"]["from_step"] == 4 and summary["steps"] == 5
    changed = {k: v for k, v in summary["resumed"]["changed"].items() if k != "out"}  # a copy: out moved too
    assert changed == {"log_every": [1, 5], "resume": [False, True], "steps": [4, 5]}
    assert read_json(out / "config.json")["steps"] == 5


# ----------------------------------------------------------------------------- Stage 2
def policy_argv(world, out: Path, **kw) -> list[str]:
    """``umibridge train-policy`` flags of a 2-update batch-2 run on the tiny world (overrides in ``kw``)."""
    flags = {"out": out, "data.datasets": world["datasets"], "data.features": world["features"],
             "data.filter": world["filter"], "data.feature_kind": "cls", "steps": 2, "batch_size": 2,
             "save_every": 1, "progress": "false", "device": "cpu", "regularizer.head_width": 32, **kw}
    return ["train-policy", *[f"--{k}={v}" for k, v in flags.items()]]


def lam_teacher(world, folder: Path, nan: bool = False) -> Path:
    """A Stage 1 run folder holding one (untrained) checkpoint sized for the world's pooled wrist features."""
    n, _, d = FeatureStore(world["features"]).index["pooled_shape"]
    model = LatentActionModel(LamModelConfig(feature_dim=d, grid=n, **SMALL_MODEL))
    weights = {k: v.contiguous() for k, v in model.state_dict().items()}
    if nan:
        name = next(k for k, v in weights.items() if v.is_floating_point())
        weights[name] = torch.full_like(weights[name], float("nan"))
    step = folder / "checkpoints/step_0000001"
    step.mkdir(parents=True)
    save_file(weights, str(step / "model.safetensors"))
    atomic_write_json(step / "state.json", {"model_config": model.config_dict(), "config": {"delta_s": 1.0}})
    atomic_write_json(folder / "checkpoints/latest.json", {"step": 1, "path": step.name})
    return folder


def test_policy_refuses_an_existing_run_and_an_empty_resume(policy_world, tmp_path, capsys):
    out = tmp_path / "run"
    (out / "checkpoints/step_000030").mkdir(parents=True)
    (out / "metrics.jsonl").write_text("".join(json.dumps({"step": i, "loss": 1.0}) + "\n" for i in range(30)))
    (out / "policy").mkdir()
    (out / "policy/model.safetensors").write_bytes(b"exported")
    before = snapshot(out)
    rc, err = run_cli(policy_argv(policy_world, out, **{"regularizer.enabled": "false"}), capsys)
    one_line_error(rc, err, "--out", "metrics.jsonl", "--overwrite")
    rc, err = run_cli(policy_argv(policy_world, out, resume="true", **{"regularizer.enabled": "false"}), capsys)
    one_line_error(rc, err, "nothing to resume", "step_000030")  # last.json missing: never a restart from 0
    assert snapshot(out) == before


def test_policy_teacher_errors_are_one_line(policy_world, tmp_path, capsys):
    rc, err = run_cli(policy_argv(policy_world, tmp_path / "a", teacher="/no/such/lam"), capsys)
    one_line_error(rc, err, "/no/such/lam", "no Stage 1 checkpoint")
    nan = lam_teacher(policy_world, tmp_path / "nan_lam", nan=True)
    rc, err = run_cli(policy_argv(policy_world, tmp_path / "b", teacher=nan, **{"data.feature_kind": "pooled"}), capsys)
    one_line_error(rc, err, "NaN")
    pooled = lam_teacher(policy_world, tmp_path / "lam")
    rc, err = run_cli(policy_argv(policy_world, tmp_path / "c", teacher=pooled), capsys)
    one_line_error(rc, err, "--data.feature_kind cls", "--data.feature_kind pooled")
    assert not (tmp_path / "c/checkpoints").exists() and not (tmp_path / "c/policy").exists()


def test_policy_nan_features_are_named_at_load(policy_world, tmp_path, capsys):
    features = tmp_path / "features"
    shutil.copytree(policy_world["features"], features)
    _poison_shard(features, "marvin", "right_wrist", 0, "cls")
    rc, err = run_cli(policy_argv(policy_world, tmp_path / "run", **{"data.features": features,
                                                                     "regularizer.enabled": "false"}), capsys)
    one_line_error(rc, err, "marvin/right_wrist episode 0", "NaN")
    assert not (tmp_path / "run/policy").exists()


def _policy_cfg(world, out: Path, **kw):
    from umibridge.policy.config_policy import PolicyTrainConfig
    from umibridge.policy.data import MixtureConfig
    from umibridge.policy.regularizer import RegularizerConfig

    data = MixtureConfig(datasets=world["datasets"], features=world["features"], filter=world["filter"],
                         feature_kind="cls")
    # the teacher is passed to the trainer; its path is a setting a resume compares, so one for every copy
    base = {"teacher": Path("unused-teacher"), "data": data, "steps": 2, "batch_size": 2, "save_every": 1,
            "progress": False, "regularizer": RegularizerConfig(head_width=32, warmup_steps=1, ramp_steps=1)}
    return PolicyTrainConfig(out=out, **{**base, **kw})


def _tiny_teacher(world, cls=TinyLam):
    from umibridge.policy.teacher import LamTeacher

    torch.manual_seed(123)
    return LamTeacher(cls(feature_dim=FeatureStore(world["features"]).get("marvin", "left_wrist", 0, "cls").shape[-1]))


@pytest.fixture(scope="module")
def policy_run(policy_world, tmp_path_factory) -> Path:
    """A finished 2-update Stage 2 run: checkpoints at 1 and 2. Copy it before changing it."""
    from umibridge.policy import train as policy_train

    out = tmp_path_factory.mktemp("hardening") / "policy"
    policy_train.run(_policy_cfg(policy_world, out), teacher=_tiny_teacher(policy_world))
    return out


def test_policy_resume_falls_back_past_a_missing_last_json_and_a_truncated_model(policy_world, policy_run, tmp_path):
    from umibridge.policy import train as policy_train

    out = copy_run(policy_run, tmp_path / "run")
    (out / "checkpoints/last.json").unlink()
    truncate(out / "checkpoints/step_000002/model.safetensors")
    policy_train.run(_policy_cfg(policy_world, out, resume=True), teacher=_tiny_teacher(policy_world))
    summary = policy_train.read_summary(out)
    assert summary["resumed_from"] == 1 and summary["resumed"]["skipped"][0].startswith("step_000002")
    assert (out / "metrics.jsonl").read_text() == (policy_run / "metrics.jsonl").read_text()
    a, b = (load_file(str(r / "checkpoints/step_000002/model.safetensors")) for r in (policy_run, out))
    assert all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("change, named", [({"batch_size": 3}, "batch_size 2 -> 3"), ({"lr": 0.3}, "lr None -> 0.3"),
                                           ({"seed": 1}, "seed 0 -> 1")])
def test_policy_resume_refuses_changed_settings(policy_world, policy_run, tmp_path, change, named):
    from umibridge.policy import train as policy_train

    out = copy_run(policy_run, tmp_path / "run")
    before = snapshot(out)
    with pytest.raises(ConfigChangedError, match=named):
        policy_train.run(_policy_cfg(policy_world, out, resume=True, **change), teacher=_tiny_teacher(policy_world))
    assert snapshot(out) == before


def test_policy_resumes_a_checkpoint_saved_before_a_field_existed(policy_world, policy_run, tmp_path):
    """A setting added since the checkpoint (here ``data.image_transforms``) at its default is no change."""
    from lerobot.transforms import ImageTransformsConfig

    from umibridge.policy import train as policy_train
    from umibridge.policy.data import MixtureConfig

    out = copy_run(policy_run, tmp_path / "run")
    shutil.rmtree(out / "checkpoints/step_000002")
    state_file = out / "checkpoints/step_000001/training_state.json"
    state = json.loads(state_file.read_text())
    del state["config"]["data"]["image_transforms"]  # as a checkpoint of the code before the field
    state_file.write_text(json.dumps(state))
    with pytest.raises(ConfigChangedError, match=r"data.image_transforms.enable None -> True"):
        policy_train.run(_policy_cfg(policy_world, out, resume=True, data=MixtureConfig(
            datasets=policy_world["datasets"], features=policy_world["features"], filter=policy_world["filter"],
            feature_kind="cls", image_transforms=ImageTransformsConfig(enable=True))),
            teacher=_tiny_teacher(policy_world))
    policy_train.run(_policy_cfg(policy_world, out, resume=True), teacher=_tiny_teacher(policy_world))
    assert policy_train.read_summary(out)["resumed_from"] == 1
    assert (out / "metrics.jsonl").read_text() == (policy_run / "metrics.jsonl").read_text()


class NanDynamicsLam(TinyLam):
    """Finite weights, NaN forward dynamics: L_policy-dyn is NaN from the first update."""

    def predict_residual(self, f_t, z, view, slots=None):
        return super().predict_residual(f_t, z, view, slots) * float("nan")


def test_policy_nan_loss_stops_before_anything_is_saved(policy_world, tmp_path):
    from umibridge.policy import train as policy_train

    out = tmp_path / "run"
    with pytest.raises(NonFiniteError, match="update 0: .*loss_policy_dyn=nan"):
        policy_train.run(_policy_cfg(policy_world, out), teacher=_tiny_teacher(policy_world, NanDynamicsLam))
    assert not (out / "checkpoints").exists() and not (out / "policy").exists()
