"""π0.5 in Stage 2, offline, on stock packages: LeRobot's own ``PI05Policy`` at tiny sizes.

The tiny build (umibridge.policy.tiny_pi05) against LeRobot's stock build, the regularizer reaching
PaliGemma, and ``umibridge train-policy --policy.type pi05`` -> stock reload -> ``umibridge deploy``
in simulation on the tiny world (the shared ``policy_world`` fixture).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file
from test_policy import WRIST_KEYS, TinyLam, wrist_features  # noqa: I001 - sibling test helpers

from umibridge.lerobot_compat import pi05_sizes_for, pi05_sizes_from_folder, tiny_paligemma_folder
from umibridge.policy.adapters import adapt, make_policy, set_trained_parts, trained_parameter_counts
from umibridge.policy.regularizer import LatentRegularizer, RegularizerConfig
from umibridge.policy.teacher import LamTeacher
from umibridge.policy.tiny_pi05 import (
    PI05_BASE,
    TINY_PI05,
    TINY_TOKENIZER_MAX_LENGTH,
    build_tiny_paligemma,
    tiny_pi05_config,
)

PATCHED = ("get_gemma_config", "PaliGemmaForConditionalGenerationWithPiGemma", "PiGemmaForCausalLM")


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    """The tiny model's matmuls are too small to split: on a busy 2-core box the gradient test took 4.3 s with
    two threads and 0.4 s with one (measured), as the world fixtures also run."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def tiny_paligemma(tmp_path_factory):
    return build_tiny_paligemma(tmp_path_factory.mktemp("tiny_pi05"))


def pi05_batch(batch_size: int = 2, seed: int = 0) -> dict:
    """A raw LeRobot batch for π0.5's preprocessor: two wrist views at the tiny side, 20-D state, a chunk of 10."""
    g = torch.Generator().manual_seed(seed)
    side = TINY_PI05.image_size
    batch = {k: torch.rand(batch_size, 3, side, side, generator=g) for k in WRIST_KEYS}
    batch["observation.state"] = torch.rand(batch_size, 20, generator=g) * 2 - 1
    batch["action"] = torch.rand(batch_size, 10, 20, generator=g) * 2 - 1
    batch["task"] = ["fold the shirt", "put the snack in the tray"][:batch_size]
    return batch


def unit_stats() -> dict:
    """Quantile statistics (π0.5 normalises state and action with q01 / q99) mapping [-1, 1] to itself."""
    return {k: {"q01": torch.full((20,), -1.0), "q99": torch.ones(20)} for k in ("observation.state", "action")}


