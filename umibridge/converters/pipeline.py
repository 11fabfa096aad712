"""Scheduling, resuming and aggregating conversions (the crash-safety contract lives here).

Layout of one source's conversion::

    <out>                              # the finished LeRobot v3 dataset (replaced atomically)
    .<out name>.staging/               # resume state, kept between runs
    ├── run.lock                       # flock held by the running conversion and its workers
    ├── units/<unit key>/              # one committed unit per episode (renamed from .partial)
    │   ├── manifest.json              # status ok|rejected, input sha256, converter version, config hash
    │   └── dataset/                   # a finalized one-episode LeRobot dataset (status ok; deleted
    │                                  #   after the assembly unless keep_units: manifest "dataset": "pruned")
    └── datatrove/convert-<fingerprint>/   # datatrove logs and completions of this (tasks, config, inputs)

1. ``discover`` lists the episodes; every unit whose manifest matches (input content hash,
   converter version, config hash) is kept, every other one is (re)built: a changed input,
   version or config invalidates exactly the units it affects.
2. Units are built by :class:`ConvertShard`, a datatrove pipeline step (local, Slurm or Ray
   executor). A unit is written under ``<key>.partial`` and renamed only once every frame of its
   videos has decoded, so a SIGKILL at any moment leaves only an orphan ``.partial`` that the next
   run deletes.
3. The committed units are merged into ``<out>.partial`` by
   :func:`umibridge.converters.merge.merge_datasets` (the dataset ``aggregate_datasets`` makes, in
   one streaming pass instead of one HF-datasets metadata load per unit; episode order = sorted
   episode ids, so every run yields the same indices), the umibridge metadata, exclusions and
   card are added, the result is validated (the videos by packet counts: their frames decoded in
   step 2 and the merge copies packets), and only then renamed onto ``<out>``. Units pruned after
   an earlier assembly are converted again first; a run that would leave fewer episodes than
   ``<out>`` holds is refused unless ``overwrite``.

docs/convert.md lists what a run guarantees (no data loss, resumed == uninterrupted, byte for byte).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import re
import shutil
import threading
import time
import traceback
from collections import Counter
from collections.abc import Callable
from functools import lru_cache, partial
from pathlib import Path
from typing import Any

from datatrove.pipeline.base import PipelineStep
from tqdm import tqdm

from umibridge.cards import render_card
from umibridge.config import ConfigError, one_line
from umibridge.converters.base import Converter, EpisodeRef, RejectedEpisode
from umibridge.converters.config_convert import RAW_FOLDERS, ConvertConfig
from umibridge.converters.merge import merge_datasets
from umibridge.converters.registry import get_converter
from umibridge.converters.validate import DatasetInvalid, validate_dataset
from umibridge.converters.writer import UnitWriteError, WrittenEpisode, check_unit_videos, write_episode_dataset
from umibridge.executors import (
    available_cores,
    children_die_with_this_process,
    cpu_start_method,
    die_with_parent,
    make_executor,
    output_lock,
    output_lock_path,
)
from umibridge.io import (
    PartialPath,
    atomic_path,
    atomic_write_json,
    atomic_write_text,
    config_hash,
    read_json,
    read_jsonl,
    recover_replaced,
    remove_orphan_partials,
    sha256_file,
)
from umibridge.lerobot_compat import installed_lerobot_version, rgb_encoder_config
from umibridge.schema import IDENTITY_PATH

log = logging.getLogger(__name__)
# LeRobot is imported inside the functions that write with it: ``lerobot.datasets`` takes 6-11 s to
# import on 2 cores (measured), which ``umibridge convert --help`` would pay otherwise.

UMIBRIDGE_META = str(Path(IDENTITY_PATH).parent)  # our sidecar folder inside each dataset
MANIFEST_FORMAT = "umibridge.convert_unit"
VIDEO_CHECK = "decoded"  # an ok unit's videos decoded to its frame count before it was committed
PRUNED = "pruned"  # a manifest's "dataset" once the unit's dataset was deleted after an assembly
RUN_LOCK = "run.lock"  # in the staging folder: held by a run and its workers (executors.output_lock)


class ConversionError(RuntimeError):
    """A conversion could not be completed (units missing after the run, or the output failed validation)."""


class SourceNotFound(ConversionError):
    """``src`` does not exist or holds no episode of the source's format; nothing was written."""


class DatasetWouldShrink(ConversionError):
    """The run would replace an existing dataset with one of fewer episodes (allowed with ``overwrite``)."""


class OutputNotOurs(ConversionError):
    """``out`` exists and is neither empty nor a dataset umibridge wrote: it is never replaced, whatever the flags."""


class OutputCorrupt(ConversionError):
    """The dataset already at ``out`` has unreadable metadata (replaced only with ``overwrite``)."""


BUILD_RECORD = f"{UMIBRIDGE_META}/build.json"  # written last into every dataset an assembly produced


