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

import contextlib
import importlib
import importlib.metadata
import inspect
import logging
import threading
from collections.abc import Callable, Iterator
from functools import lru_cache
from pathlib import Path
from typing import Any

from packaging.version import Version

SUPPORTED_LEROBOT = ("0.7",)  # major.minor releases whose internals were read (0.7.1 tested)
MINIMUM_LEROBOT = "0.7.1"
log = logging.getLogger(__name__)


class LeRobotVersionError(ImportError):
    """The installed LeRobot is not a release whose internals this module uses."""


class LeRobotInternalsError(ImportError):
    """An attribute or signature of LeRobot that umibridge patches or calls is missing or changed."""


class WeightsNotLoadedError(RuntimeError):
    """A policy LeRobot loaded does not hold the weights of its file (:func:`check_weights_loaded`)."""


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
    ("lerobot.datasets.dataset_reader", "DatasetReader._query_videos",
     "overridden by read_cameras_from (the frame store), called by decode_dataset_videos"),
    ("lerobot.policies.common.vla_utils", "resize_with_pad", "SmolVLA's image resize, replayed by the frame store"),
    ("lerobot.policies.common.vla_utils", "resize_with_pad_torch", "pi0.5's image resize, replayed by the frame store"),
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
    "DatasetReader._query_videos": ("query_timestamps", "ep_idx"),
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


def rgb_encoder_config(vcodec: str) -> Any:
    """LeRobot's ``RGBEncoderConfig`` for ``vcodec`` with LeRobot's streaming defaults (g=2, crf=30).

    ``"auto"`` is resolved by LeRobot (a hardware encoder where one is available, else SVT-AV1). The
    encoder threads are not part of the config: LeRobot passes them to ``get_codec_options``.
    """
    check_lerobot_internals()
    from lerobot.configs.video import RGBEncoderConfig

    return RGBEncoderConfig(vcodec=vcodec)


def use_streaming_encoder(dataset: Any, encoder: Any) -> None:
    """Make ``dataset`` (created with ``streaming_encoding=True``) feed its frames to ``encoder``.

    ``encoder`` has the interface of LeRobot's ``StreamingVideoEncoder`` (``start_episode``,
    ``feed_frame``, ``finish_episode``, ``cancel_episode``, ``close``). LeRobot 0.7 keeps the one it
    built in its ``DatasetWriter``'s private ``_streaming_encoder`` and calls it from ``add_frame``,
    ``save_episode``, ``clear_episode_buffer`` and ``flush_pending_videos`` (:data:`WRITER_READS`,
    checked by :func:`check_lerobot_internals`).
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


# ----------------------------------------------------------------------------- the frame store's reader hooks
def decode_dataset_videos(dataset: Any, episode: int, query_timestamps: dict[str, list[float]]) -> dict[str, Any]:
    """Decode ``{video key: [episode timestamps]}`` of one episode exactly as the dataset's items are decoded.

    LeRobot's own ``DatasetReader._query_videos`` (timestamp shift into the episode's file, tolerance, backend),
    bypassing a frame store attached with :func:`read_cameras_from`. Returns ``{key: (T, C, H, W)}`` float frames
    (``(C, H, W)`` for one timestamp).
    """
    check_lerobot_internals()
    from lerobot.datasets.dataset_reader import DatasetReader

    return DatasetReader._query_videos(dataset._ensure_reader(), query_timestamps, episode)


def read_cameras_from(dataset: Any, cameras: tuple[str, ...], read: Callable[[str, int, list[float]], Any]) -> None:
    """Serve ``cameras`` of ``dataset``'s items from ``read(camera, episode, timestamps)`` instead of its videos.

    The dataset's reader is swapped for a subclass of LeRobot's ``DatasetReader`` that overrides
    ``_query_videos`` only: rows, delta windows, padding masks, image transforms and tasks stay LeRobot's.
    Other video keys are still decoded. The swapped reader pickles (DataLoader workers under ``spawn``) when
    ``read`` does.
    """
    check_lerobot_internals()
    reader = dataset._ensure_reader()
    swapped = _store_backed_reader_class().__new__(_store_backed_reader_class())
    swapped.__dict__.update(reader.__dict__)  # the loaded table and indices, not a second load
    swapped.stored_cameras, swapped.read_stored = tuple(cameras), read
    dataset.reader = swapped


@lru_cache(maxsize=1)
def _store_backed_reader_class() -> type:
    # Built on first use: importing lerobot.datasets costs seconds that light commands should not pay. The
    # module's __getattr__ serves it by name, for pickle.
    from lerobot.datasets.dataset_reader import DatasetReader

    class StoreBackedReader(DatasetReader):
        """LeRobot's reader, with some cameras read through ``read_stored`` (:func:`read_cameras_from`)."""

        stored_cameras: tuple[str, ...] = ()
        read_stored: Callable[[str, int, list[float]], Any]

        def _query_videos(self, query_timestamps: dict[str, list[float]], ep_idx: int) -> dict[str, Any]:
            decode = {k: ts for k, ts in query_timestamps.items() if k not in self.stored_cameras}
            frames = super()._query_videos(decode, ep_idx) if decode else {}
            for key in query_timestamps.keys() - decode.keys():  # squeezed as LeRobot squeezes a decode
                frames[key] = self.read_stored(key, ep_idx, list(query_timestamps[key])).squeeze(0)
            return frames

    StoreBackedReader.__module__, StoreBackedReader.__qualname__ = __name__, "StoreBackedReader"
    return StoreBackedReader


