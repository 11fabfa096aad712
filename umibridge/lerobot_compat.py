"""Every use of LeRobot internals, behind small named functions, for the LeRobot release they were read from.

The writer's fast paths (umibridge/converters/writer.py) reach past LeRobot's documented API: they
hand a dataset's writer our own streaming encoder, memoize its task lookup and skip a no-op
``embed_images``. Those are not API and may change in any release, so:

* :func:`require_lerobot_version` refuses a LeRobot outside :data:`SUPPORTED_LEROBOT` at import, with
  :class:`LeRobotVersionError` naming the version found and the one expected;
* :func:`check_lerobot_internals` checks, before the first patch, that every module attribute and
  signature listed in :data:`REACHED_INTERNALS` is there, and raises :class:`LeRobotInternalsError`
  naming each one that is not. A patch of an attribute LeRobot no longer reads would otherwise do
  nothing, silently (LeRobot 0.4.4 kept the streaming encoder on the dataset, 0.7 on its writer:
  setting the old attribute left LeRobot's own encoder running).

That check runs the first time a function here needs LeRobot's dataset modules, not when this module
is imported: importing ``lerobot.datasets.dataset_writer`` takes 9-10 s on 2 cores (measured, LeRobot
0.7.1), which ``umibridge --help`` and every light stage would pay otherwise.

The LeRobot version is part of each converted unit's config hash (``converters/pipeline.py``):
units written by another LeRobot release are re-converted, never merged with this one's.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import inspect
import logging
from collections.abc import Callable
from functools import lru_cache
from typing import Any

from packaging.version import Version

SUPPORTED_LEROBOT = ("0.7",)  # major.minor releases whose internals were read (0.7.1 tested)
MINIMUM_LEROBOT = "0.7.1"
log = logging.getLogger(__name__)


class LeRobotVersionError(ImportError):
    """The installed LeRobot is not a release whose internals this module uses."""


class LeRobotInternalsError(ImportError):
    """An attribute or signature of LeRobot that umibridge patches or calls is missing or changed."""


def installed_lerobot_version() -> str | None:
    """The installed LeRobot distribution's version (None: not installed)."""
    try:
        return importlib.metadata.version("lerobot")
    except importlib.metadata.PackageNotFoundError:
        return None


def require_lerobot_version(found: str | None) -> None:
    """Raise :class:`LeRobotVersionError` unless ``found`` is a supported LeRobot release.

    Raises:
        LeRobotVersionError: naming both versions (or that LeRobot is missing) and the fix.
    """
    wanted = f"lerobot>={MINIMUM_LEROBOT},<0.8"
    if found is not None:
        version = Version(found)
        if f"{version.major}.{version.minor}" in SUPPORTED_LEROBOT and version >= Version(MINIMUM_LEROBOT):
            return
    what = "LeRobot is not installed" if found is None else f"found lerobot {found}"
    raise LeRobotVersionError(f"umibridge needs {wanted} ({what}): its writer relies on internals of that release "
                              f"(umibridge/lerobot_compat.py). Install it with `pip install '{wanted}'`.")


require_lerobot_version(installed_lerobot_version())


# (module, attribute path, what umibridge does with it). Each is checked by check_lerobot_internals.
REACHED_INTERNALS: tuple[tuple[str, str, str], ...] = (
    ("lerobot.datasets.dataset_writer", "embed_images",
     "wrapped by skip_empty_image_embedding (the name DatasetWriter._save_episode_data calls)"),
    ("lerobot.datasets.dataset_writer", "DatasetWriter", "its _streaming_encoder is replaced by use_streaming_encoder"),
    ("lerobot.datasets.lerobot_dataset", "LeRobotDataset.create", "called with rgb_encoder= and encoder_threads="),
    ("lerobot.datasets.dataset_metadata", "LeRobotDatasetMetadata.get_task_index",
     "memoized per dataset by remember_task_indices"),
    ("lerobot.datasets.video_utils", "StreamingVideoEncoder",
     "the interface EpisodeVideoEncoder implements (start_episode, feed_frame, finish_episode, ...)"),
    ("lerobot.configs.video", "RGBEncoderConfig.get_codec_options", "codec options of our encoder"),
    ("lerobot.datasets.compute_stats", "sample_indices", "the frames LeRobot's episode stats sample"),
    ("lerobot.datasets.compute_stats", "auto_downsample_height_width", "LeRobot's stats downsampling"),
)
# The private attribute use_streaming_encoder sets, and the DatasetWriter methods that must read it: a
# LeRobot that moved the encoder elsewhere would otherwise run its own encoder and ignore ours, silently.
WRITER_READS = ("_streaming_encoder", ("__init__", "add_frame", "save_episode", "clear_episode_buffer",
                                        "flush_pending_videos"))