def test_tiny_pi05_is_the_stock_build_at_small_sizes(tiny_paligemma):
    """Same module tree, state-dict keys and LeRobot settings as ``PI05Policy``'s own build; only sizes differ.

    The stock build (``lerobot/pi05_base``'s architecture, 4.1 B parameters) is made on the meta device: no memory.
    """
    from lerobot.policies.pi05 import modeling_pi05

    with torch.device("meta"):
        stock = modeling_pi05.PaliGemmaWithExpertModel(
            modeling_pi05.get_gemma_config("gemma_2b"), modeling_pi05.get_gemma_config("gemma_300m"),
            use_adarms=[False, True], precision=torch.float32)
    cfg = tiny_pi05_config(tiny_paligemma, WRIST_KEYS)
    assert tiny_paligemma_folder(cfg) == tiny_paligemma
    policy = make_policy("pi05", cfg)
    tiny = policy.model.paligemma_with_expert

    def by_layer(module):
        return {re.sub(r"layers\.\d+\.", "layers.N.", k) for k in module.state_dict()}

    assert by_layer(tiny) == by_layer(stock)

    def flat(d, prefix=""):
        out = {}
        for k, v in d.items():
            out.update(flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
        return out

    sizes = {"vocab_size", "image_token_index", "hidden_size", "intermediate_size", "num_hidden_layers", "head_dim",
             "num_attention_heads", "image_size", "projection_dim", "adarms_cond_dim", "num_image_tokens"}
    for ours, theirs in ((tiny.paligemma.config, stock.paligemma.config),
                         (tiny.gemma_expert.config, stock.gemma_expert.config)):
        a, b = flat(ours.to_dict()), flat(theirs.to_dict())
        assert a.keys() == b.keys()
        assert {k for k in a if a[k] != b[k]} <= {k for k in a if k.rsplit(".", 1)[-1] in sizes}
    # PI05_BASE describes what LeRobot builds; the tiny model is ~0.24 M parameters, the stock one 4.1 B
    text, vision = stock.paligemma.config.text_config, stock.paligemma.config.vision_config
    assert (text.hidden_size, text.intermediate_size, text.num_hidden_layers, text.head_dim, text.vocab_size) == (
        PI05_BASE.vlm_width, PI05_BASE.vlm_mlp, PI05_BASE.depth, PI05_BASE.head_dim, PI05_BASE.vocab)
    assert (vision.hidden_size, vision.intermediate_size, vision.num_hidden_layers, vision.image_size) == (
        PI05_BASE.vision_width, PI05_BASE.vision_mlp, PI05_BASE.vision_layers, PI05_BASE.image_size)
    assert stock.gemma_expert.config.hidden_size == PI05_BASE.expert_width
    total = sum(p.numel() for p in policy.parameters())
    assert 150_000 < total < 300_000, total
    assert sum(p.numel() for p in stock.parameters()) > 4e9
    vlm_text = tiny.paligemma.config.text_config
    assert (vlm_text.hidden_size, vlm_text.num_hidden_layers, tiny.gemma_expert.config.hidden_size) == (
        TINY_PI05.vlm_width, TINY_PI05.depth, TINY_PI05.expert_width)


def test_the_size_patch_is_scoped_and_only_for_tiny_configs(tiny_paligemma):
    """The three LeRobot names are patched only inside the block, restored after an error, and a config that
    names no tiny folder (``lerobot/pi05_base``'s tokenizer) builds stock sizes."""
    from lerobot.policies.pi05 import modeling_pi05
    from lerobot.policies.pi05.configuration_pi05 import PI05Config

    before = {name: getattr(modeling_pi05, name) for name in PATCHED}
    with pytest.raises(RuntimeError, match="inside"):
        with pi05_sizes_from_folder(tiny_paligemma):
            assert modeling_pi05.get_gemma_config("gemma_2b").width == TINY_PI05.vlm_width
            with pytest.raises(ValueError, match="gemma_2b"):
                modeling_pi05.get_gemma_config("gemma_7b")
            raise RuntimeError("inside")
    assert {name: getattr(modeling_pi05, name) for name in PATCHED} == before
    assert modeling_pi05.get_gemma_config("gemma_2b").width == PI05_BASE.vlm_width
    stock = PI05Config()  # text_tokenizer_name = google/paligemma-3b-pt-224
    assert tiny_paligemma_folder(stock) is None
    with pi05_sizes_for(stock):
        assert modeling_pi05.get_gemma_config("gemma_2b").width == PI05_BASE.vlm_width


def test_tiny_tokenizer_reads_the_whole_pi05_prompt(tiny_paligemma):
    """π0.5's processor writes the state as 256 bins into the prompt: each bin is one token and nothing is cut."""
    from lerobot.policies.factory import make_pre_post_processors

    pre, _ = make_pre_post_processors(tiny_pi05_config(tiny_paligemma, WRIST_KEYS), dataset_stats=unit_stats())
    batch = pre(pi05_batch())
    tokens, mask = batch["observation.language.tokens"], batch["observation.language.attention_mask"]
    assert tokens.shape == (2, TINY_TOKENIZER_MAX_LENGTH)
    # <bos> Task : fold the shirt , State : 20 bins ; \n Action : -> at most ~40 of 48, never truncated
    assert (mask.sum(1) < TINY_TOKENIZER_MAX_LENGTH).all() and (mask.sum(1) >= 20 + 10).all()
    unk = pre.steps[-2].input_tokenizer.unk_token_id  # the TokenizerProcessorStep (before the device step)
    assert not (tokens[mask] == unk).any()


def test_each_auxiliary_loss_reaches_every_paligemma_part(tiny_paligemma):
    """L_align and L_policy-dyn reach every PaliGemma text layer, the SigLIP tower, the projector and the embeddings,
    never the action expert (it reads no ẑ) nor the frozen teacher; ``train_vlm=False`` freezes PaliGemma."""
    from lerobot.policies.factory import make_pre_post_processors

    torch.manual_seed(0)
    cfg = tiny_pi05_config(tiny_paligemma, WRIST_KEYS)
    policy = make_policy("pi05", cfg)
    pre, _ = make_pre_post_processors(cfg, dataset_stats=unit_stats())
    teacher = LamTeacher(TinyLam())
    reg = LatentRegularizer(TINY_PI05.vlm_width, teacher, RegularizerConfig(head_width=32, warmup_steps=0,
                                                                           ramp_steps=0))
    adapter = adapt(policy)
    paligemma = policy.model.paligemma_with_expert.paligemma.model
    groups = {f"text layer {i}": layer for i, layer in enumerate(paligemma.language_model.layers)}
    groups.update({"vision tower": paligemma.vision_tower, "projector": paligemma.multi_modal_projector,
                   "text embeddings": paligemma.language_model.embed_tokens})
    assert len(paligemma.language_model.layers) == TINY_PI05.depth
    f_t, f_next = wrist_features()
    for term in ("align", "dynamics"):
        policy.zero_grad(set_to_none=True)
        reg.zero_grad(set_to_none=True)
        out = adapter.forward(pre(pi05_batch()))
        getattr(reg(out.prefix, out.prefix_mask, f_t, f_next, torch.ones(2, 2)), term).backward()
        for name, module in groups.items():
            norm = sum(float(p.grad.norm()) for p in module.parameters() if p.grad is not None)
            assert norm > 0, f"L_{term} gives no gradient to PaliGemma's {name}"
        expert = policy.model.paligemma_with_expert.gemma_expert
        assert all(p.grad is None or p.grad.abs().sum() == 0 for p in expert.parameters())
        assert all(p.grad is None and not p.requires_grad for p in teacher.model.parameters())
    adapter.close()
    counts = trained_parameter_counts(policy, reg.head)
    assert min(counts.values()) > 0, counts
    set_trained_parts(cfg, train_vlm=False, train_vision_encoder=False)
    assert trained_parameter_counts(make_policy("pi05", cfg))["trained_vlm_params"] == 0


def _write_lam_checkpoint(folder: Path, features: Path) -> Path:
    """A small real Stage 1 checkpoint (random weights) reading the world's pooled wrist features."""
    from umibridge.features.store import FeatureStore
    from umibridge.io import atomic_write_json
    from umibridge.lam.model import LamModelConfig, LatentActionModel

    grid = FeatureStore(features).get("marvin", "left_wrist", 0, "pooled").shape  # (frames, n, n, D)
    torch.manual_seed(123)
    model = LatentActionModel(LamModelConfig(feature_dim=grid[-1], grid=grid[1], token_grid=grid[1], width=16,
                                             latent_dim=8, idm_layers=1, fdm_layers=1, heads=2))
    step = folder / "checkpoints/step_0000001"
    step.mkdir(parents=True)
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(step / "model.safetensors"))
    atomic_write_json(step / "state.json", {"model_config": model.config_dict(), "config": {"delta_s": 1.0}})
    atomic_write_json(step.parent / "latest.json", {"step": 1, "path": step.name})
    return folder


