"""Policy adapters: a LeRobot policy's own loss L_R and the VLM prefix hidden states H_t of THAT forward.

The Stage 2 regularizer reads H_t (images, instruction and state, never the action suffix) from the
same forward pass that computes the flow-matching loss, so it costs no extra VLM pass and the
deployed policy is the unmodified LeRobot class. Nothing in LeRobot is patched at class level:

* H_t is taken by a forward hook on the VLM text model's final norm. In SmolVLA and pi0.5 the
  VLM layers only ever see the prefix stream (the action expert has its own layers), so this norm
  fires once per training forward with the prefix alone. The policy's training forward calls the
  joint VLM+expert model as a method, not a module, so a hook on that wrapper would never fire.
* The prefix padding mask is taken by wrapping the instance's ``embed_prefix`` (an instance
  attribute, removed by :meth:`HookedPrefixAdapter.close`; never saved in the state dict).
  Padded language positions hold garbage (their attention rows are fully masked), so every
  consumer of H_t must use this mask.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from torch import Tensor, nn

PI05_INSTALL_HINT = "pi0.5 needs LeRobot's pi extra: pip install 'lerobot[pi]>=0.7.1,<0.8'"


class PolicyAdapterError(RuntimeError):
    """The policy cannot be adapted (unsupported type, missing dependency, hook did not fire)."""


@dataclass
class PolicyForward:
    """One training forward of a policy.

    Attributes:
        loss: the policy's own loss L_R (scalar, flow matching for SmolVLA / pi0.5).
        loss_dict: the policy's logging dict.
        prefix: VLM prefix hidden states H_t ``(B, L, D)`` from the same forward.
        prefix_mask: ``(B, L)`` bool, True where the prefix token is real (not padding).
    """

    loss: Tensor
    loss_dict: dict[str, Any]
    prefix: Tensor
    prefix_mask: Tensor


class PolicyAdapter(Protocol):
    """The two capabilities Stage 2 needs from a policy."""

    policy: nn.Module
    hidden_size: int

    def forward(self, batch: dict[str, Any]) -> PolicyForward:
        """L_R of ``batch`` and the prefix hidden states of that forward."""
        ...

    def close(self) -> None:
        """Remove every hook; the policy is left exactly as LeRobot built it."""
        ...


class HookedPrefixAdapter:
    """Adapter for LeRobot flow-matching VLAs whose VLM text model ends in a ``norm`` module.

    Args:
        policy: the LeRobot policy (``forward(batch) -> (loss, loss_dict)``).
        flow_model: the submodule that owns ``embed_prefix`` (``policy.model``).
        final_norm: the VLM text model's final norm (fires on the prefix stream only).
        hidden_size: width of H_t.
        forward_fn: the policy's own loss forward (default ``policy.forward``); a policy subclass that
            overrides ``forward`` to add the regularizer passes its parent's, e.g.
            ``functools.partial(SmolVLAPolicy.forward, self)``.
    """

    def __init__(self, policy: nn.Module, flow_model: nn.Module, final_norm: nn.Module, hidden_size: int,
                 forward_fn: Callable[[dict[str, Any]], tuple[Tensor, dict]] | None = None) -> None:
        self.policy = policy
        self.hidden_size = hidden_size
        self._forward_fn = forward_fn or policy.forward
        self._flow_model = flow_model
        self._store: dict[str, Tensor] = {}
        self._handle = final_norm.register_forward_hook(self._keep_prefix)
        original = flow_model.embed_prefix

        def embed_prefix(*args, **kwargs):
            out = original(*args, **kwargs)
            self._store["prefix_mask"] = out[1]
            return out

        flow_model.embed_prefix = embed_prefix

    def _keep_prefix(self, module: nn.Module, args: tuple, output: Any) -> None:
        # pi0.5's adaRMS norm returns (hidden, gate); SmolVLA's RMSNorm returns the tensor.
        self._store["prefix"] = output[0] if isinstance(output, tuple) else output

    def forward(self, batch: dict[str, Any]) -> PolicyForward:
        """Run the policy's training forward; see :class:`PolicyForward`.

        Raises:
            PolicyAdapterError: the hooks did not capture the prefix (e.g. a compiled model).
        """
        self._store.clear()
        loss, loss_dict = self._forward_fn(batch)
        if "prefix" not in self._store or "prefix_mask" not in self._store:
            raise PolicyAdapterError("the prefix hooks did not fire during the policy forward "
                                     "(compile_model=True is not supported)")
        prefix, mask = self._store.pop("prefix"), self._store.pop("prefix_mask")
        if prefix.shape[:2] != mask.shape:
            raise PolicyAdapterError(f"prefix {tuple(prefix.shape)} and its mask {tuple(mask.shape)} disagree")
        return PolicyForward(loss=loss, loss_dict=dict(loss_dict), prefix=prefix, prefix_mask=mask.bool())

    def close(self) -> None:
        """Remove the hook and the ``embed_prefix`` wrapper."""
        self._handle.remove()
        self._flow_model.__dict__.pop("embed_prefix", None)
        self._store.clear()


def smolvla_adapter(policy: nn.Module, forward_fn: Callable | None = None) -> HookedPrefixAdapter:
    """Adapter for ``lerobot.policies.smolvla.SmolVLAPolicy`` (H_t = the SmolVLM text model's final norm)."""
    text_model = policy.model.vlm_with_expert.get_vlm_model().text_model
    return HookedPrefixAdapter(policy, policy.model, text_model.norm, int(text_model.config.hidden_size), forward_fn)


def train_smolvla_vlm_tail(policy: nn.Module) -> int:
    """Let the last VLM text layer(s) and final norm of a SmolVLA whose VLM trains train too; returns their count.

    With ``train_expert_only=False``, LeRobot 0.7's SmolVLA freezes ``text_model.norm`` and the last
    text layer (two when the expert has half the layers) "to avoid unused params" under DDP: the
    action expert reads each layer's keys and values, never the last layer's output, so L_R cannot
    reach them. H_t is read at that norm (:func:`smolvla_adapter`), so L_align and L_policy-dyn do, and
    the paper trains every θ. Only ``lm_head`` stays frozen (no loss reads it). A policy with its VLM
    frozen, or another policy type, is left as it is.
    """
    if not hasattr(getattr(policy, "model", None), "vlm_with_expert") or policy.config.train_expert_only:
        return 0  # not a SmolVLA (the plugin's subclass is one), or its VLM is frozen
    text_model = policy.model.vlm_with_expert.get_vlm_model().text_model
    tail = [p for p in [*text_model.norm.parameters(), *text_model.layers[-2:].parameters()] if not p.requires_grad]
    for param in tail:
        param.requires_grad = True
    return len(tail)


def pi05_available() -> tuple[bool, str]:
    """Whether LeRobot's pi0.5 can be built here: ``(ok, reason)`` (the reason is the install hint).

    LeRobot 0.7 builds pi0.5 on stock transformers 5 (its ``pi`` extra; no transformers fork any more), so
    importing its modeling module is the whole check.
    """
    try:
        importlib.import_module("lerobot.policies.pi05.modeling_pi05")
    except ImportError as e:
        return False, f"{PI05_INSTALL_HINT} ({type(e).__name__}: {e})"
    return True, ""


def pi05_adapter(policy: nn.Module) -> HookedPrefixAdapter:
    """Adapter for ``lerobot.policies.pi05.PI05Policy`` (H_t = PaliGemma's language model final norm)."""
    language_model = policy.model.paligemma_with_expert.paligemma.language_model
    return HookedPrefixAdapter(policy, policy.model, language_model.norm, int(language_model.config.hidden_size))


ADAPTERS = {"smolvla": smolvla_adapter, "pi05": pi05_adapter}

VLM_MODULES = {"smolvla": "model.vlm_with_expert.vlm.", "pi05": "model.paligemma_with_expert.paligemma."}
"""Parameter-name prefix of each policy's VLM (vision tower, connector, text model, embeddings)."""


def set_trained_parts(config: Any, train_vlm: bool, train_vision_encoder: bool) -> None:
    """Map Stage 2's choice of trained parts onto a LeRobot SmolVLA / pi0.5 config, in place.

    The paper trains every VLA parameter θ with the query head ψ ("Auxiliary losses update the query
    head and VLM prefix, while L_R trains the standard VLA policy path"). SmolVLA's own defaults
    (``train_expert_only=True``, ``freeze_vision_encoder=True``) freeze the whole VLM, so L_align and
    L_policy-dyn could reach only the query head and the state projection: with them, λ = 1 and λ = 0
    predicted actions 1.9e-6 apart on average (0.1 % of their spread) after 300 updates.

    Args:
        config: a ``SmolVLAConfig`` or ``PI05Config`` (both have the two LeRobot fields).
        train_vlm: train the VLM (text layers, embeddings, connector): ``train_expert_only = not train_vlm``.
        train_vision_encoder: train the vision tower too: ``freeze_vision_encoder = not train_vision_encoder``.

    Raises:
        PolicyAdapterError: the config has neither field (a policy type Stage 2 does not know).
    """
    if train_vision_encoder and not train_vlm:
        raise PolicyAdapterError("the vision tower cannot train with the VLM frozen (LeRobot's train_expert_only "
                                 "freezes the whole VLM)")
    for name in ("train_expert_only", "freeze_vision_encoder"):
        if not hasattr(config, name):
            raise PolicyAdapterError(f"{type(config).__name__} has no {name!r}: cannot choose its trained parts")
    config.train_expert_only = not train_vlm
    config.freeze_vision_encoder = not train_vision_encoder


def trained_parameter_counts(policy: nn.Module, head: nn.Module | None = None) -> dict[str, int]:
    """Trained (``requires_grad``) parameters by group: VLM, the rest of the policy (expert), query head.

    Returns:
        ``{"trained_vlm_params", "trained_expert_params", "trained_head_params"}``; the "expert" group is
        everything of the policy outside its VLM (action expert, state and action projections).
    """
    prefix = VLM_MODULES.get(getattr(policy, "name", None), "model.vlm_with_expert.vlm.")
    vlm = expert = 0
    for name, param in policy.named_parameters():
        if param.requires_grad:
            if name.startswith(prefix):
                vlm += param.numel()
            else:
                expert += param.numel()
    trained_head = sum(p.numel() for p in head.parameters() if p.requires_grad) if head is not None else 0
    return {"trained_vlm_params": vlm, "trained_expert_params": expert, "trained_head_params": trained_head}


def adapt(policy: nn.Module) -> HookedPrefixAdapter:
    """The adapter for a LeRobot policy, chosen by its registered ``name``.

    Raises:
        PolicyAdapterError: the policy type has no adapter, or pi0.5 cannot be imported.
    """
    name = getattr(policy, "name", None)
    if name not in ADAPTERS:
        raise PolicyAdapterError(f"no Stage 2 adapter for policy type {name!r}; supported: {sorted(ADAPTERS)}")
    if name == "pi05":
        ok, reason = pi05_available()
        if not ok:
            raise PolicyAdapterError(reason)
    return ADAPTERS[name](policy)


def make_policy(policy_type: str, config: Any) -> nn.Module:
    """Build a LeRobot policy of ``policy_type`` ("smolvla" | "pi05") from its config.

    A ``PI05Config`` from :func:`umibridge.policy.tiny_pi05.tiny_pi05_config` builds the stock ``PI05Policy`` at
    the tiny sizes its folder names (:func:`umibridge.lerobot_compat.pi05_sizes_for`).

    Raises:
        PolicyAdapterError: unknown type, or pi0.5 where LeRobot's pi0.5 does not import
            (checked before the build, with the install command).
    """
    if policy_type == "smolvla":
        from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

        policy = SmolVLAPolicy(config)
        train_smolvla_vlm_tail(policy)
        return policy
    if policy_type == "pi05":
        ok, reason = pi05_available()
        if not ok:
            raise PolicyAdapterError(reason)
        from lerobot.policies.pi05.modeling_pi05 import PI05Policy

        from umibridge.lerobot_compat import pi05_sizes_for

        with pi05_sizes_for(config):  # a config naming a tiny PaliGemma folder builds those sizes, else the stock ones
            return PI05Policy(config)
    raise PolicyAdapterError(f"unknown policy type {policy_type!r}; supported: {sorted(ADAPTERS)}")


__all__ = [
    "PI05_INSTALL_HINT",
    "HookedPrefixAdapter",
    "PolicyAdapter",
    "PolicyAdapterError",
    "PolicyForward",
    "adapt",
    "make_policy",
    "pi05_adapter",
    "pi05_available",
    "set_trained_parts",
    "smolvla_adapter",
    "train_smolvla_vlm_tail",
    "trained_parameter_counts",
]