def refuse_foreign_output(out: Path) -> None:
    """Raise :class:`OutputNotOurs` unless ``out`` is missing, an empty folder or a dataset we wrote.

    The assembly swaps the new dataset in place of ``out`` and deletes what was there, so a user's
    folder given as ``--out`` (``--out ~/work`` instead of ``--out ~/work/marvin``) would be deleted.
    A dataset we wrote is recognised by its build record (:data:`BUILD_RECORD`), which no other
    tool writes; a LeRobot dataset from another tool is refused too, as is a file. ``overwrite``
    does not change this: it allows a smaller dataset, not deleting someone else's files.
    """
    if not (out.exists() or out.is_symlink()):
        return
    if out.is_symlink() or not out.is_dir():
        raise OutputNotOurs(f"--out {out} exists and is not a folder; nothing was changed. "
                            "Give a new folder (or one holding a dataset umibridge wrote)")
    if (out / BUILD_RECORD).is_file() or not any(out.iterdir()):
        return
    shown = sorted(p.name for p in out.iterdir())[:3]
    raise OutputNotOurs(
        f"--out {out} is not empty and not a dataset umibridge wrote (it holds {shown}"
        f"{', ...' if len(shown) == 3 else ''}; no {BUILD_RECORD}); it would be replaced whole, so nothing was "
        "changed. Give a new or empty folder (convert all: the folder that holds the datasets)")


def existing_episodes(out: Path) -> int | None:
    """Episode count of the dataset already at ``out`` (None: no dataset there).

    Raises:
        OutputCorrupt: its ``meta/info.json`` is not JSON or has no integer ``total_episodes``.
    """
    info = out / "meta" / "info.json"
    if not info.is_file():
        return None
    try:
        return int(read_json(info)["total_episodes"])
    except (ValueError, KeyError, TypeError, UnicodeDecodeError) as e:  # JSONDecodeError is a ValueError
        raise OutputCorrupt(f"{info} is unreadable ({type(e).__name__}: {one_line(e)}); nothing was changed. "
                            "Pass --overwrite to replace this dataset with the one this run builds") from None


def refuse_to_shrink(cfg: ConvertConfig, n_episodes: int, what: str) -> None:
    """Raise :class:`DatasetWouldShrink` when ``n_episodes`` is fewer than the dataset at ``cfg.out`` holds.

    A mistyped ``src`` or a partial copy of the raw tree would otherwise silently replace a finished
    dataset with a smaller one.
    """
    try:
        old = existing_episodes(cfg.out)
    except OutputCorrupt:
        if cfg.overwrite:
            return
        raise
    if old is not None and n_episodes < old and not cfg.overwrite:
        raise DatasetWouldShrink(
            f"{cfg.out} holds {old} episodes and this run would shrink it from {old} to {n_episodes} ({what}); "
            f"nothing was changed. Check --src {cfg.src}, or pass --overwrite to replace it.")


# ----------------------------------------------------------------------------- identities
def unit_key(episode_id: str) -> str:
    """A file-name-safe, collision-free folder name for an episode id."""
    safe = re.sub(r"[^A-Za-z0-9._-]+", "_", episode_id).strip("_")[:80]
    return f"{safe}-{hashlib.sha1(episode_id.encode()).hexdigest()[:8]}"


def source_config_hash(conv: Converter, cfg: ConvertConfig) -> str:
    """Hash of everything that changes a unit's output except its input bytes and the code version.

    The encoder's thread count is a run setting to the user but changes the bitstream (libx264 at
    224x224, 1 against 4 threads: decoded frames differ by up to 149 levels), so the threads a unit is
    encoded with are hashed too: a resumed run keeps only units encoded as it would encode them.
    So is the LeRobot release: it writes the parquet, metadata and codec settings (0.7 added
    ``movflags=faststart`` and ``fast-decode=0`` for SVT-AV1), so units written under another
    release are re-converted, never merged with this one's.
    """
    return config_hash({"converter": conv.name, **cfg.content_fields(), **conv.config_extras(cfg),
                        "encoder_threads": encoder_identity(cfg), "lerobot": installed_lerobot_version()})


def encoder_identity(cfg: ConvertConfig) -> str:
    """The encoder threads a unit of ``cfg`` gets (:func:`default_encoder_threads`); the codec's own
    default depends on the machine's cores, so it is named with them.
    """
    threads = default_encoder_threads(cfg)
    return f"codec default on {available_cores()} cores" if threads is None else str(threads)


@lru_cache(maxsize=256)
def _file_sha256(path: str, size: int, mtime_ns: int) -> str:
    # Keyed by (size, mtime) so a multi-episode UMI zip is hashed once per process, not once per episode.
    return sha256_file(path)


def input_sha256(ref: EpisodeRef, src: Path) -> str:
    """Content hash of a unit's input files (names relative to ``src``) plus its index in the file."""
    h = hashlib.sha256()
    for name in sorted(ref.input_files):
        p = src / name
        h.update(name.encode())
        if p.is_file():
            st = p.stat()
            h.update(_file_sha256(str(p), st.st_size, st.st_mtime_ns).encode())
        else:
            h.update(b"<missing>")
    h.update(str(ref.index_in_file).encode())
    return h.hexdigest()


def input_stat(ref: EpisodeRef, src: Path) -> list[list[Any]]:
    """Cheap identity of a unit's input files: ``[name, size, mtime_ns]`` each (``[name]`` when missing)."""
    stats = []
    for name in ref.input_files:
        p = src / name
        st = p.stat() if p.is_file() else None
        stats.append([name, st.st_size, st.st_mtime_ns] if st else [name])
    return stats


