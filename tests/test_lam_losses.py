"""Stage 1 losses against hand computations, gradient routing per variant, masked arms (tiny tensors)."""

from __future__ import annotations

import itertools
import math

import pytest
import torch

from umibridge.lam.config_lam import FEATURE_L1S
from umibridge.lam.losses import (
    VARIANTS,
    LossWeights,
    action_loss,
    carries_terms,
    feature_loss,
    residual_loss,
    stage1_losses,
)
from umibridge.lam.model import MIN_ANGLE_SCALE, ActionNormalizer, LamModelConfig, LatentActionModel
from umibridge.losses import feature_residual_loss, geodesic_distance, rot6d_to_matrix

D, N, H, B = 8, 4, 3, 5


def tiny_model(seed: int = 0) -> LatentActionModel:
    torch.manual_seed(seed)
    return LatentActionModel(LamModelConfig(feature_dim=D, grid=N, token_grid=2, width=16, latent_dim=8,
                                            idm_layers=1, fdm_layers=1, heads=2, horizon=H))


def rand_pair(g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.randn(B, N, N, D, generator=g), torch.randn(B, N, N, D, generator=g)


def rand_actions(g: torch.Generator) -> torch.Tensor:
    a = torch.randn(B, 2, H, 10, generator=g) * 0.1
    a[..., 3:9] = torch.tensor([1.0, 0, 0, 0, 1, 0]) + 0.1 * a[..., 3:9]
    return a


def batches(seed: int = 0) -> dict[str, dict]:
    g = torch.Generator().manual_seed(seed)
    umi = {"features": {"head": rand_pair(g), "left_wrist": rand_pair(g), "right_wrist": rand_pair(g)},
           "actions": rand_actions(g), "arm_mask": torch.ones(B, 2)}
    ego = {"features": {"ego": rand_pair(g)}, "actions": None, "arm_mask": torch.ones(B, 2)}
    paired = {"features": {"ego": rand_pair(g), "head": rand_pair(g)}, "actions": None, "arm_mask": torch.ones(B, 2)}
    return {"umi": umi, "ego": ego, "paired": paired}


def rot_z(theta: float) -> torch.Tensor:
    c, s = math.cos(theta), math.sin(theta)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def test_feature_residual_loss_is_l1_plus_beta_cosine():
    a = torch.tensor([[1.0, 2.0, -1.0], [0.5, 0.0, 0.0]])
    b = torch.tensor([[0.0, 2.0, 1.0], [1.0, 1.0, 0.0]])
    l1 = torch.tensor([(1 + 0 + 2) / 3, (0.5 + 1 + 0) / 3])
    cos = torch.tensor([(0 + 4 - 1) / (math.sqrt(6) * math.sqrt(5)), 0.5 / (0.5 * math.sqrt(2))])
    expected = l1 + 0.2 * (1 - cos)
    torch.testing.assert_close(feature_residual_loss(a, b, reduction="none"), expected)
    torch.testing.assert_close(feature_residual_loss(a, b), expected.mean())


@pytest.mark.parametrize("theta", [0.0, 0.3, 1.5, math.pi - 1e-3, math.pi - 1e-6])
def test_geodesic_from_rot6d_rows_including_near_pi(theta):
    R1, R2 = rot_z(0.2), rot_z(0.2 + theta)
    r6d = R2[:2].reshape(6) * 3.0  # first two ROWS, scaled: Gram-Schmidt must undo the scale
    got = geodesic_distance(R1, rot6d_to_matrix(r6d))
    assert abs(float(got) - theta) < 2e-6


@pytest.mark.parametrize(("rotation_loss", "angle_scale", "rotation_term"), [
    ("geodesic", 0.2, 0.4),  # the angle in radians, whatever the scale
    ("scaled", 0.2, 2.0 - 0.5),  # 0.4 / 0.2 = 2 units: Huber's linear part
    ("scaled", 0.8, 0.5 * 0.5**2),  # 0.5 units: its quadratic part
])
def test_action_loss_is_weighted_huber_geodesic_huber(rotation_loss, angle_scale, rotation_term):
    model = tiny_model()
    model.action_norm.angle.fill_(angle_scale)
    with torch.no_grad():  # D_U outputs a fixed chunk: weight 0, bias = the prediction
        model.action_decoder.weight.zero_()
        pred = torch.zeros(H, 10)
        pred[:, :3] = torch.tensor([0.5, -2.0, 0.0])  # |err| 0.5 (quadratic) and 2.0 (linear) on Huber δ=1
        pred[:, 3:9] = rot_z(0.4)[:2].reshape(6).float()
        pred[:, 9] = 3.0
        model.action_decoder.bias.copy_(pred.reshape(-1))
    target = torch.zeros(1, H, 10)
    target[..., 3:9] = torch.tensor([1.0, 0, 0, 0, 1, 0])
    target[..., 9] = 1.0
    w = LossWeights(position=2.0, rotation=3.0, gripper=5.0, rotation_loss=rotation_loss)
    huber_dp = (0.5 * 0.5**2 + (2.0 - 0.5) + 0.0) / 3
    huber_g = 2.0 - 0.5
    expected = 2.0 * huber_dp + 3.0 * rotation_term + 5.0 * huber_g
    got = action_loss(model, torch.zeros(1, 8), target, 0, w)
    assert abs(float(got.detach()) - expected) < 1e-5


def test_action_normalizer_fits_the_rms_rotation_angle_per_step():
    norm = ActionNormalizer(horizon=2)
    chunks = torch.zeros(3, 2, 2, 10)
    angles = torch.tensor([[0.1, 0.3], [0.2, 0.0], [0.2, 0.0]])  # (sample, step); arm 1 never turns
    for n, k in itertools.product(range(3), range(2)):
        chunks[n, 0, k, 3:9] = rot_z(float(angles[n, k]))[:2].reshape(6).float()
        chunks[n, 1, k, 3:9] = torch.tensor([1.0, 0, 0, 0, 1, 0])
    norm.fit(chunks)
    expected = angles.pow(2).mean(0).sqrt()
    assert torch.allclose(norm.angle[0], expected, atol=1e-6)
    assert torch.equal(norm.angle[1], torch.full((2,), MIN_ANGLE_SCALE))  # the floor keeps the term finite


def test_exchange_terms_route_latents_and_view_embeddings():
    model, b = tiny_model(), batches()["umi"]
    calls = []
    original = model.predict_residual

    def recording(f_t, z, view, slots=None):
        calls.append((view, None if slots is None else tuple(bool(s) for s in slots)))
        return original(f_t, z, view, slots)

    model.predict_residual = recording
    terms = stage1_losses(model, "umi", b["features"], b["actions"], b["arm_mask"])
    model.predict_residual = original
    # dyn head, then per arm: own wrist, head latent -> wrist, wrist latent -> head.
    assert calls == [("head", None), ("wrist", (True, False)), ("wrist", (True, False)), ("head", None),
                     ("wrist", (False, True)), ("wrist", (False, True)), ("head", None)]
    f = b["features"]
    z_head = model.encode(*f["head"])
    to_wrist = to_head = 0.0
    for arm, view in enumerate(("left_wrist", "right_wrist")):
        z_wrist = model.encode(*f[view])[:, arm]
        slots = torch.tensor([arm == 0, arm == 1])
        to_wrist = to_wrist + residual_loss(model, *f[view], z_head, "wrist", slots).mean()
        swapped = z_head.clone()
        swapped[:, arm] = z_wrist
        to_head = to_head + residual_loss(model, *f["head"], swapped, "head").mean()
    torch.testing.assert_close(terms["hw_head_to_wrist"], to_wrist)
    torch.testing.assert_close(terms["hw_wrist_to_head"], to_head)
    pb = batches()["paired"]
    eh = stage1_losses(model, "paired", pb["features"], None, pb["arm_mask"])
    z_e, z_h = model.encode(*pb["features"]["ego"]), model.encode(*pb["features"]["head"])
    torch.testing.assert_close(eh["eh_ego_to_head"], residual_loss(model, *pb["features"]["head"], z_e, "head").mean())
    torch.testing.assert_close(eh["eh_head_to_ego"], residual_loss(model, *pb["features"]["ego"], z_h, "ego").mean())
    assert set(terms) == {"dyn_head", "dyn_wrist", "act_head", "act_wrist", "hw_head_to_wrist",
                          "hw_wrist_to_head", "total"}


def _grads(model) -> dict[str, bool]:
    parts = {"decoder": ["action_decoder"], "idm": ["idm", "arm_queries", "to_latent"], "fdm": ["fdm", "fdm_out"]}
    out = {}
    for part, prefixes in parts.items():
        out[part] = any(p.grad is not None and p.grad.abs().sum() > 0 for n, p in model.named_parameters()
                        if n.split(".")[0] in prefixes)
    return out


@pytest.mark.parametrize("feature_l1", FEATURE_L1S)  # the paper preset's "sum" routes exactly as "mean"
@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_gradient_routing_per_variant(variant, feature_l1):
    uses_u = VARIANTS[variant][1]
    for source, b in batches().items():
        model = tiny_model()
        terms = stage1_losses(model, source, b["features"], b["actions"], b["arm_mask"], variant,
                              weights=LossWeights(feature_l1=feature_l1))
        if not terms["total"].requires_grad:  # e.g. a paired batch in a variant without L_EH
            assert source == "paired" and not VARIANTS[variant][3]
            continue
        terms["total"].backward()
        got = _grads(model)
        assert got["decoder"] == (uses_u and source == "umi"), (variant, source)  # L_EH never reaches D_U
        assert got["idm"] and got["fdm"], (variant, source)


def test_masked_arms_contribute_exactly_zero():
    model = tiny_model()
    b = batches()["umi"]
    mask = torch.tensor([[1.0, 0.0]] * B)  # right arm idle everywhere
    feats = {v: (a.clone().requires_grad_(), c.clone().requires_grad_()) for v, (a, c) in b["features"].items()}
    actions = b["actions"].clone().requires_grad_()
    terms = stage1_losses(model, "umi", feats, actions, mask)
    terms["total"].backward()
    assert float(feats["right_wrist"][0].grad.abs().sum()) == 0.0
    assert float(feats["right_wrist"][1].grad.abs().sum()) == 0.0
    assert float(actions.grad[:, 1].abs().sum()) == 0.0
    assert float(actions.grad[:, 0].abs().sum()) > 0.0
    # Changing everything of the idle arm leaves every term unchanged.
    feats2 = {v: (a.detach().clone(), c.detach().clone()) for v, (a, c) in feats.items()}
    feats2["right_wrist"] = (feats2["right_wrist"][0] + 5.0, feats2["right_wrist"][1] * -3.0)
    actions2 = actions.detach().clone()
    actions2[:, 1, :, :3] += 10.0
    terms2 = stage1_losses(model, "umi", feats2, actions2, mask)
    for k in terms:
        assert terms[k].detach().item() == terms2[k].detach().item(), k
    none = stage1_losses(model, "umi", feats2, actions2, torch.zeros(B, 2))
    for k in ("act_head", "act_wrist", "hw_head_to_wrist", "hw_wrist_to_head", "dyn_wrist"):
        assert none[k].detach().item() == 0.0, k


@pytest.mark.parametrize("train", [False, True])
def test_encoder_forward_equals_the_module_bit_for_bit(train):
    from umibridge.lam.model import encoder_forward

    torch.manual_seed(0)
    model = LatentActionModel(LamModelConfig()).train(train)
    x = torch.randn(6, 17, 64, requires_grad=True)
    for encoder in (model.idm, model.fdm):
        ours, theirs = encoder_forward(encoder, x), encoder(x)
        assert torch.equal(ours, theirs)
        g_ours, = torch.autograd.grad(ours.square().sum(), x)
        g_theirs, = torch.autograd.grad(theirs.square().sum(), x)
        torch.testing.assert_close(g_ours, g_theirs, rtol=1e-5, atol=1e-6)


def test_feature_loss_sum_is_the_paper_l1_per_token_and_mean_is_unchanged():
    g = torch.Generator().manual_seed(3)
    a, b = torch.randn(B, 6, D, generator=g), torch.randn(B, 6, D, generator=g)
    cos = torch.nn.functional.cosine_similarity(a, b, dim=-1)
    summed = feature_loss(a, b, "sum")
    assert summed.shape == (B, 6)
    assert torch.allclose(summed, (a - b).abs().sum(-1) + 0.2 * (1 - cos), atol=1e-6)
    assert torch.equal(feature_loss(a, b, "mean"), feature_residual_loss(a, b, reduction="none"))
    # the two forms differ by D in the L1 term only
    assert torch.allclose(summed - feature_loss(a, b, "mean"), (a - b).abs().mean(-1) * (D - 1), atol=1e-5)
    with pytest.raises(ValueError, match="feature_l1"):
        feature_loss(a, b, "max")


def test_stage1_losses_follow_feature_l1():
    model, data = tiny_model(), batches()
    mean = stage1_losses(model, "umi", **data["umi"], weights=LossWeights(feature_l1="mean"))
    summed = stage1_losses(model, "umi", **data["umi"], weights=LossWeights(feature_l1="sum"))
    for k in ("dyn_head", "dyn_wrist", "hw_head_to_wrist", "hw_wrist_to_head"):
        assert summed[k] > mean[k] * 2  # L1 summed over D = 8 features
    for k in ("act_head", "act_wrist"):
        assert torch.equal(summed[k], mean[k])


def test_presets_paper_literal_forms_and_latent_wider_than_the_decoder():
    from umibridge.config import ConfigError
    from umibridge.geometry import ARM_DIM
    from umibridge.lam.config_lam import LamTrainConfig

    paper = LamTrainConfig(preset="paper")
    assert (paper.feature_l1, paper.rotation_loss, paper.latent_dim) == ("sum", "geodesic", 512)
    small = LamTrainConfig(preset="cpu-small")
    assert (small.feature_l1, small.rotation_loss) == ("mean", "scaled")
    for cfg in (paper, small):  # D_U: R^d -> R^(H x 10); d must exceed it or L_U can pin the whole latent
        assert cfg.latent_dim > cfg.horizon * ARM_DIM
    assert LamTrainConfig(preset="paper", feature_l1="mean", rotation_loss="scaled").feature_l1 == "mean"
    with pytest.raises(ConfigError):
        LamTrainConfig(feature_l1="max")


@pytest.mark.parametrize(("variant", "source", "carries"), [
    ("full", "paired", True), ("no_eh", "paired", False), ("dynamics_only", "paired", False),
    ("dynamics_only", "umi", True), ("no_action", "ego", True)])
def test_carries_terms_matches_stage1_losses(variant, source, carries):
    model, data = tiny_model(), batches()
    terms = stage1_losses(model, source, **data[source], variant=variant)
    assert carries_terms(variant, source) is carries
    assert (len(terms) > 1) is carries


def test_loss_figure_titles_are_readable(monkeypatch, tmp_path):
    from umibridge.lam import train

    captured = {}
    monkeypatch.setattr(train, "save_png", lambda fig, path: captured.setdefault("fig", fig) and str(path))
    records = [{"step": s, "lr": 1e-3, "grad_norm": 1.0, "seconds": 0.1, "total": 2.0 / s, "dyn_head": 1.0 / s,
                "eh_ego_to_head": 0.5 / s, "total_umi": 2.0} for s in (10, 20)]
    train.plot_loss_curves(records, tmp_path / "loss.png", "no_hw")
    fig = captured["fig"]
    titles = {ax.get_title() for ax in fig.axes}
    assert {"L_dyn (UMI head)", "L_EH ego→head", "L_S1 total (all batches)"} <= titles
    assert fig._suptitle.get_text() == "Stage 1 (LAM) losses: variant no_hw, 20 updates"
