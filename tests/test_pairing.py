"""Pairing: one-to-one matching, confidence threshold and reasons, named errors, the sim world, the real world."""

import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from umibridge.config import ConfigError
from umibridge.pairing import pairing
from umibridge.pairing.config_pairing import PairConfig
from umibridge.pairing.descriptors import (
    FeatureShapeError,
    RateMismatchError,
    Sequence,
    build_sequence,
    grid_pool,
    resample,
    with_motion,
)
from umibridge.pairing.matching import NullModel, match_group
from umibridge.pairing.pairing import MissingEpisodeMetadataError

# The simulated pairing world is the DTW benchmark's fixture too: one copy, in benchmarks/.
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from pairing_sim import SimWorld, make_sim_world  # noqa: E402


def pair_sim(world: SimWorld, out: Path, **fields) -> dict:
    """The pair stage on a simulated world's datasets and in-memory store; ``fields``: other config fields."""
    return pairing.run(PairConfig(datasets=world.datasets_dir, out=out, **fields), store=world.store)


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    return make_sim_world(tmp_path_factory.mktemp("sim"), n_groups=4, takes_per_group=3, seed=0)


@pytest.fixture(scope="module")
def paired(sim, tmp_path_factory):
    out = tmp_path_factory.mktemp("out")
    return pair_sim(sim, out, ground_truth=sim.ground_truth_dir), out


def _candidates(out):
    return [json.loads(line) for line in (out / "candidates.jsonl").read_text().splitlines()]


# ----------------------------------------------------------------------------- matching
def test_matching_is_one_to_one_on_rectangular_groups():
    rng = np.random.default_rng(0)
    null = NullModel(cost_median=1.0, cost_spread=0.2)
    for shape in [(1, 1), (3, 5), (5, 3), (4, 4)]:
        matches, free_rows, free_cols = match_group(rng.random(shape), threshold=0.0, null=null)
        rows, cols = [m.row for m in matches], [m.col for m in matches]
        assert len(set(rows)) == len(rows) == len(set(cols)) == min(shape)
        assert sorted(rows + free_rows) == list(range(shape[0]))
        assert sorted(cols + free_cols) == list(range(shape[1]))


def test_threshold_is_honoured_and_confidence_is_bounded():
    costs = np.array([[0.1, 0.5, 0.6], [0.45, 0.4, 0.5], [0.6, 0.6, 0.2]])
    null = NullModel(cost_median=0.6, cost_spread=0.1, cost_z_mean=2.0, margin_z_mean=0.5)
    for threshold in (0.0, 0.3, 0.6, 1.0):
        matches, *_ = match_group(costs, threshold=threshold, null=null)
        for m in matches:
            assert 0.0 <= m.confidence <= 1.0
            assert m.accepted == (m.confidence >= threshold)
    matches, *_ = match_group(costs, threshold=0.0, null=null)
    by_row = {m.row: m for m in matches}
    assert by_row[0].confidence > by_row[1].confidence  # a clear winner beats a near tie
    assert match_group(costs, threshold=0.0, null=None)[0][0].confidence == 0.0  # nothing to calibrate on


def test_margin_is_the_assignment_min_marginal():
    # Row 0's cheapest entry (column 1) belongs to row 1: the runner-up-in-row margin would be
    # negative, the assignment's min-marginal is what forbidding (0, 0) really costs.
    costs = np.array([[0.5, 0.4], [0.9, 0.1]])
    matches, *_ = match_group(costs, threshold=0.0, null=NullModel(cost_median=1.0, cost_spread=0.1))
    by_row = {m.row: m for m in matches}
    assert by_row[0].col == 0 and by_row[0].margin == pytest.approx((0.4 + 0.9) - (0.5 + 0.1))
    assert by_row[0].cost_z == pytest.approx((1.0 - 0.5) / 0.1)
    assert by_row[0].margin_z == pytest.approx(by_row[0].margin / np.std(costs, ddof=1))  # the group's own spread
    assert by_row[0].score == pytest.approx(min(by_row[0].cost_z, by_row[0].margin_z))  # uncalibrated: (0, 1)
    single, *_ = match_group(np.array([[0.3]]), threshold=0.0, null=NullModel(cost_median=1.0, cost_spread=0.1))
    assert single[0].margin == pytest.approx(0.7)  # no alternative assignment: "no pair" priced at m0


