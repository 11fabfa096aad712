"""Every use of LeRobot internals, behind small named functions, for the one LeRobot version they were read from.

The writer's fast paths (umibridge/converters/writer.py) reach past LeRobot's public API: they
replace a dataset's streaming encoder, memoize its task lookup, skip a no-op ``embed_images`` and
reuse LeRobot's private codec settings. Those are not API and may change in any release, so this
module checks the installed version when it is imported and refuses any other one with
:class:`LeRobotVersionError`, naming the version found and the one expected; updating LeRobot
means re-checking each function here against the new source. :func:`ensure_num2words` is the
stand-in that lets the SmolVLM processor of LeRobot's SmolVLA build without ``num2words``.

LeRobot's own modules are imported inside the functions: ``lerobot.datasets.lerobot_dataset``
takes 6-11 s to import on 2 cores (measured), which ``umibridge convert --help`` would pay otherwise.
"""

from __future__ import annotations

import importlib.metadata
import logging
from collections.abc import Callable
from functools import lru_cache
from typing import Any

EXPECTED_LEROBOT_VERSION = "0.4.4"
log = logging.getLogger(__name__)


class LeRobotVersionError(ImportError):
    """The installed LeRobot is not the version whose internals this module uses."""


def installed_lerobot_version() -> str | None:
    """The installed LeRobot distribution's version (None: not installed)."""
    try:
        return importlib.metadata.version("lerobot")
    except importlib.metadata.PackageNotFoundError:
        return None


def require_lerobot_version(found: str | None, expected: str = EXPECTED_LEROBOT_VERSION) -> None:
    """Raise :class:`LeRobotVersionError` unless ``found`` is ``expected``.

    Raises:
        LeRobotVersionError: naming both versions (or that LeRobot is missing) and the fix.
    """
    if found == expected:
        return
    what = "LeRobot is not installed" if found is None else f"found lerobot {found}"
    raise LeRobotVersionError(f"umibridge needs lerobot=={expected} ({what}): its writer relies on internals of "
                              f"that version (umibridge/lerobot_compat.py). Install it with "
                              f"`pip install lerobot=={expected}`.")


require_lerobot_version(installed_lerobot_version())


def codec_options(vcodec: str, g: int, crf: int, preset: int | None = None) -> dict[str, str]:
    """The PyAV encoder options LeRobot's own video writer passes for ``vcodec`` (``_get_codec_options``)."""
    from lerobot.datasets.video_utils import _get_codec_options

    return _get_codec_options(vcodec, g=g, crf=crf, preset=preset)


def use_streaming_encoder(dataset: Any, encoder: Any) -> None:
    """Make ``dataset`` (created with ``streaming_encoding=True``) feed its frames to ``encoder``.

    ``encoder`` has the interface of LeRobot's ``StreamingVideoEncoder`` (``start_episode``,
    ``feed_frame``, ``finish_episode``, ``cancel_episode``, ``close``); LeRobot keeps it in a private
    attribute and calls it from ``add_frame``, ``save_episode`` and ``finalize``.
    """
    dataset._streaming_encoder = encoder


def remember_task_indices(dataset: Any) -> None:
    """Memoize ``dataset.meta.get_task_index`` for the tasks it has found (see :func:`known_task_index_memo`)."""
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
    Installed once per process (idempotent).
    """
    import lerobot.datasets.lerobot_dataset as lerobot_dataset
    from datasets.features.features import require_storage_embed

    original = lerobot_dataset.embed_images
    if getattr(original, "skips_empty", False):
        return

    def embed_images(dataset):
        if any(require_storage_embed(f) for f in dataset.features.values()):
            return original(dataset)
        return dataset

    embed_images.skips_empty = True
    lerobot_dataset.embed_images = embed_images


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


def ensure_num2words() -> None:
    """Make ``SmolVLMProcessor`` constructible where the ``num2words`` package is absent.

    The processor refuses to build without ``num2words`` (the ``smolvla`` extra), yet uses it
    only to spell out frame numbers in VIDEO prompts, which SmolVLA never builds. Where the package
    is missing, the processor module's reference is replaced by ``str`` of the number and a
    warning names the real fix (``pip install 'umibridge[smolvla]'``).
    """
    try:
        import num2words  # noqa: F401
    except ImportError:
        from transformers.models.smolvlm import processing_smolvlm

        if getattr(processing_smolvlm, "num2words", None) is None:
            log.warning("num2words is not installed; SmolVLM video prompts will spell numbers as digits "
                        "(pip install 'umibridge[smolvla]' for the real package)")
            processing_smolvlm.num2words = lambda n, **_: str(n)