# Parameters those callables must still take (name -> required parameter names).
REACHED_SIGNATURES: dict[str, tuple[str, ...]] = {
    "DatasetWriter": ("streaming_encoder",),
    "LeRobotDataset.create": ("rgb_encoder", "encoder_threads", "streaming_encoding", "encoder_drop_on_full"),
    "StreamingVideoEncoder.start_episode": ("video_keys", "temp_dir", "depth_video_keys"),
    "StreamingVideoEncoder.feed_frame": ("video_key", "image"),
    "StreamingVideoEncoder.finish_episode": (),
    "StreamingVideoEncoder.cancel_episode": (),
    "StreamingVideoEncoder.close": (),
    "RGBEncoderConfig.get_codec_options": ("encoder_threads", "as_strings"),
}


def _resolve(module: str, path: str) -> Any:
    obj: Any = importlib.import_module(module)
    for name in path.split("."):
        obj = getattr(obj, name)
    return obj


def missing_internals(reached: tuple[tuple[str, str, str], ...] | None = None,
                      signatures: dict[str, tuple[str, ...]] | None = None) -> list[str]:
    """What of ``reached`` / ``signatures`` (default: :data:`REACHED_INTERNALS` / :data:`REACHED_SIGNATURES`)
    the installed LeRobot lacks (empty: everything is there).
    """
    reached = REACHED_INTERNALS if reached is None else reached
    signatures = REACHED_SIGNATURES if signatures is None else signatures
    problems, found = [], {}
    for module, path, why in reached:
        try:
            found[path] = _resolve(module, path)
        except (ImportError, AttributeError) as e:
            problems.append(f"{module}.{path} ({why}): {type(e).__name__}: {e}")
    for path, params in signatures.items():
        head, _, method = path.partition(".")
        target = found.get(path) or (getattr(found[head], method, None) if head in found and method else None)
        if target is None:
            if not any(path.startswith(p) for p in found):
                continue  # its owner is reported missing above
            problems.append(f"{path}: missing")
            continue
        have = inspect.signature(target).parameters
        if lost := [p for p in params if p not in have]:
            problems.append(f"{path}: no parameter {', '.join(lost)} (has {', '.join(have)})")
    if (writer := found.get("DatasetWriter")) is not None:
        attribute, methods = WRITER_READS
        for method in methods:
            source = inspect.getsource(getattr(writer, method, lambda: None))
            if f"self.{attribute}" not in source:
                problems.append(f"DatasetWriter.{method} no longer uses self.{attribute} "
                                "(use_streaming_encoder sets it)")
    return problems


@lru_cache(maxsize=1)
def check_lerobot_internals() -> None:
    """Check once per process that every LeRobot internal umibridge reaches is there.

    Raises:
        LeRobotInternalsError: listing each missing attribute or changed signature.
    """
    if problems := missing_internals():
        raise LeRobotInternalsError(
            f"lerobot {installed_lerobot_version()} lacks what umibridge's writer patches or calls "
            f"(umibridge/lerobot_compat.py):\n  " + "\n  ".join(problems))


def rgb_encoder_config(vcodec: str, encoder_threads: int | None = None) -> Any:
    """LeRobot's ``RGBEncoderConfig`` for ``vcodec`` with LeRobot's streaming defaults (g=2, crf=30).

    ``"auto"`` is resolved by LeRobot (a hardware encoder where one is available, else SVT-AV1).
    ``encoder_threads`` is not part of the config: LeRobot passes it to ``get_codec_options``.
    """
    check_lerobot_internals()
    from lerobot.configs.video import RGBEncoderConfig

    return RGBEncoderConfig(vcodec=vcodec)


