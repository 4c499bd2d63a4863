"""Configuration of synthetic sequences: frozen dataclasses, loaded with `hybrid_vio.config.load_config`.

A dataset file (`configs/synthetic/*.yaml`) is a `SyntheticDatasetConfig`: the camera, IMU and world shared by all
its sequences, and a list of sequences, each with its own seed, motion and conditions.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal

from hybrid_vio.io_utils import ascii_digits


def _check_range(name: str, value: float, lo: float, hi: float) -> None:
    if not lo <= value <= hi:
        raise ValueError(f"{name} must be in [{lo}, {hi}], got {value}")


def _check_pair(name: str, pair: tuple[float, float], lo: float, hi: float) -> None:
    if not lo <= pair[0] <= pair[1] <= hi:
        raise ValueError(f"{name} must be a range [a, b] with {lo} <= a <= b <= {hi}, got {list(pair)}")


@dataclass(frozen=True)
class CameraConfig:
    """Pinhole camera of the rendered images (grey or colour, no distortion) and its timing."""

    width: int = 192
    """Image width in pixels."""
    height: int = 64
    """Image height in pixels."""
    hfov_deg: float = 81.6
    """Horizontal field of view (KITTI camera 0: 81.6 deg); fy = fx (square pixels), principal point at the centre."""
    frame_period_s: float = 0.1
    """Time between camera frames (KITTI: 10 Hz)."""
    extrinsic: Literal["kitti_2011_09_30", "kitti_2011_10_03"] = "kitti_2011_09_30"
    """Camera-IMU extrinsic T_cam_imu: that of KITTI camera 0 and the OXTS IMU on the given recording date."""
    camera_height_m: float = 1.65
    """Height of the camera above the ground for car motion (KITTI: 1.65 m)."""
    color: bool = False
    """Render RGB colour images, written to image_2/ (KITTI's colour camera folder); false: grey, to image_0/."""

    def __post_init__(self):
        _check_range("width", self.width, 16, 4096)
        _check_range("height", self.height, 16, 4096)
        _check_range("hfov_deg", self.hfov_deg, 10.0, 150.0)
        # from 0.01 s: the sequences are written in the KITTI layout, whose IMU timing takes no shorter frame
        _check_range("frame_period_s", self.frame_period_s, 0.01, 2.0)
        _check_range("camera_height_m", self.camera_height_m, 0.2, 5.0)


@dataclass(frozen=True)
class ImuConfig:
    """Simulated IMU: white noise and bias random walk (continuous-time densities); defaults of a MEMS IMU.

    The default densities are the ADIS16448 figures used for EuRoC (Kalibr): gyro 1.6968e-4 rad/s/sqrt(Hz) and
    1.9393e-5 rad/s^2/sqrt(Hz), accelerometer 2.0e-3 m/s^2/sqrt(Hz) and 3.0e-3 m/s^3/sqrt(Hz).
    """

    accel_noise_density: float = 2.0e-3
    """Accelerometer white noise, m/s^2/sqrt(Hz)."""
    gyro_noise_density: float = 1.6968e-4
    """Gyroscope white noise, rad/s/sqrt(Hz)."""
    accel_bias_random_walk: float = 3.0e-3
    """Accelerometer bias random walk, m/s^3/sqrt(Hz)."""
    gyro_bias_random_walk: float = 1.9393e-5
    """Gyroscope bias random walk, rad/s^2/sqrt(Hz)."""
    accel_bias_init_sigma: float = 0.05
    """Standard deviation of the initial accelerometer bias per axis, m/s^2."""
    gyro_bias_init_sigma: float = 0.002
    """Standard deviation of the initial gyroscope bias per axis, rad/s."""
    gyro_scale_error: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Mean scale-factor error of the gyro per IMU axis (the gyro reads (1 + s) times the true rate, plus bias and
    noise); dimensionless."""
    gyro_scale_error_sigma: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Standard deviation per axis of the scale-factor error drawn once per sequence about gyro_scale_error."""
    gravity_m_s2: float = 9.80665
    """Magnitude of gravity in the simulated world, m/s^2 (standard gravity). A property of the generated data: it
    goes into each sequence's calib.yaml (gravity_world_m_s2), which the loader reads; the value that loaders assume
    for real data is `hybrid_vio.sequence.GRAVITY_M_S2`."""

    def __post_init__(self):
        for name in ("accel_noise_density", "gyro_noise_density", "accel_bias_random_walk",
                     "gyro_bias_random_walk", "accel_bias_init_sigma", "gyro_bias_init_sigma"):
            _check_range(name, getattr(self, name), 0.0, 10.0)
        for name, lo in (("gyro_scale_error", -0.2), ("gyro_scale_error_sigma", 0.0)):
            object.__setattr__(self, name, tuple(float(v) for v in getattr(self, name)))
            if len(getattr(self, name)) != 3:
                raise ValueError(f"{name} must have 3 values (IMU axes x, y, z), got {list(getattr(self, name))}")
            for v in getattr(self, name):
                _check_range(name, v, lo, 0.2)
        _check_range("gravity_m_s2", self.gravity_m_s2, 9.7, 9.9)

    def without_errors(self) -> ImuConfig:
        """This IMU without noise, bias or scale-factor error: it reads the motion exactly (same gravity)."""
        return replace(self, accel_noise_density=0.0, gyro_noise_density=0.0, accel_bias_random_walk=0.0,
                       gyro_bias_random_walk=0.0, accel_bias_init_sigma=0.0, gyro_bias_init_sigma=0.0,
                       gyro_scale_error=(0.0, 0.0, 0.0), gyro_scale_error_sigma=(0.0, 0.0, 0.0))


@dataclass(frozen=True)
class WorldConfig:
    """The scene placed along the path: buildings on both sides, parked objects, poles, lane markings."""

    building_setback_m: tuple[float, float] = (7.0, 13.0)
    """Range of the lateral distance from the path to a building front."""
    building_length_m: tuple[float, float] = (6.0, 20.0)
    """Range of building front lengths."""
    building_height_m: tuple[float, float] = (4.0, 18.0)
    """Range of building heights."""
    building_gap_m: tuple[float, float] = (0.5, 8.0)
    """Range of the gaps between neighbouring buildings."""
    building_probability: float = 0.85
    """Probability that a slot along the path holds a building (else open space)."""
    objects_per_100m: float = 12.0
    """Parked cars / crates per 100 m of path (both sides together)."""
    poles_per_100m: float = 6.0
    """Poles (lamps, signs) per 100 m of path."""
    lane_markings: bool = True
    """Dashed centre line and solid edge lines on the road."""
    clearance_m: float = 2.5
    """No object comes closer than this to the path (horizontal distance)."""
    max_range_m: float = 150.0
    """Nothing beyond this distance is drawn (haze takes over before)."""

    def __post_init__(self):
        _check_pair("building_setback_m", self.building_setback_m, 2.0, 100.0)
        _check_pair("building_length_m", self.building_length_m, 1.0, 200.0)
        _check_pair("building_height_m", self.building_height_m, 1.0, 200.0)
        _check_pair("building_gap_m", self.building_gap_m, 0.0, 100.0)
        _check_range("building_probability", self.building_probability, 0.0, 1.0)
        _check_range("objects_per_100m", self.objects_per_100m, 0.0, 200.0)
        _check_range("poles_per_100m", self.poles_per_100m, 0.0, 200.0)
        _check_range("clearance_m", self.clearance_m, 0.5, 20.0)
        _check_range("max_range_m", self.max_range_m, 10.0, 2000.0)


@dataclass(frozen=True)
class ConditionsConfig:
    """Hard conditions and sensor faults; every one is off by default. All random choices come from the seed."""

    light: Literal["day", "overcast", "low_light"] = "day"
    """'day': sun and shadows of face orientation; 'overcast': flat light, low gain, grey sky, more noise;
    'low_light': dusk, very low gain and strong noise."""
    wet_ground: bool = False
    """Wet road with puddles that mirror the world (reflection blended by a Fresnel term and a puddle mask)."""
    wet_reflectivity: float = 0.7
    """Largest reflection weight in puddles (0-1)."""
    low_texture: bool = False
    """Texture contrast cut to `low_texture_contrast`, no lane markings, few objects."""
    low_texture_contrast: float = 0.15
    """Contrast factor of all textures under low_texture."""
    motion_blur_exposure_s: float = 0.0
    """Exposure time for motion blur (0: sharp); the image averages `motion_blur_samples` renders within it."""
    motion_blur_samples: int = 5
    """Sub-frames averaged for motion blur."""
    exposure_flicker: float = 0.0
    """Standard deviation of the per-frame log-gain (0: no flicker; 0.2 is strong)."""
    image_noise_std: float = 1.0
    """Read noise in grey levels (0-255) at day light; overcast / low light raise it."""
    dropped_frame_probability: float = 0.0
    """Probability that a frame's image file is not written (frame 0 is always written)."""
    imu_gaps_per_minute: float = 0.0
    """Mean number of IMU gaps per minute (intervals marked invalid in frame_valid)."""
    imu_gap_duration_s: tuple[float, float] = (0.5, 2.0)
    """Range of IMU gap durations."""
    timestamp_jitter_s: float = 0.0
    """Standard deviation of the error of the camera timestamps written to times.txt (images stay at true times)."""

    def __post_init__(self):
        _check_range("wet_reflectivity", self.wet_reflectivity, 0.0, 1.0)
        _check_range("low_texture_contrast", self.low_texture_contrast, 0.0, 1.0)
        _check_range("motion_blur_exposure_s", self.motion_blur_exposure_s, 0.0, 0.2)
        _check_range("motion_blur_samples", self.motion_blur_samples, 2, 32)
        _check_range("exposure_flicker", self.exposure_flicker, 0.0, 1.0)
        _check_range("image_noise_std", self.image_noise_std, 0.0, 50.0)
        _check_range("dropped_frame_probability", self.dropped_frame_probability, 0.0, 0.5)
        _check_range("imu_gaps_per_minute", self.imu_gaps_per_minute, 0.0, 30.0)
        _check_pair("imu_gap_duration_s", self.imu_gap_duration_s, 0.01, 30.0)
        _check_range("timestamp_jitter_s", self.timestamp_jitter_s, 0.0, 0.02)


@dataclass(frozen=True)
class MotionConfig:
    """How the IMU body moves."""

    kind: Literal["car", "free"] = "car"
    """'car': planar, non-holonomic, turns and stops; 'free': 6-DoF handheld / drone motion."""
    max_speed_m_s: float = 15.0
    """Largest speed (car: cruise speeds are drawn up to it)."""
    stop_probability: float = 0.15
    """Car: probability that a speed segment is a stop."""
    max_lateral_accel_m_s2: float = 3.0
    """Car: turn radii are chosen so that v^2 / R stays below this."""
    max_long_accel_m_s2: float = 2.0
    """Car: largest acceleration / braking."""
    free_height_m: tuple[float, float] = (1.0, 3.0)
    """Free motion: range of the height of the body above the ground."""
    free_tilt_deg: float = 10.0
    """Free motion: scale of the random roll and pitch."""

    def __post_init__(self):
        _check_range("max_speed_m_s", self.max_speed_m_s, 0.1, 40.0)
        _check_range("stop_probability", self.stop_probability, 0.0, 1.0)
        _check_range("max_lateral_accel_m_s2", self.max_lateral_accel_m_s2, 0.1, 10.0)
        _check_range("max_long_accel_m_s2", self.max_long_accel_m_s2, 0.1, 10.0)
        _check_pair("free_height_m", self.free_height_m, 0.2, 100.0)
        _check_range("free_tilt_deg", self.free_tilt_deg, 0.0, 60.0)


DURATION_RANGE_S = (1.0, 3600.0)  # of a rendered sequence


@dataclass(frozen=True)
class SequenceConfig:
    """One synthetic sequence."""

    name: str
    """Sequence name in the KITTI layout, two digits ('00')."""
    seed: int
    """Seed of everything random in this sequence (motion, world, noise, faults)."""
    duration_s: float = 30.0
    """Length of the sequence."""
    motion: MotionConfig = field(default_factory=MotionConfig)
    """How the body moves."""
    conditions: ConditionsConfig = field(default_factory=ConditionsConfig)
    """Hard conditions and sensor faults."""

    def __post_init__(self):
        if not (len(self.name) == 2 and ascii_digits(self.name)):
            raise ValueError(f"name must be two digits like '00', got {self.name!r}")
        _check_range("seed", self.seed, 0, 2**31 - 1)
        _check_range("duration_s", self.duration_s, *DURATION_RANGE_S)


@dataclass(frozen=True)
class SyntheticDatasetConfig:
    """A synthetic dataset: shared sensors and world settings, and its sequences."""

    sequences: tuple[SequenceConfig, ...]
    """The sequences to write (distinct names)."""
    camera: CameraConfig = field(default_factory=CameraConfig)
    """The camera of all sequences."""
    imu: ImuConfig = field(default_factory=ImuConfig)
    """The IMU of all sequences (rate: 10 rows per camera frame, the KITTI layout)."""
    world: WorldConfig = field(default_factory=WorldConfig)
    """How the scene is built along each path."""

    def __post_init__(self):
        names = [s.name for s in self.sequences]
        if not names:
            raise ValueError("sequences must list at least one sequence")
        if len(set(names)) != len(names):
            raise ValueError(f"sequence names must be distinct, got {names}")


def kitti_oxts_imu() -> ImuConfig:
    """A simulated IMU like KITTI's OXTS RT3003 output, so that simulated 09/10 IMU looks to the network like the real
    IMU of 00-08 it was trained on.

    White noise: as measured per sample on the real training IMU (`calibration.white_noise_density` on 00-08; the
    filtered OXTS output is far smoother per sample than its spec sheet or the graph's 1 s prediction model:
    docs/experiments.md). Bias random walks as in configs/graph/kitti.yaml. Initial biases: the RMS over the
    training sequences 00-08 of the real IMU's per-sequence mean bias, as the graph estimates it with ground-truth
    relative poses (`python benchmarks/imu_twin.py`: 0.0064 m/s^2, 14.5 urad/s; the output is bias-compensated).
    Gyro scale-factor error: the window-weighted mean over the training sequences 00-06, 08 of the real gyro's scale
    error against the ground truth, and their spread as the per-sequence sigma (same benchmark). Without it the twin
    dead-reckoned rotation 4.5-20 times better than the real IMU does. The motion it reads is the ground truth
    smoothed as the real IMU reads it (`generate._imu_body_motion`).
    """
    return ImuConfig(accel_noise_density=2.5e-3, gyro_noise_density=1.0e-4, accel_bias_random_walk=1.67e-4,
                     gyro_bias_random_walk=2.91e-6, accel_bias_init_sigma=0.0064, gyro_bias_init_sigma=1.45e-5,
                     gyro_scale_error=(-0.0102, -0.0265, 0.0016), gyro_scale_error_sigma=(0.0034, 0.0116, 0.0026))


@dataclass(frozen=True)
class WorldVariationConfig:
    """How the extra worlds of `generate --kitti-motion --worlds K` differ from the first (world 0 is the configured
    world and conditions): every extra world draws its own layout and textures (its seed), sun, and, with these
    probabilities, light, wet ground, low texture, motion blur and exposure flicker. No faults: the training
    windows stay complete."""

    overcast_probability: float = 0.3
    """Share of extra worlds under overcast light."""
    low_light_probability: float = 0.15
    """Share of extra worlds at dusk (low light); the rest are day."""
    wet_ground_probability: float = 0.25
    """Share of extra worlds with a wet, reflecting road."""
    low_texture_probability: float = 0.1
    """Share of extra worlds with low texture contrast."""
    motion_blur_probability: float = 0.2
    """Share of extra worlds with motion blur (exposure drawn from motion_blur_exposure_s)."""
    motion_blur_exposure_s: tuple[float, float] = (0.004, 0.012)
    """Range of the exposure time of blurred worlds."""
    flicker_probability: float = 0.2
    """Share of extra worlds with exposure flicker (log-gain std drawn from flicker_std)."""
    flicker_std: tuple[float, float] = (0.03, 0.12)
    """Range of the per-frame log-gain standard deviation of flickering worlds."""
    building_probability: tuple[float, float] = (0.5, 0.95)
    """Range of the share of slots along the road holding a building."""
    objects_per_100m: tuple[float, float] = (4.0, 20.0)
    """Range of parked objects per 100 m."""
    poles_per_100m: tuple[float, float] = (2.0, 10.0)
    """Range of poles per 100 m."""

    def __post_init__(self):
        for name in ("overcast_probability", "low_light_probability", "wet_ground_probability",
                     "low_texture_probability", "motion_blur_probability", "flicker_probability"):
            _check_range(name, getattr(self, name), 0.0, 1.0)
        if self.overcast_probability + self.low_light_probability > 1.0:
            raise ValueError("overcast_probability + low_light_probability must not exceed 1")
        _check_pair("motion_blur_exposure_s", self.motion_blur_exposure_s, 0.0, 0.2)
        _check_pair("flicker_std", self.flicker_std, 0.0, 1.0)
        _check_pair("building_probability", self.building_probability, 0.0, 1.0)
        _check_pair("objects_per_100m", self.objects_per_100m, 0.0, 200.0)
        _check_pair("poles_per_100m", self.poles_per_100m, 0.0, 200.0)


@dataclass(frozen=True)
class KittiMotionConfig:
    """Rendering along real KITTI ground-truth trajectories (`hybrid-vio generate --kitti-motion`)."""

    camera: CameraConfig = field(default_factory=CameraConfig)
    """Image size and colour (the intrinsics are KITTI camera 0's, scaled to it; hfov_deg, extrinsic,
    frame_period_s and camera_height_m are not used: the extrinsic and camera height are KITTI's, the frame times
    the IMU timing file's)."""
    imu: ImuConfig = field(default_factory=kitti_oxts_imu)
    """The simulated IMU, for sequences without a real IMU file (default: like KITTI's OXTS, kitti_oxts_imu)."""
    world: WorldConfig = field(default_factory=WorldConfig)
    """How the scene is built along each trajectory."""
    conditions: ConditionsConfig = field(default_factory=ConditionsConfig)
    """Hard conditions for all sequences (faults apply to the images and simulated IMU only)."""
    seed: int = 0
    """Base seed; sequence NN uses seed + int(NN) (its extra worlds: that and the world's number)."""
    world_variation: WorldVariationConfig = field(default_factory=WorldVariationConfig)
    """How the extra worlds of --worlds K differ from the first."""

    def __post_init__(self):
        _check_range("seed", self.seed, 0, 2**31 - 101)
