"""The paired ego-UMI dataset D_EH^P that ``umibridge pair`` writes: its columns, writer, card and reader.

``<pairs>/ego_umi_pairs/`` holds ``data/samples.parquet`` (one row per aligned sample: ego frames
``(t, t+delta)`` and the DTW-aligned UMI head frames ``(w(t), w(t+delta))``) and ``meta/info.json``
(which datasets and camera were paired, the interval, the threshold). The sample table is small
(tens of bytes per sample: the paper's 21,634 samples are under 2 MB), so it is read whole.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow.parquet as pq

from umibridge import __version__
from umibridge.cards import load_template, render_template
from umibridge.io import _json_default, atomic_path, read_json
from umibridge.pairing.config_pairing import PairConfig

PAIRED_DATASET_DIR = "ego_umi_pairs"
PAIRED_FORMAT = "umibridge.ego_umi_pairs"
SAMPLE_ARRAYS = ("ego_episode_index", "ego_frame_t", "ego_frame_t_delta",
                 "umi_episode_index", "umi_frame_t", "umi_frame_t_delta")
SAMPLE_COLUMNS = [
    "sample_index",
    "pair_id",
    "ego_episode_index",
    "ego_frame_t",
    "ego_frame_t_delta",
    "umi_episode_index",
    "umi_frame_t",
    "umi_frame_t_delta",
    "ego_time_s",
    "umi_time_s",
    "umi_delta_s",
    "confidence",
]


class PairedDatasetError(ValueError):
    """The folder is not a D_EH^P written by ``umibridge pair`` (missing files, wrong format or columns)."""


@dataclass(frozen=True)
class PairedDataset:
    """D_EH^P as integer arrays, one entry per sample (aligned by position).

    Attributes:
        root: the ``ego_umi_pairs`` folder.
        info: ``meta/info.json`` (``ego_dataset``, ``umi_dataset``, ``camera``, ``delta_s``...).
        arrays: ``{name: (N,) int64}`` for every name of :data:`SAMPLE_ARRAYS`, plus ``pair_id``.
        confidence: ``(N,)`` the pair's match confidence.
    """

    root: Path
    info: dict[str, Any]
    arrays: dict[str, np.ndarray]
    confidence: np.ndarray

    def __len__(self) -> int:
        return len(self.confidence)

    @property
    def ego_dataset(self) -> str:
        """Name of the ego (EgoDex) dataset the samples index."""
        return str(self.info["ego_dataset"])

    @property
    def umi_dataset(self) -> str:
        """Name of the UMI dataset the samples index."""
        return str(self.info["umi_dataset"])

    @property
    def camera(self) -> str:
        """Camera role both sides were paired on (the head views)."""
        return str(self.info["camera"])


def read_paired_dataset(path: str | Path) -> PairedDataset:
    """Open D_EH^P from the ``umibridge pair`` output folder or its ``ego_umi_pairs`` sub-folder.

    Raises:
        PairedDatasetError: no ``meta/info.json`` / ``data/samples.parquet``, another format, or a
            missing column.
    """
    root = Path(path)
    if not (root / "meta/info.json").is_file() and (root / PAIRED_DATASET_DIR / "meta/info.json").is_file():
        root = root / PAIRED_DATASET_DIR
    info_path, samples_path = root / "meta/info.json", root / "data/samples.parquet"
    if not info_path.is_file() or not samples_path.is_file():
        raise PairedDatasetError(f"{path}: no meta/info.json and data/samples.parquet (run `umibridge pair` first)")
    info = read_json(info_path)
    if info.get("format") != PAIRED_FORMAT:
        raise PairedDatasetError(f"{info_path}: format {info.get('format')!r} is not {PAIRED_FORMAT!r}")
    table = pq.read_table(samples_path)
    missing = {*SAMPLE_ARRAYS, "pair_id", "confidence"} - set(table.column_names)
    if missing:
        raise PairedDatasetError(f"{samples_path}: missing columns {sorted(missing)}")
    arrays = {c: table.column(c).to_numpy().astype(np.int64) for c in (*SAMPLE_ARRAYS, "pair_id")}
    return PairedDataset(root, info, arrays, table.column("confidence").to_numpy().astype(np.float64))


def write_paired_dataset(root: Path, samples: list[dict[str, Any]], cfg: PairConfig, n_pairs: int) -> int:
    """Write D_EH^P atomically: ``data/samples.parquet``, ``meta/info.json`` and the card ``README.md``.

    Args:
        root: the ``ego_umi_pairs`` folder (replaced as a whole).
        samples: one dict per sample with every column of :data:`SAMPLE_COLUMNS` but ``sample_index``.
        cfg: the pairing config (datasets, camera, interval and threshold go into ``meta/info.json``).
        n_pairs: accepted pairs the samples come from.

    Returns:
        The number of samples written.
    """
    frame = pd.DataFrame(samples, columns=SAMPLE_COLUMNS[1:])
    frame.insert(0, "sample_index", np.arange(len(frame), dtype=np.int64))
    with atomic_path(root) as tmp:
        (tmp / "data").mkdir(parents=True)
        (tmp / "meta").mkdir()
        frame.to_parquet(tmp / "data/samples.parquet", index=False)
        info = {
            "format": PAIRED_FORMAT,
            "schema_version": 1,
            "n_pairs": n_pairs,
            "n_samples": len(frame),
            "ego_dataset": cfg.ego_dataset,
            "umi_dataset": cfg.umi_dataset,
            "camera": cfg.camera,
            "delta_s": cfg.delta_s,
            "sample_stride_s": cfg.sample_stride_s,
            "threshold": cfg.threshold,
            "columns": SAMPLE_COLUMNS,
            "code_version": __version__,
        }
        (tmp / "meta/info.json").write_text(json.dumps(info, sort_keys=True, default=_json_default) + "\n")
        (tmp / "README.md").write_text(render_card(info))
    return len(frame)


def render_card(info: dict[str, Any]) -> str:
    """The dataset card of D_EH^P from the ``ego_umi_pairs`` card template (``{{ key }}`` placeholders)."""
    return render_template(load_template("ego_umi_pairs"), {"license": "other", **info})
