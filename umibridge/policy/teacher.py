"""The frozen Stage 1 teacher of Stage 2: wrist latents z* and the forward dynamics F_omega.

Per arm k, from the same demonstration's cached wrist features:

* ``z*_{t,k} = sg[Q_phi(f^W_{t,k}, f^W_{t+Δ,k})]`` (the IDM, no gradient at all);
* ``F_omega(f^W_{t,k}, ẑ_{t,k}, e_UW)`` (the FDM), differentiable in ẑ so that L_policy-dyn trains
  the query head and the VLM prefix, while every teacher parameter stays frozen.

Both domains use the UMI wrist view embedding e_UW: the robot wrist camera plays the role of the
UMI wrist camera (same gripper, same mount). The teacher is kept OUT of the policy's module tree,
so it is never saved with the policy, never switched to train mode and never seen by the optimizer.

The targets z* and Δf^W depend only on the frozen teacher and the cached features, so given a key
per sample (which cached pair of rows it read) they are computed once per (sample, arm) and then
read back from a :class:`TargetCache` (docs/policy.md has the measured saving).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Hashable, Iterable, Sequence
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file
from torch import Tensor, nn

from umibridge.config import InputError
from umibridge.io import read_json

log = logging.getLogger(__name__)

UMI_WRIST_VIEW = "wrist"
"""Name of the UMI wrist view embedding e_UW in the Stage 1 model's view table."""
LATEST = "latest.json"
STATE = "state.json"
WEIGHTS = "model.safetensors"
TARGET_CACHE_BYTES = 2 << 30
"""Default budget of the teacher-target cache: z* (d floats) and Δf^W (g² x D floats) per (sample, arm);
2 GiB holds ~1 M demo-size rows or ~40 k rows of a ViT-B/14 cache (48 KiB of Δf each)."""


class TeacherLoadError(InputError, RuntimeError):
    """A Stage 1 checkpoint cannot be turned into a teacher (missing, unreadable, or no LAM code)."""


class TeacherMismatchError(TeacherLoadError):
    """The teacher reads other features than the Stage 2 data gives (feature kind or shape)."""


class NonFiniteTeacherError(TeacherLoadError):
    """The teacher's weights hold NaN or Inf: every target it gives would be NaN."""


@runtime_checkable
class Stage1Model(Protocol):
    """What Stage 2 needs from a Stage 1 latent action model (an ``nn.Module``).

    Features are the cache's pooled grids ``(N, n, n, D)``; residuals live on the model's own token
    grid, hence :meth:`residual_target`.
    """

    def encode(self, f_t: Tensor, f_next: Tensor) -> Tensor:
        """IDM Q_phi: per-arm latents ``(N, 2, d)`` (left, right) from one view's ``(t, t+Δ)``."""
        ...

    def predict_residual(self, f_t: Tensor, z: Tensor, view: str, slots: Tensor | None = None) -> Tensor:
        """FDM F_omega: Δf̂ from f_t, the latents in arm slots ``(N, 2, d)`` and e_view.

        ``slots`` = present arms, ``(2,)`` bool for every row or ``(N, 2)`` bool per row.
        """
        ...

    def residual_target(self, f_t: Tensor, f_next: Tensor) -> Tensor:
        """Δf = f_{t+Δ} − f_t in the FDM's output space."""
        ...


class FrozenTeacher(Protocol):
    """The teacher as Stage 2 uses it, one wrist view of one arm per row (see :class:`LamTeacher`)."""

    latent_dim: int

    def wrist_latent(self, f_t: Tensor, f_next: Tensor, arm: Tensor, keys: Sequence[Hashable] | None = None
                     ) -> Tensor:
        """``z*_k = sg[Q_phi(f^W_t, f^W_{t+Δ})]_k`` of arm ``arm`` per row, ``(N, d)``, no graph.

        ``keys``: one hashable per row naming its (sample, arm) pair of cached rows; a teacher may
        return a row computed earlier for the same key.
        """
        ...

    def wrist_residual(self, f_t: Tensor, z: Tensor, arm: Tensor) -> Tensor:
        """``F_omega(f^W_t, z, e_UW)`` with ``z (N, d)`` in slot ``arm``; gradients reach ``z`` only."""
        ...

    def residual_target(self, f_t: Tensor, f_next: Tensor, keys: Sequence[Hashable] | None = None) -> Tensor:
        """``Δf^W`` in the space :meth:`wrist_residual` predicts (``keys`` as in :meth:`wrist_latent`)."""
        ...


