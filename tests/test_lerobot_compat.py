"""umibridge.lerobot_compat: refuses an unsupported LeRobot by name, and every internal it reaches exists."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from umibridge import lerobot_compat
from umibridge.lerobot_compat import (
    MINIMUM_LEROBOT,
    REACHED_INTERNALS,
    REACHED_SIGNATURES,
    LeRobotInternalsError,
    LeRobotVersionError,
    installed_lerobot_version,
    missing_internals,
    require_lerobot_version,
)


@pytest.mark.parametrize("version", ["0.4.4", "0.6.1", "0.7.0", "0.7.1rc1", "0.8.0", "1.0.0"])
def test_another_release_is_refused_naming_both(version):
    with pytest.raises(LeRobotVersionError, match=rf"lerobot>={MINIMUM_LEROBOT},<0\.8 \(found lerobot {version}\)"):
        require_lerobot_version(version)


def test_missing_lerobot_is_named_and_supported_releases_pass():
    with pytest.raises(LeRobotVersionError, match="LeRobot is not installed"):
        require_lerobot_version(None)
    for version in (MINIMUM_LEROBOT, "0.7.2", installed_lerobot_version()):
        require_lerobot_version(version)


def test_the_check_runs_at_import():
    """A fresh interpreter whose distribution metadata says 0.5.0 cannot import the module (nor the writer)."""
    code = ("import importlib.metadata as m\n"
            "real = m.version\n"
            "m.version = lambda name: '0.5.0' if name == 'lerobot' else real(name)\n"
            "import umibridge.converters.writer\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode != 0
    assert "LeRobotVersionError" in done.stderr and "found lerobot 0.5.0" in done.stderr


def test_every_reached_internal_exists_in_the_installed_lerobot():
    """The list the writer's patches rely on: attributes, and the parameters of each callable."""
    assert missing_internals() == []
    lerobot_compat.check_lerobot_internals()  # and the cached check the patches call passes
    patched = {path for _, path, _ in REACHED_INTERNALS}
    assert {"embed_images", "DatasetWriter", "LeRobotDatasetMetadata.get_task_index"} <= patched
    assert "streaming_encoder" in REACHED_SIGNATURES["DatasetWriter"]
    assert missing_internals(lerobot_compat.PI05_INTERNALS, {}) == []  # the tiny pi0.5's replaced names
    lerobot_compat.check_pi05_internals()


def test_a_missing_attribute_or_parameter_is_named_not_silently_skipped():
    """What LeRobot 0.4.4 -> 0.7 did: the encoder moved, embed_images moved, start_episode grew a parameter."""
    moved = (("lerobot.datasets.lerobot_dataset", "embed_images", "wrapped"),
             ("lerobot.datasets.no_such_module", "Thing", "called"),
             ("lerobot.datasets.video_utils", "StreamingVideoEncoder", "the interface"))
    problems = missing_internals(moved, {"StreamingVideoEncoder.start_episode": ("video_keys", "gpu_id"),
                                         "StreamingVideoEncoder.flush_all": ()})
    text = "\n".join(problems)
    assert "lerobot.datasets.lerobot_dataset.embed_images (wrapped)" in text
    assert "lerobot.datasets.no_such_module.Thing" in text
    assert "StreamingVideoEncoder.start_episode: no parameter gpu_id" in text
    assert "StreamingVideoEncoder.flush_all: missing" in text
    assert len(problems) == 4


def test_the_writer_patches_refuse_when_lerobot_lacks_an_internal(monkeypatch):
    """The cached check raises before any patch is applied, listing what is missing."""
    monkeypatch.setattr(lerobot_compat, "REACHED_INTERNALS",
                        REACHED_INTERNALS + (("lerobot.datasets.dataset_writer", "_gone", "set by a patch"),))
    lerobot_compat.check_lerobot_internals.cache_clear()
    try:
        with pytest.raises(LeRobotInternalsError, match=r"dataset_writer\._gone \(set by a patch\)"):
            lerobot_compat.skip_empty_image_embedding()
    finally:
        monkeypatch.undo()
        lerobot_compat.check_lerobot_internals.cache_clear()


def test_our_encoder_is_the_one_lerobots_writer_feeds(tmp_path):
    """0.4.4 kept the streaming encoder on the dataset; 0.7 on its DatasetWriter. The swap must land there."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from umibridge.converters.writer import EpisodeVideoEncoder

    features = {"observation.images.head": {"dtype": "video", "shape": (16, 16, 3), "names": ["h", "w", "c"]}}
    rgb = lerobot_compat.rgb_encoder_config("h264")
    ds = LeRobotDataset.create("t/swap", fps=10, features=features, root=tmp_path / "ds", rgb_encoder=rgb,
                               streaming_encoding=True)
    ours = EpisodeVideoEncoder(10, rgb)
    lerobot_compat.use_streaming_encoder(ds, ours)
    assert ds.writer._streaming_encoder is ours
    for i in range(3):
        ds.add_frame({"observation.images.head": np.full((16, 16, 3), 40 * i, np.uint8), "task": "t"})
    ds.save_episode()
    ds.finalize()
    assert LeRobotDataset("t/swap", root=tmp_path / "ds").meta.total_frames == 3  # the episode index is written
    plain = LeRobotDataset.create("t/plain", fps=10, features=features, root=tmp_path / "plain", rgb_encoder=rgb)
    with pytest.raises(LeRobotInternalsError, match="streaming_encoding=True"):
        lerobot_compat.use_streaming_encoder(plain, ours)  # LeRobot built no encoder: nothing would feed ours
    plain.finalize()


def test_a_writer_that_stopped_reading_the_encoder_attribute_is_named(monkeypatch):
    monkeypatch.setattr(lerobot_compat, "WRITER_READS", ("_video_encoder", ("add_frame",)))
    assert missing_internals() == ["DatasetWriter.add_frame no longer uses self._video_encoder "
                                   "(use_streaming_encoder sets it)"]
