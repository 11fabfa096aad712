"""Stage 1 test helpers: a small LAM config over the tiny world (the world itself is ``conftest.lam_world``)."""

from __future__ import annotations

from pathlib import Path

from umibridge.lam.config_lam import LamTrainConfig

SMALL_MODEL = {"token_grid": 2, "width": 16, "latent_dim": 8, "idm_layers": 1, "fdm_layers": 1, "heads": 2}


def config(world, out: Path, **kw) -> LamTrainConfig:
    """A seconds-long ``cpu-small``-shaped run on ``world`` (override any field with ``kw``)."""
    base = {"features": str(world["features"]), "datasets": world["datasets"], "pairs": world["pairs"],
            "filter": world["filter"], "out": out, "steps": 4, "batch_size": 4, "warmup_steps": 1, "align_start": 0,
            "log_every": 1, "checkpoint_every": 2, "progress": False, "threads": 1, **SMALL_MODEL}
    return LamTrainConfig(**{**base, **kw})
