"""The ``lerobot_policy_umibridge`` plugin under stock ``lerobot-train`` (no --policy.discover_packages_path).

One run of the installed ``lerobot-train`` console script (2 regularized updates of the tiny SmolVLA on the tiny
world's marvin set, a real Stage 1 checkpoint as teacher) is shared by the tests: its console line and
``umibridge_metrics.jsonl`` carry the Stage 2 terms, its checkpoint stores relative input paths and loads for
inference once the teacher is gone, and its stock export loads in a Python where umibridge cannot be imported.
"""

from __future__ import annotations

import importlib.metadata
import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from umibridge.features.store import FeatureStore
from umibridge.io import atomic_write_json

pytestmark = pytest.mark.slow
STEP = "checkpoints/000002"


def console_script(name: str) -> Path:
    path = Path(sys.executable).parent / name
    if not path.is_file():
        pytest.skip(f"LeRobot's {name} is not installed beside {sys.executable}")
    return path


def make_teacher(world, folder: Path) -> Path:
    from umibridge.lam.model import LamModelConfig, LatentActionModel

    grid = FeatureStore(world["features"]).get("marvin", "left_wrist", 0, "pooled").shape
    model = LatentActionModel(LamModelConfig(feature_dim=grid[-1], grid=grid[1]))
    step = folder / "checkpoints/step_0000001"
    step.mkdir(parents=True)
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(step / "model.safetensors"))
    atomic_write_json(step / "state.json", {"model_config": model.config_dict(), "config": {"delta_s": 1.0}})
    atomic_write_json(folder / "checkpoints/latest.json", {"step": 1, "path": step.name})
    return folder


@pytest.fixture(scope="module")
def run(policy_world, tmp_path_factory):
    try:
        importlib.metadata.distribution("lerobot_policy_umibridge")
    except importlib.metadata.PackageNotFoundError:
        pytest.skip("lerobot_policy_umibridge is not installed (make setup installs it)")
    from umibridge.policy.tiny_smolvla import build_tiny_vlm

    root = tmp_path_factory.mktemp("plugin_run")
    world = policy_world
    teacher = make_teacher(world, root / "lam")
    vlm = build_tiny_vlm(root / "vlm")
    marvin = world["datasets"] / "marvin"
    out = root / "run"
    args = [
        "--policy.type=umibridge_smolvla",  # found through the installed distribution alone
        f"--policy.vlm_model_name={vlm}", "--policy.load_vlm_weights=false", "--policy.num_vlm_layers=4",
        "--policy.num_expert_layers=-1", "--policy.self_attn_every_n_layers=2",
        "--policy.expert_width_multiplier=0.75", "--policy.resize_imgs_with_padding=[64,64]",
        "--policy.chunk_size=10", "--policy.n_action_steps=10", "--policy.num_steps=4",
        f"--policy.teacher_path={teacher}", f"--policy.features_path={world['features']}",
        f"--policy.dataset_root={marvin}", f"--policy.filter_path={world['filter']}",
        "--policy.reg_head_width=32", "--policy.reg_warmup_steps=0", "--policy.reg_ramp_steps=1",
        "--policy.device=cpu", "--policy.push_to_hub=false", "--dataset.repo_id=local/marvin",
        f"--dataset.root={marvin}", "--dataset.video_backend=pyav", "--steps=2", "--batch_size=2",
        "--num_workers=0", "--save_freq=2", "--log_freq=1", "--trackio.enable=false", f"--output_dir={out}",
    ]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([str(console_script("lerobot-train")), *args], env=env, capture_output=True, text=True,
                          timeout=900, cwd=root)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    return {"out": out, "log": proc.stdout + proc.stderr, "teacher": teacher, "world": world, "root": root}


