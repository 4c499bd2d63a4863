"""network/loss.py: Eqs. 12-15 against numpy/scipy closed forms; the NLL against scipy.stats.norm; gradients."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.stats import norm

from hybrid_vio import conventions
from network.config import LossConfig
from network.loss import frame_loss, gaussian_nll, seq_loss, vio_loss


def _data(seed: int, B: int = 3, S: int = 5):
    rng = np.random.default_rng(seed)
    gt = np.concatenate([rng.normal(scale=[0.1, 0.05, 1.0], size=(B, S, 3)),
                         rng.normal(scale=0.02, size=(B, S, 3))], axis=-1)
    pred = gt + rng.normal(scale=[0.05, 0.05, 0.05, 0.01, 0.01, 0.01], size=(B, S, 6))
    logvar = rng.uniform(-8, 1, size=(B, S, 6))
    return pred, logvar, gt


def _rmse(e):
    return np.sqrt(np.mean(e ** 2))


def test_frame_loss_matches_numpy():
    pred, _, gt = _data(0)
    got = frame_loss(torch.from_numpy(pred), torch.from_numpy(gt), lambda_1=50.0).item()
    expected = _rmse(pred[..., :3] - gt[..., :3]) + 50.0 * _rmse(pred[..., 3:] - gt[..., 3:])
    assert got == pytest.approx(expected, rel=1e-7)


def test_seq_loss_matches_scipy_composition():
    pred, _, gt = _data(1)

    def window_motion(rel6):  # T_c0_cS by numpy/scipy: product of the S relative transforms, then [t, psi]
        T = conventions.pose6_to_matrix(rel6)
        out = np.tile(np.eye(4), (rel6.shape[0], 1, 1))
        for k in range(rel6.shape[1]):
            out = out @ T[:, k]
        return conventions.matrix_to_pose6(out)

    p, g = window_motion(pred), window_motion(gt)
    expected = _rmse(p[:, :3] - g[:, :3]) + 20.0 * _rmse(p[:, 3:] - g[:, 3:])
    got = seq_loss(torch.from_numpy(pred), torch.from_numpy(gt), lambda_2=20.0).item()
    assert got == pytest.approx(expected, rel=1e-7)


def test_seq_loss_sees_compounding_that_frame_loss_cannot():
    # the same per-pair errors, once all in one direction and once alternating: L_frame is equal, L_seq is not
    S = 6
    gt = torch.zeros(1, S, 6, dtype=torch.float64)
    gt[..., 2] = 1.0
    same, alt = gt.clone(), gt.clone()
    same[..., 0] += 0.1
    alt[..., 0] += 0.1 * torch.tensor([1, -1] * (S // 2), dtype=torch.float64)
    assert frame_loss(same, gt, 1.0).item() == pytest.approx(frame_loss(alt, gt, 1.0).item())
    # translation error (0.1 S, 0, 0) at the end of the window: RMSE over 3 components = 0.1 S / sqrt(3)
    assert seq_loss(same, gt, 1.0).item() == pytest.approx(0.1 * S / np.sqrt(3), rel=1e-6)
    assert seq_loss(alt, gt, 1.0).item() == pytest.approx(0.0, abs=1e-5)


def test_nll_matches_scipy_normal_logpdf():
    pred, logvar, gt = _data(2)
    got = gaussian_nll(torch.from_numpy(pred), torch.from_numpy(logvar), torch.from_numpy(gt)).item()
    expected = -norm.logpdf(gt, loc=pred, scale=np.exp(0.5 * logvar)).mean()
    assert got == pytest.approx(expected, rel=1e-10)


def test_nll_trains_only_the_log_variances():
    pred, logvar, gt = _data(3)
    p = torch.from_numpy(pred).requires_grad_(True)
    lv = torch.from_numpy(logvar).requires_grad_(True)
    gaussian_nll(p, lv, torch.from_numpy(gt)).backward()
    assert p.grad is None or torch.count_nonzero(p.grad) == 0
    r2 = (pred - gt) ** 2
    np.testing.assert_allclose(lv.grad.numpy(), 0.5 * (1.0 - r2 * np.exp(-logvar)) / pred.size, rtol=1e-10)
    # its minimiser over the log-variances is the log of the squared residual
    lv_star = torch.from_numpy(np.log(r2)).requires_grad_(True)
    gaussian_nll(torch.from_numpy(pred), lv_star, torch.from_numpy(gt)).backward()
    np.testing.assert_allclose(lv_star.grad.numpy(), 0.0, atol=1e-15)


@pytest.mark.parametrize("kind", ["frame", "frame+seq"])
def test_vio_loss_total_is_the_weighted_sum_and_mean_gradient_ignores_nll(kind):
    pred, logvar, gt = _data(4)
    cfg = LossConfig(kind=kind, lambda_1=30.0, lambda_2=40.0, seq_weight=0.5, nll_weight=2.0)
    p = torch.from_numpy(pred).requires_grad_(True)
    terms = vio_loss(p, torch.from_numpy(logvar), torch.from_numpy(gt), cfg)
    assert terms["total"].item() == pytest.approx(
        terms["frame"].item() + 0.5 * terms["seq"].item() + 2.0 * terms["nll"].item(), rel=1e-12)
    if kind == "frame":
        assert terms["seq"].item() == 0.0
    terms["total"].backward()
    q = torch.from_numpy(pred).requires_grad_(True)
    paper = frame_loss(q, torch.from_numpy(gt), 30.0)
    if kind == "frame+seq":
        paper = paper + 0.5 * seq_loss(q, torch.from_numpy(gt), 40.0)
    paper.backward()
    np.testing.assert_allclose(p.grad.numpy(), q.grad.numpy(), rtol=1e-12, atol=1e-15)


def test_loss_gradient_is_finite_at_zero_error():
    gt = torch.from_numpy(_data(5)[2])
    p = gt.clone().requires_grad_(True)
    terms = vio_loss(p, torch.zeros_like(gt), gt, LossConfig(kind="frame+seq"))
    terms["total"].backward()
    assert terms["frame"].item() < 1e-7 and terms["seq"].item() < 1e-7
    assert torch.isfinite(p.grad).all()


def test_vio_loss_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="B, S, 6"):
        vio_loss(torch.zeros(2, 3, 6), torch.zeros(2, 3, 6), torch.zeros(2, 4, 6), LossConfig())


def test_variance_only_windows_train_the_variances_and_the_others_the_means():
    pred, logvar, gt = _data(6, B=4)
    held = torch.tensor([False, True, False, True])
    cfg = LossConfig(kind="frame+seq", lambda_1=30.0, lambda_2=40.0, nll_weight=2.0)
    p, lv = torch.from_numpy(pred).requires_grad_(True), torch.from_numpy(logvar).requires_grad_(True)
    terms = vio_loss(p, lv, torch.from_numpy(gt), cfg, variance_only=held)
    rest, both = [0, 2], [1, 3]
    assert terms["frame"].item() == pytest.approx(
        frame_loss(torch.from_numpy(pred[rest]), torch.from_numpy(gt[rest]), 30.0).item(), rel=1e-12)
    assert terms["seq"].item() == pytest.approx(
        seq_loss(torch.from_numpy(pred[rest]), torch.from_numpy(gt[rest]), 40.0).item(), rel=1e-12)
    assert terms["nll"].item() == pytest.approx(gaussian_nll(
        torch.from_numpy(pred[both]), torch.from_numpy(logvar[both]), torch.from_numpy(gt[both])).item(), rel=1e-12)
    terms["total"].backward()
    assert torch.count_nonzero(p.grad[both]) == 0 and torch.count_nonzero(p.grad[rest]) > 0
    assert torch.count_nonzero(lv.grad[rest]) == 0 and torch.count_nonzero(lv.grad[both]) > 0


def test_a_batch_of_variance_only_windows_has_no_mean_loss_but_keeps_the_graph():
    pred, logvar, gt = _data(7, B=2)
    p = torch.from_numpy(pred).requires_grad_(True)
    terms = vio_loss(p, torch.from_numpy(logvar), torch.from_numpy(gt), LossConfig(kind="frame+seq"),
                     variance_only=torch.tensor([True, True]))
    assert terms["frame"].item() == 0.0 and terms["seq"].item() == 0.0 and terms["nll"].item() != 0.0
    terms["total"].backward()
    assert p.grad is not None and torch.count_nonzero(p.grad) == 0
    with pytest.raises(ValueError, match="variance_only"):
        vio_loss(p, torch.from_numpy(logvar), torch.from_numpy(gt), LossConfig(), variance_only=torch.ones(3).bool())


def test_the_loss_of_a_batch_without_held_out_windows_never_reads_a_value_back_from_the_device():
    """On the meta device a tensor has no values: any host read (a mask's any(), boolean indexing) fails there,
    and on a GPU it would be a sync per micro-batch."""
    import torch

    from network.config import LossConfig
    from network.loss import vio_loss
    with torch.device("meta"):
        x = torch.zeros(4, 3, 6)
        terms = vio_loss(x, x, x, LossConfig())
    assert set(terms) == {"frame", "seq", "nll", "total"} and terms["total"].shape == ()