@pytest.fixture(scope="module")
def trained_pi05(policy_world, tmp_path_factory):
    """``umibridge train-policy --policy.type pi05`` (no pretrained path): 2 regularized updates of batch 2 on
    the tiny world, the last Marvin episode held out for deployment."""
    from umibridge import cli

    root = tmp_path_factory.mktemp("pi05_run")
    teacher = _write_lam_checkpoint(root / "lam", policy_world["features"])
    out = root / "run"
    rc = cli.main(["train-policy", "--policy.type=pi05", f"--out={out}", f"--teacher={teacher}",
                   f"--data.datasets={policy_world['datasets']}", f"--data.features={policy_world['features']}",
                   f"--data.filter={policy_world['filter']}", "--data.robot_held_out=1", "--steps=2",
                   "--batch_size=2", "--save_every=1", "--device=cpu", "--progress=false",
                   "--regularizer.head_width=32", "--regularizer.warmup_steps=0", "--regularizer.ramp_steps=0"])
    assert rc == 0
    from umibridge.policy.train import read_summary

    return {"out": out, "summary": read_summary(out), "world": policy_world}


def test_train_policy_builds_trains_and_exports_a_stock_pi05(trained_pi05):
    """The regularized run reaches PaliGemma; its export reloads with the stock class, strict, and acts."""
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy

    from umibridge.policy.data import MixtureConfig, Stage2Dataset

    out, summary = trained_pi05["out"], trained_pi05["summary"]
    assert summary["policy_type"] == "pi05" and summary["pretrained_path"] is None and summary["regularizer"]
    assert summary["steps"] == 2 and summary["trained_vlm_params"] > 0 and summary["trained_head_params"] > 0
    metrics = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [m["lambda_align"] for m in metrics] == [1.0, 1.0]
    assert all(torch.isfinite(torch.tensor([m["loss_R"], m["loss_align"], m["loss_policy_dyn"]])).all()
               for m in metrics)
    first = load_file(str(out / "checkpoints/step_000001/model.safetensors"))
    last = load_file(str(out / "checkpoints/step_000002/model.safetensors"))
    vlm = [k for k in last if k.startswith("policy.model.paligemma_with_expert.paligemma.model.language_model.")]
    assert vlm and any(not torch.equal(first[k], last[k]) for k in vlm)  # the second update moved PaliGemma
    policy_dir = Path(summary["policy"])
    saved = load_file(str(policy_dir / "model.safetensors"))
    assert not any(k.startswith(("head.", "regularizer.")) for k in saved)
    config = json.loads((policy_dir / "config.json").read_text())
    assert config["type"] == "pi05" and config["text_tokenizer_name"] == str((out / "tiny_pi05").resolve())
    from lerobot.configs.policies import PreTrainedConfig

    with pi05_sizes_for(PreTrainedConfig.from_pretrained(policy_dir)):
        policy = PI05Policy.from_pretrained(policy_dir, strict=True)
    # LeRobot's PI05Policy.from_pretrained prints a load failure and goes on: compare every weight
    loaded = policy.state_dict()
    trained = {k.removeprefix("policy."): v for k, v in last.items() if k.startswith("policy.")}
    assert loaded.keys() == trained.keys() and all(torch.equal(loaded[k], trained[k]) for k in trained)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(policy_dir))
    world = trained_pi05["world"]
    frame = Stage2Dataset(MixtureConfig(datasets=world["datasets"], umi_weight=0.0)).datasets["robot"][5]
    obs = {k: v for k, v in frame.items() if k.startswith("observation.")}
    obs["task"] = frame["task"]
    action = post(policy.select_action(pre(obs)))
    assert action.shape == (1, 20) and torch.isfinite(action).all()