def test_console_line_and_metrics_file_carry_the_stage2_terms(run):
    lines = [ln for ln in run["log"].splitlines() if "step:" in ln and "loss:" in ln]
    assert len(lines) == 2, run["log"][-3000:]
    for key in ("loss_R:", "loss_align:", "loss_policy_dyn:", "lambda_align:", "lambda_dyn:"):
        assert all(key in ln for ln in lines), (key, lines)
    rows = [json.loads(ln) for ln in (run["out"] / "umibridge_metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2]
    # λ ramps 0 -> 1 over one update after 0 warm-up: λ(0) = 0, λ(1) = 1
    assert [r["lambda_align"] for r in rows] == [0.0, 1.0] and [r["lambda_dyn"] for r in rows] == [0.0, 1.0]
    for r in rows:
        expected = r["loss_R"] + r["lambda_align"] * r["loss_align"] + r["lambda_dyn"] * r["loss_policy_dyn"]
        assert r["loss"] == pytest.approx(expected, rel=1e-5)


def test_checkpoint_stores_relative_input_paths(run):
    model = run["out"] / STEP / "pretrained_model"
    config = json.loads((model / "config.json").read_text())
    policy = json.loads((model / "train_config.json").read_text())["policy"]
    for saved in (config, policy):
        for key in ("teacher_path", "features_path", "dataset_root", "filter_path"):
            assert not Path(saved[key]).is_absolute(), (key, saved[key])
        assert (model / saved["teacher_path"]).resolve() == run["teacher"].resolve()
        assert (model / saved["dataset_root"]).resolve() == (run["world"]["datasets"] / "marvin").resolve()


def test_checkpoint_reloads_with_its_teacher_and_for_inference_without_it(run, tmp_path):
    from lerobot.policies.factory import make_pre_post_processors

    from umibridge.policy.lerobot_plugin import UmibridgeSmolVLAPolicy
    from umibridge.policy.teacher import TeacherLoadError

    model = run["out"] / STEP / "pretrained_model"
    weights = load_file(str(model / "model.safetensors"))
    assert int(weights["reg_step"]) == 2 and any(k.startswith("regularizer.head.") for k in weights)
    full = UmibridgeSmolVLAPolicy.from_pretrained(model, strict=True)  # relative paths resolve: the head is back
    assert full.regularizer is not None and int(full.reg_step) == 2
    assert torch.equal(full.regularizer.head.proj_out.weight, weights["regularizer.head.proj_out.weight"])

    moved = tmp_path / "elsewhere/pretrained_model"  # the teacher, features and dataset are not beside it
    shutil.copytree(model, moved)
    policy = UmibridgeSmolVLAPolicy.from_pretrained(moved, strict=True)
    assert policy.regularizer is None and not policy.training
    stock_keys = {k for k in weights if not k.startswith("regularizer.")}
    assert set(policy.state_dict()) == stock_keys
    assert all(torch.equal(policy.state_dict()[k], weights[k]) for k in stock_keys)
    with pytest.raises(TeacherLoadError, match="inference only"):
        policy.get_optim_params()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=moved)
    obs = {k: torch.rand(*ft.shape) for k, ft in policy.config.input_features.items()}
    with torch.no_grad():
        action = post(policy.select_action(pre({**obs, "task": "pick up the cube"})))
    assert action.shape == (1, policy.config.output_features["action"].shape[0])


ISOLATED = textwrap.dedent("""
    import importlib.abc, json, sys

    class Block(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in ("umibridge", "lerobot_policy_umibridge"):
                raise ImportError(f"blocked: {name}")
            return None

    sys.meta_path.insert(0, Block())
    import torch
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    folder = sys.argv[1]
    policy = SmolVLAPolicy.from_pretrained(folder, strict=True)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=folder)
    obs = {k: torch.rand(*ft.shape) for k, ft in policy.config.input_features.items()}
    obs["task"] = "pick up the cube"
    with torch.no_grad():
        action = post(policy.select_action(pre(obs)))
    assert not any(m.split(".")[0] == "umibridge" for m in sys.modules)
    print(json.dumps({"type": policy.config.type, "action": list(action.shape)}))
""")


def test_stock_export_beside_each_checkpoint_loads_without_umibridge(run):
    model = run["out"] / STEP / "pretrained_model"
    export = run["out"] / STEP / "pretrained_model_smolvla"
    config = json.loads((export / "config.json").read_text())
    assert config["type"] == "smolvla" and "teacher_path" not in config
    assert not any(k.startswith(("regularizer.", "reg_step")) for k in load_file(str(export / "model.safetensors")))
    assert {f.name for f in export.iterdir()} == {f.name for f in model.iterdir()} - {"train_config.json"}
    # -I: no PYTHONPATH, no user site, no cwd on sys.path; the import blocker covers the editable install
    env = {"PATH": os.environ.get("PATH", ""), "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-I", "-c", ISOLATED, str(export)], env=env, capture_output=True,
                          text=True, timeout=600, cwd=run["root"])
    assert proc.returncode == 0, proc.stderr[-4000:]
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    assert got["type"] == "smolvla" and got["action"][-1] == config["output_features"]["action"]["shape"][0]


def test_export_command_writes_the_same_folder(run, tmp_path, capsys):
    from umibridge.policy.export import main

    model = run["out"] / STEP / "pretrained_model"
    assert main([str(model), str(tmp_path / "stock")]) == 0
    a = load_file(str(tmp_path / "stock/model.safetensors"))
    b = load_file(str(run["out"] / STEP / "pretrained_model_smolvla/model.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert main([str(tmp_path)]) == 1 and "not a policy folder" in capsys.readouterr().out
