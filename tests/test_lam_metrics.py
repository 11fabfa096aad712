"""Stage 1 evaluation metrics on hand-built latents: perfect, random and known cases."""

from __future__ import annotations

from math import comb

import numpy as np
import pytest

from umibridge.lam import metrics as m
from umibridge.lam.sampling import split_episodes


@pytest.mark.parametrize("k,n", [(453, 1012), (0, 10), (10, 10), (3, 7), (50, 100)])
def test_wilson_interval_matches_statsmodels(k, n):
    proportion = pytest.importorskip("statsmodels.stats.proportion")
    lo, hi = m.wilson_interval(k, n)
    ref_lo, ref_hi = proportion.proportion_confint(k, n, alpha=0.05, method="wilson")
    assert lo == pytest.approx(ref_lo, abs=1e-12) and hi == pytest.approx(ref_hi, abs=1e-12)


def test_wilson_interval_reproduces_the_papers_eh_interval():
    lo, hi = m.wilson_interval(453, 1012)  # Table II, "Ours": EH R@5 0.448 [0.417, 0.478], n = 1,012
    assert (round(lo, 3), round(hi, 3)) == (0.417, 0.478)


def test_wilson_interval_rejects_impossible_counts():
    with pytest.raises(ValueError):
        m.wilson_interval(11, 10)


def _chunks(rng, n=200, h=4):
    return rng.normal(size=(n, h, m.ARM_DIMS))


def test_perfect_decoder_has_zero_error_and_mean_baseline_is_one_std():
    rng = np.random.default_rng(0)
    train, held = _chunks(rng, 5000), _chunks(rng, 5000)
    norm = m.ErrorNormalizer.fit(train)
    true = norm(held)
    perfect = m.arm_errors(true, true)
    assert perfect["pose_rmse"] == 0.0 and perfect["gripper_rmse"] == 0.0
    base = m.mean_action_rmse(true)
    assert base["pose_rmse"] == pytest.approx(1.0, abs=0.03)
    assert base["gripper_rmse"] == pytest.approx(1.0, abs=0.05)


def test_idle_arms_are_excluded_from_action_errors():
    rng = np.random.default_rng(1)
    true = _chunks(rng, 10)
    pred = true.copy()
    pred[5:] += 100.0  # wildly wrong, but those samples' arm is idle
    active = np.arange(10) < 5
    assert m.arm_errors(pred, true, active)["pose_rmse"] == 0.0
    assert m.arm_errors(pred, true, active)["n"] == 5


def test_pose_error_splits_into_translation_and_rotation_parts():
    true = np.zeros((4, 2, m.ARM_DIMS))
    pred = true.copy()
    pred[..., 0:3] = 2.0  # every Δp entry off by 2, every r6d entry exact
    pred[..., 3:9] = 0.0
    errors = m.arm_errors(pred, true)
    assert errors["translation_rmse"] == pytest.approx(2.0) and errors["rotation_rmse"] == 0.0
    assert errors["pose_rmse"] == pytest.approx(np.sqrt(3 * 4 / 9))  # 3 of the 9 pose entries off by 2
    assert np.isnan(m.arm_errors(pred, true, np.zeros(10, bool))["pose_rmse"])


def test_fdm_score_is_one_for_a_perfect_model_and_near_zero_for_noise():
    rng = np.random.default_rng(2)
    true = rng.normal(size=(300, 4, 4, 16))
    assert m.fdm_score(true, true) == pytest.approx(1.0)
    assert abs(m.fdm_score(rng.normal(size=true.shape), true)) < 0.05


def _timeline(n_eps=10, length=30):
    ep = np.repeat(np.arange(n_eps), length)
    t = np.tile(np.arange(length), n_eps)
    return ep, t


def test_perfect_retrieval_gives_recall_one():
    rng = np.random.default_rng(3)
    ep, t = _timeline()
    z = rng.normal(size=(len(ep), 32))
    ranks = m.hit_ranks(z, z + 1e-4 * rng.normal(size=z.shape), ep, t, ep, t, tolerance=0)
    assert m.recall_curve(ranks, [1, 5]) == {1: 1.0, 5: 1.0}


@pytest.mark.parametrize("tolerance", [0, 3])
def test_random_retrieval_is_at_the_computed_chance_level(tolerance):
    rng = np.random.default_rng(4)
    ep, t = _timeline(n_eps=20, length=40)
    hits = np.array([((ep == e) & (np.abs(t - ti) <= tolerance)).sum() for e, ti in zip(ep, t, strict=True)])
    chance = m.chance_recall_at_k(len(ep), hits, 5)
    if tolerance == 0:
        assert chance == pytest.approx(5 / len(ep))
    observed = [
        m.recall_curve(m.hit_ranks(rng.normal(size=(len(ep), 16)), rng.normal(size=(len(ep), 16)), ep, t, ep, t,
                                   tolerance=tolerance), [5])[5]
        for _ in range(8)
    ]
    assert np.mean(observed) == pytest.approx(chance, abs=4 * np.std(observed) / np.sqrt(8) + 0.01)


