"""Typed config of ``umibridge eval-lam`` (draccus): Table II of a trained Stage 1 run."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from umibridge.config import ConfigError

# Held-out UMI samples evaluated and training-split samples for the error normalisation, the probes and the
# baselines; ``train-lam``'s end-of-run held-out action errors use the same counts, so its figures are
# ``eval-lam``'s wrist, gripper, head and mean-action columns.
MAX_SAMPLES = 4000
PROBE_SAMPLES = 4000
BATCH_SIZE = 128


@dataclass
class LamEvalConfig:
    """Stage 1 evaluation (``umibridge eval-lam --help``)."""

    run: Path = Path("outputs/demo/lam")
    """the ``train-lam`` output folder (its ``config.json`` and latest checkpoint)."""
    out: Path | None = None
    """where ``eval.json``, ``table.md`` and the PNG go (default ``RUN/eval``)."""
    features: str | None = None
    """override the run's inputs (default: as trained)."""
    datasets: Path | None = None
    """override the run's inputs (default: as trained)."""
    pairs: Path | None = None
    """override the run's inputs (default: as trained)."""
    filter: Path | None = None
    """override the run's inputs (default: as trained)."""
    tolerance_s: float = 0.5
    """a retrieval hit is the query's own episode within this many seconds of its instant."""
    max_samples: int = MAX_SAMPLES
    """held-out UMI samples evaluated (evenly spaced over all valid instants)."""
    probe_samples: int = PROBE_SAMPLES
    """training-split samples for the normalization, the probes and the baselines."""
    ridge: float = 1e-3
    """ridge penalty of the probes (relative to the mean feature variance)."""
    phase_bins: int = 10
    """bins of normalized episode time in the task + phase baseline."""
    batch_size: int = BATCH_SIZE
    """samples per model call."""
    device: str = "auto"
    """``auto`` (CUDA when present), ``cpu`` or ``cuda``."""

    def __post_init__(self) -> None:
        self.run = Path(self.run)
        self.out = self.run / "eval" if self.out is None else Path(self.out)
        if not (self.run / "config.json").is_file():
            raise ConfigError(f"--run {self.run}: no config.json (not a train-lam output folder)")
        if self.tolerance_s < 0 or self.max_samples < 10 or self.probe_samples < 10 or self.batch_size < 1:
            raise ConfigError("tolerance_s must be >= 0; max_samples, probe_samples >= 10; batch_size >= 1")
        if self.device not in ("auto", "cpu", "cuda"):
            raise ConfigError(f"device must be auto, cpu or cuda, got {self.device!r}")
