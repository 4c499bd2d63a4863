"""Training loss, Eqs. 12-15, plus the Gaussian NLL that trains the covariance head.

    L_total = L_frame + seq_weight * L_seq + nll_weight * L_nll                 (Eq. 12 has seq_weight = 1)
    L_frame = RMSE(t_frame - t^_frame) + lambda_1 RMSE(psi_frame - psi^_frame)  (Eq. 13)
    T_1->n = T_1->2 T_2->3 ... T_n-1->n                                         (Eq. 11)
    L_seq   = RMSE(t_seq - t^_seq)     + lambda_2 RMSE(psi_seq - psi^_seq)      (Eq. 15)
RMSE(e) = sqrt(mean of e^2 over the batch, the pairs and the 3 components). L_seq composes the window's predicted
relative poses as SE(3) matrices (differentiably, `network/geometry.compose_relative`), and the ground truth's the
same way, and compares translation and Euler angles of T_1->n. Angle errors are wrapped to (-pi, pi].

L_nll: the mean over all pairs and the 6 components of the Gaussian negative log-likelihood
    0.5 * (log(2 pi) + logvar + r^2 exp(-logvar)),   r = (pose - gt) DETACHED,
so its gradient reaches only the log-variances: the means are trained by the paper's loss alone (an NLL on the
means would down-weight the hard pairs the paper's loss is meant to fit).

variance_only (B,) bool splits a batch: the paper's terms over the other windows, L_nll over these only. The
training windows of a trajectory are fitted by the means, so their errors are smaller than on motion the network has
never seen; windows held out of the paper's loss show the covariance head errors the size of those (the train
config's variance_holdout_share).
"""
from __future__ import annotations

import math

import torch

from network.config import LossConfig
from network.geometry import compose_relative, matrix_to_pose6, wrap_angle

# keeps sqrt's derivative finite (0 * finite) when every error is exactly zero; far below any real error
_RMSE_EPS = 1e-20


def rmse(err: torch.Tensor) -> torch.Tensor:
    """sqrt(mean(err^2)) over every element."""
    return torch.sqrt(err.pow(2).mean() + _RMSE_EPS)


def frame_loss(pose: torch.Tensor, gt: torch.Tensor, lambda_1: float) -> torch.Tensor:
    """Eq. 13. pose, gt (B, S, 6) [t, psi] of T_ck_ck+1."""
    return rmse(pose[..., :3] - gt[..., :3]) + lambda_1 * rmse(wrap_angle(pose[..., 3:] - gt[..., 3:]))


def seq_loss(pose: torch.Tensor, gt: torch.Tensor, lambda_2: float) -> torch.Tensor:
    """Eqs. 11, 15: compare T_c0_cS composed from the predicted and the true relative poses (B, S, 6)."""
    pred_seq = matrix_to_pose6(compose_relative(pose)[:, -1])
    gt_seq = matrix_to_pose6(compose_relative(gt)[:, -1])
    return rmse(pred_seq[:, :3] - gt_seq[:, :3]) + lambda_2 * rmse(wrap_angle(pred_seq[:, 3:] - gt_seq[:, 3:]))


def gaussian_nll(pose: torch.Tensor, logvar: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """Mean Gaussian NLL of gt under N(pose, exp(logvar)), per component; the residual is detached.

    Shape: pose, logvar, gt (..., 6). Returns a scalar.
    """
    resid = (pose - gt).detach()
    resid = torch.cat([resid[..., :3], wrap_angle(resid[..., 3:])], dim=-1)
    return 0.5 * (math.log(2.0 * math.pi) + logvar + resid.pow(2) * torch.exp(-logvar)).mean()


def _in_graph_zero(x: torch.Tensor) -> torch.Tensor:
    """0 that depends on x: a term over no window keeps every parameter in the graph (DDP expects that)."""
    return x.sum() * 0.0


def _any(rows) -> bool:
    return isinstance(rows, slice) or bool(rows.any())


def vio_loss(pose: torch.Tensor, logvar: torch.Tensor, gt: torch.Tensor, cfg: LossConfig,
             variance_only: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """The total loss and its terms. pose, logvar, gt (B, S, 6); variance_only (B,) bool or None (every window
    trains both). Returns {"total", "frame", "seq", "nll"}; a term over no window is 0."""
    if pose.shape != gt.shape or logvar.shape != gt.shape or gt.ndim != 3 or gt.shape[-1] != 6:
        raise ValueError(f"pose, logvar, gt must all be (B, S, 6); got {tuple(pose.shape)}, "
                         f"{tuple(logvar.shape)}, {tuple(gt.shape)}")
    if variance_only is None:  # every row: a slice, since a boolean mask and its any() wait for a GPU each step
        mean_rows = nll_rows = slice(None)
    else:
        if variance_only.shape != gt.shape[:1]:
            raise ValueError(f"variance_only must be ({gt.shape[0]},), got {tuple(variance_only.shape)}")
        mean_rows, nll_rows = ~variance_only, variance_only
    terms = {"frame": _in_graph_zero(pose), "seq": _in_graph_zero(pose), "nll": _in_graph_zero(logvar)}
    if _any(mean_rows):
        terms["frame"] = frame_loss(pose[mean_rows], gt[mean_rows], cfg.lambda_1)
        if cfg.kind == "frame+seq":
            terms["seq"] = seq_loss(pose[mean_rows], gt[mean_rows], cfg.lambda_2)
    if _any(nll_rows):
        terms["nll"] = gaussian_nll(pose[nll_rows], logvar[nll_rows], gt[nll_rows])
    terms["total"] = terms["frame"] + cfg.seq_weight * terms["seq"] + cfg.nll_weight * terms["nll"]
    return terms