def __getattr__(name: str) -> Any:
    if name == "StoreBackedReader":  # pickle's lookup of the class built on first use
        return _store_backed_reader_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# ----------------------------------------------------------------------------- pi0.5 at the sizes of a folder
# The one patch of LeRobot's policy code (why: umibridge/policy/tiny_pi05.py's module docstring). It lives
# here, beside the writer's, so every reach into LeRobot is in this module and checked before it is used.
PI05_INTERNALS: tuple[tuple[str, str, str], ...] = (
    ("lerobot.policies.pi05.modeling_pi05", "get_gemma_config", "replaced: the folder's Gemma sizes"),
    ("lerobot.policies.pi05.modeling_pi05", "GemmaConfig", "built with the folder's sizes"),
    ("lerobot.policies.pi05.modeling_pi05", "PaliGemmaForConditionalGenerationWithPiGemma",
     "replaced: built with the folder's vocabulary, vision tower and projector"),
    ("lerobot.policies.pi05.modeling_pi05", "PiGemmaForCausalLM", "replaced: built with the folder's vocabulary"),
    ("lerobot.policies.pi05.modeling_pi05", "PI05Policy._convert_openpi_state_dict",
     "maps a weights file's keys for check_weights_loaded"),
)


@lru_cache(maxsize=1)
def check_pi05_internals() -> None:
    """Check once per process that the names :func:`pi05_sizes_from_folder` replaces exist.

    Raises:
        LeRobotInternalsError: naming each one that does not.
    """
    if problems := missing_internals(PI05_INTERNALS, {}):
        raise LeRobotInternalsError(f"lerobot {installed_lerobot_version()} lacks what umibridge's tiny pi0.5 "
                                    f"replaces (umibridge/lerobot_compat.py):\n  " + "\n  ".join(problems))


PALIGEMMA_VARIANT = "gemma_2b"
"""``PI05Config.paligemma_variant``'s default: the folder's PaliGemma text model stands in for it."""
ACTION_EXPERT_VARIANT = "gemma_300m"
"""``PI05Config.action_expert_variant``'s default: the folder's action expert stands in for it."""
EXPERT_DIR = "action_expert"
VISION_SIZE_FIELDS = ("hidden_size", "intermediate_size", "num_hidden_layers", "num_attention_heads", "patch_size")
"""SigLIP fields LeRobot leaves at PaliGemma's so400m defaults (or hard-codes); the image side is the policy's own
``image_resolution``."""
_PATCH_LOCK = threading.RLock()


