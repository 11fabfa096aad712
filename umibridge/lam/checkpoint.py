"""The reader of a ``train-lam`` run folder, and the run-folder guards both trainers share.

A run folder holds ``config.json``, ``summary.json``, ``metrics.jsonl`` and
``checkpoints/step_XXXXXXX/`` (``model.safetensors``, ``optimizer.safetensors``, ``state.json``)
with ``checkpoints/latest.json`` naming the newest; docs/lam.md, "Trainer and checkpoints".

The guards (used by ``train-lam`` and ``train-policy``): a run folder that already holds a run is
refused unless the run resumes or overwrites it (:func:`check_run_folder`, :func:`clear_run`); a resume
reads the newest checkpoint that loads, never a half-written or emptied one (:func:`newest_intact`),
and refuses a changed config (:func:`config_changes`); NaN or Inf in the inputs or the weights is an
error that names where (:func:`check_finite`, :func:`check_finite_features`).
"""

from __future__ import annotations

import dataclasses
import logging
import re
import shutil
from collections.abc import Collection, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file

from umibridge.config import InputError
from umibridge.features.store import FeatureStore
from umibridge.io import read_json
from umibridge.lam.model import LamModelConfig, LatentActionModel

log = logging.getLogger(__name__)

CHECKPOINTS = "checkpoints"
LATEST = "latest.json"
LAM_FILES = ("model.safetensors", "optimizer.safetensors", "state.json")
RUN_MARKERS = ("metrics.jsonl", "summary.json", CHECKPOINTS)
"""What makes a folder hold a run: a new run there would cut its metrics or mix its checkpoints."""
FEATURE_BLOCK_ROWS = 256  # rows per finiteness check: the memory bound of check_finite_features


class FeatureStoreMismatchError(InputError, RuntimeError):
    """The checkpoint was trained on another feature store (fingerprints differ)."""


class CheckpointError(InputError, RuntimeError):
    """The run folder has no checkpoint that loads (none written, or every one damaged)."""


class RunExists(InputError, FileExistsError):
    """The output folder already holds a run, and neither resume nor overwrite was asked for."""


class ConfigChangedError(InputError, ValueError):
    """A resume asks for other settings than the checkpoint was trained with."""


class NonFiniteError(InputError, ArithmeticError):
    """NaN or Inf in the inputs, the weights or the loss (the message names where)."""


# ----------------------------------------------------------------------------- run folder
def check_run_folder(out: Path, resume: bool, overwrite: bool, markers: Sequence[str] = RUN_MARKERS) -> list[str]:
    """What of an old run ``out`` holds; refuses to start a new run over it.

    Returns:
        The ``markers`` present under ``out`` (empty: no run there).

    Raises:
        RunExists: ``out`` holds a run and neither ``resume`` nor ``overwrite`` is set.
    """
    held = [name for name in markers if (out / name).exists()]
    if held and not (resume or overwrite):
        raise RunExists(f"--out {out} already holds a run ({', '.join(held)}): pass --resume true to continue it, "
                        "--overwrite true to replace it, or choose another --out")
    return held


def clear_run(out: Path, artifacts: Sequence[str]) -> None:
    """Delete an old run's ``artifacts`` (names under ``out``; nothing else there is touched).

    ``summary.json`` goes first: a kill half-way leaves a folder that no longer reads as finished.
    """
    for name in sorted(artifacts, key=lambda n: n != "summary.json"):
        path = out / name
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        elif path.exists() or path.is_symlink():
            path.unlink()


def step_folders(root: Path) -> list[tuple[int, Path]]:
    """``(step, folder)`` of every ``step_<digits>`` folder under ``root``, newest first."""
    if not root.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in root.iterdir() if p.is_dir() and (m := re.fullmatch(r"step_(\d+)", p.name))]
    return sorted(found, reverse=True)