class TargetCache:
    """Rows of a frozen function of the cached features, memoized by key within a byte budget.

    Once the budget is full, new keys are computed every time and not stored (nothing is evicted:
    random sampling gives an LRU no better hit rate than keeping the first rows). A
    :meth:`freeze` cache stores nothing more: what a key returns then no longer depends on which
    batch first met it (a batched matmul's rounding can depend on its row count), so a resumed run
    computes exactly what an uninterrupted one did.

    Args:
        max_bytes: most bytes of stored rows.
    """

    def __init__(self, max_bytes: int = TARGET_CACHE_BYTES) -> None:
        self.max_bytes = max_bytes
        self.bytes = 0
        self.hits = self.misses = 0
        self.frozen = False
        self._rows: dict[Hashable, Tensor] = {}

    def freeze(self) -> None:
        """Store no more rows (see the class docstring)."""
        self.frozen = True

    def full(self) -> bool:
        """Whether the budget is spent (within one row of a typical size)."""
        if not self._rows:
            return self.max_bytes <= 0
        row = next(iter(self._rows.values()))
        return self.bytes + row.numel() * row.element_size() > self.max_bytes

    def __len__(self) -> int:
        return len(self._rows)

    def lookup(self, keys: Sequence[Hashable], compute: Callable[[Tensor], Tensor], device: torch.device) -> Tensor:
        """The row of every key on ``device``; ``compute(index)`` gives the rows at ``index`` for the misses.

        Stored rows live in host memory, so the budget never competes with the policy for GPU memory.
        """
        stored = [self._rows.get(key) for key in keys]
        if all(row is not None for row in stored):  # the steady state: one stack and one copy to device
            self.hits += len(keys)
            return torch.stack(stored).to(device)
        missing = [i for i, row in enumerate(stored) if row is None]
        self.hits += len(keys) - len(missing)
        self.misses += len(missing)
        fresh: dict[int, Tensor] = {}
        if missing:
            rows = compute(torch.tensor(missing, dtype=torch.long, device=device))
            for i, row in zip(missing, rows, strict=True):
                fresh[i] = row
                size = row.numel() * row.element_size()
                if not self.frozen and keys[i] not in self._rows and self.bytes + size <= self.max_bytes:
                    self._rows[keys[i]] = row.to("cpu", copy=True)  # its own storage: the batch is freed
                    self.bytes += size
        return torch.stack([fresh[i] if i in fresh else self._rows[key].to(device) for i, key in enumerate(keys)])


