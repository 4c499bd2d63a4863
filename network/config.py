"""Frozen configuration dataclasses of the EMA-VIO network (loaded by `hybrid_vio.config.load_config`).

One `ModelConfig` selects every variant of the paper's ablation (Table III):
- `fusion.kind`: `ema` (external-memory attention, Eqs. 4-9) or `lstm` (VINet-like two-layer LSTM);
- `inertial.kind`: `wavenet` (Eqs. 2-3) or `lstm` (VINet-like);
- `loss.kind`: `frame` (Eq. 13) or `frame+seq` (Eqs. 12-15, the multi-state constraint "MC").
YAML files under `configs/model/` override the defaults below.
"""
from __future__ import annotations

import typing
from dataclasses import dataclass, field
from typing import Literal


def _positive(name: str, value) -> None:
    if value <= 0:
        raise ValueError(f"{name} must be > 0, got {value}")


def _check_choices(config) -> None:
    """Every Literal field of a config dataclass holds one of its values: a config made in Python, not read from
    YAML (which checks them), must not fall through to a builder's default branch."""
    for name, hint in typing.get_type_hints(type(config)).items():
        if typing.get_origin(hint) is Literal and getattr(config, name) not in typing.get_args(hint):
            raise ValueError(f"{name} must be one of {', '.join(map(repr, typing.get_args(hint)))}, got "
                             f"{getattr(config, name)!r}")


@dataclass(frozen=True)
class VisualEncoderConfig:
    """FlowNetS front end (Eq. 1): six conv + ReLU layers, pooling, one fully connected layer."""

    image_height: int = 64
    """Input image height in pixels (images are resized to this before the network)."""
    image_width: int = 192
    """Input image width in pixels."""
    image_channels: int = 1
    """Channels per image: 1 grey or 3 RGB; the two frames of a pair are stacked to 2x this."""
    conv_channels: tuple[int, ...] = (8, 16, 32, 32, 64, 64)
    """Output channels of the six conv layers; FlowNetS conv1..conv4_1 is (64, 128, 256, 256, 512, 512)."""
    kernel_sizes: tuple[int, ...] = (7, 5, 5, 3, 3, 3)
    """Kernel sizes of the six conv layers (FlowNetS: 7, 5, 5, 3, 3, 3)."""
    strides: tuple[int, ...] = (2, 2, 2, 1, 2, 1)
    """Strides of the six conv layers (FlowNetS: 2, 2, 2, 1, 2, 1)."""
    pool_size: tuple[int, int] = (2, 3)
    """Output (height, width) of the adaptive average pooling before the fully connected layer."""
    feature_dim: int = 128
    """F_V: length of the visual feature vector."""

    def __post_init__(self):
        for name in ("image_height", "image_width", "feature_dim"):
            _positive(name, getattr(self, name))
        if self.image_channels not in (1, 3):
            raise ValueError(f"image_channels must be 1 or 3, got {self.image_channels}")
        for name in ("conv_channels", "kernel_sizes", "strides"):
            values = getattr(self, name)
            if len(values) != 6:
                raise ValueError(f"{name} must list 6 values (FlowNetS has six conv layers), got {len(values)}")
            for v in values:
                _positive(name, v)
        if len(self.pool_size) != 2 or min(self.pool_size) <= 0:
            raise ValueError(f"pool_size must be two values > 0, got {self.pool_size}")
        stride = 1
        for s in self.strides:
            stride *= s
        if self.image_height < stride or self.image_width < stride:
            raise ValueError(f"image {self.image_height}x{self.image_width} is smaller than the encoder's total "
                             f"stride {stride}")