def test_null_model_calibrates_on_null_groups():
    rng = np.random.default_rng(0)
    null_groups = [1.0 + 0.1 * rng.normal(size=(3, 3)) for _ in range(12)]
    null = NullModel.fit(null_groups)
    assert null.n_assignments == 36 and null.n_costs == 108
    assert null.cost_median == pytest.approx(1.0, abs=0.05) and 0.05 < null.cost_spread < 0.15
    # Calibrated: about half the null assignments reach confidence 0.5, few reach 0.95.
    assert 0.3 <= null.accepted_fraction(0.5) <= 0.7 and null.accepted_fraction(0.95) <= 0.15
    assert null.confidence(10.0) > 0.999 and null.n_assignments == len(null.scores)
    too_few = NullModel.fit([np.array([[1.0, 1.1]])])
    assert (too_few.cost_z_mean, too_few.cost_z_std, too_few.margin_z_mean, too_few.margin_z_std) == (0, 1, 0, 1)
    assert (too_few.score_mean, too_few.accepted_fraction(0.5)) == (None, None)


def _null_groups(seed: int = 0) -> list[np.ndarray]:
    """Null groups: clips of different sessions, costs ~1.6 +- 0.15."""
    rng = np.random.default_rng(seed)
    return [1.6 + 0.15 * rng.normal(size=(3, 3)) for _ in range(24)]


# A real 3 x 3 group whose takes all look alike (every cost far below the null's: same session):
# ego 0 and ego 2 are twins on columns 0 and 2 (swapping them costs only 0.03 more), ego 1 is clear.
NEAR_MISS = np.array([[0.80, 1.10, 0.81], [1.15, 0.85, 1.20], [0.82, 1.25, 0.80]])


def test_near_miss_swap_is_rejected_but_a_clear_pair_is_kept():
    null = NullModel.fit(_null_groups())
    matches, *_ = match_group(NEAR_MISS, threshold=0.7, null=null)
    by_row = {m.row: m for m in matches}
    for twin in (by_row[0], by_row[2]):  # a huge cost_z, a chance-level margin: rejected
        assert twin.cost_z > 4 and twin.margin_z < null.margin_z_mean and not twin.accepted
        assert twin.score == pytest.approx((twin.margin_z - null.margin_z_mean) / null.margin_z_std)
    assert by_row[1].accepted and by_row[1].confidence > 0.9
    assert null.accepted_fraction(0.7) < 0.3  # both parts at the null's 70th percentile: far fewer than 30 %


def test_old_summed_score_accepted_the_near_miss():
    # The rule before issue 35: score = cost_z + margin_z, calibrated on the null assignments'
    # summed scores. The twins' cost_z bought them acceptance (the demo world's two false pairs).
    null = NullModel.fit(_null_groups())
    summed = [m.cost_z + m.margin_z for c in _null_groups() for m in match_group(c, 0.0, null)[0]]
    twins = [m for m in match_group(NEAR_MISS, 0.0, null)[0] if m.row in (0, 2)]
    for twin in twins:
        old = NullModel.confidence((twin.cost_z + twin.margin_z - np.mean(summed)) / np.std(summed, ddof=1))
        assert old >= 0.7 > twin.confidence


# ----------------------------------------------------------------------------- descriptors
def test_resample_puts_both_rates_on_one_grid():
    t10 = np.arange(0, 50) / 10.0
    x = np.stack([np.sin(t10), np.cos(t10)], 1)
    values, grid = resample(x, t10, 5.0)
    assert np.allclose(np.diff(grid), 0.2)
    assert np.allclose(values, x[::2], atol=1e-12)


def test_grid_pool_keeps_the_layout():
    patches = np.zeros((2, 16, 16, 3), dtype=np.float16)
    patches[:, :4, :4, 0] = 1.0  # something in the top-left 4x4 patches only
    grid = grid_pool(patches, 4, chunk=1).reshape(2, 4, 4, 3)
    assert grid[:, 0, 0, 0] == pytest.approx([1.0, 1.0]) and grid[:, 1:, :, 0].sum() == 0 == grid[:, :, 1:, 0].sum()
    assert np.allclose(grid_pool(patches, 1)[:, 0], 1 / 16)  # 1 x 1 is the patch mean
    odd = grid_pool(np.ones((1, 5, 5, 2)), 2)  # adaptive bins when the side does not divide the grid
    assert odd.shape == (1, 8) and np.allclose(odd, 1.0)
    assert grid_pool(np.ones((1, 1, 1, 2)), 4).shape == (1, 2)  # side capped at the cached grid