class LamTeacher:
    """A Stage 1 model frozen for Stage 2: eval mode, ``requires_grad=False`` on every parameter.

    A wrist camera sees one arm, so its latent is read at that arm's IDM query and the FDM gets
    only that arm's slot, as in Stage 1.

    Args:
        model: a :class:`Stage1Model`.
        wrist_view: the view embedding used for BOTH domains' wrist features (e_UW).
        delta_s: the Stage 1 interval Δ, if known (the trainer checks the data against it).
        cache_bytes: budget of each target cache (z*, Δf^W), used where rows come with keys.

    Raises:
        TeacherLoadError: ``model`` lacks the Stage 1 interface.
        NonFiniteTeacherError: its weights hold NaN or Inf.
    """

    def __init__(self, model: nn.Module, wrist_view: str = UMI_WRIST_VIEW, delta_s: float | None = None,
                 cache_bytes: int = TARGET_CACHE_BYTES) -> None:
        if not isinstance(model, Stage1Model):
            raise TeacherLoadError(f"{type(model).__name__} lacks encode / predict_residual / residual_target")
        from umibridge.lam.checkpoint import non_finite_tensors

        bad = non_finite_tensors(model.state_dict())
        if bad:  # a NaN teacher trained a policy with 47 of its 124 tensors NaN, and exported it
            raise NonFiniteTeacherError(f"the teacher's weights hold NaN or Inf in {len(bad)} tensors "
                                        f"({', '.join(bad[:5])}): train the Stage 1 model again")
        self.model = model.eval().requires_grad_(False)
        self.wrist_view = wrist_view
        self.delta_s = delta_s
        cfg = getattr(model, "cfg", None)
        self.latent_dim = int(getattr(model, "latent_dim", None) or cfg.latent_dim)
        self.latent_cache, self.residual_cache = TargetCache(cache_bytes), TargetCache(cache_bytes)

    @property
    def feature_shape(self) -> tuple[int, ...] | None:
        """The per-row feature shape the model reads, ``(n, n, D)`` for a Stage 1 LAM; None when it does not say."""
        cfg = getattr(self.model, "cfg", None)
        if cfg is None or not hasattr(cfg, "grid") or not hasattr(cfg, "feature_dim"):
            return None
        return (int(cfg.grid), int(cfg.grid), int(cfg.feature_dim))

    def to(self, device: torch.device | str) -> LamTeacher:
        """Move the frozen model (dtype unchanged: the teacher runs in float32); the caches stay in host memory."""
        self.model.to(device)
        return self

    def _frozen(self) -> nn.Module:
        if self.model.training:  # someone called .train() on it: dropout would make the targets noisy
            self.model.eval()
        return self.model

    def precompute(self, samples: Iterable[dict[str, Tensor]], batch_size: int = 256) -> int:
        """Fill both target caches from every sample's wrist features, then freeze them.

        The rows go through the teacher in a fixed order and fixed chunks, so two runs over the same
        samples cache bit-identical targets (see :class:`TargetCache`); a run stops early when the
        budget is spent, and the rest is computed in each batch.

        Args:
            samples: dicts with ``wrist.f_t`` / ``wrist.f_next`` ``(K, *F)``, ``wrist.mask`` ``(K,)`` and
                ``wrist.key`` (the data's per-sample rows; see ``umibridge.policy.data.wrist_sample``).
            batch_size: rows per teacher call.

        Returns:
            The (sample, arm) rows cached.
        """
        device = next(self.model.parameters()).device
        chunk: list[tuple[tuple[int, ...], Tensor, Tensor, int]] = []

        def flush() -> None:
            keys = [c[0] for c in chunk]
            f_t = torch.stack([c[1] for c in chunk]).to(device).float()
            f_next = torch.stack([c[2] for c in chunk]).to(device).float()
            self.wrist_latent(f_t, f_next, torch.tensor([c[3] for c in chunk], device=device), keys)
            self.residual_target(f_t, f_next, keys)
            chunk.clear()

        for sample in samples:
            if self.latent_cache.full() or self.residual_cache.full():
                break
            owner = tuple(sample["wrist.key"].tolist())
            for arm in sample["wrist.mask"].bool().nonzero().flatten().tolist():
                chunk.append(((*owner, arm), sample["wrist.f_t"][arm], sample["wrist.f_next"][arm], arm))
            if len(chunk) >= batch_size:
                flush()
        if chunk:
            flush()
        self.latent_cache.freeze()
        self.residual_cache.freeze()
        return len(self.latent_cache)

    def wrist_latent(self, f_t: Tensor, f_next: Tensor, arm: Tensor, keys: Sequence[Hashable] | None = None
                     ) -> Tensor:
        """z* under ``inference_mode``: the target carries no graph into the teacher or the features.

        With ``keys`` (one per row), rows seen before come from :attr:`latent_cache`.
        """
        if keys is not None:
            return self.latent_cache.lookup(keys, lambda i: self.wrist_latent(f_t[i], f_next[i], arm[i]), f_t.device)
        self._frozen()
        with torch.inference_mode():  # a target: no graph, no version counters
            z = self.model.encode(f_t, f_next)
            z = z[torch.arange(z.shape[0], device=z.device), arm].float()
        return z.clone()  # an ordinary tensor again, usable in the autograd graph of L_align

    def wrist_residual(self, f_t: Tensor, z: Tensor, arm: Tensor) -> Tensor:
        """Δf̂ with the graph through the frozen FDM into ``z`` (the teacher's weights need no grad).

        One FDM call for every row: each row's latent sits in its own arm's slot and only that
        slot is present (per-row slots), exactly as a call per arm would compute it; one call
        instead of two halves the per-op overhead that dominates at Stage 2's batch sizes.
        """
        self._frozen()
        slots = torch.nn.functional.one_hot(arm, 2).bool()
        in_slots = z.unsqueeze(1) * slots.unsqueeze(-1).to(z.dtype)  # the absent slot is dropped by the FDM
        return self.model.predict_residual(f_t, in_slots, self.wrist_view, slots)

    def residual_target(self, f_t: Tensor, f_next: Tensor, keys: Sequence[Hashable] | None = None) -> Tensor:
        """Δf^W on the FDM's grid (no graph); with ``keys``, rows seen before come from :attr:`residual_cache`."""
        if keys is not None:
            return self.residual_cache.lookup(keys, lambda i: self.residual_target(f_t[i], f_next[i]), f_t.device)
        self._frozen()
        with torch.inference_mode():
            target = self.model.residual_target(f_t, f_next).float()
        return target.clone()