def use_streaming_encoder(dataset: Any, encoder: Any) -> None:
    """Make ``dataset`` (created with ``streaming_encoding=True``) feed its frames to ``encoder``.

    ``encoder`` has the interface of LeRobot's ``StreamingVideoEncoder`` (``start_episode``,
    ``feed_frame``, ``finish_episode``, ``cancel_episode``, ``close``). LeRobot 0.7 keeps the one it
    built in its ``DatasetWriter``'s private ``_streaming_encoder`` and calls it from ``add_frame``,
    ``save_episode``, ``clear_episode_buffer`` and ``flush_pending_videos`` (:data:`WRITER_READS`, checked by :func:`check_lerobot_internals`).
    Building a second ``DatasetWriter`` around ours instead is not safe: the replaced writer's
    ``__del__`` finalizes the metadata both share, and the episode index is then never written.

    Raises:
        LeRobotInternalsError: the dataset has no writer holding LeRobot's streaming encoder (not created
            with ``streaming_encoding=True`` and video features, already finalized, or LeRobot changed).
    """
    check_lerobot_internals()
    from lerobot.datasets.video_utils import StreamingVideoEncoder

    writer = getattr(dataset, "writer", None)
    theirs = getattr(writer, "_streaming_encoder", None)
    if not isinstance(theirs, StreamingVideoEncoder):
        raise LeRobotInternalsError(f"expected the dataset's writer to hold LeRobot's StreamingVideoEncoder in "
                                    f"_streaming_encoder, found {type(theirs).__name__} (create the dataset with "
                                    f"streaming_encoding=True and a video feature)")
    theirs.close()  # never started: its threads start with an episode
    writer._streaming_encoder = encoder


def remember_task_indices(dataset: Any) -> None:
    """Memoize ``dataset.meta.get_task_index`` for the tasks it has found (see :func:`known_task_index_memo`)."""
    check_lerobot_internals()
    dataset.meta.get_task_index = known_task_index_memo(dataset.meta.get_task_index)


def known_task_index_memo(get_task_index: Callable[[str], int | None]) -> Callable[[str], int | None]:
    """``get_task_index`` remembering the tasks it has found (an unknown task is asked again).

    ``save_episode`` looks the task up once per FRAME through a pandas ``.loc`` (25 ms for 270
    frames, measured); an episode has one task, and a task's index never changes once assigned.
    """
    known: dict[str, int] = {}

    def lookup(task: str) -> int | None:
        if task not in known:
            index = get_task_index(task)
            if index is None:
                return None
            known[task] = index
        return known[task]

    return lookup


def skip_empty_image_embedding() -> None:
    """Make LeRobot's ``save_episode`` skip ``embed_images`` on tables without image columns.

    ``save_episode`` runs HF ``datasets``' ``embed_images`` (a per-ROW ``Dataset.map`` of
    ``embed_table_storage``, ~80 ms for a 60-frame episode, measured) even when no column holds
    images. ``embed_table_storage`` only rewrites columns whose feature ``require_storage_embed``
    (HF ``Image``/``Audio``/``Video``); datasets whose videos are mp4 files have none, so the
    per-row map is a pure no-op. Tables that do hold images still go through LeRobot's function.
    LeRobot 0.7's writer imports the function by name from ``io_utils``, so the writer module's
    name is the one replaced. Installed once per process (idempotent).
    """
    check_lerobot_internals()
    import lerobot.datasets.dataset_writer as dataset_writer
    from datasets.features.features import require_storage_embed

    original = dataset_writer.embed_images
    if getattr(original, "skips_empty", False):
        return

    def embed_images(dataset):
        if any(require_storage_embed(f) for f in dataset.features.values()):
            return original(dataset)
        return dataset

    embed_images.skips_empty = True
    dataset_writer.embed_images = embed_images


@lru_cache(maxsize=1)
def default_video_backend() -> str:
    """The LeRobot video backend to read with: ``torchcodec`` where it loads FFmpeg's libraries, else ``pyav``.

    LeRobot picks torchcodec whenever the package is installed, and torchcodec fails at its first
    decode where FFmpeg's shared libraries are missing (a pip-only install); PyAV ships its own.
    """
    try:
        from torchcodec.decoders import VideoDecoder  # noqa: F401 - loads FFmpeg's libraries
    except Exception:  # noqa: BLE001 - any load failure (missing libraries, ABI) means: use PyAV
        return "pyav"
    return "torchcodec"
