"""Geometry core against scipy's Rotation, plus property tests (hypothesis)."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation

from umibridge import geometry as g
from umibridge import losses

finite = st.floats(-10, 10, allow_nan=False, allow_infinity=False)
vec3 = arrays(np.float64, 3, elements=finite)
quat = arrays(np.float64, 4, elements=st.floats(-1, 1, allow_nan=False)).filter(lambda q: np.linalg.norm(q) > 1e-3)


def random_poses(n, seed=0):
    rng = np.random.default_rng(seed)
    return g.make_pose(Rotation.random(n, random_state=seed).as_matrix(), rng.normal(size=(n, 3)))


# ------------------------------------------------------------------ against scipy
def test_rotvec_matrix_quat_match_scipy():
    r = Rotation.random(200, random_state=1)
    np.testing.assert_allclose(g.rotvec_to_matrix(r.as_rotvec()), r.as_matrix(), atol=1e-12)
    q = r.as_quat()
    q *= np.where(q[:, 3:] < 0, -1, 1)
    np.testing.assert_allclose(g.matrix_to_quat(r.as_matrix()), q, atol=1e-12)
    np.testing.assert_allclose(g.quat_to_matrix(q), r.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(g.matrix_to_rotvec(r.as_matrix()), r.as_rotvec(), atol=1e-10)


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-5, np.pi - 1e-6, np.pi])
def test_rotvec_edge_angles(angle):
    axis = np.array([0.3, -0.5, 0.81])
    axis /= np.linalg.norm(axis)
    rv = axis * angle
    np.testing.assert_allclose(g.rotvec_to_matrix(rv), Rotation.from_rotvec(rv).as_matrix(), atol=1e-9)
    back = g.rotvec_to_matrix(g.matrix_to_rotvec(g.rotvec_to_matrix(rv)))
    np.testing.assert_allclose(back, g.rotvec_to_matrix(rv), atol=1e-7)


def test_rot6d_is_first_two_rows():
    R = Rotation.random(5, random_state=2).as_matrix()
    d6 = g.matrix_to_rot6d(R)
    np.testing.assert_array_equal(d6[:, :3], R[:, 0, :])
    np.testing.assert_array_equal(d6[:, 3:], R[:, 1, :])
    np.testing.assert_allclose(g.rot6d_to_matrix(d6), R, atol=1e-12)
    np.testing.assert_array_equal(g.matrix_to_rot6d(np.eye(3)), [1, 0, 0, 0, 1, 0])


def test_rot6d_gram_schmidt_projects_noisy_input():
    R = Rotation.random(50, random_state=3).as_matrix()
    noisy = g.matrix_to_rot6d(R) + np.random.default_rng(0).normal(scale=1e-3, size=(50, 6))
    Rn = g.rot6d_to_matrix(noisy)
    np.testing.assert_allclose(Rn @ np.swapaxes(Rn, -1, -2), np.broadcast_to(np.eye(3), Rn.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(Rn), 1.0, atol=1e-12)
    assert g.geodesic_distance_np(R, Rn).max() < 5e-3


def test_relative_forward_backward_and_previous():
    T = random_poses(20)
    base = T[0]
    rel = g.relative_forward(T, base)
    np.testing.assert_allclose(g.relative_backward(rel, base), T, atol=1e-12)
    np.testing.assert_allclose(rel[0], np.eye(4), atol=1e-12)
    prev = g.relative_to_previous(T)
    np.testing.assert_allclose(prev[0], np.eye(4))
    np.testing.assert_allclose(prev[5], np.linalg.inv(T[4]) @ T[5], atol=1e-12)
    np.testing.assert_allclose(g.integrate_relative(T[0], prev), T, atol=1e-10)


def test_pack_unpack_bimanual_left_first():
    T = random_poses(4)
    left = g.pack_arm(T[:2], np.array([0.01, 0.02]))
    right = g.pack_arm(T[2:], np.array([0.03, 0.04]))
    v = g.pack_bimanual({"left": left, "right": right})
    assert v.shape == (2, 20)
    sl = g.arm_slices("right")
    np.testing.assert_allclose(v[:, sl.gripper][:, 0], [0.03, 0.04])
    np.testing.assert_allclose(v[:, g.arm_slices("left").pos], T[:2, :3, 3])
    parts = g.unpack_bimanual(v)
    Tr, gr = g.unpack_arm(parts["right"])
    np.testing.assert_allclose(Tr, T[2:], atol=1e-12)
    np.testing.assert_allclose(gr, [0.03, 0.04])
    with pytest.raises(KeyError):
        g.pack_bimanual({"left": left})
    with pytest.raises(ValueError):
        g.arm_slices("middle")


def test_interpolate_poses_midpoint_and_clamp():
    T = random_poses(2, seed=4)
    out = g.interpolate_poses(np.array([0.0, 1.0]), T, np.array([-1.0, 0.5, 2.0]))
    np.testing.assert_allclose(out[0], T[0], atol=1e-12)
    np.testing.assert_allclose(out[2], T[1], atol=1e-12)
    np.testing.assert_allclose(out[1, :3, 3], T[:, :3, 3].mean(0), atol=1e-12)
    half = g.geodesic_distance_np(T[0, :3, :3], out[1, :3, :3])
    full = g.geodesic_distance_np(T[0, :3, :3], T[1, :3, :3])
    assert half == pytest.approx(full / 2, abs=1e-9)


# ------------------------------------------------------------------ properties
@settings(max_examples=200, deadline=None)
@given(quat)
def test_quat_round_trip(q):
    R = g.quat_to_matrix(q)
    np.testing.assert_allclose(g.quat_to_matrix(g.matrix_to_quat(R)), R, atol=1e-9)
    np.testing.assert_allclose(g.rot6d_to_matrix(g.matrix_to_rot6d(R)), R, atol=1e-9)
    np.testing.assert_allclose(g.rotvec_to_matrix(g.matrix_to_rotvec(R)), R, atol=1e-7)


@settings(max_examples=100, deadline=None)
@given(quat, quat, vec3, vec3)
def test_backward_of_forward_is_identity(q1, q2, p1, p2):
    T = g.make_pose(g.quat_to_matrix(q1), p1)
    base = g.make_pose(g.quat_to_matrix(q2), p2)
    np.testing.assert_allclose(g.relative_backward(g.relative_forward(T, base), base), T, atol=1e-9)
    np.testing.assert_allclose(g.pose9d_to_pose(g.pose_to_pose9d(T)), T, atol=1e-9)


@settings(max_examples=200, deadline=None)
@given(quat, quat)
def test_geodesic_symmetric_and_bounded(q1, q2):
    R1, R2 = g.quat_to_matrix(q1), g.quat_to_matrix(q2)
    d12 = g.geodesic_distance_np(R1, R2)
    assert 0.0 <= d12 <= np.pi + 1e-12
    assert d12 == pytest.approx(g.geodesic_distance_np(R2, R1), abs=1e-9)
    ref = (Rotation.from_matrix(R1).inv() * Rotation.from_matrix(R2)).magnitude()
    assert d12 == pytest.approx(ref, abs=1e-7)
    t = losses.geodesic_distance(torch.tensor(R1), torch.tensor(R2)).item()
    assert 0.0 <= t <= np.pi + 1e-6
    assert t == pytest.approx(ref, abs=1e-5)


# ------------------------------------------------------------------ torch losses
def test_torch_geodesic_near_zero_and_pi_has_finite_gradient():
    axis = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    for angle in (0.0, 1e-6, np.pi - 1e-6, np.pi):
        d6 = torch.tensor(g.matrix_to_rot6d(g.rotvec_to_matrix(axis.numpy() * angle)), requires_grad=True)
        R = losses.rot6d_to_matrix(d6)
        dist = losses.geodesic_distance(torch.eye(3, dtype=torch.float64), R)
        dist.backward()
        assert torch.isfinite(d6.grad).all(), angle
        assert dist.item() == pytest.approx(angle, abs=1e-5)


def test_torch_rot6d_matches_numpy():
    d6 = np.random.default_rng(5).normal(size=(10, 6))
    np.testing.assert_allclose(losses.rot6d_to_matrix(torch.tensor(d6)).numpy(), g.rot6d_to_matrix(d6), atol=1e-12)


def test_feature_residual_loss_definition():
    a = torch.randn(4, 7, 32)
    b = torch.randn(4, 7, 32)
    expected = (a - b).abs().mean(-1) + 0.2 * (1 - torch.nn.functional.cosine_similarity(a, b, dim=-1))
    torch.testing.assert_close(losses.feature_residual_loss(a, b, reduction="none"), expected)
    assert losses.feature_residual_loss(a, a).item() == pytest.approx(0.0, abs=1e-6)
    assert losses.FEATURE_LOSS_BETA == 0.2
    with pytest.raises(ValueError):
        losses.feature_residual_loss(a, b, reduction="max")


def test_huber_matches_torch():
    a, b = torch.randn(10), torch.randn(10)
    torch.testing.assert_close(losses.huber(a, b, delta=0.5), torch.nn.functional.huber_loss(a, b, delta=0.5))
