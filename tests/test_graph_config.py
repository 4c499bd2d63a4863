"""graph.config: range checks, and the shipped YAML files against the sources they cite."""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import gtsam
import numpy as np
import pytest

from graph.config import EstimatorConfig, ImuNoiseConfig
from hybrid_vio.config import load_config, load_yaml_mapping
from hybrid_vio.errors import HybridVioError

CONFIGS = Path(__file__).resolve().parents[1] / "configs" / "graph"


@pytest.mark.parametrize("name", ["kitti.yaml", "euroc.yaml", "synthetic.yaml"])
def test_shipped_configs_load(name):
    from hybrid_vio.pipeline import load_graph_config
    cfg = load_graph_config(CONFIGS / name)  # which refuses imu_gap_s: it follows from the IMU's rate
    assert isinstance(cfg.imu, ImuNoiseConfig)
    assert cfg.lag_s == 3.0


def test_kitti_white_noise_is_five_times_gtsam_kitti_metadata_and_the_random_walks_are_its_own():
    path = Path(os.path.dirname(gtsam.__file__)) / "Data" / "KittiEquivBiasedImu_metadata.txt"
    header, values = path.read_text().split("\n")[:2]
    meta = dict(zip(header.split(), map(float, values.split())))
    imu = load_config(CONFIGS / "kitti.yaml", EstimatorConfig).imu
    assert imu.accel_noise_density == pytest.approx(5 * meta["AccelerometerSigma"])
    assert imu.gyro_noise_density == pytest.approx(5 * meta["GyroscopeSigma"])
    assert imu.accel_bias_random_walk == pytest.approx(meta["AccelerometerBiasSigma"])
    assert imu.gyro_bias_random_walk == pytest.approx(meta["GyroscopeBiasSigma"])
    assert imu.gyro_bias_prior_sigma_rad_s == pytest.approx(1e-4)  # notes/gtsam.md


def test_euroc_noise_is_the_sensor_yaml(euroc_clip_dir):
    """Random walks as in sensor.yaml, white noise 10 times it (in-flight vibration, see the YAML's comment)."""
    spec = load_yaml_mapping(euroc_clip_dir / "mav0" / "imu0" / "sensor.yaml")
    imu = load_config(CONFIGS / "euroc.yaml", EstimatorConfig).imu
    assert imu.gyro_noise_density == pytest.approx(10 * spec["gyroscope_noise_density"])
    assert imu.gyro_bias_random_walk == pytest.approx(spec["gyroscope_random_walk"])
    assert imu.accel_noise_density == pytest.approx(10 * spec["accelerometer_noise_density"])
    assert imu.accel_bias_random_walk == pytest.approx(spec["accelerometer_random_walk"])


@pytest.mark.parametrize("field,value", [
    ("lag_s", 0.0), ("lag_s", 100.0), ("gate_probability", 1.0), ("gate_probability", 0.1),
    ("relinearize_threshold", 0.0), ("relinearize_skip", 0), ("init_vel_sigma_m_s", -1.0),
    ("imu_gap_s", 0.0), ("gap_noise_inflation", 0.5), ("smoothed_covariance", "some"),
])
def test_estimator_config_range_checks(field, value):
    with pytest.raises(ValueError):
        dataclasses.replace(EstimatorConfig(), **{field: value})


@pytest.mark.parametrize("field,value", [
    ("accel_noise_density", 0.0), ("gyro_noise_density", -1e-3), ("gyro_bias_prior_sigma_rad_s", float("nan")),
    ("integration_sigma", 0.0),
])
def test_imu_config_range_checks(field, value):
    with pytest.raises(ValueError):
        dataclasses.replace(ImuNoiseConfig(), **{field: value})


def test_yaml_errors_name_the_key(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("imu:\n  gyro_noise_density: -1.0\n")
    with pytest.raises(HybridVioError, match="imu"):
        load_config(bad, EstimatorConfig)
    bad.write_text("lag_seconds: 3.0\n")
    with pytest.raises(HybridVioError, match="lag_seconds"):
        load_config(bad, EstimatorConfig)


def test_default_is_valid():
    cfg = EstimatorConfig()
    assert np.isfinite(cfg.imu.gyro_noise_density) and cfg.imu_gap_s > 0
