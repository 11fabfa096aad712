"""The frozen Stage 1 teacher of Stage 2: wrist latents z* and the forward dynamics F_omega.

Per arm k, from the same demonstration's cached wrist features:

* ``z*_{t,k} = sg[Q_phi(f^W_{t,k}, f^W_{t+Δ,k})]`` (the IDM, no gradient at all);
* ``F_omega(f^W_{t,k}, ẑ_{t,k}, e_UW)`` (the FDM), differentiable in ẑ so that L_policy-dyn trains
  the query head and the VLM prefix, while every teacher parameter stays frozen.

Both domains use the UMI wrist view embedding e_UW: the robot wrist camera plays the role of the
UMI wrist camera (same gripper, same mount). The teacher is kept OUT of the policy's module tree,
so it is never saved with the policy, never switched to train mode and never seen by the optimizer.
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol, runtime_checkable

import torch
from torch import Tensor, nn

UMI_WRIST_VIEW = "UW"


class TeacherLoadError(RuntimeError):
    """A Stage 1 checkpoint cannot be turned into a teacher (missing, unreadable, or no LAM code)."""


@runtime_checkable
class Stage1Model(Protocol):
    """What Stage 2 needs from a Stage 1 latent action model (an ``nn.Module``)."""

    latent_dim: int

    def encode(self, view: str, f_t: Tensor, f_next: Tensor) -> Tensor:
        """IDM: ``z = Q_phi(f_t, f_{t+Δ})``, ``(N, *F), (N, *F) -> (N, latent_dim)``."""
        ...

    def predict_residual(self, f_t: Tensor, z: Tensor, view: str) -> Tensor:
        """FDM: ``Δf̂ = F_omega(f_t, z, e_view)``, ``(N, *F), (N, latent_dim) -> (N, *F)``."""
        ...


class FrozenTeacher(Protocol):
    """The teacher as Stage 2 uses it (see :class:`LamTeacher`)."""

    latent_dim: int

    def wrist_latent(self, f_t: Tensor, f_next: Tensor) -> Tensor:
        """``z* = sg[Q_phi(f^W_t, f^W_{t+Δ})]``, no graph."""
        ...

    def wrist_residual(self, f_t: Tensor, z: Tensor) -> Tensor:
        """``F_omega(f^W_t, z, e_UW)``; gradients reach ``z`` only."""
        ...


class LamTeacher:
    """A Stage 1 model frozen for Stage 2: eval mode, ``requires_grad=False`` on every parameter.

    Args:
        model: a :class:`Stage1Model`.
        wrist_view: the view embedding used for BOTH domains' wrist features (e_UW).
    """

    def __init__(self, model: nn.Module, wrist_view: str = UMI_WRIST_VIEW) -> None:
        if not isinstance(model, Stage1Model):
            raise TeacherLoadError(f"{type(model).__name__} lacks latent_dim / encode / predict_residual")
        self.model = model.eval().requires_grad_(False)
        self.wrist_view = wrist_view
        self.latent_dim = int(model.latent_dim)

    def to(self, device: torch.device | str) -> LamTeacher:
        """Move the frozen model (dtype unchanged: the teacher runs in float32)."""
        self.model.to(device)
        return self

    def wrist_latent(self, f_t: Tensor, f_next: Tensor) -> Tensor:
        """z* under ``no_grad``: the target carries no graph into the teacher or the features."""
        with torch.no_grad():
            return self.model.encode(self.wrist_view, f_t, f_next).float()

    def wrist_residual(self, f_t: Tensor, z: Tensor) -> Tensor:
        """Δf̂ with the graph through the frozen FDM into ``z`` (the teacher's weights need no grad)."""
        if self.model.training:  # someone called .train() on it: dropout would make the target noisy
            self.model.eval()
        return self.model.predict_residual(f_t, z, self.wrist_view)


def load_teacher(checkpoint: str | Path, device: torch.device | str = "cpu") -> LamTeacher:
    """A frozen teacher from a Stage 1 checkpoint folder (safetensors weights + JSON config).

    Raises:
        TeacherLoadError: the folder is missing, or the Stage 1 model code cannot load it.
    """
    path = Path(checkpoint)
    if not path.exists():
        raise TeacherLoadError(f"{path}: no Stage 1 checkpoint there (train one with `umibridge train-lam`)")
    try:
        from umibridge.lam.model import load_lam
    except ImportError as e:
        raise TeacherLoadError(f"the Stage 1 model code (umibridge.lam.model.load_lam) is not available: {e}") from e
    try:
        model = load_lam(path)
    except (OSError, ValueError, KeyError) as e:
        raise TeacherLoadError(f"{path}: cannot load the Stage 1 model: {e}") from e
    return LamTeacher(model).to(device)
