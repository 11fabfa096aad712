"""The converter contract: the episode unit, the validated episode, the named rejection and :class:`Converter`.

A converter is three small functions behind :class:`Converter`:

* ``discover(cfg)`` lists the episodes of a raw tree as :class:`EpisodeRef` units of work (cheap:
  file names and headers only);
* ``load(ref, cfg)`` checks ONE episode completely (keys, shapes, dtypes, finite values,
  strictly increasing timestamps, equal stream lengths) and returns an :class:`Episode` whose
  numeric columns are in memory and whose images are a lazy, streaming iterator, or raises
  :class:`RejectedEpisode` with a named reason;
* ``features(cfg)`` declares the LeRobot schema without touching any file.

Its config is a :class:`~umibridge.converters.config_convert.ConvertConfig` subclass; the shared
checks, frame helpers and resampling are in :mod:`~umibridge.converters.checks`,
:mod:`~umibridge.converters.frames` and :mod:`~umibridge.converters.resample`, the registry in
:mod:`~umibridge.converters.registry`. The writer (:mod:`umibridge.converters.writer`) turns an
:class:`Episode` into a LeRobot dataset and the pipeline (:mod:`umibridge.converters.pipeline`)
schedules, resumes and aggregates.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from umibridge.converters.config_convert import ConvertConfig

__all__ = ["REJECTION_REASONS", "Converter", "Episode", "EpisodeRef", "RejectedEpisode"]

REJECTION_REASONS: frozenset[str] = frozenset(
    {
        "nan_pose",  # NaN/Inf in a pose, joint or gripper stream
        "non_monotonic_timestamps",  # a stream's timestamps do not strictly increase
        "stream_length_mismatch",  # streams of one episode disagree on length or time coverage
        "truncated_hdf5",  # h5py cannot open or read the file
        "mp4_unreadable",  # the container cannot be opened or decoded (e.g. no moov atom)
        "mp4_missing",  # an EgoDex hdf5 without its paired mp4
        "missing_key",  # a required group / array / attribute is absent
        "episode_ends_mismatch",  # UMI meta/episode_ends disagrees with the data arrays
        "bad_shape",  # an array's shape or dtype differs from the documented layout
        "image_unreadable",  # a stored JPEG / JPEG-XL frame does not decode
        "kinematics_config_mismatch",  # the Marvin file names a kinematics config we do not have
        "too_short",  # fewer than 2 frames after resampling (no action can be formed)
        "bad_metadata",  # a metadata sidecar is not JSON, has a field of the wrong type, or an implausible fps
        "unreadable_input",  # any other read failure of the raw input (message in `detail`)
        "joint_out_of_limits",  # a joint angle outside the kinematics config's limits
        "non_rigid_transform",  # a 4x4 transform whose rotation block is not a rotation (scale, shear, mirror)
        "bad_intrinsics",  # a camera matrix of the wrong shape, non-finite or with a non-positive focal length
        "bad_fps",  # a frame rate that is not finite or outside PLAUSIBLE_FPS
        "fps_mismatch",  # two files of one episode disagree on the frame rate
        "hdf5_missing",  # an EgoDex mp4 without its paired hdf5
        "gripper_out_of_range",  # a gripper width outside the gripper's opening range (unit mix-up, corrupt log)
    }
)


class RejectedEpisode(Exception):
    """An episode that fails input validation; recorded in ``exclusions.jsonl``, the rest convert.

    Args:
        reason: one of :data:`REJECTION_REASONS`.
        detail: a human-readable explanation (which key, which frame, which values).
    """

    def __init__(self, reason: str, detail: str) -> None:
        if reason not in REJECTION_REASONS:
            raise ValueError(f"unknown rejection reason {reason!r}")
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


def worst_outside(values: np.ndarray, lo, hi) -> tuple[tuple[int, ...], int] | None:
    """(index of the value farthest outside ``[lo, hi]``, how many are outside); None when all are inside.

    The range checks of the converters (joint limits, gripper widths) name the worst sample in their
    rejection detail.
    """
    excess = np.maximum(lo - values, values - hi)
    if not np.any(excess > 0):
        return None
    return tuple(int(x) for x in np.unravel_index(int(np.argmax(excess)), excess.shape)), int((excess > 0).sum())


@dataclass(frozen=True)
class EpisodeRef:
    """One unit of work: an episode and the files that define its content.

    Attributes:
        episode_id: the identity shared with the ground-truth sidecar (e.g. ``egodex:part1/pour/3``).
        source_file: the primary raw file, relative to the converter's ``src``.
        input_files: every file whose bytes define this episode, relative to ``src`` (hashed
            into the completion manifest).
        index_in_file: episode number inside a multi-episode file (UMI), else None.
    """

    episode_id: str
    source_file: str
    input_files: tuple[str, ...]
    index_in_file: int | None = None


@dataclass
class Episode:
    """A validated episode ready to be written.

    Attributes:
        ref: the unit it came from.
        task: the language instruction (LeRobot ``task`` column).
        identity: source identity for ``meta/umibridge/episodes.jsonl`` (task_name, scene,
            operator, session, plus source-specific extras).
        columns: non-video features, each ``(n_frames, D)`` float32.
        images: a callable returning a fresh iterator of ``{feature_key: HxWx3 uint8}`` dicts, one
            per output frame; it decodes lazily so memory stays bounded by a few frames.
    """

    ref: EpisodeRef
    task: str
    identity: dict[str, Any]
    columns: dict[str, np.ndarray]
    images: Callable[[], Iterator[dict[str, np.ndarray]]]

    @property
    def n_frames(self) -> int:
        """Number of output frames."""
        return int(next(iter(self.columns.values())).shape[0])


class Converter:
    """Base class of a registered converter (see the module docstring)."""

    name: ClassVar[str] = ""
    version: ClassVar[str] = "0"
    config_class: ClassVar[type[ConvertConfig]] = ConvertConfig
    robot_type: ClassVar[str] = ""
    card_kind: ClassVar[str] = ""

    def features(self, cfg: ConvertConfig) -> dict[str, dict[str, Any]]:
        """The LeRobot ``features`` dict this converter writes."""
        raise NotImplementedError

    def discover(self, cfg: ConvertConfig) -> list[EpisodeRef]:
        """Every episode under ``cfg.src``, sorted by episode id."""
        raise NotImplementedError

    def load(self, ref: EpisodeRef, cfg: ConvertConfig) -> Episode:
        """Validate and prepare one episode; raises :class:`RejectedEpisode`."""
        raise NotImplementedError

    def config_extras(self, cfg: ConvertConfig) -> dict[str, Any]:
        """Extra content identity (e.g. the sha256 of a kinematics config) for the config hash."""
        return {}