def checkpoint_problem(folder: Path, files: Sequence[str]) -> str | None:
    """Why ``folder`` cannot be loaded, or None when it is intact.

    Checked: each of ``files`` is there, a ``.json`` parses to an object, a safetensors file's header parses
    and covers the file exactly (a truncated one does not). Cheap: headers only, no tensor is read.
    """
    for name in files:
        path = folder / name
        try:
            if name.endswith(".json"):
                if not isinstance(read_json(path), dict):
                    return f"{name} is not a JSON object"
            else:
                with safe_open(str(path), "pt"):
                    pass
        except FileNotFoundError:
            return f"{name} is missing"
        except (OSError, ValueError, SafetensorError) as e:
            return f"{name} does not load ({e})"
    return None


def newest_intact(root: Path, files: Sequence[str]) -> tuple[Path | None, list[str]]:
    """The newest step folder under ``root`` that loads, and why each newer one was skipped.

    The step folders, not the ``latest.json`` pointer, decide: a folder is committed whole (atomic rename)
    before the pointer is written, so the newest intact folder is the last save even when the pointer is
    missing, emptied or names a deleted folder.

    Returns:
        ``(folder or None, ["step_XXXXXXX: why it does not load", ...])``.
    """
    skipped = []
    for _, folder in step_folders(root):
        problem = checkpoint_problem(folder, files)
        if problem is None:
            return folder, skipped
        skipped.append(f"{folder.name}: {problem}")
    return None, skipped


def resume_checkpoint(root: Path, files: Sequence[str], what: str) -> tuple[Path, list[str]]:
    """The checkpoint a ``--resume`` continues from (:func:`newest_intact`); warns about each one skipped.

    A skipped folder is left in place (the resumed run replaces it when it saves that step again).

    Raises:
        CheckpointError: no step folder under ``root`` loads.
    """
    folder, skipped = newest_intact(root, files)
    if folder is None:  # the error lists them: no warning lines beside its one line
        found = f"none of its checkpoints loads ({'; '.join(skipped)})" if skipped else "it holds no checkpoint"
        raise CheckpointError(f"{what} --resume: {root} has nothing to resume, {found}; start again with "
                              "--overwrite true or another --out")
    for reason in skipped:
        log.warning("%s --resume: skipping damaged checkpoint %s", what, reason)
    return folder, skipped


def latest_checkpoint(run: str | Path) -> Path:
    """The folder of the run's newest intact checkpoint (:func:`newest_intact`; a damaged one is skipped).

    Raises:
        CheckpointError: no checkpoint under ``run`` loads.
    """
    root = Path(run) / CHECKPOINTS
    folder, skipped = newest_intact(root, LAM_FILES)
    if folder is None:
        detail = f" that loads ({'; '.join(skipped)})" if skipped else ""
        raise CheckpointError(f"{root}: no checkpoint{detail}; train one with `umibridge train-lam`")
    for reason in skipped:
        log.warning("skipping damaged checkpoint %s", reason)
    return folder


