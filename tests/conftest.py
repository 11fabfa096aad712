"""Shared session fixtures: the tiny synthetic world, built ONCE per test session.

synth (tiny) -> convert (every source) -> head-camera features. Several test files check different
stages on the same world; building it once keeps the suite inside CI's budget (the world
alone takes ~30-60 s on 2 cores). Tests must treat these folders as read-only.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from umibridge import synth
from umibridge.robots.marvin.kinematics import default_kinematics_config

KIN_CFG = default_kinematics_config()
TINY_RESOLUTION = "96x96"  # converted views; the feature encoder resizes to its own input size anyway


@pytest.fixture(scope="session")
def tiny_raw(tmp_path_factory) -> Path:
    """RAW tree of ``umibridge synth --scale tiny --seed 0`` (with ground_truth/)."""
    out = tmp_path_factory.mktemp("tiny_world") / "raw"
    synth.run(synth.SynthConfig(out=out, scale="tiny", seed=0))
    return out


@pytest.fixture(scope="session")
def tiny_datasets(tiny_raw) -> dict:
    """Every source of the tiny world converted: LeRobot datasets egodex / hifi_umi / marvin (and the report)."""
    from umibridge import converters
    from umibridge.converters import RAW_FOLDERS, ConvertConfig
    from umibridge.report import update_report

    root = tiny_raw.parent
    figures = converters.run(ConvertConfig(src=tiny_raw, out=root / "datasets", sources=list(RAW_FOLDERS),
                                           resolution=TINY_RESOLUTION, vcodec="h264",
                                           keep_units=True))  # units: test_convert_merge
    update_report(root / "report.json", "convert", figures)  # as the demo does
    index = {r["episode_id"]: r for r in json.loads((tiny_raw / "ground_truth/index.json").read_text())}
    return {"raw": tiny_raw, "datasets": root / "datasets", "figures": figures, "index": index,
            "report": root / "report.json"}


@pytest.fixture(scope="session")
def tiny_features(tiny_datasets) -> Path:
    """Head-camera features of the tiny world (tiny random-weight Dinov2, 10 fps kept)."""
    import torch

    from umibridge.features import extract
    from umibridge.features.config_features import FeatureConfig

    torch.set_num_threads(1)
    out = tiny_datasets["datasets"].parent / "features"
    extract.run(FeatureConfig(datasets=tiny_datasets["datasets"], out=out, model="tiny", cameras=["head"], keep_fps=10))
    return out


@pytest.fixture(scope="session")
def converted_world(tmp_path_factory) -> dict:
    """The converter tests' hand-made raw world (``test_convert_world.build_world``), every source converted.

    Shared by the converter test files, so it is built once per run. Returns ``{root, raw,
    datasets, truth, figures}``.
    """
    from test_convert_world import CONVERT_RES, build_world

    from umibridge import converters
    from umibridge.converters import RAW_FOLDERS, ConvertConfig

    root = tmp_path_factory.mktemp("convert_world")
    truth = build_world(root / "raw")
    figures = converters.run(ConvertConfig(src=root / "raw", out=root / "datasets", sources=list(RAW_FOLDERS),
                                           resolution=CONVERT_RES, vcodec="h264"))
    return {"root": root, "raw": root / "raw", "datasets": root / "datasets", "truth": truth, "figures": figures}


@pytest.fixture(scope="session")
def lam_world(tiny_datasets, tmp_path_factory) -> dict[str, Path]:
    """Every camera of the tiny world's UMI and ego datasets (10 fps kept), its pairs and masks (Stage 1 tests)."""
    import torch

    from umibridge.features import extract
    from umibridge.features.config_features import FeatureConfig
    from umibridge.filtering import activity
    from umibridge.filtering.config_filter import FilterConfig
    from umibridge.pairing import pairing
    from umibridge.pairing.config_pairing import PairConfig

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("lam_world")
    datasets = tiny_datasets["datasets"]
    gt = tiny_datasets["raw"] / "ground_truth"
    chosen = root / "datasets"  # the two datasets Stage 1 reads (the robot's cameras are not needed)
    for name in ("egodex", "hifi_umi"):
        (chosen / name).parent.mkdir(parents=True, exist_ok=True)
        (chosen / name).symlink_to(datasets / name, target_is_directory=True)
    extract.run(FeatureConfig(datasets=chosen, out=root / "features", model="tiny", keep_fps=10))
    pairing.run(PairConfig(datasets=datasets, features=root / "features", out=root / "pairs", ground_truth=gt))
    activity.run(FilterConfig(datasets=datasets, out=root / "filter", ground_truth=gt))
    return {"datasets": datasets, "features": root / "features", "pairs": root / "pairs", "filter": root / "filter",
            "root": root}


@pytest.fixture(scope="session")
def policy_world(tiny_datasets, tmp_path_factory) -> dict[str, Path]:
    """The tiny world's datasets + wrist-camera features (10 fps kept) + activity masks (Stage 2 tests)."""
    import torch

    from umibridge.features import extract
    from umibridge.features.config_features import FeatureConfig
    from umibridge.filtering import activity
    from umibridge.filtering.config_filter import FilterConfig

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("policy_world")
    extract.run(FeatureConfig(datasets=tiny_datasets["datasets"], out=root / "features", model="tiny",
                              cameras=["left_wrist", "right_wrist"], keep_fps=10))
    activity.run(FilterConfig(datasets=tiny_datasets["datasets"], out=root / "filter"))
    return {"datasets": tiny_datasets["datasets"], "features": root / "features", "filter": root / "filter"}