def test_a_tiny_pi05_export_is_a_pretrained_path_at_its_own_sizes(trained_pi05, tmp_path):
    """``--policy.pretrained_path <export>`` rebuilds the tiny sizes the export's config names (not the stock
    4 B model) and starts from its weights."""
    from umibridge.policy import train
    from umibridge.policy.config_policy import PolicySpec, PolicyTrainConfig
    from umibridge.policy.data import MixtureConfig
    from umibridge.policy.regularizer import RegularizerConfig

    world, export = trained_pi05["world"], trained_pi05["summary"]["policy"]
    captured = {}
    build_policy = train.build_policy

    def keep_start(cfg, device):  # the policy as built, before any update
        policy = build_policy(cfg, device)
        captured["start"] = {k: v.detach().clone() for k, v in policy.state_dict().items()}
        return policy

    cfg = PolicyTrainConfig(out=tmp_path / "post", policy=PolicySpec(type="pi05", pretrained_path=export),
                            data=MixtureConfig(datasets=world["datasets"], robot_held_out=1),
                            regularizer=RegularizerConfig(enabled=False), steps=1, batch_size=2, progress=False)
    train.build_policy = keep_start
    try:
        figures = train.run(cfg)
    finally:
        train.build_policy = build_policy
    assert figures["pretrained_path"] == export and 0 < figures["trained_vlm_params"] < 1e6
    exported = load_file(str(Path(export) / "model.safetensors"))
    assert all(torch.equal(captured["start"][k], exported[k]) for k in exported)


