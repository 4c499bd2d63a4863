"""The fusion noise model: how the network's relative poses and variances become factors of the graph.

The network predicts, per frame pair, a relative pose `[t, psi]` (pose 6-vector order) and its variance, calibrated
per frame on validation sequences (`LoadedNetwork.variance_scale`). Its errors are correlated from frame to frame
(neighbouring pairs share images and scene; `benchmarks/covariance_analysis.py` measures the autocorrelation), and a
graph that takes every factor as independent trusts the sum of a window's factors many times more than it should.
A `FusionNoiseModel` says how much to trust them, one of:

- `per_frame`:  cov = diag(var): independent factors with the per-frame calibrated variance (the baseline);
- `inflated`:   cov = diag(var * scale): independent factors, each variance component multiplied by its scale;
- `correlated`: the error of pair k is c_k + w_k, a white part w_k with variance (1 - share) * var * scale and a
  slowly varying offset c_k with stationary variance share * var * scale and correlation rho over rho_dt_s seconds,
  carried as a state of the graph (`graph.estimator.CorrelatedOffset`): the graph then estimates the network's
  current offset against the IMU instead of averaging it away as if it were noise. The state is the offset in
  units of its own sigma, c_k / sqrt(share * var_k * scale) per pose 6-vector component, as the fit measured it
  (on normalised errors): a pair whose variance is 100 times its neighbour's then carries an offset 10 times
  larger, with the same correlation. (The graph reports the offset itself, `measurement_offset`, in GTSAM's
  tangent order [rot, trans].)

Every vector here is in pose 6-vector order [tx, ty, tz, rx, ry, rz] (camera frame); the conversion to GTSAM's
[rotation, translation] tangent order happens in `relative_pose`, through `hybrid_vio.conventions`. A model is
fitted on validation sequences (`hybrid_vio.fusion_fit`) and stored with the checkpoint (`to_dict` / `from_dict`).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Literal

import numpy as np

from hybrid_vio.config import from_dict, to_dict
from hybrid_vio.conventions import pose6_cov_to_tangent_cov, pose6_to_matrix, pose6_to_tangent_jacobian

KINDS = ("per_frame", "inflated", "correlated")
ONES = (1.0,) * 6
ZEROS = (0.0,) * 6
MIN_SHARE = 1e-4  # a component without correlated part keeps a tiny offset column, as the fitted tables were
                  # measured with (a zero one would do too: the unitless state has its own unit prior)


def _check6(name: str, values, lo: float, hi: float, lo_open: bool = False, hi_open: bool = False) -> None:
    if len(values) != 6:
        raise ValueError(f"{name} must have 6 values (pose 6-vector order), got {len(values)}")
    for v in values:
        if not (np.isfinite(v) and (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)):
            raise ValueError(f"{name} values must lie in {'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}, "
                             f"got {list(values)}")


@dataclass(frozen=True)
class FusionNoiseModel:
    """How the network's per-pair (pose6, variance) enter the graph (see the module docstring)."""

    kind: Literal["per_frame", "inflated", "correlated"] = "per_frame"
    """'per_frame', 'inflated' or 'correlated'."""
    scale: tuple[float, float, float, float, float, float] = ONES
    """Multiplies each variance component [t, psi] (inflated and correlated)."""
    correlated_share: tuple[float, float, float, float, float, float] = ZEROS
    """Correlated: share of each (scaled) variance component carried by the offset state, in [0, 1)."""
    rho: tuple[float, float, float, float, float, float] = ZEROS
    """Correlated: correlation of the offset over rho_dt_s, in [0, 1)."""
    rho_dt_s: float = 0.1
    """Correlated: the interval (s) rho holds over, the frame interval of the data it was fitted on (models stored
    before it was recorded: 0.1 s, about that of every data set they were fitted on: synthetic 0.1 s, KITTI motion
    0.104 s)."""
    label: str = ""
    """What this model is (the name of the candidate it was fitted as)."""

    def __post_init__(self):
        for name in ("scale", "correlated_share", "rho"):  # plain floats: checkpoints are unpickled weights-only
            object.__setattr__(self, name, tuple(float(v) for v in getattr(self, name)))
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {', '.join(KINDS)}, got {self.kind!r}")
        _check6("scale", self.scale, 0.0, 1e8, lo_open=True)
        _check6("correlated_share", self.correlated_share, 0.0, 1.0, hi_open=True)
        _check6("rho", self.rho, 0.0, 1.0, hi_open=True)
        object.__setattr__(self, "rho_dt_s", float(self.rho_dt_s))
        if not (np.isfinite(self.rho_dt_s) and self.rho_dt_s > 0):
            raise ValueError(f"rho_dt_s must be a positive time in s, got {self.rho_dt_s!r}")

    @property
    def name(self) -> str:
        return self.label or self.kind

    def relative_pose(self, t_i_s: float, pose6: np.ndarray, var: np.ndarray):
        """The graph measurement (`graph.estimator.RelativePose`) of the pair ending at the frame being added, from
        the network's pose6 (6,) and variance (6,) of T_ci_cj."""
        from graph.estimator import CorrelatedOffset, RelativePose
        pose6 = np.asarray(pose6, dtype=float)
        var = np.asarray(var, dtype=float) * (np.asarray(self.scale) if self.kind != "per_frame" else 1.0)
        T = pose6_to_matrix(pose6)
        if self.kind != "correlated":
            return RelativePose(float(t_i_s), T, pose6_cov_to_tangent_cov(pose6, np.diag(var)))
        share = np.maximum(np.asarray(self.correlated_share), MIN_SHARE)
        # the offset state n in pose 6-vector order, as rho is; scale maps it to GTSAM's tangent [rot, trans]
        scale = pose6_to_tangent_jacobian(pose6) * np.sqrt(var * share)
        offset = CorrelatedOffset(scale, np.asarray(self.rho), self.rho_dt_s)
        return RelativePose(float(t_i_s), T, pose6_cov_to_tangent_cov(pose6, np.diag(var * (1.0 - share))), offset)

    def marginal_variance(self, var: np.ndarray) -> np.ndarray:
        """The variance (..., 6) of one pair's error that this model implies (white + offset part)."""
        return np.asarray(var, dtype=float) * (np.asarray(self.scale) if self.kind != "per_frame" else 1.0)

    def to_dict(self) -> dict:
        return to_dict(self)

    @classmethod
    def from_dict(cls, data: dict, source: str = "<checkpoint>") -> "FusionNoiseModel":
        return from_dict(data, cls, source=source, prefix="fusion_noise.")

    def replace(self, **changes) -> "FusionNoiseModel":
        return dataclasses.replace(self, **changes)


PER_FRAME = FusionNoiseModel()


def for_network(net) -> FusionNoiseModel:
    """The model a network's factors get unless one is given: the one its checkpoint carries (`LoadedNetwork.
    fusion_noise`), else per frame (no network, or a checkpoint made before fitting existed)."""
    return getattr(net, "fusion_noise", None) or PER_FRAME