@dataclass(frozen=True)
class InertialEncoderConfig:
    """Inertial encoder: WaveNet (Eqs. 2-3) or a VINet-like LSTM, over the IMU samples of one frame pair."""

    kind: Literal["wavenet", "lstm"] = "wavenet"
    """`wavenet`: dilated causal gated convolutions; `lstm`: recurrent baseline."""
    n_imu: int = 11
    """IMU samples per frame pair, both ends included (KITTI 100 Hz IMU / 10 Hz camera: 11)."""
    channels: int = 64
    """WaveNet: number of kernels of each dilated conv layer (the paper: 64); F_I has this length."""
    kernel_size: int = 2
    """WaveNet: kernel size of the dilated causal convolutions (WaveNet's own choice, 2)."""
    dilations: tuple[int, ...] = (1, 2, 4, 8)
    """WaveNet: dilation of each layer (the paper: four layers, doubling)."""
    residual_1x1: bool = True
    """WaveNet: 1x1 convolutions on the residual and skip paths (as in WaveNet); false: identity paths."""
    output_stack: bool = False
    """WaveNet: WaveNet's own output stack after the skip sum, ReLU -> 1x1 conv -> ReLU -> 1x1 conv (the paper
    hands the skip sum on as it is: false)."""
    time_reduction: Literal["last", "mean", "last+mean"] = "last"
    """WaveNet: how the time axis of the skip sum becomes F_I: its last step (whose receptive field holds every
    sample of the interval), its mean over the interval's steps, or the sum of both."""
    lstm_hidden: int = 64
    """LSTM variant: hidden size; F_I has this length."""
    lstm_layers: int = 2
    """LSTM variant: number of stacked layers."""
    accel_scale_m_s2: float = 9.81
    """Accelerometer readings are divided by this inside the network (keeps gravity near 1)."""
    gyro_scale_rad_s: float = 1.0
    """Gyroscope readings are divided by this inside the network."""

    def __post_init__(self):
        for name in ("n_imu", "channels", "kernel_size", "lstm_hidden", "lstm_layers"):
            _positive(name, getattr(self, name))
        if self.n_imu < 2:
            raise ValueError(f"n_imu must be >= 2, got {self.n_imu}")
        if not self.dilations or min(self.dilations) <= 0:
            raise ValueError(f"dilations must be a non-empty list of values > 0, got {self.dilations}")
        _positive("accel_scale_m_s2", self.accel_scale_m_s2)
        _positive("gyro_scale_rad_s", self.gyro_scale_rad_s)
        _check_choices(self)
        if self.kind == "wavenet" and self.time_reduction == "last" and self.n_imu > self.receptive_field:
            raise ValueError(f"the last step of the WaveNet sees {self.receptive_field} samples (1 + (kernel_size - "
                             f"1) x sum of dilations), fewer than n_imu = {self.n_imu}: the first ones would never "
                             "reach F_I; add a dilation or use time_reduction 'mean' or 'last+mean'")

    @property
    def receptive_field(self) -> int:
        """WaveNet: samples that one output step depends on."""
        return 1 + (self.kernel_size - 1) * sum(self.dilations)

    @property
    def feature_dim(self) -> int:
        """F_I length."""
        return self.channels if self.kind == "wavenet" else self.lstm_hidden


@dataclass(frozen=True)
class FusionConfig:
    """Fusion over the window's frame-pair tokens: external-memory attention (Eqs. 4-9) or a two-layer LSTM."""

    kind: Literal["ema", "lstm"] = "ema"
    """`ema`: external-memory self-attention with a causal mask; `lstm`: VINet-like recurrent fusion."""
    memory_size: int = 32
    """EMA: rows of each external memory M_Q1, M_Q2, M_K1, M_K2 (the paper leaves it open)."""
    lstm_hidden: int = 128
    """LSTM variant: hidden size (the fused feature length)."""
    lstm_layers: int = 2
    """LSTM variant: stacked layers (VINet: 2)."""

    def __post_init__(self):
        for name in ("memory_size", "lstm_hidden", "lstm_layers"):
            _positive(name, getattr(self, name))
        _check_choices(self)


@dataclass(frozen=True)
class RegressorConfig:
    """Pose regressor (Eq. 10): two linear layers with ReLU, to the pose and bounded log-variances."""

    hidden_dim: int = 128
    """Width of the hidden linear layer."""
    logvar_min: float = -16.0
    """Lower bound of the predicted log-variances (log of m^2 or rad^2)."""
    logvar_max: float = 4.0
    """Upper bound of the predicted log-variances."""

    def __post_init__(self):
        _positive("hidden_dim", self.hidden_dim)
        if not self.logvar_min < self.logvar_max:
            raise ValueError(f"logvar_min ({self.logvar_min}) must be < logvar_max ({self.logvar_max})")


@dataclass(frozen=True)
class LossConfig:
    """Training loss: L_frame (+ L_seq) (Eqs. 12-15) plus a Gaussian NLL that trains only the covariance head."""

    kind: Literal["frame", "frame+seq"] = "frame+seq"
    """`frame`: per-frame loss only; `frame+seq`: adds the multi-state sequence loss (MC)."""
    lambda_1: float = 10.0
    """Weight of the rotation RMSE in L_frame (Eq. 13); the paper gives no value. Larger weights let the rotation
    gradients swamp the shared layers, so translation is not learnt (docs/experiments.md)."""
    lambda_2: float = 10.0
    """Weight of the rotation RMSE in L_seq (Eq. 15)."""
    seq_weight: float = 1.0
    """Weight of L_seq in the total (the paper: 1, Eq. 12)."""
    nll_weight: float = 0.1
    """Weight of the Gaussian NLL of the log-variances (its residuals are detached: it never moves the means)."""

    def __post_init__(self):
        for name in ("lambda_1", "lambda_2", "seq_weight", "nll_weight"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        _check_choices(self)


@dataclass(frozen=True)
class ModelConfig:
    """The whole network: encoders, fusion, regressor, loss and the window length."""

    name: str = "ema_vio"
    """A label for reports."""
    seq_len: int = 4
    """S: frame pairs per window (S + 1 images); the fusion attends over these S tokens."""
    visual: VisualEncoderConfig = field(default_factory=VisualEncoderConfig)
    """Visual encoder settings."""
    inertial: InertialEncoderConfig = field(default_factory=InertialEncoderConfig)
    """Inertial encoder settings."""
    fusion: FusionConfig = field(default_factory=FusionConfig)
    """Fusion settings."""
    regressor: RegressorConfig = field(default_factory=RegressorConfig)
    """Pose regressor settings."""
    loss: LossConfig = field(default_factory=LossConfig)
    """Loss settings."""

    def __post_init__(self):
        _positive("seq_len", self.seq_len)