# ----------------------------------------------------------------------------- resume checks
def _flat(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, Mapping):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def config_defaults(cls: type) -> dict[str, Any]:
    """The defaults of dataclass ``cls``'s fields, nested dataclasses expanded (fields without a default omitted)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if f.default is not dataclasses.MISSING:
            value = f.default
        elif f.default_factory is not dataclasses.MISSING:
            value = f.default_factory()
        else:
            continue
        out[f.name] = dataclasses.asdict(value) if dataclasses.is_dataclass(value) else value
    return out


def config_changes(saved: Mapping[str, Any], current: Mapping[str, Any], allowed: Collection[str],
                   defaults: Mapping[str, Any] | None = None) -> tuple[dict[str, list[Any]], dict[str, list[Any]]]:
    """The fields (nested ones dotted) whose value differs between a checkpoint's config and this run's.

    All are JSON-shaped (paths as strings). Returns ``(refused, allowed_changes)``, each
    ``field -> [saved, current]``; a field in ``allowed`` may change on resume. A field the checkpoint
    does not record (added to the code since it was saved) that keeps its value in ``defaults`` is no
    change: a new field's default is the behaviour the code had before it.
    """
    old, new = _flat(saved), _flat(current)
    added = {k for k, v in _flat(defaults or {}).items() if k not in old and new.get(k) == v}
    changed = {k: [old.get(k), new.get(k)] for k in sorted((old.keys() | new.keys()) - added)
               if old.get(k) != new.get(k)}
    refused = {k: v for k, v in changed.items() if k not in allowed}
    return refused, {k: v for k, v in changed.items() if k in allowed}


def refuse_changes(refused: Mapping[str, list[Any]], checkpoint: Path) -> None:
    """Raise :class:`ConfigChangedError` naming every refused change (``field saved -> asked``)."""
    if refused:
        listed = ", ".join(f"{k} {a!r} -> {b!r}" for k, (a, b) in refused.items())
        raise ConfigChangedError(f"--resume from {checkpoint} changes {listed}: resume with the settings it was "
                                 "trained with, or start a new run (--overwrite true or another --out)")


def non_finite_tensors(tensors: Mapping[str, torch.Tensor]) -> list[str]:
    """The names of the floating-point tensors of ``tensors`` that hold NaN or Inf."""
    return [k for k, v in tensors.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]


def check_finite(tensors: Mapping[str, torch.Tensor], where: str) -> None:
    """Raise :class:`NonFiniteError` naming the tensors of ``tensors`` that hold NaN or Inf.

    Raises:
        NonFiniteError: some floating-point tensor is not finite.
    """
    bad = non_finite_tensors(tensors)
    if bad:
        more = f" and {len(bad) - 5} more" if len(bad) > 5 else ""
        raise NonFiniteError(f"{where}: {len(bad)} of {len(tensors)} tensors hold NaN or Inf "
                             f"({', '.join(bad[:5])}{more})")


def check_finite_features(store: FeatureStore, dataset: str, cameras: Sequence[str], kind: str,
                          episodes: Collection[int] | None = None) -> None:
    """Refuse NaN or Inf in the features a run reads: every row of ``dataset``'s ``cameras``, episode by episode.

    Memory stays at :data:`FEATURE_BLOCK_ROWS` rows (one float64 sum per block; only a non-finite sum
    looks for its rows), so the check costs one read of the rows, which the run reads anyway.

    Raises:
        NonFiniteError: a row holds NaN or Inf (named by dataset, camera, episode and frame).
    """
    for camera in cameras:
        for ep in store.episodes(dataset, camera):
            if episodes is not None and ep not in episodes:
                continue
            frames = store.frame_indices(dataset, camera, ep)
            for i in range(0, len(frames), FEATURE_BLOCK_ROWS):
                block = np.asarray(frames[i:i + FEATURE_BLOCK_ROWS])
                rows = store.rows_at(dataset, camera, ep, block, kind)
                if np.isfinite(rows.sum(dtype=np.float64)):
                    continue
                bad = block[~np.isfinite(rows.reshape(len(rows), -1)).all(1)]
                raise NonFiniteError(f"feature cache {store.root}: {dataset}/{camera} episode {ep} has NaN or Inf "
                                     f"{kind} features at frames {bad[:5].tolist()}; rebuild it with "
                                     "`umibridge features`")


# ----------------------------------------------------------------------------- model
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


def load_weights(path: Path) -> dict[str, torch.Tensor]:
    """The tensors of a checkpoint's safetensors file, refused when a floating-point one holds NaN or Inf.

    Raises:
        CheckpointError: the file does not load.
        NonFiniteError: a tensor is not finite.
    """
    try:
        tensors = load_file(str(path))
    except (OSError, SafetensorError) as e:
        raise CheckpointError(f"{path} does not load ({e})") from e
    check_finite(tensors, str(path))
    return tensors


def load_model(run: str | Path, store: FeatureStore,
               device: torch.device | str = "cpu") -> tuple[LatentActionModel, dict[str, Any]]:
    """The latest intact checkpoint's model (eval mode) and its ``state.json``.

    Raises:
        CheckpointError: the run has no checkpoint that loads.
        FeatureStoreMismatchError: it was trained on another feature store than ``store``.
        NonFiniteError: its weights hold NaN or Inf.
    """
    path = latest_checkpoint(run)
    state = read_json(path / "state.json")
    check_fingerprint(path, state, store)
    model = LatentActionModel(LamModelConfig(**state["model_config"]))
    model.load_state_dict(load_weights(path / "model.safetensors"))
    return model.to(device).eval(), state