def current_input_sha256(ref: EpisodeRef, src: Path, manifest: dict[str, Any] | None,
                         read_inputs: bool = True) -> tuple[str | None, list]:
    """The unit's input hash and :func:`input_stat`; the hash comes from its manifest while the files'
    size and mtime are unchanged (the identity ``_file_sha256`` already trusts within a process).

    Without this, every resumed or re-assembled run read every raw file in full again: once per
    worker to check its units and once more in the parent to check them before the merge.
    With ``read_inputs=False`` a changed size or mtime gives ``None`` instead of hashing the files.
    """
    stat = input_stat(ref, src)
    if manifest is not None and manifest.get("input_stat") == stat and manifest.get("source_sha256"):
        return manifest["source_sha256"], stat
    return (input_sha256(ref, src) if read_inputs else None), stat


def _fingerprint(refs: list[EpisodeRef], src: Path) -> list[Any]:
    """Cheap identity of the inputs (name, size, mtime) for the datatrove logging dir."""
    return [[r.episode_id, input_stat(r, src)] for r in refs]


# ----------------------------------------------------------------------------- one unit
def unit_dir(cfg: ConvertConfig, episode_id: str) -> Path:
    """The committed folder of an episode's unit."""
    return cfg.staging_dir / "units" / unit_key(episode_id)


def _manifest_matches(m: dict[str, Any], in_sha: str, version: str, chash: str) -> bool:
    return (
        m.get("format") == MANIFEST_FORMAT
        and (m.get("status") != "ok" or m.get("video_check") == VIDEO_CHECK)
        and m.get("source_sha256") == in_sha
        and m.get("converter_version") == version
        and m.get("config_hash") == chash
    )


def is_pruned(manifest: dict[str, Any]) -> bool:
    """Whether an ok unit's one-episode dataset was deleted after an assembly (:func:`prune_units`)."""
    return manifest.get("status") == "ok" and manifest.get("dataset") == PRUNED


def unit_state(conv: Converter, cfg: ConvertConfig, ref: EpisodeRef, chash: str, read_inputs: bool = True,
               need_dataset: bool = False) -> tuple[dict[str, Any] | None, str | None, list[list[Any]]]:
    """The committed manifest of ``ref``'s unit (None: missing or stale), its input hash and :func:`input_stat`.

    Stale means another input hash, converter version or config hash, or an ok unit whose videos
    were not decoded before it was committed (an older umibridge). ``read_inputs=False`` never hashes
    an input: one whose size or mtime changed makes the unit stale (see :func:`unit_is_current`).
    ``need_dataset``: a pruned unit counts as missing (an assembly needs its dataset again).
    """
    mpath = unit_dir(cfg, ref.episode_id) / "manifest.json"
    m = read_json(mpath) if mpath.is_file() else None
    in_sha, stat = current_input_sha256(ref, cfg.src, m, read_inputs)
    current = m is not None and in_sha is not None and _manifest_matches(m, in_sha, conv.version, chash)
    current = current and not (need_dataset and is_pruned(m))
    if current and m.get("input_stat") != stat:
        # the bytes were hashed and are unchanged (a `touch`, a copy): record the new size and mtime, or
        # every later run hashes the input again (tiny world, egodex: 2 hashes per unit per run)
        m["input_stat"] = stat
        atomic_write_json(mpath, m)
    return (m if current else None), in_sha, stat


def unit_is_current(conv: Converter, cfg: ConvertConfig, ref: EpisodeRef, chash: str) -> bool:
    """Whether ``ref``'s unit is committed and current, without reading any input.

    For scheduling: the launcher must not hash terabytes of raw files on one machine; the rank that
    gets the unit hashes its input and keeps the unit if the content is unchanged.
    """
    return unit_state(conv, cfg, ref, chash, read_inputs=False)[0] is not None


def convert_unit(conv: Converter, cfg: ConvertConfig, ref: EpisodeRef, chash: str | None = None,
                 need_dataset: bool = False) -> dict[str, Any]:
    """Build (or reuse) the unit of ``ref``; returns its manifest.

    A rejected episode is a committed unit too (status ``rejected``), so re-runs do not re-read it.
    An ok unit is committed only after every frame of its videos has decoded. ``need_dataset``
    rebuilds a pruned unit's dataset (a current, pruned unit is reused otherwise).
    """
    return start_unit(conv, cfg, ref, chash, need_dataset).finish()


@dataclasses.dataclass
class UnitInProgress:
    """A unit written under its ``.partial`` folder whose videos may still be decoding (:func:`start_unit`).

    :meth:`finish` waits for the decode, then commits the unit; until then a kill leaves only the
    orphan ``.partial`` that the next run deletes, as for any unit being written.
    """

    manifest: dict[str, Any]
    partial: PartialPath | None = None  # None: the committed unit was current, nothing to do
    written: WrittenEpisode | None = None  # None: rejected
    ok_fields: dict[str, Any] = dataclasses.field(default_factory=dict)  # the manifest's, once decoded

    def finish(self) -> dict[str, Any]:
        """Check that every camera's mp4 decodes to the unit's frame count, commit the unit; returns its manifest.

        Raises:
            UnitWriteError: a video is short, long or does not decode (the unit is deleted).
        """
        if self.partial is None:
            return self.manifest
        tmp = self.partial.tmp
        try:
            if self.written is not None:
                check_unit_videos(tmp / "dataset", self.written.n_frames, self.written.video_checks)
                self.manifest.update(self.ok_fields)
            else:
                shutil.rmtree(tmp / "dataset", ignore_errors=True)
            atomic_write_json(tmp / "manifest.json", self.manifest)
            self.partial.commit()
        except BaseException:
            self.partial.discard()
            raise
        return self.manifest

    def discard(self) -> None:
        """Delete the uncommitted unit (a later unit failed first)."""
        if self.partial is not None:
            self.partial.discard()


