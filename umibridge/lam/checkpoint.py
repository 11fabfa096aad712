"""The reader of a ``train-lam`` run folder: where its checkpoints are, and the trained model.

A run folder holds ``config.json``, ``summary.json``, ``metrics.jsonl`` and
``checkpoints/step_XXXXXXX/`` (``model.safetensors``, ``optimizer.safetensors``, ``state.json``)
with ``checkpoints/latest.json`` naming the newest; docs/lam.md, "Trainer and checkpoints".
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file

from umibridge.features.store import FeatureStore
from umibridge.io import read_json
from umibridge.lam.model import LamModelConfig, LatentActionModel

CHECKPOINTS = "checkpoints"
LATEST = "latest.json"


class FeatureStoreMismatchError(RuntimeError):
    """The checkpoint was trained on another feature store (fingerprints differ)."""


class CheckpointError(RuntimeError):
    """The run folder has no checkpoint."""


def latest_checkpoint(run: str | Path) -> Path:
    """The folder of the run's newest checkpoint.

    Raises:
        CheckpointError: no ``checkpoints/latest.json`` under ``run``.
    """
    latest = Path(run) / CHECKPOINTS / LATEST
    if not latest.is_file():
        raise CheckpointError(f"{latest} not found: the run has no checkpoint (train one with `umibridge train-lam`)")
    return latest.parent / read_json(latest)["path"]


def check_fingerprint(checkpoint: Path, state: dict[str, Any], store: FeatureStore) -> None:
    """Refuse a checkpoint whose ``state.json`` names another feature store than ``store``.

    Raises:
        FeatureStoreMismatchError: the fingerprints differ.
    """
    trained, here = state["feature_store_fingerprint"], store.fingerprint()
    if trained != here:
        raise FeatureStoreMismatchError(
            f"{checkpoint} was trained on feature store {trained[:12]}, {store.root} is {here[:12]}; "
            "use the same cache or start a new --out")


def load_model(run: str | Path, store: FeatureStore,
               device: torch.device | str = "cpu") -> tuple[LatentActionModel, dict[str, Any]]:
    """The latest checkpoint's model (eval mode) and its ``state.json``.

    Raises:
        CheckpointError: the run has no checkpoint.
        FeatureStoreMismatchError: it was trained on another feature store than ``store``.
    """
    path = latest_checkpoint(run)
    state = read_json(path / "state.json")
    check_fingerprint(path, state, store)
    model = LatentActionModel(LamModelConfig(**state["model_config"]))
    model.load_state_dict(load_file(str(path / "model.safetensors")))
    return model.to(device).eval(), state
