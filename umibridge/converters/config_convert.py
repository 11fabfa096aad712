"""The config of the convert stage: one :class:`ConvertConfig` for ``convert <source>`` and ``convert all``.

Each source extends it beside its reader (``egodex/config_egodex.py``, ...) with the options only
it has. ``convert all`` is the same class with ``sources`` set: ``src`` is then a raw tree
``SRC/<source>/`` and every listed source is converted to ``OUT/<source>``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from umibridge.config import ConfigError, unknown_choice
from umibridge.executors import ExecutorConfig

# raw sub-folder of each source under RAW/ (docs/formats/raw_layouts.md), in conversion order
RAW_FOLDERS = {"egodex": "egodex", "hifi_umi": "hifi_umi", "marvin": "marvin"}
ALL_SOURCES_VCODEC = "h264"  # `convert all` and the demo: NVDEC-friendly and ~3x faster to encode on 2 cores than AV1
VCODECS = ("libsvtav1", "h264", "hevc", "h264_nvenc", "hevc_nvenc", "auto")

# Fields that say WHERE and HOW FAST to run, not WHAT to produce: excluded from the config hash,
# so changing them never invalidates finished work.
RUN_FIELDS = frozenset(
    {"src", "out", "sources", "staging", "tasks", "executor", "encoder_threads", "overwrite", "keep_units"}
)


@dataclass
class ConvertExecutorConfig(ExecutorConfig):
    """:class:`~umibridge.executors.ExecutorConfig` with a conversion's defaults (``--executor.*``).

    A Slurm or Ray rank asks for 4 CPUs (the decode threads of three cameras plus their encoders keep
    about that many busy) at 1950 MB each, a common per-core share of cluster nodes. A subclass, not a
    ``default_factory``: draccus builds a nested config from its class defaults as soon as one of its
    fields is given on the command line, so a factory's values would be lost to ``--executor.kind slurm``.
    """

    cpus_per_task: int = 4
    """CPUs per Slurm or Ray task (4: three cameras' decode threads and their encoders)."""
    mem_per_cpu: str | None = "1950M"
    """Slurm ``--mem-per-cpu`` (None: the cluster's default)."""


@dataclass
class ConvertConfig:
    """Options shared by every converter (each source extends it beside its reader)."""

    source_name: ClassVar[str | None] = None  # the registered converter a subclass configures

    src: Path = Path("raw")
    """the source's raw tree (e.g. ``RAW/egodex``); with ``sources``, the raw tree ``RAW``."""
    out: Path = Path("datasets/out")
    """the LeRobot dataset to write (replaced atomically when finished); with ``sources``, the datasets folder
    (``OUT/<source>`` each)."""
    sources: list[str] | None = None
    """None: ``src`` holds one source, the one of this config's class (``EgoDexConfig``, ...). A list (plain
    ``ConvertConfig`` only; what ``umibridge convert all`` sets): the sources of the raw tree ``src`` to convert, in
    :data:`RAW_FOLDERS` order; a listed source without its folder is skipped. The fields here apply to each; a
    source's own options keep their defaults."""
    fps: int = 30
    """output frame rate; streams are resampled onto ``k / fps`` (integer: LeRobot's rule)."""
    resolution: str = "224x224"
    """output frame size ``HxW`` (or one number for square frames)."""
    vcodec: str = "libsvtav1"
    """LeRobot video codec: ``libsvtav1`` (LeRobot's default, smallest files) or ``h264`` / ``hevc`` for datasets
    decoded on NVDEC GPUs (docs/engineering.md, "Performance anchors")."""
    executor: ConvertExecutorConfig = field(default_factory=ConvertExecutorConfig)
    """where the shards run (``--executor.kind local|slurm|ray``, ``--executor.workers``: parallel conversion processes,
    ...); see :class:`ConvertExecutorConfig` for the defaults."""
    tasks: int | None = None
    """number of datatrove shards (default: 1 for one worker, else ``4 * workers``; at most one per episode)."""
    staging: Path | None = None
    """folder of per-episode units and manifests (default: ``.<out name>.staging`` beside out; with ``sources``:
    ``<out>.staging/<source>``)."""
    repo_id: str | None = None
    """the repo id recorded in the dataset (and used by ``publish``; default ``umibridge/<source>``; not with
    ``sources``)."""
    encoder_threads: int | None = None
    """threads per video encoder (None: the cores one rank has, see ``pipeline.default_encoder_threads``; the codec's
    default for one local worker). The thread count changes the bitstream, so the resolved count is part of the
    units' config hash."""
    overwrite: bool = False
    """allow a run to replace an existing dataset with one of fewer episodes (without it, such a run is refused and the
    old dataset stays)."""
    keep_units: bool = False
    """keep each unit's one-episode dataset in staging after the assembly (only their small manifests are kept
    otherwise): an added or changed episode then re-converts only itself, at the cost of the staging holding a second
    copy of the dataset."""

    def __post_init__(self) -> None:
        self.src, self.out = Path(self.src), Path(self.out)
        if not isinstance(self.fps, int) or self.fps <= 0:
            raise ConfigError(f"fps must be a positive integer (LeRobot stores integer fps), got {self.fps!r}")
        self.hw  # noqa: B018 - parse the resolution now to fail before any I/O
        if self.vcodec not in VCODECS:
            raise unknown_choice("vcodec", self.vcodec, VCODECS)
        if self.sources is not None:
            if self.source_name is not None:
                raise ConfigError(f"sources is for a raw tree of several sources (a plain ConvertConfig); this "
                                  f"{type(self).__name__} converts {self.source_name} from src")
            for name in self.sources:
                if name not in RAW_FOLDERS:
                    raise unknown_choice("source", name, list(RAW_FOLDERS))
            if self.repo_id is not None:
                raise ConfigError("repo_id names one dataset; with sources each dataset is umibridge/<source> "
                                  "(convert a source alone to give it a repo id)")

    @property
    def hw(self) -> tuple[int, int]:
        """The output ``(height, width)``."""
        text = str(self.resolution).lower().replace(" ", "")
        try:
            parts = [int(p) for p in text.split("x")]
        except ValueError:
            raise ConfigError(f"resolution must look like 224x224 or 224, got {self.resolution!r}") from None
        if len(parts) == 1:
            parts = parts * 2
        if len(parts) != 2 or min(parts) < 16 or any(p % 2 for p in parts):
            raise ConfigError(f"resolution must be two even sizes >= 16 (HxW), got {self.resolution!r}")
        return parts[0], parts[1]

    @property
    def staging_dir(self) -> Path:
        """Where per-episode units and datatrove logs live (kept between runs: it is the resume state)."""
        return Path(self.staging) if self.staging else self.out.with_name(f".{self.out.name}.staging")

    def content_fields(self) -> dict[str, Any]:
        """The fields that change the output: the config hash is computed from these only."""
        d = {k: v for k, v in dataclasses.asdict(self).items() if k not in RUN_FIELDS}
        d["resolution"] = list(self.hw)
        return d