def test_chance_recall_closed_form():
    assert m.chance_recall_at_k(10, np.array([1]), 1) == pytest.approx(0.1)
    assert m.chance_recall_at_k(10, np.array([2]), 3) == pytest.approx(1 - comb(8, 3) / comb(10, 3))


def test_hit_ranks_is_chunk_invariant_and_marks_queries_without_hits():
    rng = np.random.default_rng(5)
    ep, t = _timeline(6, 12)
    q, g = rng.normal(size=(len(ep), 8)), rng.normal(size=(len(ep), 8))
    a = m.hit_ranks(q, g, ep, t, ep, t, tolerance=1, chunk=7)
    b = m.hit_ranks(q, g, ep, t, ep, t, tolerance=1, chunk=1000)
    np.testing.assert_array_equal(a, b)
    missing = m.hit_ranks(q[:3], g, ep[:3] + 100, t[:3], ep, t)
    assert (missing == len(g) + 1).all()


def test_linear_probe_is_fit_on_train_rows_only():
    rng = np.random.default_rng(6)
    x = rng.normal(size=(400, 12))
    w_true = rng.normal(size=(12, 3))
    y = x @ w_true
    train = np.arange(400) < 300
    y_poisoned = y.copy()
    y_poisoned[~train] = 1e6  # held-out labels must never reach the fit
    probe = m.fit_linear_probe(x[train], y_poisoned[train], ridge=1e-9)
    np.testing.assert_allclose(m.apply_linear_probe(probe, x[~train]), y[~train], atol=1e-6)


@pytest.mark.parametrize("rows, inputs", [(200, 30), (40, 120)])  # primal and dual (wider than tall) forms
def test_linear_probe_is_the_ridge_solution_in_either_form(rows, inputs):
    rng = np.random.default_rng(7)
    x, y = rng.normal(size=(rows, inputs)), rng.normal(size=(rows, 4))
    xc, yc = x - x.mean(0), y - y.mean(0)
    lam = 0.1 * np.trace(xc.T @ xc) / inputs
    w = np.linalg.solve(xc.T @ xc + lam * np.eye(inputs), xc.T @ yc)  # the textbook primal ridge
    got_w, got_b = m.fit_linear_probe(x, y, ridge=0.1)
    np.testing.assert_allclose(got_w, w, atol=1e-9)
    np.testing.assert_allclose(got_b, y.mean(0) - x.mean(0) @ w, atol=1e-9)


@pytest.mark.parametrize("rows, inputs", [(300, 40), (60, 200)])
def test_select_ridge_is_grouped_cross_validation(rows, inputs):
    rng = np.random.default_rng(8)
    x = rng.normal(size=(rows, inputs))
    y = x[:, :3] @ rng.normal(size=(3, 5)) + rng.normal(size=(rows, 5))
    groups = np.repeat(np.arange(10), rows // 10)
    ridges = (1e-3, 1e-2, 1e-1, 1.0, 10.0)

    def cv_error(ridge):  # by hand: fold k holds groups g with g % 4 == k, fit on the others
        err = 0.0
        for k in range(4):
            test = groups % 4 == k
            fit = m.fit_linear_probe(x[~test], y[~test], ridge)
            err += float(((m.apply_linear_probe(fit, x[test]) - y[test]) ** 2).sum())
        return err

    assert m.select_ridge(x, y, groups, ridges) == ridges[int(np.argmin([cv_error(r) for r in ridges]))]
    assert m.select_ridge(x, y, np.zeros(rows), ridges) == ridges[0]  # one group: nothing to cross-validate


def test_task_phase_baseline_recovers_a_scripted_signal():
    rng = np.random.default_rng(7)
    task = rng.integers(0, 3, 3000)
    phase = rng.random(3000)
    script = np.sin(2 * np.pi * phase)[:, None] * (task[:, None] + 1)  # action = f(task, phase) only
    feats = m.task_phase_features(task, phase, n_tasks=3, bins=20)
    probe = m.fit_linear_probe(feats[:2000], script[:2000], ridge=1e-6)
    resid = m.apply_linear_probe(probe, feats[2000:]) - script[2000:]
    assert 1 - resid.var() / script[2000:].var() > 0.9


def test_the_held_out_split_is_by_episode_and_reproducible():
    eps = list(range(20))
    train, held = split_episodes(eps, 0.25, seed=3)
    assert sorted(train + held) == eps and not set(train) & set(held) and len(held) == 5
    assert split_episodes(list(reversed(eps)), 0.25, seed=3) == (train, held)  # the order given does not matter
    assert split_episodes(eps, 0.25, seed=4) != (train, held)
    assert split_episodes([4], 0.25, seed=3) == ([4], []) and split_episodes(eps, 0.0, seed=3) == (eps, [])
