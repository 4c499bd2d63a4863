"""Differentiable pose geometry in torch: the torch twin of `hybrid_vio/conventions.py` (which `network/` may not
import; `tests/test_network_geometry.py` checks both against scipy).

Conventions (the project's only ones):
- pose 6-vector `[tx, ty, tz, rx, ry, rz]`, translation first, metres and radians, of the relative pose `T_ci_cj`
  (maps frame-j camera points into frame i), `T_ci_cj = T_world_ci^-1 T_world_cj`;
- Euler angles psi = (rx, ry, rz) with `R = Ry(ry) @ Rx(rx) @ Rz(rz)` (scipy `from_euler("YXZ", [ry, rx, rz])`);
  the middle angle rx is the one that locks at +-90 deg, and camera x (pitch) stays far from that on a vehicle.

Expanding R = Ry(b) Rx(a) Rz(c) (a = rx, b = ry, c = rz, s = sin, c. = cos):
    R[1, 2] = -sin a,   R[0, 2] = sin b cos a,   R[2, 2] = cos b cos a,
    R[1, 0] = cos a sin c,   R[1, 1] = cos a cos c,
so rx = asin(-R12), ry = atan2(R02, R22), rz = atan2(R10, R11).
"""
from __future__ import annotations

import torch

# keeps asin's derivative finite at the (never reached in practice) gimbal lock rx = +-90 deg
_ASIN_CLAMP = 1.0 - 1e-7


def _rot_x(a: torch.Tensor) -> torch.Tensor:
    one, zero = torch.ones_like(a), torch.zeros_like(a)
    c, s = torch.cos(a), torch.sin(a)
    return torch.stack([one, zero, zero, zero, c, -s, zero, s, c], dim=-1).reshape(a.shape + (3, 3))


def _rot_y(b: torch.Tensor) -> torch.Tensor:
    one, zero = torch.ones_like(b), torch.zeros_like(b)
    c, s = torch.cos(b), torch.sin(b)
    return torch.stack([c, zero, s, zero, one, zero, -s, zero, c], dim=-1).reshape(b.shape + (3, 3))


def _rot_z(g: torch.Tensor) -> torch.Tensor:
    one, zero = torch.ones_like(g), torch.zeros_like(g)
    c, s = torch.cos(g), torch.sin(g)
    return torch.stack([c, -s, zero, s, c, zero, zero, zero, one], dim=-1).reshape(g.shape + (3, 3))


def euler_to_matrix(psi: torch.Tensor) -> torch.Tensor:
    """psi (..., 3) = (rx, ry, rz) rad -> R (..., 3, 3) = Ry(ry) @ Rx(rx) @ Rz(rz)."""
    return _rot_y(psi[..., 1]) @ _rot_x(psi[..., 0]) @ _rot_z(psi[..., 2])


def matrix_to_euler(R: torch.Tensor) -> torch.Tensor:
    """R (..., 3, 3) -> psi (..., 3) = (rx, ry, rz) rad, rx in [-pi/2, pi/2], ry and rz in (-pi, pi]."""
    rx = torch.asin((-R[..., 1, 2]).clamp(-_ASIN_CLAMP, _ASIN_CLAMP))
    ry = torch.atan2(R[..., 0, 2], R[..., 2, 2])
    rz = torch.atan2(R[..., 1, 0], R[..., 1, 1])
    return torch.stack([rx, ry, rz], dim=-1)


def pose6_to_matrix(pose6: torch.Tensor) -> torch.Tensor:
    """[tx, ty, tz, rx, ry, rz] (..., 6) -> T (..., 4, 4)."""
    R = euler_to_matrix(pose6[..., 3:])
    top = torch.cat([R, pose6[..., :3, None]], dim=-1)
    bottom = torch.zeros(pose6.shape[:-1] + (1, 4), dtype=pose6.dtype, device=pose6.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def matrix_to_pose6(T: torch.Tensor) -> torch.Tensor:
    """T (..., 4, 4) -> [tx, ty, tz, rx, ry, rz] (..., 6)."""
    return torch.cat([T[..., :3, 3], matrix_to_euler(T[..., :3, :3])], dim=-1)


def compose_relative(pose6: torch.Tensor) -> torch.Tensor:
    """Chain a window's relative poses (the multi-state constraint, Eq. 11).

    Shape: pose6 (B, S, 6), entry k = T_ck_ck+1. Returns (B, S, 4, 4), entry k = T_c0_ck+1 =
    T_c0_c1 @ T_c1_c2 @ ... @ T_ck_ck+1; entry S-1 is T_1->n of the paper.
    """
    T = pose6_to_matrix(pose6)
    out = [T[:, 0]]
    for k in range(1, T.shape[1]):
        out.append(out[-1] @ T[:, k])
    return torch.stack(out, dim=1)


def wrap_angle(a: torch.Tensor) -> torch.Tensor:
    """Angles (...) rad -> the same angles in (-pi, pi], differentiably (atan2 of sin, cos)."""
    return torch.atan2(torch.sin(a), torch.cos(a))
