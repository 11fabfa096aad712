"""DTW: identical paths and costs to tslearn (random, real-shaped, tie-heavy, banded); the torch path."""

import numpy as np
import pytest
from tslearn.metrics import dtw_path

from umibridge.pairing.dtw import DTWInputError, dtw, dtw_from_cost, dtw_normalized_costs_torch, sqeuclidean_cost


def _tslearn(a, b, radius=None):
    kw = {} if radius is None else {"global_constraint": "sakoe_chiba", "sakoe_chiba_radius": radius}
    return dtw_path(a, b, **kw)


def _assert_same(a, b, radius=None):
    path, dist = _tslearn(a, b, radius)
    ours = dtw(a, b, radius)
    assert [tuple(p) for p in ours.path.tolist()] == path
    assert ours.distance == pytest.approx(dist, rel=1e-9, abs=1e-12)
    assert ours.cost == pytest.approx(dist**2, rel=1e-9, abs=1e-12)
    assert ours.normalized_cost == pytest.approx(ours.cost / len(path))


def _walk(rng, n, d):
    return np.cumsum(rng.normal(size=(n, d)), axis=0)


@pytest.mark.parametrize("kind", ["iid", "walk", "unit"])
def test_random_data_matches_tslearn(kind):
    rng = np.random.default_rng(0)
    for _ in range(6):
        n, m = rng.integers(3, 80, 2)
        if kind == "iid":
            a, b = rng.normal(size=(n, 16)), rng.normal(size=(m, 16))
        elif kind == "walk":
            base = _walk(rng, 120, 8)
            a = base[np.sort(rng.choice(120, n))] + 0.1 * rng.normal(size=(n, 8))
            b = base[np.sort(rng.choice(120, m))] + 0.1 * rng.normal(size=(m, 8))
        else:
            a, b = rng.normal(size=(n, 16)), rng.normal(size=(m, 16))
            a /= np.linalg.norm(a, axis=1, keepdims=True)
            b /= np.linalg.norm(b, axis=1, keepdims=True)
        _assert_same(a.astype(np.float32), b.astype(np.float32))


def test_real_shaped_dinov2_width_matches_tslearn():
    rng = np.random.default_rng(1)
    base = _walk(rng, 400, 384)
    a = base[np.sort(rng.choice(400, 300, replace=False))] + rng.normal(size=(300, 384))
    b = base[np.sort(rng.choice(400, 350, replace=False))] + rng.normal(size=(350, 384))
    _assert_same(a.astype(np.float32), b.astype(np.float32))


def test_tie_heavy_inputs_follow_tslearn_tie_order():
    rng = np.random.default_rng(2)
    for _ in range(20):
        n, m = rng.integers(2, 40, 2)
        a = np.repeat((rng.random((n, 2)) < 0.5).astype(float), rng.integers(1, 5), axis=0)
        b = np.repeat((rng.random((m, 2)) < 0.5).astype(float), rng.integers(1, 5), axis=0)
        _assert_same(a, b)
    zeros = dtw(np.zeros((3, 1)), np.zeros((4, 1)))
    assert [tuple(p) for p in zeros.path.tolist()] == [(0, 0), (0, 1), (1, 2), (2, 3)]  # verified_apis.md 2


@pytest.mark.parametrize("radius", [0, 1, 3, 10])
def test_sakoe_chiba_band_matches_tslearn(radius):
    rng = np.random.default_rng(3)
    for n, m in [(20, 20), (15, 30), (30, 12), (1, 7)]:
        _assert_same(rng.normal(size=(n, 4)), rng.normal(size=(m, 4)), radius)
        _assert_same(np.zeros((n, 2)), np.zeros((m, 2)), radius)


def test_cost_matrix_is_clamped_and_float64():
    a = np.ones((5, 3), dtype=np.float32) * 1e4
    cost = sqeuclidean_cost(a, a)
    assert cost.dtype == np.float64 and (cost >= 0).all()
    assert dtw_from_cost(cost).cost == 0.0


def test_torch_batched_costs_equal_numba():
    rng = np.random.default_rng(4)
    queries = [rng.normal(size=(int(rng.integers(4, 25)), 6)) for _ in range(3)]
    refs = [rng.normal(size=(int(rng.integers(4, 25)), 6)) for _ in range(4)]
    for radius in (None, 2):
        batched = dtw_normalized_costs_torch(queries, refs, radius)
        direct = np.array([[dtw(q, r, radius).normalized_cost for r in refs] for q in queries])
        np.testing.assert_allclose(batched, direct, rtol=1e-10)


@pytest.mark.parametrize(
    "a, b",
    [
        (np.zeros((0, 3)), np.zeros((4, 3))),
        (np.zeros((3, 3)), np.zeros((4, 2))),
        (np.full((3, 2), np.nan), np.zeros((4, 2))),
        (np.zeros((2, 2, 2)), np.zeros((4, 2))),
    ],
)
def test_bad_inputs_raise_named_error(a, b):
    with pytest.raises(DTWInputError):
        dtw(a, b)