def test_the_exported_pi05_deploys_in_simulation(trained_pi05, tmp_path, capsys):
    """``umibridge deploy --policy <run>/policy --dry-run``: a few ticks on the simulated Marvin from the held-out
    episode, through the safety layer."""
    from umibridge import cli

    summary = trained_pi05["summary"]
    held_out = summary["held_out"]["robot"]["episodes"][0]
    rc = cli.main(["deploy", f"--policy={summary['policy']}", f"--dataset={trained_pi05['world']['datasets']}/marvin",
                   f"--episode={held_out}", "--robot.type=marvin", "--dry-run", "--steps=3",
                   f"--robot.calibration_dir={tmp_path}"])
    assert rc == 0
    out = capsys.readouterr().out
    figures = json.loads(out[out.index("{"):])
    assert figures["steps"] == 3 and figures["backend"] == "sim" and figures["policy"]["type"] == "pi05"
    assert figures["policy"]["mean_inference_ms"] > 0 and figures["mean_tracking_error_m"] >= 0
    # without the tiny folder its config names, the stock 4 B build would be tried: deploy names the folder instead
    import shutil

    from umibridge.deploy import DeployError, check_policy_folder

    moved = tmp_path / "policy"
    shutil.copytree(summary["policy"], moved)
    config = json.loads((moved / "config.json").read_text())
    config["text_tokenizer_name"] = str(tmp_path / "no_tiny_pi05")
    (moved / "config.json").write_text(json.dumps(config))
    with pytest.raises(DeployError, match="text_tokenizer_name names .*no_tiny_pi05"):
        check_policy_folder(moved)


def test_a_pi05_whose_weights_do_not_fit_is_named_not_deployed_with_random_weights(trained_pi05, tmp_path):
    """LeRobot's PI05Policy.from_pretrained prints a failed load and returns fresh weights; deploy refuses."""
    import shutil

    from safetensors.torch import save_file

    from umibridge.deploy import DeployError
    from umibridge.deploy.policies import LeRobotPolicy

    moved = tmp_path / "policy"
    shutil.copytree(trained_pi05["summary"]["policy"], moved)
    weights = load_file(str(moved / "model.safetensors"))
    key = sorted(k for k in weights if k.endswith("time_mlp_in.weight"))[0]
    weights[key] = torch.zeros(weights[key].shape[0], weights[key].shape[1] + 1)  # a shape LeRobot cannot load
    save_file(weights, str(moved / "model.safetensors"))
    with pytest.raises(DeployError, match=f"{key}.*did not load"):
        LeRobotPolicy(moved, task="t", device="cpu")


def test_the_exported_pi05_is_rolled_out_by_evaluate_policy(trained_pi05, tmp_path):
    """``umibridge evaluate-policy`` takes the π0.5 folder as it takes SmolVLA's: a rollout with its chunk executed."""
    from umibridge import cli

    out = tmp_path / "eval"
    rc = cli.main(["evaluate-policy", f"--policy={trained_pi05['summary']['policy']}", "--tasks=[shirt_folding]",
                   "--rollouts=1", "--max_seconds=0.3", "--render_size=32", f"--out={out}", "--executor.workers=1",
                   "--progress=false"])
    assert rc == 0
    record = json.loads((out / "rollouts.jsonl").read_text())
    summary = json.loads((out / "evaluation.json").read_text())
    assert summary["policy"]["path"] == str(trained_pi05["summary"]["policy"]) and record["ticks"] == 9
    assert 1 <= record["inferences"] <= 9 and not record["success"]