def checkpoint_folder(path: str | Path) -> Path:
    """The Stage 1 checkpoint step folder for a run folder, its ``checkpoints/`` or a step folder.

    In a run folder, the newest step folder that loads (``latest.json`` emptied, or naming a deleted or
    truncated folder, falls back to the previous checkpoint with a warning).

    Raises:
        TeacherLoadError: nothing there looks like a Stage 1 checkpoint, or none of them loads.
    """
    path = Path(path)
    if (path / WEIGHTS).is_file() and (path / STATE).is_file():
        return path
    for root in (path / "checkpoints", path):
        if (root / LATEST).is_file() or any(root.glob("step_*")):
            from umibridge.lam.checkpoint import newest_intact

            folder, skipped = newest_intact(root, (WEIGHTS, STATE))
            if folder is None:
                raise TeacherLoadError(f"--teacher {path}: no Stage 1 checkpoint under {root} loads "
                                       f"({'; '.join(skipped)}); train one with `umibridge train-lam`")
            for reason in skipped:
                log.warning("teacher: skipping damaged Stage 1 checkpoint %s", reason)
            return folder
    raise TeacherLoadError(f"--teacher {path}: no Stage 1 checkpoint there ({WEIGHTS} + {STATE}, or "
                           f"checkpoints/{LATEST}); train one with `umibridge train-lam`")


def load_teacher(checkpoint: str | Path, device: torch.device | str = "cpu") -> LamTeacher:
    """A frozen teacher from a Stage 1 checkpoint (``model.safetensors`` + ``state.json``'s ``model_config``).

    Raises:
        TeacherLoadError: no checkpoint, the Stage 1 model code is absent, or the weights do not fit.
        NonFiniteTeacherError: the weights hold NaN or Inf.
    """
    folder = checkpoint_folder(checkpoint)
    try:
        from umibridge.lam.model import LamModelConfig, LatentActionModel
    except ImportError as e:
        raise TeacherLoadError(f"the Stage 1 model code (umibridge.lam.model) is not available: {e}") from e
    try:
        state: dict[str, Any] = read_json(folder / STATE)
        model = LatentActionModel(LamModelConfig(**state["model_config"]))
        model.load_state_dict(load_file(str(folder / WEIGHTS)), strict=True)
    except (OSError, KeyError, TypeError, ValueError, RuntimeError, SafetensorError) as e:
        raise TeacherLoadError(f"{folder}: cannot load the Stage 1 model: {e}") from e
    delta_s = state.get("config", {}).get("delta_s")
    return LamTeacher(model, delta_s=None if delta_s is None else float(delta_s)).to(device)