def start_unit(conv: Converter, cfg: ConvertConfig, ref: EpisodeRef, chash: str | None = None,
               need_dataset: bool = False) -> UnitInProgress:
    """Write the unit of ``ref`` under its ``.partial`` folder, its videos' decode started (see :func:`convert_unit`).

    :meth:`UnitInProgress.finish` commits it. Between the two a caller can start the next unit,
    whose encode then overlaps this one's decode check (:class:`ConvertShard`).
    """
    chash = chash or source_config_hash(conv, cfg)
    committed, in_sha, stat = unit_state(conv, cfg, ref, chash, need_dataset=need_dataset)
    if committed is not None:
        return UnitInProgress(committed)
    # no timing in here: two runs write the same bytes (datatrove's logs keep the timings)
    manifest: dict[str, Any] = {
        "format": MANIFEST_FORMAT, "episode_id": ref.episode_id, "source_file": ref.source_file,
        "input_files": list(ref.input_files), "index_in_file": ref.index_in_file, "source_sha256": in_sha,
        "input_stat": stat,
        "converter": conv.name, "converter_version": conv.version, "config_hash": chash,
        "lerobot_version": installed_lerobot_version(),
    }
    unit = UnitInProgress(manifest, PartialPath(unit_dir(cfg, ref.episode_id)))
    tmp = unit.partial.tmp
    try:
        tmp.mkdir(parents=True)
        try:
            episode = conv.load(ref, cfg)
            unit.written = write_episode_dataset(
                episode, tmp / "dataset", repo_id=f"umibridge/{unit_key(ref.episode_id)}", fps=cfg.fps,
                features=conv.features(cfg), robot_type=conv.robot_type, vcodec=cfg.vcodec,
                encoder_threads=cfg.encoder_threads,
            )
            unit.ok_fields = dict(status="ok", n_frames=unit.written.n_frames, fps=cfg.fps, task=episode.task,
                                  **episode.identity, video_check=VIDEO_CHECK)
        except RejectedEpisode as e:
            manifest.update(status="rejected", reason=e.reason, detail=e.detail)
        except UnitWriteError:
            raise
        except Exception as e:  # noqa: BLE001 - any other read failure is the input's fault: reject, never crash mid-run
            log.warning("unexpected failure on %s:\n%s", ref.episode_id, traceback.format_exc())
            manifest.update(status="rejected", reason="unreadable_input", detail=f"{type(e).__name__}: {e}")
    except BaseException:
        unit.discard()
        raise
    return unit


# ----------------------------------------------------------------------------- datatrove step
class ConvertShard(PipelineStep):
    """datatrove step: rank ``r`` of ``W`` converts ``refs[r::W]`` (each unit resumable on its own).

    Args:
        source: registered converter name.
        cfg: the source config.
        refs: every episode of the run, sorted by id.
    """

    name = "umibridge convert"
    type = "converter"

    def __init__(self, source: str, cfg: ConvertConfig, refs: list[EpisodeRef], need_dataset: bool = False) -> None:
        super().__init__()
        self.source, self.cfg, self.refs, self.need_dataset = source, cfg, refs, need_dataset
        self.launcher_pid = os.getpid()

    def run(self, data=None, rank: int = 0, world_size: int = 1):  # noqa: D102 - datatrove's signature
        if self.cfg.executor.kind == "local" and os.getpid() != self.launcher_pid:
            die_with_parent()  # a worker started by a forkserver: forked children are tied at the fork
        conv = get_converter(self.source)
        chash = source_config_hash(conv, self.cfg)
        mine = self.refs[rank::world_size]
        # Unit i is committed after unit i+1 is written: its videos decode while the next episode loads and
        # encodes, instead of the rank waiting for the decode between the two.
        pending: UnitInProgress | None = None
        try:
            # a local run draws one bar for all its workers (EpisodeProgress, in the launcher)
            local = self.cfg.executor.kind == "local"
            for ref in tqdm(mine, desc=f"{self.source} rank {rank}", unit="ep", disable=local or len(mine) < 2):
                try:
                    unit = start_unit(conv, self.cfg, ref, chash, need_dataset=self.need_dataset)
                except Exception:  # the units written before a failure stay committed, as one at a time
                    done, pending = pending, None
                    self._commit(done)
                    raise
                done, pending = pending, unit
                self._commit(done)
            done, pending = pending, None
            self._commit(done)
        except BaseException:
            if pending is not None:
                pending.discard()
            raise
        return None

    def _commit(self, unit: UnitInProgress | None) -> None:
        """Finish a started unit (its decode check, then the commit) and count it; None: no unit yet."""
        if unit is None:
            return
        manifest = unit.finish()
        self.stat_update(manifest["status"])
        if manifest["status"] == "ok":
            self.stat_update("frames", value=manifest["n_frames"])


def _executor(cfg: ConvertConfig, pipeline: list, tasks: int, logging_dir: Path, depends=None, job_name: str = ""):
    # Only a local run of several workers starts processes (one worker runs in-process). Once zarr is
    # imported, the probe waits up to 1 s for library threads to stop, and a process with any other
    # thread alive (a notebook kernel's) waited all of it: 1.01 s of idle before each conversion.
    forks = cfg.executor.kind == "local" and min(cfg.executor.workers, tasks) > 1
    return make_executor(cfg.executor, pipeline, tasks, logging_dir, depends=depends,
                         job_name=job_name or "umibridge-convert",
                         start_method=cpu_start_method() if forks else "forkserver")


