"""THE module that owns every convention conversion of the project. Each has a round-trip test.

Pose 6-vector (network output, loss, files of relative poses): `[tx, ty, tz, rx, ry, rz]`, translation first,
metres and radians, of the relative pose `T_a_b` (maps frame-b points into frame a).

Euler convention (the only one in the project): `psi = (rx, ry, rz)`, angles about the x, y and z axes, and
    R = Ry(ry) @ Rx(rx) @ Rz(rz)          (scipy: Rotation.from_euler("YXZ", [ry, rx, rz]))
Why this order: in the camera frame (x right, y down, z forward) a car's yaw is about y, and yaw is the angle that
gets large over a window; the middle angle of an Euler sequence is the one that locks at +-90 deg, so the middle
angle here is x (camera pitch), which a car or a handheld camera keeps far from 90 deg.
`network/geometry.py` implements the same convention in torch (it may not import this package); a test checks both
against scipy.

GTSAM Pose3 tangent and covariance order: `[rotation, translation]` (`TANGENT_ROT_TRANS`); the perturbation is on the
right: `T = T_hat * Exp(xi)`. The project's own 6x6 covariances are in pose-6-vector order `[t, psi]` until they are
handed to `graph/`, which takes them in GTSAM order.

Quaternions: scipy `as_quat()` and TUM files are `(x, y, z, w)`; evo is `(w, x, y, z)`; EuRoC ground truth files are
`(w, x, y, z)` in columns 4-7.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

EULER_SCIPY_SEQ = "YXZ"  # intrinsic; angles passed as [ry, rx, rz]
_PSI_TO_SCIPY = [1, 0, 2]  # psi (rx, ry, rz) -> scipy angle order (ry, rx, rz); its own inverse


# ---------------------------------------------------------------- Euler angles
def euler_to_matrix(psi: np.ndarray) -> np.ndarray:
    """psi (..., 3) = (rx, ry, rz) rad -> R (..., 3, 3) = Ry @ Rx @ Rz."""
    psi = np.asarray(psi, dtype=float)
    flat = psi.reshape(-1, 3)[:, _PSI_TO_SCIPY]
    return Rotation.from_euler(EULER_SCIPY_SEQ, flat).as_matrix().reshape(psi.shape[:-1] + (3, 3))


def matrix_to_euler(R: np.ndarray) -> np.ndarray:
    """R (..., 3, 3) -> psi (..., 3) = (rx, ry, rz) rad, rx in [-pi/2, pi/2]."""
    R = np.asarray(R, dtype=float)
    flat = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_euler(EULER_SCIPY_SEQ)[:, _PSI_TO_SCIPY]
    return flat.reshape(R.shape[:-2] + (3,))


# ---------------------------------------------------------------- pose 6-vectors
def pose6_to_matrix(pose6: np.ndarray) -> np.ndarray:
    """[tx, ty, tz, rx, ry, rz] (..., 6) -> T (..., 4, 4)."""
    pose6 = np.asarray(pose6, dtype=float)
    T = np.zeros(pose6.shape[:-1] + (4, 4))
    T[..., :3, :3] = euler_to_matrix(pose6[..., 3:])
    T[..., :3, 3] = pose6[..., :3]
    T[..., 3, 3] = 1.0
    return T


def matrix_to_pose6(T: np.ndarray) -> np.ndarray:
    """T (..., 4, 4) -> [tx, ty, tz, rx, ry, rz] (..., 6)."""
    T = np.asarray(T, dtype=float)
    return np.concatenate([T[..., :3, 3], matrix_to_euler(T[..., :3, :3])], axis=-1)


# ---------------------------------------------------------------- GTSAM tangent order
# index maps between the pose-6 order [t, r] and GTSAM's tangent order [r, t]; each is its own inverse
TANGENT_ROT_TRANS = np.array([3, 4, 5, 0, 1, 2])


def trans_rot_to_rot_trans(x: np.ndarray) -> np.ndarray:
    """A 6-vector (..., 6) or 6x6 covariance (..., 6, 6) in [t, r] order -> GTSAM's [r, t] order."""
    x = np.asarray(x, dtype=float)
    if x.shape[-2:] == (6, 6):
        return x[..., TANGENT_ROT_TRANS, :][..., :, TANGENT_ROT_TRANS]
    return x[..., TANGENT_ROT_TRANS]


rot_trans_to_trans_rot = trans_rot_to_rot_trans  # the permutation is an involution


def euler_right_jacobian(psi: np.ndarray) -> np.ndarray:
    """J (3, 3) with R(psi)^T R(psi + dpsi) = Exp(J dpsi) to first order (body-frame rates of the Euler angles).

    R = Ry Rx Rz gives R^T dR = [Rz^T e_x]^ drx + [Rz^T Rx^T e_y]^ dry + [e_z]^ drz.
    """
    rx, ry, rz = np.asarray(psi, dtype=float)
    Rx = so3_exp(np.array([rx, 0.0, 0.0]))
    Rz = so3_exp(np.array([0.0, 0.0, rz]))
    return np.stack([Rz.T[:, 0], Rz.T @ Rx.T[:, 1], np.array([0.0, 0.0, 1.0])], axis=1)


