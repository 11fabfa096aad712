"""What `pair` reads from a feature cache is what `features` wrote (sha-checked), and its skip sees the shards."""

from __future__ import annotations

import shutil

import pytest

from umibridge.features import FeatureStore
from umibridge.features.cache import STORE_INDEX
from umibridge.io import read_json


def _flip_last_byte(path) -> bytes:
    data = path.read_bytes()
    path.write_bytes(data[:-1] + bytes([data[-1] ^ 0xFF]))
    return data


@pytest.fixture
def world(tiny_features, tmp_path):
    """A private copy of the tiny world's feature cache, beside the (read-only) converted datasets."""
    from umibridge.features.store import CorruptShardError  # noqa: F401 - the named error exists

    features = tmp_path / "features"
    shutil.copytree(tiny_features, features)
    return {"datasets": tiny_features.parent / "datasets", "features": features,
            "raw": tiny_features.parent / "raw"}


def test_a_corrupted_shard_is_a_named_error_when_read(world):
    from umibridge.features.store import CorruptShardError

    store = FeatureStore.open(world["features"])
    shard = store.shards[0]
    _flip_last_byte(world["features"] / shard["path"])
    episode = shard["episodes"][0]["episode_index"]
    with pytest.raises(CorruptShardError, match=shard["path"]):
        store.get(shard["dataset"], shard["camera"], episode)


def test_pair_never_skips_onto_a_shard_changed_since_it_ran(world):
    from umibridge.features.store import CorruptShardError
    from umibridge.pairing import pairing
    from umibridge.pairing.config_pairing import PairConfig

    out = world["features"].parent / "pairs"
    cfg = PairConfig(datasets=world["datasets"], features=world["features"], out=out,
                     ground_truth=world["raw"] / "ground_truth")
    good = pairing.run(cfg)
    index = read_json(world["features"] / STORE_INDEX)
    shard = next(world["features"] / s["path"] for s in index["shards"] if s["dataset"] == "hifi_umi")
    original = _flip_last_byte(shard)
    with pytest.raises(CorruptShardError):  # the index did not change, but the shard did: no skip
        pairing.run(cfg)
    shard.write_bytes(original)  # what `features` does to a shard that fails its check
    again = pairing.run(cfg)
    assert again["n_pairs"] == good["n_pairs"] > 0