def is_tiny_paligemma(folder: str | Path) -> bool:
    """Whether ``folder`` is one :func:`build_tiny_paligemma` wrote (a PaliGemma config beside an action expert's).

    A local copy of ``google/paligemma-3b-pt-224`` has a PaliGemma ``config.json`` too, never ``action_expert/``.
    """
    folder = Path(folder).expanduser()
    return (folder / "config.json").is_file() and (folder / EXPERT_DIR / "config.json").is_file()


def tiny_paligemma_folder(config: Any) -> Path | None:
    """The tiny PaliGemma folder a ``PI05Config`` names (``text_tokenizer_name``), or None for a stock-size π0.5."""
    if getattr(config, "type", None) != "pi05":
        return None
    name = getattr(config, "text_tokenizer_name", None)
    if not isinstance(name, str) or not name or not is_tiny_paligemma(name):
        return None
    return Path(name).expanduser()


def _openpi_sizes(gemma: Any) -> dict[str, int]:
    """``modeling_pi05.GemmaConfig``'s arguments (openpi's names) from a transformers ``GemmaConfig``."""
    return {"width": gemma.hidden_size, "depth": gemma.num_hidden_layers, "mlp_dim": gemma.intermediate_size,
            "num_heads": gemma.num_attention_heads, "num_kv_heads": gemma.num_key_value_heads,
            "head_dim": gemma.head_dim}


@contextlib.contextmanager
def pi05_sizes_from_folder(folder: str | Path) -> Iterator[None]:
    """While active, LeRobot's ``PI05Policy`` is built at the sizes written in ``folder`` (the one patch).

    Builds and loads alike: ``PI05Policy(config)`` and ``PI05Policy.from_pretrained(dir)`` inside the block give
    the tiny model. The three names are restored on exit, also after an error. The patched names are globals
    of one module, so the block holds a process-wide lock: a second thread's block waits, but a stock-size
    π0.5 built by another thread meanwhile would get these sizes (umibridge builds policies in one thread).

    Args:
        folder: a folder from :func:`build_tiny_paligemma`.

    Raises:
        ValueError: (inside the block) a config whose variants are not :data:`PALIGEMMA_VARIANT` and
            :data:`ACTION_EXPERT_VARIANT`, which the folder's two models stand in for.
    """
    check_pi05_internals()
    from lerobot.policies.pi05 import modeling_pi05
    from transformers import GemmaConfig, PaliGemmaConfig

    folder = Path(folder).expanduser()
    paligemma = PaliGemmaConfig.from_pretrained(folder)
    expert = GemmaConfig.from_pretrained(folder / EXPERT_DIR)
    gemma_sizes = {PALIGEMMA_VARIANT: _openpi_sizes(paligemma.text_config),
                   ACTION_EXPERT_VARIANT: _openpi_sizes(expert)}

    def get_gemma_config(variant: str):
        if variant not in gemma_sizes:
            raise ValueError(f"{folder} gives sizes for paligemma_variant={PALIGEMMA_VARIANT!r} and "
                             f"action_expert_variant={ACTION_EXPERT_VARIANT!r}, not {variant!r}")
        return modeling_pi05.GemmaConfig(**gemma_sizes[variant])

    stock_paligemma = modeling_pi05.PaliGemmaForConditionalGenerationWithPiGemma
    stock_expert = modeling_pi05.PiGemmaForCausalLM

    def paligemma_of_folder_size(config):
        # LeRobot's config already has the text sizes (from get_gemma_config); these are the ones it hard-codes
        config.vocab_size = config.text_config.vocab_size = paligemma.text_config.vocab_size
        config.image_token_index = paligemma.image_token_index
        for name in VISION_SIZE_FIELDS:
            setattr(config.vision_config, name, getattr(paligemma.vision_config, name))
        config.vision_config.projection_dim = config.text_config.hidden_size  # the projector feeds the text model
        return stock_paligemma(config=config)

    def expert_of_folder_size(config):
        config.vocab_size = expert.vocab_size  # its embeddings are dropped by LeRobot; its LM head stays
        return stock_expert(config=config)

    patches = {"get_gemma_config": get_gemma_config,
               "PaliGemmaForConditionalGenerationWithPiGemma": paligemma_of_folder_size,
               "PiGemmaForCausalLM": expert_of_folder_size}
    with _PATCH_LOCK:
        saved = {name: getattr(modeling_pi05, name) for name in patches}
        for name, value in patches.items():
            setattr(modeling_pi05, name, value)
        try:
            yield
        finally:
            for name, value in saved.items():
                setattr(modeling_pi05, name, value)