def test_with_motion_appends_the_time_derivative():
    t = np.arange(20) / 10.0
    seq = Sequence(values=np.stack([np.cos(t), np.sin(t)], 1), times=t, frame_indices=np.arange(20), episode_fps=10.0)
    moving = with_motion(seq, 0.5)
    assert moving.values.shape == (20, 4) and np.allclose(np.linalg.norm(moving.values, axis=1), 1.0)
    assert with_motion(seq, 0.0) is seq


def test_episode_std_removes_a_take_s_own_gain_and_offset():
    """Per-take relighting/exposure, modelled as a gain and offset per descriptor dimension: ``episode_std`` makes
    the two takes identical, ``episode`` (offset only) leaves the gain in."""
    rng = np.random.default_rng(0)
    t = np.arange(40) / 10.0
    base = np.stack([np.sin(t), np.cos(2 * t), t ** 2, rng.normal(size=40)], 1)
    lit = base * np.array([1.3, 0.7, 1.1, 2.0]) + np.array([0.5, -0.2, 3.0, 1.0])
    take = lambda v: Sequence(values=v, times=t, frame_indices=np.arange(40), episode_fps=10.0)  # noqa: E731
    run = pairing._PairingRun.__new__(pairing._PairingRun)
    run.cfg = PairConfig(center="episode_std")
    a, b = run._center([take(base), take(lit)], ("g", "ego"))
    np.testing.assert_allclose(a.values, b.values, atol=1e-5)  # up to the std floor
    run.cfg = PairConfig(center="episode")
    a, b = run._center([take(base), take(lit)], ("g", "ego"))
    assert np.abs(a.values - b.values).max() > 0.05


def test_descriptor_errors_are_named():
    feats = np.ones((10, 4))
    with pytest.raises(FeatureShapeError):
        build_sequence(feats, np.arange(9), 30.0, 30.0, 10.0)
    with pytest.raises(FeatureShapeError):
        build_sequence(feats, np.arange(10)[::-1], 30.0, 30.0, 10.0)
    with pytest.raises(RateMismatchError):  # rows every 3 frames at 30 fps = 10 rows/s, store claims 30
        build_sequence(feats, np.arange(0, 30, 3), 30.0, 30.0, 10.0)


def test_config_validation():
    with pytest.raises(ConfigError):
        PairConfig(group_keys=[])
    with pytest.raises(ConfigError):
        PairConfig(feature_kind="patch")
    with pytest.raises(ConfigError):
        PairConfig(threshold=1.5)
    with pytest.raises(ConfigError):
        PairConfig(grid_side=0)
    with pytest.raises(ConfigError):
        PairConfig(path_motion_s=-1.0)


# ----------------------------------------------------------------------------- the sim world, end to end
def test_sim_world_precision_and_outputs(paired, sim):
    summary, out = paired
    assert summary["eval_precision"] >= 0.95
    assert summary["eval_recall"] >= 0.9
    assert summary["eval_mean_abs_frame_error"] < 3.0
    pairs = pd.read_parquet(out / "pairs.parquet")
    assert len(pairs) == summary["n_pairs"]
    assert pairs["ego_episode_index"].is_unique and pairs["umi_episode_index"].is_unique
    assert (pairs["confidence"] >= summary["threshold"]).all()
    for _, row in pairs.iterrows():
        path = np.stack([row["path_ego_step"], row["path_umi_step"]], 1)
        assert tuple(path[0]) == (0, 0) and (np.diff(path, axis=0) >= 0).all()
    samples = pd.read_parquet(out / "ego_umi_pairs/data/samples.parquet")
    assert len(samples) == summary["n_samples"] > 0
    assert (samples["ego_frame_t_delta"] > samples["ego_frame_t"]).all()
    assert (samples["umi_frame_t_delta"] > samples["umi_frame_t"]).all()
    assert set(samples["pair_id"]) <= set(pairs["pair_id"])
    info = json.loads((out / "ego_umi_pairs/meta/info.json").read_text())
    assert info["n_samples"] == len(samples) and info["n_pairs"] == len(pairs)
    assert str(len(pairs)) in (out / "ego_umi_pairs/README.md").read_text()
    assert json.loads((out / "manifest.json").read_text())["summary"] == summary
    for key in ("confidence_histogram_png", "alignment_png"):
        assert (out / "plots" / summary[key].rsplit("/", 1)[-1]).stat().st_size > 0
    assert not list(out.rglob("*.partial"))


