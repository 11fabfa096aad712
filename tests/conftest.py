"""Shared session fixtures: the tiny synthetic world, built ONCE per test session.

synth (tiny) -> convert_all -> head-camera features. Several test files check different
stages on the same world; building it once keeps the suite inside CI's budget (the world
alone takes ~30-60 s on 2 cores). Tests must treat these folders as read-only.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from umibridge.robots.marvin.kinematics import default_kinematics_config

KIN_CFG = default_kinematics_config()
TINY_RESOLUTION = "96x96"  # converted views; the feature encoder resizes to its own input size anyway


@pytest.fixture(scope="session")
def tiny_raw(tmp_path_factory) -> Path:
    """RAW tree of ``umibridge synth --scale tiny --seed 0`` (with ground_truth/)."""
    from umibridge.synth import generate

    out = tmp_path_factory.mktemp("tiny_world") / "raw"
    generate(out, scale="tiny", seed=0)
    return out


@pytest.fixture(scope="session")
def tiny_datasets(tiny_raw) -> dict:
    """``convert_all`` of the tiny world: LeRobot datasets egodex / hifi_umi / marvin."""
    from umibridge.converters import convert_all

    root = tiny_raw.parent
    kwargs = {"kinematics_config": KIN_CFG} if KIN_CFG.is_file() else {}
    figures = convert_all(tiny_raw, root / "datasets", workers=1, resolution=TINY_RESOLUTION,
                          report=root / "report.json", keep_units=True, **kwargs)  # units: test_convert_merge
    index = {r["episode_id"]: r for r in json.loads((tiny_raw / "ground_truth/index.json").read_text())}
    return {"raw": tiny_raw, "datasets": root / "datasets", "figures": figures, "index": index,
            "report": root / "report.json"}


@pytest.fixture(scope="session")
def tiny_features(tiny_datasets) -> Path:
    """Head-camera features of the tiny world (tiny random-weight Dinov2, 10 fps kept)."""
    import torch

    from umibridge.features import extract_features

    torch.set_num_threads(1)
    out = tiny_datasets["datasets"].parent / "features"
    extract_features(tiny_datasets["datasets"], out, cameras=["head"], keep_fps=10)
    return out


@pytest.fixture(scope="session")
def converted_world(tmp_path_factory) -> dict:
    """The converter tests' hand-made raw world (``test_convert_world.build_world``) and its ``convert_all``.

    Shared by the converter test files, so it is built once per run. Returns ``{root, raw,
    datasets, truth, figures}``.
    """
    from test_convert_world import CONVERT_RES, build_world

    from umibridge.converters import convert_all

    root = tmp_path_factory.mktemp("convert_world")
    truth = build_world(root / "raw")
    figures = convert_all(root / "raw", root / "datasets", workers=1, resolution=CONVERT_RES, kinematics_config=KIN_CFG)
    return {"root": root, "raw": root / "raw", "datasets": root / "datasets", "truth": truth, "figures": figures}


@pytest.fixture(scope="session")
def lam_world(tiny_datasets, tmp_path_factory) -> dict[str, Path]:
    """Every camera of the tiny world's UMI and ego datasets (10 fps kept), its pairs and masks (Stage 1 tests)."""
    import torch

    from umibridge.features import extract_features
    from umibridge.pairing import run_pairing
    from umibridge.pairing.activity import run_filter

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("lam_world")
    datasets = tiny_datasets["datasets"]
    gt = tiny_datasets["raw"] / "ground_truth"
    chosen = root / "datasets"  # the two datasets Stage 1 reads (the robot's cameras are not needed)
    for name in ("egodex", "hifi_umi"):
        (chosen / name).parent.mkdir(parents=True, exist_ok=True)
        (chosen / name).symlink_to(datasets / name, target_is_directory=True)
    extract_features(chosen, root / "features", keep_fps=10)
    run_pairing(datasets, root / "features", root / "pairs", ground_truth=gt)
    run_filter(datasets, root / "filter", ground_truth=gt)
    return {"datasets": datasets, "features": root / "features", "pairs": root / "pairs", "filter": root / "filter",
            "root": root}


@pytest.fixture(scope="session")
def policy_world(tiny_datasets, tmp_path_factory) -> dict[str, Path]:
    """The tiny world's datasets + wrist-camera features (10 fps kept) + activity masks (Stage 2 tests)."""
    import torch

    from umibridge.features import extract_features
    from umibridge.pairing.activity import run_filter

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("policy_world")
    extract_features(tiny_datasets["datasets"], root / "features", cameras=["left_wrist", "right_wrist"],
                     keep_fps=10)
    run_filter(tiny_datasets["datasets"], root / "filter")
    return {"datasets": tiny_datasets["datasets"], "features": root / "features", "filter": root / "filter"}