def pi05_sizes_for(config: Any) -> contextlib.AbstractContextManager:
    """The context to build or load the policy of ``config`` in: the tiny sizes it names, else nothing.

    Args:
        config: any LeRobot policy config; only a ``PI05Config`` naming a tiny folder changes what is built.
    """
    folder = tiny_paligemma_folder(config)
    return contextlib.nullcontext() if folder is None else pi05_sizes_from_folder(folder)


def pi05_file_keys(policy: Any, shapes: dict[str, tuple[int, ...]]) -> dict[str, str]:
    """``{policy key: file key}``: how ``PI05Policy.from_pretrained`` maps the keys of a weights file.

    Its loader renames OpenPI checkpoints' keys (``lerobot/pi05_base``) with ``_convert_openpi_state_dict``.
    Run on tensors of the file's shapes on the meta device (no memory, no read), each value keeps its
    identity through a rename; a value the conversion copies (a tied embedding) maps to no file key and is
    left out. A native LeRobot export keeps its keys.
    """
    import torch

    check_pi05_internals()
    placeholders = {key: torch.empty(shape, device="meta") for key, shape in shapes.items()}
    source = {id(t): key for key, t in placeholders.items()}
    converted = policy._convert_openpi_state_dict(placeholders)
    return {new: source[id(t)] for new, t in converted.items() if id(t) in source}


def check_weights_loaded(policy: Any, weights_file: str | Path, sample: int = 16) -> None:
    """Check that a loaded ``PI05Policy`` holds the tensors of its ``weights_file`` (``model.safetensors``).

    LeRobot 0.7's ``PI05Policy.from_pretrained`` (the OpenPI port's loader) catches any failure to read or
    load the file, prints it and returns the freshly initialised model, ``strict=True`` or not: a shape
    mismatch deploys random weights with exit 0. Every key of the file (as the loader renames it,
    :func:`pi05_file_keys`) must be in the policy's state dict with its shape (read from the safetensors
    header, no tensor), and ``sample`` of them, spread over the file, must equal the loaded values.

    Raises:
        WeightsNotLoadedError: naming the first key that is missing, misshapen or unequal.
    """
    import torch
    from safetensors import safe_open

    state = policy.state_dict()
    with safe_open(str(weights_file), framework="pt") as f:
        shapes = {key: tuple(f.get_slice(key).get_shape()) for key in f.keys()}
        mapping = pi05_file_keys(policy, shapes)
        for key, file_key in sorted(mapping.items()):
            if key not in state:
                raise WeightsNotLoadedError(f"{weights_file}: {file_key} is not a parameter of the loaded "
                                            f"{type(policy).__name__} (its weights did not load)")
            shape = shapes[file_key]
            if shape != tuple(state[key].shape):
                raise WeightsNotLoadedError(f"{weights_file}: {file_key} is {shape} in the file, "
                                            f"{tuple(state[key].shape)} in the model (its weights did not load)")
        checked = sorted(mapping)[:: max(1, len(mapping) // sample)]
        for key in checked:
            if not torch.equal(f.get_tensor(mapping[key]).to(state[key].dtype), state[key].detach().cpu()):
                raise WeightsNotLoadedError(f"{weights_file}: {mapping[key]} differs from the loaded "
                                            f"{type(policy).__name__} (its weights did not load)")