class AssembleStep(PipelineStep):
    """datatrove step (one task) that aggregates the units once every shard is done (Slurm/Ray)."""

    name = "umibridge assemble"
    type = "converter"

    def __init__(self, source: str, cfg: ConvertConfig, refs: list[EpisodeRef], command: str) -> None:
        super().__init__()
        self.source, self.cfg, self.refs, self.command = source, cfg, refs, command

    def run(self, data=None, rank: int = 0, world_size: int = 1):  # noqa: D102
        assemble(get_converter(self.source), self.cfg, self.refs, self.command)
        return None


# ----------------------------------------------------------------------------- aggregation
def _unit_manifests(conv: Converter, cfg: ConvertConfig, refs: list[EpisodeRef]) -> list[dict[str, Any]]:
    chash = source_config_hash(conv, cfg)
    out, missing = [], []
    for ref in refs:
        m = unit_state(conv, cfg, ref, chash)[0]
        if m is None:
            missing.append(ref.episode_id)
        else:
            out.append(m)
    if missing:
        raise ConversionError(f"{len(missing)} unit(s) missing or stale after the run, e.g. {missing[:3]}")
    return out


IDENTITY_FIELDS = ("episode_index", "episode_id", "source_file", "source_sha256", "task", "task_name", "scene",
                   "operator", "session", "n_frames", "fps", "converter_version", "config_hash")