def test_sim_world_reasons(paired):
    summary, out = paired
    records = _candidates(out)
    reasons = {r["reason"] for r in records if r["decision"] == "rejected"}
    assert {"group_one_side_empty", "not_assigned"} <= reasons  # ego-only group; extra ego takes
    assert all(r["reason"] for r in records if r["decision"] == "rejected")
    assert summary["rejected"]["group_one_side_empty"] == 4
    sizes = json.loads((out / "groups.json").read_text())
    assert sum(g["n_ego"] for g in sizes) + sum(g["n_umi"] for g in sizes) == summary["n_candidate_episodes"]


def test_stage_honours_the_threshold_with_reasons(sim, tmp_path):
    for threshold in (0.0, 1.0):
        out = tmp_path / str(threshold)
        summary = pair_sim(sim, out, threshold=threshold)
        matches = [r for r in _candidates(out) if r["kind"] == "match"]
        assert len(matches) == 12 == summary["n_pairs"] + summary["rejected"].get("below_confidence", 0)
        for r in matches:
            kept = r["confidence"] >= threshold
            assert r["decision"] == ("kept" if kept else "rejected")
            assert r["reason"] == (None if kept else "below_confidence")
        assert len(pd.read_parquet(out / "pairs.parquet")) == summary["n_pairs"]


def test_resume_skips_when_manifest_matches(sim, tmp_path):
    first = pair_sim(sim, tmp_path)
    stamp = (tmp_path / "pairs.parquet").stat().st_mtime_ns
    again = pair_sim(sim, tmp_path)
    assert again == first and (tmp_path / "pairs.parquet").stat().st_mtime_ns == stamp
    changed = pair_sim(sim, tmp_path, threshold=0.5)
    assert changed["threshold"] == 0.5


def test_missing_and_nan_features_become_records(tmp_path):
    world = make_sim_world(tmp_path / "w", n_groups=2, takes_per_group=3, seed=1)
    del world.store.features[("hifi_umi", "head", 0)]
    world.store.features[("egodex", "head", 1)] = world.store.features[("egodex", "head", 1)].copy()
    world.store.features[("egodex", "head", 1)][3, 0] = np.nan
    summary = pair_sim(world, tmp_path / "out")
    by_key = {
        (r.get("side"), r.get("episode_index")): r for r in _candidates(tmp_path / "out") if r["kind"] == "episode"
    }
    assert by_key[("umi", 0)]["reason"] == "missing_features"
    assert by_key[("ego", 1)]["reason"] == "nan_features"
    assert summary["n_pairs"] >= 3


def test_group_losing_a_side_to_bad_features(tmp_path):
    world = make_sim_world(tmp_path / "w", n_groups=1, takes_per_group=1, extra_ego_per_group=0, ego_only_groups=0)
    del world.store.features[("hifi_umi", "head", 0)]
    summary = pair_sim(world, tmp_path / "out")
    reasons = {(r["side"], r["reason"]) for r in _candidates(tmp_path / "out")}
    assert reasons == {("umi", "missing_features"), ("ego", "group_one_side_empty")}
    assert summary["n_pairs"] == 0


def test_mismatched_rates_without_resampling_is_a_named_error(sim, tmp_path):
    with pytest.raises(RateMismatchError):
        pairing.run(PairConfig(datasets=sim.datasets_dir, out=tmp_path, resample_hz=0), store=_RateStore(sim.store))


