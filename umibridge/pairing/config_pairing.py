"""Typed config of ``umibridge pair`` (draccus; validated in ``__post_init__``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from umibridge.config import ConfigError, unknown_choice

FEATURE_KINDS = ("cls", "pooled", "grid")
BACKENDS = ("numba", "torch")
CENTERINGS = ("group", "episode", "episode_std", "none")


@dataclass
class PairConfig:
    """Ego-UMI pairing by DTW in feature space."""

    datasets: Path = Path("outputs/demo/datasets")
    """folder holding the converted LeRobot datasets (``<datasets>/egodex``, ``<datasets>/hifi_umi``)."""
    features: Path = Path("outputs/demo/features")
    """the feature cache folder (read through ``umibridge.features.FeatureStore``)."""
    out: Path = Path("outputs/demo/pairs")
    """output folder (pair table, paired dataset, plots, manifest)."""
    ground_truth: Path | None = None
    """optional ``RAW/ground_truth`` for evaluation (never used for pairing itself)."""
    ego_dataset: str = "egodex"
    """dataset name of the bare-hand clips."""
    umi_dataset: str = "hifi_umi"
    """dataset name of the UMI clips."""
    camera: str = "head"
    """camera role compared (the head-mounted view in both)."""
    group_keys: list[str] = field(default_factory=lambda: ["operator", "scene", "task_name"])
    """episode metadata keys that form candidate groups (never all-pairs)."""
    feature_kind: str = "grid"
    """``cls`` tokens, ``pooled`` patches (mean over the patch grid) or ``grid``: the patch grid average-pooled to
    ``grid_side x grid_side`` cells and flattened, which keeps WHERE things are. On the small synthetic world
    ``grid`` 4x4 assigned 27 of 27 true pairs right, CLS 20 (docs/pairing.md, "Descriptors")."""
    grid_side: int = 4
    """cells per side of the ``grid`` descriptor (capped at the cached patch grid)."""
    center: str = "group"
    """remove the mean descriptor of each group's side (``group``), of each episode (``episode``; ``episode_std`` also
    divides each dimension by its std over the episode: for worlds lit per recording, docs/pairing.md "The study
    world") or nothing (``none``).
    Bare hands and the UMI gripper look different everywhere in the frame, and a scene looks the same in every take:
    both are static offsets shared by a whole side of a group, while what tells take k from take k' is what remains.
    On the tiny synthetic world (random-weight encoder) ``group`` turned 3 of 4 true pairs from the runner-up into
    the clear row minimum."""
    pca_components: int = 0
    """0 = no PCA; else components fitted on a frame sample."""
    pca_sample_frames: int = 4096
    """frames drawn (evenly over episodes) to fit the PCA."""
    resample_hz: float = 10.0
    """common grid rate in Hz (0 = keep the store's rows; then both rates must match)."""
    path_motion_s: float = 0.4
    """for the warping path of an accepted pair only, the descriptor gets its time derivative appended, weighted as the
    change over this many seconds (0 = off). It halves the path's frame error on the small world (5.7 -> 3.4 frames)
    but, used for matching, it cost one correct assignment of 27, so the matching costs are computed without it."""
    band_s: float | None = None
    """optional Sakoe-Chiba radius in seconds (None = unconstrained DTW; tslearn widens the band by the length
    difference, so a band changed nothing measurable here)."""
    threshold: float = 0.7
    """minimum confidence to keep a pair: both its cost and its margin must reach this quantile of the null groups'
    assignments (see matching.py), so at most 1 - threshold (0.03 on the demo world at 0.7) of the matches of a group
    without the true partner are accepted, and a swap inside an ambiguous group is not."""
    null_groups: int = 24
    """null groups (ego clips of group A x UMI clips of group B != A) sampled to calibrate the confidence; each costs
    |A_ego| x |B_umi| DTWs."""
    delta_s: float = 1.0
    """the LAM interval: each training sample is an aligned (t, t + delta_s) pair."""
    sample_stride_s: float = 1.0
    """spacing of the sample anchors along the ego clip (delta_s = non-overlapping)."""
    backend: str = "numba"
    """``numba`` (CPU) or ``torch`` (batched all-pairs costs, e.g. on a GPU)."""
    device: str = "cpu"
    """torch device for the ``torch`` backend."""
    workers: int = 1
    """threads for the numba DTWs (the kernels release the GIL); pin BLAS to 1 thread then."""
    seed: int = 0
    """seed of the PCA and null-group samples."""
    overwrite: bool = False
    """recompute even when the completion manifest matches."""

    def __post_init__(self) -> None:
        for name in ("datasets", "features", "out", "ground_truth"):
            value = getattr(self, name)
            if value is not None and not isinstance(value, Path):
                setattr(self, name, Path(value))
        if self.feature_kind not in FEATURE_KINDS:
            raise unknown_choice("feature kind", self.feature_kind, FEATURE_KINDS)
        if self.center not in CENTERINGS:
            raise unknown_choice("centering", self.center, CENTERINGS)
        if self.backend not in BACKENDS:
            raise unknown_choice("DTW backend", self.backend, BACKENDS)
        if not self.group_keys:
            raise ConfigError("group_keys must name at least one metadata key (all-pairs matching is not allowed)")
        if self.resample_hz < 0 or self.delta_s <= 0 or self.sample_stride_s <= 0:
            raise ConfigError("resample_hz must be >= 0 and delta_s, sample_stride_s > 0")
        if not 0.0 <= self.threshold <= 1.0:
            raise ConfigError(f"threshold must be in [0, 1], got {self.threshold}")
        if self.band_s is not None and self.band_s < 0:
            raise ConfigError(f"band_s must be >= 0, got {self.band_s}")
        if self.pca_components < 0 or self.null_groups < 0 or self.workers < 1 or self.grid_side < 1:
            raise ConfigError("pca_components and null_groups must be >= 0, workers and grid_side >= 1")
        if self.path_motion_s < 0:
            raise ConfigError(f"path_motion_s must be >= 0, got {self.path_motion_s}")