def episode_records(manifests: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """``meta/umibridge/episodes.jsonl`` rows: the identity fields first, then source-specific extras."""
    skip = {"format", "status", "input_files", "input_stat", "seconds", "converter", "reason", "detail",
            "dataset"}
    rows = []
    for i, m in enumerate(m for m in manifests if m["status"] == "ok"):
        row = {"episode_index": i, **{k: m.get(k) for k in IDENTITY_FIELDS if k != "episode_index"}}
        row.update({k: v for k, v in m.items() if k not in skip and k not in row})
        rows.append(row)
    return rows


def _jsonl(rows: list[dict[str, Any]]) -> str:
    return "".join(json.dumps(r, sort_keys=True) + "\n" for r in rows)


def _empty_dataset(conv: Converter, cfg: ConvertConfig, root: Path, repo_id: str) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset.create(repo_id=repo_id, fps=cfg.fps, features=conv.features(cfg), root=root,
                               robot_type=conv.robot_type, use_videos=True, rgb_encoder=rgb_encoder_config(cfg.vcodec))
    ds.finalize()


def _rebuild_in_process(conv: Converter, cfg: ConvertConfig, refs: list[EpisodeRef]) -> None:
    chash = source_config_hash(conv, cfg)
    for ref in refs:
        convert_unit(conv, cfg, ref, chash, need_dataset=True)


def prune_units(cfg: ConvertConfig, manifests: list[dict[str, Any]]) -> int:
    """Delete the one-episode datasets of the ok units of an assembled output; returns how many.

    The manifest is marked first, then the dataset deleted: a kill in between leaves a unit that a
    later assembly rebuilds, never one that claims a half-deleted dataset.
    """
    pruned = 0
    for m in manifests:
        if m["status"] != "ok" or is_pruned(m):
            continue
        folder = unit_dir(cfg, m["episode_id"])
        atomic_write_json(folder / "manifest.json", {**m, "dataset": PRUNED})
        shutil.rmtree(folder / "dataset", ignore_errors=True)
        pruned += 1
    return pruned


def assemble(conv: Converter, cfg: ConvertConfig, refs: list[EpisodeRef], command: str,
             rebuild: Callable[[list[EpisodeRef]], None] | None = None) -> dict[str, Any]:
    """Aggregate the committed units of ``refs`` into ``cfg.out`` (skipped when already up to date).

    Units pruned after an earlier assembly are rebuilt first, by ``rebuild`` (default: here, one
    after another). Unless ``cfg.keep_units``, the units' datasets are deleted once the output is
    in place (:func:`prune_units`).
    """
    manifests = _unit_manifests(conv, cfg, refs)
    ok = [m for m in manifests if m["status"] == "ok"]
    refuse_to_shrink(cfg, len(ok), f"{len(manifests) - len(ok)} of {len(manifests)} episodes were rejected")
    repo_id = cfg.repo_id or f"umibridge/{conv.name}"
    build = {
        "format": "umibridge.convert_build", "converter": conv.name, "converter_version": conv.version,
        "config_hash": source_config_hash(conv, cfg), "lerobot_version": installed_lerobot_version(),
        "repo_id": repo_id, "command": command,
        "units": [[m["episode_id"], m["source_sha256"], m["status"]] for m in manifests],
    }
    build["build_hash"] = config_hash(build)
    if _recorded_build_hash(cfg.out) == build["build_hash"]:
        if not cfg.keep_units:
            prune_units(cfg, manifests)
        return build
    pruned = {m["episode_id"] for m in ok if is_pruned(m)}
    if pruned:
        # deterministic writer: a rebuilt unit has the bytes it had (same inputs, config and encoder threads)
        (rebuild or partial(_rebuild_in_process, conv, cfg))([r for r in refs if r.episode_id in pruned])
        manifests = _unit_manifests(conv, cfg, refs)
        ok = [m for m in manifests if m["status"] == "ok"]
        if any(is_pruned(m) for m in ok):
            raise ConversionError(f"pruned units of {cfg.out} could not be rebuilt")
    refuse_foreign_output(cfg.out)  # checked again here: a cluster's assembly job runs long after the launch
    with atomic_path(cfg.out) as tmp:
        if ok:
            roots = [unit_dir(cfg, m["episode_id"]) / "dataset" for m in ok]
            merge_datasets(roots, tmp, repo_id)
        else:
            _empty_dataset(conv, cfg, tmp, repo_id)
        meta = tmp / UMIBRIDGE_META
        atomic_write_text(tmp / IDENTITY_PATH, _jsonl(episode_records(manifests)))
        rejected = [{"episode_id": m["episode_id"], "source_file": m["source_file"], "reason": m["reason"],
                     "detail": m["detail"]} for m in manifests if m["status"] != "ok"]
        atomic_write_text(tmp / "exclusions.jsonl", _jsonl(rejected))
        atomic_write_text(tmp / "README.md", render_card(conv.card_kind, tmp, command=command, repo_id=repo_id))
        # Every unit's videos decoded to its frame count before it was committed (convert_unit), and
        # the merge copies their packets without re-encoding: here the packets of every episode span are
        # counted, not decoded again. So the decode is spread over the ranks that wrote the units, and
        # a re-assembly after new episodes does not decode the whole dataset again.
        findings = validate_dataset(tmp, decode=False)
        if findings:
            raise DatasetInvalid(findings)
        atomic_write_json(meta / "build.json", build)
    if not cfg.keep_units:
        prune_units(cfg, manifests)
    return build


def _recorded_build_hash(out: Path) -> str | None:
    """The build hash of the dataset at ``out`` if its build record and ``meta/info.json`` read (else None).

    None makes the assembly run again: an output whose metadata was damaged since (a torn or edited
    ``info.json``, replaced with ``--overwrite``) is rebuilt from its units, not kept as up to date.
    """
    try:
        existing_episodes(out)
        return read_json(out / BUILD_RECORD).get("build_hash")
    except (OutputCorrupt, OSError, ValueError, AttributeError):
        return None


# ----------------------------------------------------------------------------- one source
def canonical_command(conv: Converter, cfg: ConvertConfig) -> str:
    """The CLI line that rebuilds this dataset (recorded in the card and build.json)."""
    defaults = type(cfg)()
    parts = [f"umibridge convert {conv.name.replace('_', '-')}", f"--src {cfg.src}", f"--out {cfg.out}"]
    for k, v in cfg.content_fields().items():
        d = defaults.content_fields().get(k)
        if v != d and v is not None:
            v = "x".join(map(str, v)) if k == "resolution" else v
            parts.append(f"--{k} {v}")
    return " ".join(parts)


def default_tasks(workers: int) -> int:
    """Number of datatrove shards when ``tasks`` is not set.

    4 per worker balances uneven episodes across workers; one worker has nothing to balance, and
    every datatrove task costs ~50-65 ms of logger, stats and completion bookkeeping (measured), so
    it runs a single task.
    """
    return 1 if workers == 1 else 4 * workers


def default_encoder_threads(cfg: ConvertConfig) -> int | None:
    """Threads per video encoder when ``encoder_threads`` is unset: the cores one rank has.

    One local worker keeps the codec's default (SVT-AV1 and x264 size themselves for every core).
    Several local workers split the machine's cores instead, so N workers do not each start thread
    pools for the whole machine (with 3 cameras per episode, 3N of them). On 2 cores with two
    workers (6 alternating runs each, libsvtav1): Marvin 88.7 against 100.4 s in all (-12%; h264
    -14% over 2 runs), HiFi-UMI and EgoDex within noise (+5% and 0%). Slurm and Ray ranks get the
    CPUs they ask for (``executor.cpus_per_task``).

    The split counts the workers asked for, not those a run ends up starting (fewer when fewer
    episodes are left): the thread count changes the bitstream, so a resumed run must encode its
    units as the uninterrupted run would have.
    """
    if cfg.encoder_threads is not None:
        return cfg.encoder_threads
    if cfg.executor.kind != "local":
        return cfg.executor.cpus_per_task
    if cfg.executor.workers <= 1:
        return None
    return max(1, available_cores() // cfg.executor.workers)


def run(cfg: ConvertConfig) -> dict[str, Any]:
    """Convert what ``cfg`` names end to end (resumable); returns its figures.

    A source's config (``EgoDexConfig``, ...; see :func:`umibridge.converters.make_config`) converts
    ``cfg.src`` into the dataset ``cfg.out``. A plain :class:`ConvertConfig` with ``sources`` converts
    each listed source of the raw tree ``cfg.src`` (``SRC/<source>/``, skipped when absent) into
    ``OUT/<source>``, with ConvertConfig's fields applied to each.

    Returns:
        One source: ``{"episodes", "frames", "rejections", "rejection_reasons", "seconds", "frames_per_s",
        "out", "vcodec", "fps", "resolution"}``. Sources: ``{"episodes", "frames", "rejections",
        "seconds", "frames_per_s", "workers", "sources": {name: figures}}``. A cluster run that only
        submitted its jobs (Slurm): ``{"submitted": True, ...}``.

    Raises:
        SourceNotFound: no source folder (or no episode) where ``cfg`` points; nothing was written.
        DatasetWouldShrink: the run would replace a dataset with one of fewer episodes (see ``overwrite``).
        ConfigError: a plain ConvertConfig without ``sources``, or a tree the converter refuses as a whole.
    """
    if cfg.source_name is not None:
        return _convert_source(get_converter(cfg.source_name), cfg)
    if cfg.sources is None:
        raise ConfigError("a plain ConvertConfig converts a raw tree of several sources: set sources "
                          f"(some of {list(RAW_FOLDERS)}), or use one source's config (make_config)")
    return _convert_sources(cfg)


def _convert_sources(cfg: ConvertConfig) -> dict[str, Any]:
    """:func:`run` of a raw tree ``cfg.src/<source>/`` into ``cfg.out/<source>``."""
    names = [name for name in RAW_FOLDERS if name in cfg.sources]
    if not any((cfg.src / RAW_FOLDERS[name]).is_dir() for name in names):
        state = "has none of" if cfg.src.is_dir() else "does not exist; expected"
        raise SourceNotFound(f"raw folder {cfg.src} {state} "
                             f"the source folders {sorted(RAW_FOLDERS[name] for name in names)}; nothing was written")
    # staging beside the datasets folder, so OUT/ holds nothing but datasets
    staging_root = Path(cfg.staging or cfg.out.with_name(cfg.out.name + ".staging"))
    shared = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(ConvertConfig)
              if f.name not in ("src", "out", "sources", "staging", "executor")}
    t0 = time.perf_counter()
    per_source = {}
    for name in names:
        if not (cfg.src / RAW_FOLDERS[name]).is_dir():
            continue
        conv = get_converter(name)
        source_cfg = conv.config_class(src=cfg.src / RAW_FOLDERS[name], out=cfg.out / name,
                                       staging=staging_root / name, executor=dataclasses.replace(cfg.executor),
                                       **shared)
        per_source[name] = _convert_source(conv, source_cfg)
    seconds = time.perf_counter() - t0
    if any(f.get("submitted") for f in per_source.values()):  # Slurm: jobs queued, nothing to count yet
        return {"submitted": True, "sources": per_source}
    frames = sum(f["frames"] for f in per_source.values())
    return {
        "episodes": sum(f["episodes"] for f in per_source.values()), "frames": frames,
        "rejections": sum(f["rejections"] for f in per_source.values()), "seconds": round(seconds, 3),
        "frames_per_s": round(frames / seconds, 2) if seconds > 0 else None, "workers": cfg.executor.workers,
        "sources": per_source,
    }


def _convert_source(conv: Converter, cfg: ConvertConfig) -> dict[str, Any]:
    """Convert one source with its converter ``conv`` (:func:`run` of a source's config)."""
    t0 = time.perf_counter()
    if not cfg.src.is_dir():
        raise SourceNotFound(f"{conv.name}: source folder {cfg.src} does not exist; nothing was written")
    refs = conv.discover(cfg)
    if not refs:
        raise SourceNotFound(f"{conv.name}: source folder {cfg.src} holds no {conv.name} episode "
                             f"(see docs/formats/raw_layouts.md); nothing was written")
    # One run at a time per output and per staging folder, and no worker outliving its launcher (a
    # SIGKILLed run's workers kept converting into the staging a resumed run was writing). Both locks
    # are inherited by forked workers; both are non-blocking, so their order cannot deadlock.
    with (output_lock(output_lock_path(cfg.out)), output_lock(cfg.staging_dir / RUN_LOCK),
          children_die_with_this_process()):
        return _run_source(conv, cfg, refs, t0)


def _run_source(conv: Converter, cfg: ConvertConfig, refs: list[EpisodeRef], t0: float) -> dict[str, Any]:
    recover_replaced(cfg.out)  # a kill while an older run swapped its output in
    refuse_foreign_output(cfg.out)  # before any work: hours of conversion, then a refusal, helps nobody
    refuse_to_shrink(cfg, len(refs), f"{len(refs)} episodes found in {cfg.src}")
    command = canonical_command(conv, cfg)  # recorded in the card and build.json
    remove_orphan_partials(cfg.staging_dir / "units")
    cfg = dataclasses.replace(cfg, encoder_threads=default_encoder_threads(cfg))
    chash = source_config_hash(conv, cfg)
    # Only the episodes without a committed, current unit are scheduled (a deleted or stale unit too,
    # which datatrove's completion markers of an earlier run would skip), and they are what the shards split.
    todo = [ref for ref in refs if not unit_is_current(conv, cfg, ref, chash)]
    tasks = max(1, min(len(todo), cfg.tasks or default_tasks(cfg.executor.workers)))
    fp = config_hash({"config": chash, "version": conv.version, "tasks": tasks, "inputs": _fingerprint(todo, cfg.src)})
    logging_dir = cfg.staging_dir / "datatrove" / f"convert-{fp}"
    if todo:
        step = ConvertShard(conv.name, cfg, todo)
        if cfg.executor.kind == "local":
            _run_local(cfg, step, tasks, logging_dir)
        else:  # cluster: the assembly is a dependent one-task job (Slurm: the launcher returns after submitting)
            convert_job = _executor(cfg, [step], tasks, logging_dir, job_name=f"convert-{conv.name}")
            _executor(cfg, [AssembleStep(conv.name, cfg, refs, command)], 1,
                      cfg.staging_dir / "datatrove" / f"assemble-{fp}", depends=convert_job,
                      job_name=f"assemble-{conv.name}").run()
            if cfg.executor.kind == "ray":  # Ray's executor returns once the assembly has run
                return figures(cfg, time.perf_counter() - t0)
            return {"submitted": True, "episodes_planned": len(refs), "logging_dir": str(logging_dir)}
    rebuild = partial(_rebuild_locally, conv, cfg, chash) if cfg.executor.kind == "local" else None
    assemble(conv, cfg, refs, command, rebuild=rebuild)
    return figures(cfg, time.perf_counter() - t0)


def _rebuild_locally(conv: Converter, cfg: ConvertConfig, chash: str, refs: list[EpisodeRef]) -> None:
    """Rebuild pruned units on the run's own workers (an assembly after new or changed episodes)."""
    tasks = max(1, min(len(refs), cfg.tasks or default_tasks(cfg.executor.workers)))
    # a fresh logging dir: the completion markers of an earlier rebuild of the same units (pruned again
    # since) would skip them; a unit rebuilt before a kill is kept by convert_unit anyway
    logging_dir = cfg.staging_dir / "datatrove" / "rebuild"
    shutil.rmtree(logging_dir, ignore_errors=True)
    _run_local(cfg, ConvertShard(conv.name, cfg, refs, need_dataset=True), tasks, logging_dir, desc="rebuild")


def _run_local(cfg: ConvertConfig, step: ConvertShard, tasks: int, logging_dir: Path,
               desc: str = "convert") -> None:
    # Import LeRobot's writer (~6 s) once here, before the executor forks its workers, so they
    # inherit it (executors.cpu_start_method) instead of each importing it again; the
    # assembly needs it in this process anyway.
    import lerobot.datasets.lerobot_dataset  # noqa: F401

    executor = _executor(cfg, [step], tasks, logging_dir)  # picks the start method: before the bar's thread
    with EpisodeProgress(cfg, step.refs, desc=f"{desc} {step.source}"):
        executor.run()


# Held by EpisodeProgress's thread while it draws: a fork (a local run's workers) waits until the thread holds
# no lock (tqdm's, stderr's) that a forked child could then never take; the child's copy is released.
_PROGRESS_LOCK = threading.Lock()
os.register_at_fork(before=_PROGRESS_LOCK.acquire, after_in_parent=_PROGRESS_LOCK.release,
                    after_in_child=_PROGRESS_LOCK.release)


class _Bar(tqdm):
    monitor_interval = 0  # no tqdm monitor thread: nothing but EpisodeProgress's own thread to fork around


class EpisodeProgress:
    """The launcher's episode bar of a local conversion: the units of ``refs`` committed since it started.

    The workers (other processes, or this one for a single worker) commit units; a thread here counts
    the manifests that changed (another inode or mtime than when the bar started: a unit committed,
    or a current one whose input was only touched) every ``interval`` seconds. ``disable=None``: no bar
    (and no thread) when stderr is not a terminal, as every umibridge bar.
    """

    def __init__(self, cfg: ConvertConfig, refs: list[EpisodeRef], desc: str = "convert", interval: float = 0.5,
                 disable: bool | None = None, file: Any = None) -> None:
        self.manifests = [unit_dir(cfg, r.episode_id) / "manifest.json" for r in refs]
        self.desc, self.interval, self.disable, self.file = desc, interval, disable, file
        self.bar: tqdm | None = None
        self._before: dict[Path, tuple[int, int] | None] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @staticmethod
    def _stat(path: Path) -> tuple[int, int] | None:
        try:
            st = path.stat()
        except OSError:
            return None
        return st.st_ino, st.st_mtime_ns

    def __enter__(self) -> EpisodeProgress:
        with _PROGRESS_LOCK:
            self.bar = _Bar(total=len(self.manifests), desc=self.desc, unit="ep", disable=self.disable,
                            file=self.file, dynamic_ncols=True)
        if self.bar.disable:
            return self
        self._before = {p: self._stat(p) for p in self.manifests}
        self._thread = threading.Thread(target=self._run, name="umibridge-convert-progress", daemon=True)
        self._thread.start()
        return self

    def poll(self) -> int:
        """Count the units committed since the last poll onto the bar; returns the count so far."""
        for path in [p for p, before in self._before.items() if self._stat(p) != before]:
            del self._before[path]
            with _PROGRESS_LOCK:
                self.bar.update()
        return self.bar.n

    def _run(self) -> None:
        while not self._stop.wait(self.interval):
            self.poll()

    def __exit__(self, *exc: object) -> None:
        if self._thread is not None:
            self._stop.set()
            self._thread.join()
            self.poll()
        with _PROGRESS_LOCK:
            self.bar.close()


def figures(cfg: ConvertConfig, seconds: float) -> dict[str, Any]:
    """Episodes, frames and rejections of a finished dataset (read back from its files)."""
    info = read_json(cfg.out / "meta" / "info.json")
    rejected = read_jsonl(cfg.out / "exclusions.jsonl")
    frames = int(info["total_frames"])
    return {
        "episodes": int(info["total_episodes"]), "frames": frames, "rejections": len(rejected),
        "rejection_reasons": dict(sorted(Counter(r["reason"] for r in rejected).items())),
        "seconds": round(seconds, 3), "frames_per_s": round(frames / seconds, 2) if seconds > 0 else None,
        "out": str(cfg.out), "vcodec": cfg.vcodec, "fps": cfg.fps, "resolution": "x".join(map(str, cfg.hw)),
    }