class _RateStore:
    """The sim store with the UMI features declared at a different rate (and subsampled to match)."""

    def __init__(self, store):
        self.inner = store

    def get(self, dataset, camera, episode_index, kind="cls"):
        x = self.inner.get(dataset, camera, episode_index, kind)
        return x[::2] if dataset == "hifi_umi" else x

    def frame_indices(self, dataset, camera, episode_index):
        f = self.inner.frame_indices(dataset, camera, episode_index)
        return f[::2] if dataset == "hifi_umi" else f

    def fps(self, dataset, camera):
        return self.inner.fps(dataset, camera) / (2 if dataset == "hifi_umi" else 1)


def test_cli_reports_a_missing_feature_cache(tmp_path, capsys):
    from umibridge.pairing.cli import main

    assert main(["--datasets", str(tmp_path), "--features", str(tmp_path / "none"), "--out", str(tmp_path / "o")]) == 2
    assert "FeatureStoreUnavailableError" in capsys.readouterr().err


def test_missing_metadata_is_a_named_error(tmp_path, sim):
    with pytest.raises(MissingEpisodeMetadataError):
        pairing.run(PairConfig(datasets=tmp_path, out=tmp_path / "out"), store=sim.store)


def test_torch_backend_pca_and_pooled_agree(sim, tmp_path):
    base = pair_sim(sim, tmp_path / "a")
    torch_run = pair_sim(sim, tmp_path / "b", backend="torch")
    a, b = pd.read_parquet(tmp_path / "a/pairs.parquet"), pd.read_parquet(tmp_path / "b/pairs.parquet")
    assert base["n_pairs"] == torch_run["n_pairs"]
    np.testing.assert_allclose(a["cost"], b["cost"], rtol=1e-9)
    pca = pair_sim(sim, tmp_path / "c", pca_components=8, feature_kind="pooled")
    assert pca["n_pairs"] >= 0.9 * base["n_pairs"]


# ----------------------------------------------------------------------------- the real synthetic world
@pytest.fixture(scope="module")
def tiny_world(tiny_features):
    """synth "tiny" -> convert_all -> head-camera features, shared by the session (tests/conftest.py)."""
    return tiny_features.parent


@pytest.mark.slow
def test_synthetic_world_pairing(tiny_world):
    out = tiny_world / "pairs"
    summary = pairing.run(PairConfig(datasets=tiny_world / "datasets", features=tiny_world / "features", out=out,
                                     ground_truth=tiny_world / "raw/ground_truth"))
    assert summary["n_pairs"] > 0 and summary["n_samples"] > 0
    # Defaults (grid 4x4, null-calibrated confidence >= 0.7) measured precision 1.0, recall 1.0 (4/4),
    # frame error 1.8 vs 3.2 for the linear stretch; one lost pair of 4 is the margin.
    assert summary["eval_precision"] >= 0.95
    assert summary["eval_recall"] >= 0.75
    assert summary["eval_mean_abs_frame_error"] < summary["eval_linear_baseline_frame_error"]
    pairs = pd.read_parquet(out / "pairs.parquet")
    assert pairs["ego_episode_index"].is_unique and pairs["umi_episode_index"].is_unique
    # Every sample points at frames that exist in the converted datasets.
    samples = pd.read_parquet(out / "ego_umi_pairs/data/samples.parquet")
    lengths = {}
    for name in ("egodex", "hifi_umi"):
        for line in (tiny_world / "datasets" / name / "meta/umibridge/episodes.jsonl").read_text().splitlines():
            rec = json.loads(line)
            lengths[(name, rec["episode_index"])] = rec["n_frames"]
    for _, row in samples.iterrows():
        assert row["ego_frame_t_delta"] < lengths[("egodex", row["ego_episode_index"])]
        assert row["umi_frame_t_delta"] < lengths[("hifi_umi", row["umi_episode_index"])]


@pytest.mark.slow
def test_synthetic_world_activity_filter(tiny_world):
    from umibridge.filtering import activity
    from umibridge.filtering.config_filter import FilterConfig

    summary = activity.run(FilterConfig(datasets=tiny_world / "datasets", out=tiny_world / "filter",
                                        ground_truth=tiny_world / "raw/ground_truth"))
    assert summary["eval_idle_arms_true"] >= 1
    assert summary["eval_idle_excluded_fraction"] == 1.0
    assert summary["eval_active_kept_fraction"] == 1.0
