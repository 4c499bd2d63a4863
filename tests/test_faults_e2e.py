"""End to end: the fused run completes with an estimate for every frame under an IMU gap and a dropped-frame burst.

A 6 s synthetic sequence (the project's generator: rendered images, simulated MEMS IMU) and the tiny network of
tests/test_training.py, seeded and untrained (its measurements are what they are; the gate and the graph must cope).
What is checked against the injected faults themselves: exactly the pairs that touch a missing image or an IMU
gap get no measurement, the estimator counts exactly the gap intervals, every other measurement reaches the gate,
the online covariance grows while only the IMU carries the state, and the IMU-only graph is not hurt by the gap.
"""
import numpy as np
import pytest
import torch
import yaml

from hybrid_vio import faults as F
from hybrid_vio.config import from_dict
from hybrid_vio.datasets.kitti import load_kitti_odometry
from hybrid_vio.metrics import ate_rmse
from hybrid_vio.checkpoint import LoadedNetwork
from hybrid_vio.pipeline import load_graph_config, run_sequence
from hybrid_vio.resources import config_path
from test_training import TINY_MODEL

GAP = (2.0, 0.5)     # IMU samples of [2.0 s, 2.5 s) removed
BURST = (4.0, 1.0)   # images of [4.0 s, 5.0 s) missing


@pytest.fixture(scope="module")
def short_seq(tmp_path_factory):
    from hybrid_vio.synthetic.config import SequenceConfig, SyntheticDatasetConfig
    from hybrid_vio.synthetic.generate import generate_sequence
    root = tmp_path_factory.mktemp("synthetic")
    ds = SyntheticDatasetConfig(sequences=(SequenceConfig("00", seed=300, duration_s=6.0),))
    generate_sequence(root, ds.sequences[0], ds, progress=False)
    return load_kitti_odometry(root, "00")


@pytest.fixture(scope="module")
def tiny_net():
    from network.config import ModelConfig
    from network.model import build_model
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # a tiny network on a shared machine: more threads only contend
    torch.manual_seed(0)
    cfg = from_dict(yaml.safe_load(TINY_MODEL), ModelConfig)
    yield LoadedNetwork(build_model(cfg).eval(), cfg, np.ones(6))
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def graph_config():
    return load_graph_config(config_path("graph/synthetic.yaml"))


def test_fused_run_survives_an_imu_gap_and_a_dropped_burst(short_seq, tiny_net, graph_config):
    seq = F.drop_frame_burst(F.remove_imu(short_seq, *GAP), *BURST)
    n = len(seq)
    assert n == 61 and seq.imu_interval_valid.all() == False  # noqa: E712
    result = run_sequence(seq, "fused", model=tiny_net, graph_config=graph_config)

    assert len(result.trajectory) == n and np.isfinite(result.trajectory.poses).all()
    assert np.isfinite(result.cov_pose_body).all()

    # which pairs (k-1, k) can have a measurement: both images present and the IMU interval covered
    t = seq.cam_t_s - seq.cam_t_s[0]
    image_ok = ~((t >= BURST[0] - 1e-9) & (t < sum(BURST) - 1e-9))
    gap_start, gap_end = GAP[0] - 0.01, sum(GAP)  # the last sample before and the first after the hole
    imu_ok = ~((seq.cam_t_s[:-1] < gap_end) & (seq.cam_t_s[1:] > gap_start))
    usable = image_ok[:-1] & image_ok[1:] & imu_ok
    assert (~imu_ok).sum() == 6 and (~(image_ok[:-1] & image_ok[1:])).sum() == 11
    measured = np.isfinite(result.net_pose6).all(axis=1)
    np.testing.assert_array_equal(measured, usable)

    assert result.stats["imu_gap_intervals"] == 6
    assert result.stats["accepted"] + result.stats["gated"] == usable.sum()
    np.testing.assert_array_equal(np.sort(result.gate_log[:, 1].astype(int)), np.flatnonzero(usable) + 1)

    # through the burst only the IMU carries the state: the position uncertainty must grow at every frame
    burst = np.flatnonzero(~image_ok)
    trace = np.array([np.trace(c[3:, 3:]) for c in result.cov_pose_body])
    assert np.all(np.diff(trace[burst[0]:burst[-1] + 1]) > 0)


def test_imu_only_graph_is_not_thrown_off_by_the_gap(short_seq, graph_config):
    clean = run_sequence(short_seq, "imu", graph_config=graph_config)
    gapped = run_sequence(F.remove_imu(short_seq, *GAP), "imu", graph_config=graph_config)
    assert np.isfinite(gapped.trajectory.poses).all()
    a_clean = ate_rmse(short_seq.gt, clean.trajectory)
    a_gap = ate_rmse(short_seq.gt, gapped.trajectory)
    # a 0.5 s hole is bridged by preintegrating across it (4 s of motion follow it)
    assert a_gap <= 1.25 * a_clean + 0.05, (a_clean, a_gap)


def test_gate_rejects_injected_outliers_of_an_accurate_source(short_seq, graph_config):
    """Measurements of known accuracy (the ground truth with 3 cm / 2 mrad noise, OracleSource) with 10% replaced by
    0.5-2 m / 0.05-0.3 rad outliers that keep the small stated variance: the gate must reject every outlier and
    (nearly) no good measurement, and the trajectory must match the run without outliers."""
    from hybrid_vio.pipeline import OracleSource
    clean = run_sequence(short_seq, "fused", source=OracleSource(short_seq, seed=1), graph_config=graph_config)
    injector = F.OutlierInjector(0.10, seed=4)
    faulty = run_sequence(short_seq, "fused", source=OracleSource(short_seq, seed=1), graph_config=graph_config,
                          measurement_filter=injector)
    assert len(injector.corrupted) >= 3
    log = faulty.gate_log
    bad = np.isin(log[:, 1].astype(int), injector.corrupted)
    assert bad.sum() == len(injector.corrupted)
    assert not log[bad, 3].any()                       # every outlier gated
    assert log[~bad, 3].mean() >= 0.95                 # good ones pass (chi-square 99.9%, plus IMU drift)
    a_clean, a_faulty = ate_rmse(short_seq.gt, clean.trajectory), ate_rmse(short_seq.gt, faulty.trajectory)
    assert a_faulty <= 1.2 * a_clean + 0.02, (a_clean, a_faulty)


@pytest.mark.slow  # about 1.8 s
def test_fault_suite_fuses_with_the_networks_noise_model(short_seq, tiny_net, graph_config):
    """benchmarks/faults.py runs fused mode as `run` does: with the fusion noise model the checkpoint carries."""
    import dataclasses
    import sys
    from pathlib import Path
    from hybrid_vio.fusion_noise import FusionNoiseModel
    from hybrid_vio.metrics import evaluate
    from hybrid_vio.reporting import vertical_axis
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from faults import run_scenario
    net = dataclasses.replace(tiny_net, fusion_noise=FusionNoiseModel("inflated", scale=(1000.0,) * 6))
    row = run_scenario("clean", lambda: (short_seq, None, None), net, graph_config)
    expected = evaluate(short_seq.gt, run_sequence(short_seq, "fused", model=net, graph_config=graph_config).trajectory,
                        vertical_axis(short_seq)).as_dict()
    per_frame = evaluate(short_seq.gt, run_sequence(short_seq, "fused", model=tiny_net, graph_config=graph_config)
                         .trajectory, vertical_axis(short_seq)).as_dict()
    assert row["ate_m"] == pytest.approx(expected["ate_m"], rel=1e-9)
    assert abs(expected["ate_m"] - per_frame["ate_m"]) > 1e-6  # the model matters on this sequence