def pose6_to_tangent_jacobian(pose6: np.ndarray) -> np.ndarray:
    """J (6, 6) with xi = J dp to first order, where `T(p + dp) = T(p) Exp(xi)`: pose6 (6,) [t, psi], the
    perturbation dp in [t, psi] order (J's columns), xi in GTSAM order [rotation, translation] (J's rows). The
    rotation part is w = J_euler(psi) dpsi, the translation part v = R(psi)^T dt."""
    pose6 = np.asarray(pose6, dtype=float)
    J = np.zeros((6, 6))
    J[:3, 3:] = euler_right_jacobian(pose6[3:])
    J[3:, :3] = euler_to_matrix(pose6[3:]).T
    return J


def pose6_cov_to_tangent_cov(pose6: np.ndarray, cov6: np.ndarray) -> np.ndarray:
    """Covariance of a pose 6-vector -> covariance of GTSAM's right tangent xi, `T(p + dp) = T(p) Exp(xi)`.

    pose6 (6,) [t, psi]; cov6 (6, 6) in [t, psi] order. Returns (6, 6) in GTSAM order [rotation, translation]
    (first order, `pose6_to_tangent_jacobian`).
    """
    J = pose6_to_tangent_jacobian(pose6)
    return J @ np.asarray(cov6, dtype=float) @ J.T


# ---------------------------------------------------------------- quaternions
def matrix_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """R (..., 3, 3) -> unit quaternion (..., 4) in (x, y, z, w) order, w >= 0."""
    R = np.asarray(R, dtype=float)
    q = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat()
    q = q * np.where(q[:, 3:] < 0, -1.0, 1.0)
    return q.reshape(R.shape[:-2] + (4,))


def quat_xyzw_to_matrix(q: np.ndarray) -> np.ndarray:
    """Quaternion (..., 4) in (x, y, z, w) order (normalised here) -> R (..., 3, 3)."""
    q = np.asarray(q, dtype=float)
    return Rotation.from_quat(q.reshape(-1, 4)).as_matrix().reshape(q.shape[:-1] + (3, 3))


def quat_wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    return np.asarray(q, dtype=float)[..., [1, 2, 3, 0]]


def quat_xyzw_to_wxyz(q: np.ndarray) -> np.ndarray:
    return np.asarray(q, dtype=float)[..., [3, 0, 1, 2]]


# ---------------------------------------------------------------- SE(3) / SO(3) maths, [rotation, translation] order
def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation vector (..., 3) -> R (..., 3, 3)."""
    w = np.asarray(w, dtype=float)
    return Rotation.from_rotvec(w.reshape(-1, 3)).as_matrix().reshape(w.shape[:-1] + (3, 3))


def so3_log(R: np.ndarray) -> np.ndarray:
    """R (..., 3, 3) -> rotation vector (..., 3)."""
    R = np.asarray(R, dtype=float)
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(R.shape[:-2] + (3,))


def skew(v: np.ndarray) -> np.ndarray:
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def _so3_left_jacobian(w: np.ndarray) -> np.ndarray:
    theta = np.linalg.norm(w)
    W = skew(w)
    if theta < 1e-8:
        return np.eye(3) + 0.5 * W
    return (np.eye(3) + (1 - np.cos(theta)) / theta**2 * W
            + (theta - np.sin(theta)) / theta**3 * W @ W)


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """xi (6,) in GTSAM order [w, v] -> T (4, 4), as gtsam.Pose3.Expmap."""
    w, v = np.asarray(xi[:3], float), np.asarray(xi[3:], float)
    T = np.eye(4)
    T[:3, :3] = so3_exp(w)
    T[:3, 3] = _so3_left_jacobian(w) @ v
    return T


def se3_log(T: np.ndarray) -> np.ndarray:
    """T (4, 4) -> xi (6,) in GTSAM order [w, v], as gtsam.Pose3.Logmap."""
    w = so3_log(T[:3, :3])
    v = np.linalg.solve(_so3_left_jacobian(w), T[:3, 3])
    return np.concatenate([w, v])


def se3_inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms (..., 4, 4) without a general matrix inverse."""
    T = np.asarray(T, dtype=float)
    out = np.zeros_like(T)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def adjoint(T: np.ndarray) -> np.ndarray:
    """6x6 adjoint of T in GTSAM order [w, v]: Exp(Ad_T xi) = T Exp(xi) T^-1."""
    R, t = T[:3, :3], T[:3, 3]
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[3:, 3:] = R
    A[3:, :3] = skew(t) @ R
    return A


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Angle (...,) in rad of rotations R (..., 3, 3): atan2(|vee(R - R^T)| / 2, (trace R - 1) / 2).

    Not arccos of the trace alone: near the identity arccos turns a deviation of R from orthonormality of 1e-7
    (files printed to 7 digits) into an angle of 3e-4 rad, while the skew part it leaves out carries the angle
    with full precision."""
    R = np.asarray(R, dtype=float)
    skew = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    tr = np.trace(R, axis1=-2, axis2=-1)
    return np.arctan2(0.5 * np.linalg.norm(skew, axis=-1), 0.5 * (tr - 1.0))


def make_transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """R (..., 3, 3), t (..., 3) -> T (..., 4, 4)."""
    R = np.asarray(R, dtype=float)
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T
