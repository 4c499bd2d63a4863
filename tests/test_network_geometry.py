"""network/geometry.py (torch) against hybrid_vio/conventions.py (numpy) and scipy, float64, random poses."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from hybrid_vio import conventions
from network import geometry


def _random_pose6(rng: np.random.Generator, n: int) -> np.ndarray:
    t = rng.normal(scale=2.0, size=(n, 3))
    psi = np.column_stack([rng.uniform(-1.4, 1.4, n), rng.uniform(-np.pi, np.pi, n), rng.uniform(-np.pi, np.pi, n)])
    return np.hstack([t, psi])


@pytest.mark.parametrize("n", [1, 7, 200])
def test_euler_to_matrix_matches_scipy_and_conventions(n):
    psi = _random_pose6(np.random.default_rng(n), n)[:, 3:]
    R = geometry.euler_to_matrix(torch.from_numpy(psi)).numpy()
    R_scipy = Rotation.from_euler("YXZ", psi[:, [1, 0, 2]]).as_matrix()
    np.testing.assert_allclose(R, R_scipy, atol=1e-12)
    np.testing.assert_allclose(R, conventions.euler_to_matrix(psi), atol=1e-12)
    # the documented product, one axis at a time
    Rx, Ry, Rz = (Rotation.from_euler(axis, psi[:, i:i + 1]).as_matrix().reshape(n, 3, 3)
                  for i, axis in enumerate("xyz"))
    np.testing.assert_allclose(R, Ry @ Rx @ Rz, atol=1e-12)


def test_matrix_to_euler_matches_scipy_on_random_rotations():
    R = Rotation.random(500, random_state=3).as_matrix()
    psi = geometry.matrix_to_euler(torch.from_numpy(R)).numpy()
    np.testing.assert_allclose(psi, conventions.matrix_to_euler(R), atol=1e-9)
    np.testing.assert_allclose(geometry.euler_to_matrix(torch.from_numpy(psi)).numpy(), R, atol=1e-9)


def test_pose6_matrix_round_trip_and_batch_shapes():
    pose = _random_pose6(np.random.default_rng(1), 24).reshape(2, 3, 4, 6)
    T = geometry.pose6_to_matrix(torch.from_numpy(pose))
    assert T.shape == (2, 3, 4, 4, 4)
    np.testing.assert_allclose(T.numpy(), conventions.pose6_to_matrix(pose), atol=1e-12)
    np.testing.assert_allclose(geometry.matrix_to_pose6(T).numpy(), pose, atol=1e-9)


@pytest.mark.parametrize("B,S", [(1, 1), (3, 4), (2, 10)])
def test_compose_relative_matches_numpy_chain_of_world_poses(B, S):
    rng = np.random.default_rng(10 * B + S)
    # world poses of S+1 camera frames -> relative T_ck_ck+1 = T_world_ck^-1 T_world_ck+1
    T_world = conventions.pose6_to_matrix(_random_pose6(rng, B * (S + 1))).reshape(B, S + 1, 4, 4)
    rel = np.linalg.inv(T_world[:, :-1]) @ T_world[:, 1:]
    rel6 = conventions.matrix_to_pose6(rel)
    composed = geometry.compose_relative(torch.from_numpy(rel6)).numpy()
    expected = np.linalg.inv(T_world[:, :1]) @ T_world[:, 1:]  # T_c0_ck+1
    np.testing.assert_allclose(composed, expected, atol=1e-9)


def test_compose_relative_is_differentiable():
    pose = torch.from_numpy(_random_pose6(np.random.default_rng(5), 6).reshape(2, 3, 6) * 0.3)
    pose.requires_grad_(True)

    def f(p):
        return geometry.matrix_to_pose6(geometry.compose_relative(p)[:, -1])

    assert torch.autograd.gradcheck(f, (pose,), eps=1e-6, atol=1e-6)


def test_wrap_angle():
    a = torch.tensor([0.0, 3.5, -3.5, 7.0, np.pi - 1e-9], dtype=torch.float64)
    expected = np.angle(np.exp(1j * a.numpy()))
    np.testing.assert_allclose(geometry.wrap_angle(a).numpy(), expected, atol=1e-12)
