"""`hybrid-vio convert-bag`: bags written here with rosbags from the real EuRoC clip, converted back and compared.

The source is a 40-image piece of the clip's moving segment (a EuRoC folder made here: its IMU and ground-truth rows
over the images' span), written as a ROS 1 bag (raw mono8 images, TransformStamped ground truth like EuRoC's own
bags), a ROS 2 sqlite3 bag (PNG CompressedImage, PoseStamped, the extrinsic in /tf_static) and a ROS 2 MCAP bag (rgb8
images, Odometry, receive times). The conversion must give back every pixel, every IMU value and ns time, the
ground truth, the calibration, and a folder that `load_euroc` and `hybrid-vio run` read as they read the source.
"""
from __future__ import annotations

import os
import shutil
import sqlite3
import sys
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

try:
    import rosbags  # noqa: F401
except ImportError:  # CI installs the test extra, which has it: there a missing rosbags is an error
    if os.environ.get("CI", "").lower() == "true":
        raise
    pytest.skip("convert-bag needs the rosbags package (pip install rosbags, or the bags extra)", allow_module_level=True)

from rosbags.highlevel import AnyReader  # noqa: E402
from rosbags.rosbag1 import Writer as Writer1  # noqa: E402
from rosbags.rosbag2 import StoragePlugin, Writer as Writer2  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from hybrid_vio.cli import main  # noqa: E402
from hybrid_vio.config import load_yaml_mapping  # noqa: E402
from hybrid_vio.conventions import matrix_to_quat_xyzw, se3_inverse  # noqa: E402
from hybrid_vio.datasets import rosbag  # noqa: E402
from hybrid_vio.datasets.euroc import IMU_NOISE_KEYS, load_euroc  # noqa: E402
from hybrid_vio.errors import HybridVioError  # noqa: E402

FIRST_FRAME, N_FRAMES = 95, 40  # the first frames of the clip's moving segment
IMU_MARGIN_NS = 50_000_000
IMAGE_LATENCY_NS, IMU_LATENCY_NS, GT_LATENCY_NS = 4_000_000, 1_000_000, 2_000_000


# ---------------------------------------------------------------- the source: a piece of the clip
def _csv_rows(path: Path) -> list[list[str]]:
    return [line.strip().split(",") for line in path.read_text().splitlines() if line and not line.startswith("#")]


@pytest.fixture(scope="module")
def source(euroc_clip_dir, tmp_path_factory) -> Path:
    """A EuRoC folder holding 40 images of the clip and its IMU / ground-truth rows over their span."""
    src, root = euroc_clip_dir / "mav0", tmp_path_factory.mktemp("source")
    dst = root / "mav0"
    images = _csv_rows(src / "cam0" / "data.csv")[FIRST_FRAME:FIRST_FRAME + N_FRAMES]
    t0, t1 = int(images[0][0]), int(images[-1][0])
    (dst / "cam0" / "data").mkdir(parents=True)
    for name in ("cam0", "imu0", "state_groundtruth_estimate0"):
        (dst / name).mkdir(exist_ok=True)
        shutil.copy(src / name / "sensor.yaml", dst / name / "sensor.yaml")
    for _, name in images:
        (dst / "cam0" / "data" / name).symlink_to(src / "cam0" / "data" / name)
    _write_rows(dst / "cam0" / "data.csv", images)
    imu = [r for r in _csv_rows(src / "imu0" / "data.csv") if t0 - IMU_MARGIN_NS <= int(r[0]) <= t1 + IMU_MARGIN_NS]
    _write_rows(dst / "imu0" / "data.csv", imu)
    gt = _csv_rows(src / "state_groundtruth_estimate0" / "data.csv")
    t_gt = np.array([int(r[0]) for r in gt])
    lo, hi = np.searchsorted(t_gt, t0, side="right") - 1, np.searchsorted(t_gt, t1, side="left")
    _write_rows(dst / "state_groundtruth_estimate0" / "data.csv", gt[lo:hi + 1])
    return root


def _write_rows(path: Path, rows) -> None:
    path.write_text("#header\n" + "".join(",".join(r) + "\n" for r in rows))


# ---------------------------------------------------------------- writing bags with rosbags
class BagWriter:
    """Messages of one ROS version, written in receive-time order (as a recorder does)."""

    def __init__(self, path: Path, ros: int, storage: str = "sqlite3"):
        self.ros, self.path = ros, path
        self.ts = get_typestore(Stores.ROS1_NOETIC if ros == 1 else Stores.ROS2_HUMBLE)
        self.T = self.ts.types
        self.writer = Writer1(path) if ros == 1 else Writer2(
            path, version=9, storage_plugin=StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3)
        self.topics: dict[str, str] = {}
        self.messages: list[tuple[int, int, str, object]] = []

    def header(self, t_ns: int, frame: str = ""):
        stamp = self.T["builtin_interfaces/msg/Time"](sec=int(t_ns) // 10**9, nanosec=int(t_ns) % 10**9)
        extra = {"seq": 0} if self.ros == 1 else {}
        return self.T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame, **extra)

    def add(self, topic: str, msgtype: str, receive_ns: int, msg) -> None:
        self.topics.setdefault(topic, msgtype)
        self.messages.append((int(receive_ns), len(self.messages), topic, msg))

    def declare(self, topic: str, msgtype: str) -> None:
        self.topics.setdefault(topic, msgtype)

    def write(self) -> Path:
        serialize = self.ts.serialize_ros1 if self.ros == 1 else self.ts.serialize_cdr
        with self.writer as w:
            conns = {topic: w.add_connection(topic, msgtype, typestore=self.ts)
                     for topic, msgtype in self.topics.items()}
            for receive_ns, _, topic, msg in sorted(self.messages, key=lambda m: m[:2]):
                w.write(conns[topic], receive_ns, serialize(msg, self.topics[topic]))
        return self.path

    # message builders
    def vector(self, v, kind="geometry_msgs/msg/Vector3"):
        return self.T[kind](x=float(v[0]), y=float(v[1]), z=float(v[2]))

    def quaternion(self, q_xyzw):
        return self.T["geometry_msgs/msg/Quaternion"](x=q_xyzw[0], y=q_xyzw[1], z=q_xyzw[2], w=q_xyzw[3])

    def image(self, t_ns, pixels: np.ndarray, encoding: str, frame="cam0"):
        channels = 1 if pixels.ndim == 2 else pixels.shape[2]
        bytes_per = pixels.dtype.itemsize * channels
        return self.T["sensor_msgs/msg/Image"](
            header=self.header(t_ns, frame), height=pixels.shape[0], width=pixels.shape[1], encoding=encoding,
            is_bigendian=0, step=pixels.shape[1] * bytes_per,
            data=np.ascontiguousarray(pixels).reshape(-1).view(np.uint8))

    def compressed(self, t_ns, pixels, ext=".png", frame="cam0"):
        ok, data = cv2.imencode(ext, pixels)
        return self.T["sensor_msgs/msg/CompressedImage"](header=self.header(t_ns, frame), format=ext[1:],
                                                        data=data.reshape(-1))

    def imu(self, t_ns, gyro, accel, frame="imu4"):
        cov = np.zeros(9)
        unknown = np.r_[-1.0, np.zeros(8)]
        return self.T["sensor_msgs/msg/Imu"](
            header=self.header(t_ns, frame), orientation=self.quaternion([0.0, 0.0, 0.0, 1.0]),
            orientation_covariance=unknown, angular_velocity=self.vector(gyro), angular_velocity_covariance=cov,
            linear_acceleration=self.vector(accel), linear_acceleration_covariance=cov)

    def camera_info(self, t_ns, width, height, K, D, P, model="plumb_bob", frame="cam0"):
        lower = self.ros == 2
        roi = self.T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        arrays = {"d": np.asarray(D, float), "k": np.asarray(K, float).reshape(-1), "r": np.eye(3).reshape(-1),
                  "p": np.asarray(P, float).reshape(-1)}
        return self.T["sensor_msgs/msg/CameraInfo"](
            header=self.header(t_ns, frame), height=height, width=width, distortion_model=model, binning_x=0,
            binning_y=0, roi=roi, **{(k if lower else k.upper()): v for k, v in arrays.items()})

    def transform(self, t_ns, parent, child, T):
        return self.T["geometry_msgs/msg/TransformStamped"](
            header=self.header(t_ns, parent), child_frame_id=child, transform=self.T["geometry_msgs/msg/Transform"](
                translation=self.vector(T[:3, 3]), rotation=self.quaternion(matrix_to_quat_xyzw(T[:3, :3]))))

    def quaternion_wxyz(self, q_wxyz):
        return self.quaternion([q_wxyz[1], q_wxyz[2], q_wxyz[3], q_wxyz[0]])

    def pose(self, p, q_wxyz):
        return self.T["geometry_msgs/msg/Pose"](position=self.vector(p, "geometry_msgs/msg/Point"),
                                                orientation=self.quaternion_wxyz(q_wxyz))

    def gt(self, msgtype, t_ns, p, q_wxyz, frame="world"):
        header = self.header(t_ns, frame)
        if msgtype == "geometry_msgs/msg/TransformStamped":
            transform = self.T["geometry_msgs/msg/Transform"](translation=self.vector(p),
                                                              rotation=self.quaternion_wxyz(q_wxyz))
            return self.T[msgtype](header=header, child_frame_id="body", transform=transform)
        if msgtype == "geometry_msgs/msg/PoseStamped":
            return self.T[msgtype](header=header, pose=self.pose(p, q_wxyz))
        twist = self.T["geometry_msgs/msg/TwistWithCovariance"](
            twist=self.T["geometry_msgs/msg/Twist"](linear=self.vector([0, 0, 0]), angular=self.vector([0, 0, 0])),
            covariance=np.zeros(36))
        return self.T[msgtype](header=header, child_frame_id="body", twist=twist, pose=self.T[
            "geometry_msgs/msg/PoseWithCovariance"](pose=self.pose(p, q_wxyz), covariance=np.zeros(36)))


def _clip_calibration(mav0: Path):
    cam = load_yaml_mapping(mav0 / "cam0" / "sensor.yaml")
    fx, fy, cx, cy = cam["intrinsics"]
    K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]
    P = [[fx, 0, cx, 0], [0, fy, cy, 0], [0, 0, 1, 0]]
    T_imu_cam = np.array(cam["T_BS"]["data"], dtype=float).reshape(4, 4)
    return cam, K, list(cam["distortion_coefficients"]) + [0.0], P, T_imu_cam


VARIANTS = {
    # ROS 1: raw mono8, TransformStamped ground truth (as EuRoC's own bags), extrinsic from --T-cam-imu
    "ros1": dict(ros=1, storage=None, image="mono8", gt="geometry_msgs/msg/TransformStamped", tf_static=False,
                 image_topic="/cam0/image_raw", time_source="header"),
    # ROS 2 sqlite3: PNG CompressedImage (camera info found next to it), PoseStamped, extrinsic from /tf_static
    "ros2": dict(ros=2, storage="sqlite3", image="png", gt="geometry_msgs/msg/PoseStamped", tf_static=True,
                 image_topic="/cam0/image_raw/compressed", time_source="header"),
    # ROS 2 MCAP: rgb8 (grey in three equal channels), Odometry, the bag's receive times
    "ros2-mcap": dict(ros=2, storage="mcap", image="rgb8", gt="nav_msgs/msg/Odometry", tf_static=True,
                      image_topic="/cam0/image_raw", time_source="receive"),
}


def write_bag(source: Path, path: Path, variant: dict) -> Path:
    mav0 = source / "mav0"
    w = BagWriter(path, variant["ros"], variant["storage"] or "sqlite3")
    cam, K, D, P, T_imu_cam = _clip_calibration(mav0)
    for t, name in _csv_rows(mav0 / "cam0" / "data.csv"):
        t = int(t)
        grey = cv2.imread(str(mav0 / "cam0" / "data" / name), cv2.IMREAD_GRAYSCALE)
        if variant["image"] == "png":
            msg, msgtype = w.compressed(t, grey), "sensor_msgs/msg/CompressedImage"
        elif variant["image"] == "rgb8":
            msg, msgtype = w.image(t, np.repeat(grey[:, :, None], 3, axis=2), "rgb8"), "sensor_msgs/msg/Image"
        else:
            msg, msgtype = w.image(t, grey, "mono8"), "sensor_msgs/msg/Image"
        w.add(variant["image_topic"], msgtype, t + IMAGE_LATENCY_NS, msg)
        w.add("/cam0/camera_info", "sensor_msgs/msg/CameraInfo", t + IMAGE_LATENCY_NS,
              w.camera_info(t, cam["resolution"][0], cam["resolution"][1], K, D, P))
    for row in _csv_rows(mav0 / "imu0" / "data.csv"):
        t, values = int(row[0]), [float(v) for v in row[1:]]
        w.add("/imu0", "sensor_msgs/msg/Imu", t + IMU_LATENCY_NS, w.imu(t, values[:3], values[3:]))
    for row in _csv_rows(mav0 / "state_groundtruth_estimate0" / "data.csv"):
        t, values = int(row[0]), [float(v) for v in row[1:8]]
        w.add("/vicon/firefly_sbx", variant["gt"], t + GT_LATENCY_NS, w.gt(variant["gt"], t, values[:3], values[3:]))
    if variant["tf_static"]:  # imu4 and cam0 both hang off base_link
        T_base_imu = np.eye(4)
        T_base_imu[:3, :3] = cv2.Rodrigues(np.array([0.1, -0.2, 0.3]))[0]
        T_base_imu[:3, 3] = [0.05, -0.02, 0.1]
        t0 = int(_csv_rows(mav0 / "imu0" / "data.csv")[0][0])
        tf = w.T["tf2_msgs/msg/TFMessage"](transforms=[w.transform(t0, "base_link", "imu4", T_base_imu),
                                                       w.transform(t0, "/base_link", "cam0", T_base_imu @ T_imu_cam)])
        w.add("/tf_static", "tf2_msgs/msg/TFMessage", t0, tf)
    return w.write()


@pytest.fixture(scope="module")
def convert_variant(source, tmp_path_factory):
    """Converts the bag of a variant once per module: name -> (variant, OUT)."""
    done = {}

    def convert(name: str):
        if name not in done:
            variant = VARIANTS[name]
            root = tmp_path_factory.mktemp(name)
            bag = write_bag(source, root / ("clip.bag" if variant["ros"] == 1 else "clip"), variant)
            out = root / "euroc"
            args = ["convert-bag", str(bag), "--image-topic", variant["image_topic"], "--imu-topic", "/imu0",
                    "--gt-topic", "/vicon/firefly_sbx", "--out", str(out), "--time-source", variant["time_source"],
                    "--imu-noise", str(source / "mav0" / "imu0" / "sensor.yaml"), "--no-progress"]
            if not variant["tf_static"]:
                args += ["--T-cam-imu", str(source / "mav0" / "cam0" / "sensor.yaml")]
            assert main(args) == 0
            done[name] = variant, out
        return done[name]
    return convert


@pytest.fixture(params=list(VARIANTS))
def converted(request, convert_variant):
    return convert_variant(request.param)


def _shift(variant, latency_ns: int) -> int:
    return latency_ns if variant["time_source"] == "receive" else 0


# ---------------------------------------------------------------- read back identical
def test_images_are_pixel_identical_and_named_by_time(converted, source):
    variant, out = converted
    src_rows = _csv_rows(source / "mav0" / "cam0" / "data.csv")
    out_rows = _csv_rows(out / "mav0" / "cam0" / "data.csv")
    shift = _shift(variant, IMAGE_LATENCY_NS)
    assert [int(t) for t, _ in out_rows] == [int(t) + shift for t, _ in src_rows]
    for (t, name), (t_src, name_src) in zip(out_rows, src_rows):
        assert name == f"{t}.png"
        got = cv2.imread(str(out / "mav0" / "cam0" / "data" / name), cv2.IMREAD_UNCHANGED)
        want = cv2.imread(str(source / "mav0" / "cam0" / "data" / name_src), cv2.IMREAD_UNCHANGED)
        assert got.dtype == np.uint8 and got.shape == want.shape
        np.testing.assert_array_equal(got, want)
    assert len(list((out / "mav0" / "cam0" / "data").iterdir())) == N_FRAMES


def test_imu_rows_are_exactly_equal(converted, source):
    variant, out = converted
    src = _csv_rows(source / "mav0" / "imu0" / "data.csv")
    got = _csv_rows(out / "mav0" / "imu0" / "data.csv")
    assert [int(r[0]) for r in got] == [int(r[0]) + _shift(variant, IMU_LATENCY_NS) for r in src]
    assert [[float(v) for v in r[1:]] for r in got] == [[float(v) for v in r[1:]] for r in src]


def test_ground_truth_is_equal(converted, source):
    variant, out = converted
    src = _csv_rows(source / "mav0" / "state_groundtruth_estimate0" / "data.csv")
    got = _csv_rows(out / "mav0" / "state_groundtruth_estimate0" / "data.csv")
    assert [int(r[0]) for r in got] == [int(r[0]) + _shift(variant, GT_LATENCY_NS) for r in src]
    assert len(got[0]) == 8  # t, p, q_wxyz: a bag holds no IMU biases
    np.testing.assert_array_equal(np.array([r[1:] for r in got], float), np.array([r[1:8] for r in src], float))


def test_sensor_yaml_has_the_clip_calibration(converted, source):
    variant, out = converted
    src = load_yaml_mapping(source / "mav0" / "cam0" / "sensor.yaml")
    got = load_yaml_mapping(out / "mav0" / "cam0" / "sensor.yaml")
    assert got["intrinsics"] == src["intrinsics"]
    assert got["resolution"] == src["resolution"]
    assert got["distortion_model"] == src["distortion_model"] == "radial-tangential"
    assert got["distortion_coefficients"] == src["distortion_coefficients"]
    assert got["rate_hz"] == pytest.approx(20.0, abs=0.01)
    # through --T-cam-imu (inverted twice) or /tf_static (quaternions): equal to rounding
    np.testing.assert_allclose(got["T_BS"]["data"], src["T_BS"]["data"], rtol=0, atol=1e-12)
    imu = load_yaml_mapping(out / "mav0" / "imu0" / "sensor.yaml")
    assert imu["T_BS"]["data"] == np.eye(4).reshape(-1).tolist()
    src_imu = load_yaml_mapping(source / "mav0" / "imu0" / "sensor.yaml")
    assert {k: imu.get(k) for k in IMU_NOISE_KEYS} == {k: src_imu[k] for k in IMU_NOISE_KEYS}


@pytest.mark.parametrize("name", [n for n, v in VARIANTS.items() if v["time_source"] == "header"])
def test_load_euroc_reads_the_same_sequence(name, convert_variant, source):
    variant, out = convert_variant(name)
    a, b = load_euroc(source), load_euroc(out)
    np.testing.assert_array_equal(b.cam_t_s, a.cam_t_s)
    np.testing.assert_array_equal(b.imu.t_s, a.imu.t_s)
    np.testing.assert_array_equal(b.imu.gyro_rad_s, a.imu.gyro_rad_s)
    np.testing.assert_array_equal(b.imu.accel_m_s2, a.imu.accel_m_s2)
    np.testing.assert_allclose(b.calib.T_cam_imu, a.calib.T_cam_imu, rtol=0, atol=1e-12)
    np.testing.assert_allclose(b.gt.poses, a.gt.poses, rtol=0, atol=1e-12)
    assert b.calib.camera == a.calib.camera
    assert b.imu_noise == a.imu_noise
    np.testing.assert_array_equal(b.images.read(7), a.images.read(7))


def test_run_imu_on_the_conversion_gives_the_source_trajectory(source, convert_variant, tmp_path):
    """Against the source with its ground truth cut to what a bag holds (poses): `run --init gt` starts from the
    ground truth's velocity and IMU biases where the file has them."""
    _, out = convert_variant("ros1")
    poses_only = tmp_path / "poses_only"
    shutil.copytree(source, poses_only, symlinks=True)
    gt = poses_only / "mav0" / "state_groundtruth_estimate0" / "data.csv"
    _write_rows(gt, [r[:8] for r in _csv_rows(gt)])
    for data, name in ((poses_only, "src"), (out, "bag")):
        assert main(["run", "--data", str(data), "--mode", "imu", "--out", str(tmp_path / name), "--no-progress"]) == 0
    a, b = (np.loadtxt(tmp_path / name / "trajectory.tum") for name in ("src", "bag"))
    assert a.shape == (N_FRAMES, 8)
    np.testing.assert_allclose(b, a, rtol=0, atol=1e-9)


# ---------------------------------------------------------------- small bags made up here: behaviour and errors
T0_NS = 1_700_000_000_000_000_000


def tiny_bag(path: Path, ros: int = 2, *, encoding: str = "mono8", n_images: int = 4, camera_info: bool = True,
             imu_messages: int = 31, imu_times=None, stamp_zero: bool = False, sizes=None, gt_from: int = 0,
             distortion=((0.1, 0.01, 0, 0, 0), "plumb_bob")) -> Path:
    """A few 8x6 images at 20 Hz, a 200 Hz IMU over them (or at imu_times, ns after T0), ground truth at image times
    from image gt_from on; camera info with distortion (coefficients, ROS model)."""
    w = BagWriter(path, ros)
    rng = np.random.default_rng(0)
    for k in range(n_images):
        t = T0_NS + k * 50_000_000
        height, width = sizes[k] if sizes else (6, 8)
        if encoding == "32FC1":
            pixels = rng.random((height, width), dtype=np.float32)
        else:
            pixels = rng.integers(0, 255, (height, width), dtype=np.uint8)
        w.add("/cam/image_raw", "sensor_msgs/msg/Image", t, w.image(0 if stamp_zero else t, pixels, encoding))
        if camera_info:
            w.add("/cam/camera_info", "sensor_msgs/msg/CameraInfo", t, w.camera_info(
                t, 8, 6, [[5.0, 0, 4.0], [0, 5.0, 3.0], [0, 0, 1]], distortion[0],
                [[4.0, 0, 4.5, 0], [0, 4.0, 3.5, 0], [0, 0, 1, 0]], model=distortion[1]))
        if k >= gt_from:
            w.add("/gt", "geometry_msgs/msg/PoseStamped", t, w.gt("geometry_msgs/msg/PoseStamped", t, [k, 0, 0],
                                                                   [1.0, 0, 0, 0]))
    w.declare("/imu", "sensor_msgs/msg/Imu")
    times = imu_times if imu_times is not None else [k * 5_000_000 for k in range(imu_messages)]
    for k, dt in enumerate(times):
        w.add("/imu", "sensor_msgs/msg/Imu", T0_NS + k * 5_000_000,
              w.imu(T0_NS + dt, [0.01 * k, 0.0, 0.0], [0.0, 0.0, 9.81 + 0.01 * k]))
    return w.write()


def _cli(tmp_path, bag, *extra, out=None):
    out = out or tmp_path / "out"
    bags = [str(b) for b in bag] if isinstance(bag, list) else [str(bag)]
    return main(["convert-bag", *bags, "--image-topic", "/cam/image_raw", "--imu-topic", "/imu", "--out", str(out),
                 "--no-progress", *extra]), out


def _one_line_error(capsys, *words):
    err = capsys.readouterr().err.strip().splitlines()
    errors = [line for line in err if "error:" in line]
    assert len(errors) == 1 and errors[0].startswith("hybrid-vio convert-bag: error:"), err
    for word in words:
        assert word in errors[0], (word, errors[0])


@pytest.mark.parametrize("case, extra, words", [
    ("missing topic", ["--gt-topic", "/nope"], ["'/nope' is not in the bag", "/cam/image_raw (sensor_msgs/msg/Image)"]),
    ("wrong type", ["--gt-topic", "/imu"], ["'/imu' has type sensor_msgs/msg/Imu", "geometry_msgs/msg/PoseStamped"]),
    ("wrong info type", ["--camera-info-topic", "/gt"], ["'/gt' has type", "sensor_msgs/msg/CameraInfo"]),
])
def test_topic_errors_write_nothing(tmp_path, capsys, case, extra, words):
    bag = tiny_bag(tmp_path / "bag")
    rc, out = _cli(tmp_path, bag, *extra)
    assert rc == 2
    _one_line_error(capsys, *words)
    assert not out.exists()


def test_empty_topic_is_refused(tmp_path, capsys):
    rc, out = _cli(tmp_path, tiny_bag(tmp_path / "tiny.bag", ros=1, imu_messages=0))
    assert rc == 2
    _one_line_error(capsys, "IMU topic '/imu' holds no messages")
    assert not out.exists()


def test_unknown_encoding_is_refused_before_writing(tmp_path, capsys):
    rc, out = _cli(tmp_path, tiny_bag(tmp_path / "bag", encoding="32FC1"))
    assert rc == 2
    _one_line_error(capsys, "message 0", "'32FC1' is not supported", "mono16")
    assert not out.exists()


def test_failure_after_the_first_image_leaves_no_partial_output(tmp_path, capsys):
    bag = tiny_bag(tmp_path / "bag", sizes=[(6, 8), (6, 8), (4, 8), (6, 8)], camera_info=False)
    rc, out = _cli(tmp_path, bag, "--intrinsics", "5", "5", "4", "3")
    assert rc == 2
    _one_line_error(capsys, "message 2 is 8x4, the first was 8x6")
    assert not out.exists()  # the half-written stage is gone, and the folder this conversion made


def test_missing_camera_info_needs_intrinsics(tmp_path, capsys):
    bag = tiny_bag(tmp_path / "bag", camera_info=False)
    rc, out = _cli(tmp_path, bag)
    assert rc == 2
    _one_line_error(capsys, "no camera info for '/cam/image_raw'", "--intrinsics")
    assert not out.exists()
    rc, out = _cli(tmp_path, bag, "--intrinsics", "5", "6", "4", "3", "--distortion", "0.1", "0.01", "0", "0")
    assert rc == 0
    cam = load_yaml_mapping(out / "mav0" / "cam0" / "sensor.yaml")
    assert cam["intrinsics"] == [5.0, 6.0, 4.0, 3.0] and cam["resolution"] == [8, 6]
    assert cam["distortion_model"] == "radial-tangential" and cam["distortion_coefficients"] == [0.1, 0.01, 0.0, 0.0]



@pytest.mark.parametrize("D, ros_model, model", [((0.1, 0.01, 0, 0, 0), "plumb_bob", "radial-tangential"),
                                                  ((0.1, 0.01, -0.002, 0.0003), "equidistant", "equidistant")])
def test_the_loader_reads_the_distortion_model_the_conversion_wrote(tmp_path, D, ros_model, model):
    rc, out = _cli(tmp_path, tiny_bag(tmp_path / "bag", distortion=(D, ros_model)), "--gt-topic", "/gt")
    assert rc == 0
    camera = load_euroc(out, with_images=False).calib.camera
    assert camera.distortion_model == model and camera.distortion == tuple(D[:4])


def test_distortion_of_another_length_than_radial_tangential_is_refused(tmp_path, capsys):
    rc, out = _cli(tmp_path, tiny_bag(tmp_path / "bag", camera_info=False), "--intrinsics", "5", "6", "4", "3",
                   "--distortion", "0.1", "0.01", "0")
    assert rc == 2
    _one_line_error(capsys, "--distortion (k1 k2 p1 p2 [k3]): distortion model 'radial-tangential' takes 4 or 5 "
                            "coefficients, got 3")
    assert not out.exists()


def test_intrinsics_that_cannot_be_a_camera_are_refused(tmp_path, capsys):
    bag = tiny_bag(tmp_path / "bag", camera_info=False)
    for bad in (("0", "-5", "4", "3"), ("5", "6", "nan", "3")):
        rc, out = _cli(tmp_path, bag, "--intrinsics", *bad)
        assert rc == 2
        _one_line_error(capsys, "intrinsics from --intrinsics must be finite with focal lengths > 0")
        assert not out.exists()


def test_output_folder_is_refused_unless_overwrite(tmp_path, capsys):
    bag = tiny_bag(tmp_path / "bag")
    out = tmp_path / "out"
    (out / "mav0").mkdir(parents=True)
    (out / "mav0" / "old.txt").write_text("old")
    (out / "notes.txt").write_text("mine")
    rc, _ = _cli(tmp_path, bag, out=out)
    assert rc == 2
    _one_line_error(capsys, "not empty", "--overwrite")
    assert (out / "mav0" / "old.txt").is_file()
    rc, _ = _cli(tmp_path, bag, "--overwrite", out=out)
    assert rc == 0
    assert not (out / "mav0" / "old.txt").exists() and (out / "notes.txt").read_text() == "mine"
    assert sorted(p.name for p in out.iterdir()) == ["mav0", "notes.txt"]  # no stage or old copy left
    assert len(load_euroc(out).cam_t_s) == 4


def test_errors_in_the_imu_topic_name_the_bag(tmp_path, capsys):
    bag = tiny_bag(tmp_path / "bag", imu_messages=1)
    rc, out = _cli(tmp_path, bag)
    assert rc == 2
    _one_line_error(capsys, f"{bag}: IMU topic '/imu': fewer than 2 samples with distinct times")
    assert not out.exists()


def test_unset_header_stamps_need_receive_time(tmp_path, capsys):
    bag = tiny_bag(tmp_path / "bag", stamp_zero=True)
    rc, out = _cli(tmp_path, bag)
    assert rc == 2
    _one_line_error(capsys, f"{bag}: topic '/cam/image_raw' message 0: header stamp is 0", "--time-source receive")
    rc, out = _cli(tmp_path, bag, "--time-source", "receive")
    assert rc == 0
    assert load_euroc(out).cam_t_s[0] == T0_NS * 1e-9


def test_missing_rosbags_says_how_to_install(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "rosbags.highlevel", None)  # import fails as if not installed
    rc, out = _cli(tmp_path, tmp_path / "x.bag")
    assert rc == 2
    _one_line_error(capsys, "rosbags", "pip install rosbags", "pip install -e '.[bags]'")


def test_not_a_bag(tmp_path, capsys):
    (tmp_path / "folder").mkdir()
    assert _cli(tmp_path, tmp_path / "folder")[0] == 2
    _one_line_error(capsys, "not a ROS 2 bag folder (no metadata.yaml)")
    assert _cli(tmp_path, tmp_path / "none.bag")[0] == 2
    _one_line_error(capsys, "bag not found")


def test_truncated_bag_is_bad_input(tmp_path, capsys):
    bag = tiny_bag(tmp_path / "whole.bag", ros=1)
    cut = tmp_path / "cut.bag"
    cut.write_bytes(bag.read_bytes()[: bag.stat().st_size // 2])  # a recording killed half-way, never indexed
    rc, out = _cli(tmp_path, cut)
    assert rc == 2
    _one_line_error(capsys, "cut.bag: cannot open the bag")
    assert not out.exists()


def test_split_ros1_recording_and_ros2_without_definitions(tmp_path):
    """Several .bag files of one recording read as one; a ROS 2 bag without message definitions (Humble and
    before record none) is read with the standard types."""
    whole = tiny_bag(tmp_path / "whole.bag", ros=1)
    rc, reference = _cli(tmp_path, whole, "--gt-topic", "/gt", out=tmp_path / "ref")
    assert rc == 0
    parts = []
    for k, keep in enumerate((lambda t: t < T0_NS + 70_000_000, lambda t: t >= T0_NS + 70_000_000)):
        w = BagWriter(tmp_path / f"part{k}.bag", 1)
        with AnyReader([whole]) as reader:
            for conn, t, raw in reader.messages():
                w.topics.setdefault(conn.topic, conn.msgtype)
                if keep(t):
                    w.messages.append((t, len(w.messages), conn.topic, reader.deserialize(raw, conn.msgtype)))
        parts.append(w.write())
    rc, split = _cli(tmp_path, parts, "--gt-topic", "/gt", out=tmp_path / "split")
    assert rc == 0
    ros2 = tiny_bag(tmp_path / "ros2", ros=2)
    db = sqlite3.connect(next(ros2.glob("*.db3")))
    db.execute("DELETE FROM message_definitions")
    db.commit()
    db.close()
    rc, plain = _cli(tmp_path, ros2, "--gt-topic", "/gt", out=tmp_path / "plain")
    assert rc == 0
    for other in (split, plain):
        for name in ("cam0/data.csv", "imu0/data.csv", "state_groundtruth_estimate0/data.csv"):
            assert (other / "mav0" / name).read_text() == (reference / "mav0" / name).read_text()


def test_imu_out_of_order_and_repeated_stamps_are_sorted_and_reported(tmp_path, capsys):
    times = [0, 5, 15, 10, 20, 20, 25, 30, 35, 40, 45, 50, 55, 60, 65, 70, 75, 80, 85, 90, 95, 100, 105, 110, 115,
             120, 125, 130, 135, 140, 145, 150, 155, 160]
    bag = tiny_bag(tmp_path / "bag", imu_times=[t * 1_000_000 for t in times])
    rc, out = _cli(tmp_path, bag)
    assert rc == 0
    err = capsys.readouterr().err
    assert "'/imu': 1 messages out of time order in the bag (sorted)" in err
    assert "'/imu': 1 messages repeat an earlier time stamp (dropped)" in err
    rows = _csv_rows(out / "mav0" / "imu0" / "data.csv")
    t = [int(r[0]) - T0_NS for r in rows]
    assert t == sorted(set(times_ns := [x * 1_000_000 for x in times])) and len(t) == len(times_ns) - 1
    # the first message of a repeated time is kept: message 4, not message 5
    assert float(rows[t.index(20_000_000)][6]) == 9.81 + 0.01 * 4


def test_clip_to_gt(tmp_path, capsys, caplog):
    """Images outside the ground truth: written and left out by load_euroc with a warning (as the official EuRoC
    ground truth, which starts about a second after cam0), or not written with --clip-to-gt."""
    bag = tiny_bag(tmp_path / "bag", gt_from=1)
    rc, out = _cli(tmp_path, bag, "--gt-topic", "/gt")
    assert rc == 0
    assert "1 of 4 images lie outside the ground truth of '/gt', which load_euroc leaves out" in capsys.readouterr().err
    assert len(list((out / "mav0" / "cam0" / "data").iterdir())) == 4
    with caplog.at_level("WARNING"):
        seq = load_euroc(out)
    assert len(seq.cam_t_s) == 3 and seq.cam_t_s[0] == (T0_NS + 50_000_000) * 1e-9
    assert "1 of 4 images lie outside the ground truth's time span" in caplog.text and "(1 before it, 0 after it)" \
        in caplog.text
    assert len(seq.images) == 3 and seq.images.paths[0].name == f"{T0_NS + 50_000_000}.png"
    rc, out = _cli(tmp_path, bag, "--gt-topic", "/gt", "--clip-to-gt", "--overwrite")
    assert rc == 0
    seq = load_euroc(out)
    assert len(seq.cam_t_s) == 3 and seq.cam_t_s[0] == (T0_NS + 50_000_000) * 1e-9


def test_identity_extrinsic_is_announced(tmp_path, capsys):
    rc, out = _cli(tmp_path, tiny_bag(tmp_path / "bag"))
    assert rc == 0
    captured = capsys.readouterr()
    assert "warning: camera-IMU extrinsic unknown (the bag has no /tf_static): cam0 T_BS is the identity" \
        in captured.err
    assert "cam0 T_BS: identity" in captured.out
    assert load_yaml_mapping(out / "mav0" / "cam0" / "sensor.yaml")["T_BS"]["data"] == np.eye(4).ravel().tolist()


def test_summary_names_every_topic(tmp_path, capsys):
    rc, _ = _cli(tmp_path, tiny_bag(tmp_path / "bag"), "--gt-topic", "/gt")
    assert rc == 0
    out = capsys.readouterr().out
    assert "(ROS 2): 43 messages" in out  # 4 images, 31 IMU, 4 poses, 4 camera infos
    assert "/cam/image_raw: 4 read, 4 written, 20.0 Hz" in out and "/imu: 31 read, 31 written, 200.0 Hz" in out
    assert "/gt: 4 read, 4 written" in out and "/cam/camera_info: 4 read, 1 written" in out


# ---------------------------------------------------------------- conversions, one by one
def _image(pixels: np.ndarray, encoding: str, bigendian: bool = False, pad: int = 0):
    h, w = pixels.shape[:2]
    raw = np.ascontiguousarray(pixels).reshape(h, -1).view(np.uint8) if pixels.dtype != np.uint8 else \
        np.ascontiguousarray(pixels).reshape(h, -1)
    if pad:
        raw = np.concatenate([raw, np.full((h, pad), 77, np.uint8)], axis=1)
    return SimpleNamespace(height=h, width=w, step=raw.shape[1], encoding=encoding, is_bigendian=int(bigendian),
                           data=raw.reshape(-1))


def test_mono8_with_row_padding():
    pixels = np.arange(48, dtype=np.uint8).reshape(6, 8)
    np.testing.assert_array_equal(rosbag.image_to_grey(_image(pixels, "mono8", pad=3)), pixels)


@pytest.mark.parametrize("bigendian", [False, True])
def test_mono16_scaled_by_bit_depth(bigendian):
    values = np.array([[0, 15, 16, 4095], [2048, 1000, 17, 4094]], dtype=np.uint16)
    stored = values.astype(">u2" if bigendian else "<u2")
    grey = rosbag.image_to_grey(_image(stored, "mono16", bigendian), mono16_bits=12)
    np.testing.assert_array_equal(grey, values >> 4)
    full = rosbag.image_to_grey(_image(stored, "16UC1", bigendian))
    np.testing.assert_array_equal(full, values >> 8)


def test_colour_orders():
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, (5, 7, 3), dtype=np.uint8)
    bgr = rgb[:, :, ::-1]
    expected = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    for pixels, encoding in ((rgb, "rgb8"), (bgr, "bgr8"), (np.dstack([rgb, rng.integers(0, 256, (5, 7))])
                                                          .astype(np.uint8), "rgba8")):
        np.testing.assert_array_equal(rosbag.image_to_grey(_image(pixels, encoding)), expected)
    # a grey picture in three equal channels comes back exactly
    grey = rng.integers(0, 256, (5, 7), dtype=np.uint8)
    np.testing.assert_array_equal(rosbag.image_to_grey(_image(np.dstack([grey] * 3), "rgb8")), grey)


@pytest.mark.parametrize("pattern", ["rggb", "bggr", "gbrg", "grbg"])
def test_bayer_patterns(pattern):
    """A flat colour, mosaicked by hand in the ROS pattern (first row's first two, second row's first two pixels),
    demosaics to the luma of that colour; a mix-up of patterns would swap red, green or blue."""
    colour = {"r": 200, "g": 50, "b": 120}
    tile = np.array([[colour[pattern[0]], colour[pattern[1]]], [colour[pattern[2]], colour[pattern[3]]]], np.uint8)
    mosaic = np.tile(tile, (8, 8))
    grey = rosbag.image_to_grey(_image(mosaic, f"bayer_{pattern}8"))
    luma = 0.299 * colour["r"] + 0.587 * colour["g"] + 0.114 * colour["b"]
    assert np.abs(grey[2:-2, 2:-2].astype(float) - luma).max() <= 1.0


def test_yuv422_keeps_the_luma_plane():
    rng = np.random.default_rng(2)
    y = rng.integers(0, 256, (4, 6), dtype=np.uint8)
    uv = rng.integers(0, 256, (4, 6), dtype=np.uint8)
    uyvy = np.stack([uv, y], axis=2).reshape(4, 12)  # U Y V Y ...: the luma is every second byte
    yuy2 = np.stack([y, uv], axis=2).reshape(4, 12)
    msg = _image(uyvy, "yuv422")
    msg.width = 6
    np.testing.assert_array_equal(rosbag.image_to_grey(msg), y)
    msg = _image(yuy2, "yuv422_yuy2")
    msg.width = 6
    np.testing.assert_array_equal(rosbag.image_to_grey(msg), y)


def test_short_image_data_is_refused():
    msg = _image(np.zeros((6, 8), np.uint8), "mono8")
    msg.data = msg.data[:-1]
    with pytest.raises(HybridVioError, match="image data holds 47 bytes, step x height is 48"):
        rosbag.image_to_grey(msg)


def test_compressed_jpeg_decodes_to_grey():
    grey = np.tile(np.linspace(0, 255, 32).astype(np.uint8), (16, 1))
    ok, data = cv2.imencode(".jpg", np.dstack([grey] * 3), [cv2.IMWRITE_JPEG_QUALITY, 100])
    out = rosbag.compressed_to_grey(SimpleNamespace(format="bgr8; jpeg compressed bgr8", data=data.reshape(-1)))
    assert out.shape == grey.shape and np.abs(out.astype(int) - grey).max() <= 3


def _info(D, model="plumb_bob", ros2=True):
    K = [5.0, 0, 4.0, 0, 6.0, 3.0, 0, 0, 1]
    P = [4.0, 0, 4.5, 0, 0, 4.5, 3.5, 0, 0, 0, 1, 0]
    names = ("k", "d", "p") if ros2 else ("K", "D", "P")
    return SimpleNamespace(**dict(zip(names, (np.array(K), np.array(D, float), np.array(P)))), width=8, height=6,
                           distortion_model=model, binning_x=0, binning_y=0,
                           roi=SimpleNamespace(width=0, height=0))


def test_camera_info_models():
    cam = rosbag.camera_from_info(_info([0.1, 0.2, 0.003, 0.004, 0.0], ros2=False), False, "/c")
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (5.0, 6.0, 4.0, 3.0) and (cam.width, cam.height) == (8, 6)
    assert cam.distortion_model == "radial-tangential" and cam.distortion == (0.1, 0.2, 0.003, 0.004)
    assert rosbag.camera_from_info(_info([0.1, 0.2, 0, 0, 0.05]), False, "/c").distortion == (0.1, 0.2, 0, 0, 0.05)
    eq = rosbag.camera_from_info(_info([0.1, 0.2, 0.3, 0.4], "equidistant"), False, "/c")
    assert eq.distortion_model == "equidistant" and len(eq.distortion) == 4
    rect = rosbag.camera_from_info(_info([0.1, 0.2, 0, 0, 0]), True, "/c")
    assert (rect.fx, rect.fy, rect.cx, rect.cy) == (4.0, 4.5, 4.5, 3.5) and rect.distortion_model == "none"
    assert rosbag.camera_from_info(_info([]), False, "/c").distortion_model == "none"
    rational = rosbag.camera_from_info(_info([0.1, 0.2, 0, 0, 0.05, 0.01, 0.02, 0.03], "rational_polynomial"),
                                       False, "/c")
    assert rational.distortion_model == "rational_polynomial" and len(rational.distortion) == 8


@pytest.mark.parametrize("D, model, message", [
    ([0.1, 0.2, 0.3], "kannala_brandt", "camera info '/c': unknown distortion model 'kannala_brandt'"),
    ([0.1, 0.2, 0.3, 0.4, 0.5], "equidistant", "'equidistant' takes 4 coefficients, got 5"),
])
def test_camera_info_distortion_that_the_loader_cannot_read_is_refused(D, model, message):
    with pytest.raises(HybridVioError, match=message):
        rosbag.camera_from_info(_info(D, model), False, "/c")


def test_extrinsic_option_forms(tmp_path):
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.array([0.3, -0.1, 0.2]))[0]
    T[:3, 3] = [0.1, 0.2, -0.3]
    numbers = " ".join(repr(v) for v in T.ravel().tolist())
    np.testing.assert_array_equal(rosbag.parse_T_cam_imu(numbers)[0], T)
    np.testing.assert_array_equal(rosbag.parse_T_cam_imu(numbers.replace(" ", ","))[0], T)
    kalibr = tmp_path / "camchain-imucam.yaml"
    rows = "".join(f"  - [{', '.join(repr(v) for v in row)}]\n" for row in T.tolist())
    kalibr.write_text("cam0:\n  T_cam_imu:\n" + rows)
    np.testing.assert_array_equal(rosbag.parse_T_cam_imu(str(kalibr))[0], T)
    euroc = tmp_path / "sensor.yaml"
    numbers_inverse = ", ".join(repr(v) for v in se3_inverse(T).ravel().tolist())
    euroc.write_text("%YAML:1.0\nT_BS:\n  data: [" + numbers_inverse + "]\n")
    np.testing.assert_allclose(rosbag.parse_T_cam_imu(str(euroc))[0], T, rtol=0, atol=1e-15)
    with pytest.raises(HybridVioError, match="16 numbers"):
        rosbag.parse_T_cam_imu("1 2 3")


def test_the_command_takes_the_extrinsic_as_one_argument_anywhere(tmp_path, monkeypatch):
    """`convert-bag --T-cam-imu`: 16 numbers in one argument (spaces or commas, exponents with a minus too), or a
    YAML file, before or after the bag."""
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.array([0.3, -0.1, 0.2]))[0]
    T[:3, 3] = [0.1, 0.2, -1.2e-05]
    given = []

    def convert_bag(bag, out, topics, options):  # stops there: the options are what is tested
        given.append((bag, options))
        raise HybridVioError("converted")
    monkeypatch.setattr(rosbag, "convert_bag", convert_bag)
    topics = ["--image-topic", "/a", "--imu-topic", "/b", "--out", str(tmp_path / "out"), "--no-progress"]
    numbers = [repr(v) for v in T.ravel().tolist()]
    bag = str(tmp_path / "x.bag")
    assert main(["convert-bag", "--T-cam-imu", " ".join(numbers), bag, *topics]) == 2
    assert main(["convert-bag", bag, *topics, "--T-cam-imu", ",".join(numbers)]) == 2
    yaml_file = tmp_path / "camchain-imucam.yaml"
    yaml_file.write_text("cam0:\n  T_cam_imu: [" + ", ".join(numbers) + "]\n")
    assert main(["convert-bag", "--T-cam-imu", str(yaml_file), bag, *topics]) == 2
    assert len(given) == 3
    for bag_given, options in given:
        assert [str(b) for b in bag_given] == [bag]
        np.testing.assert_array_equal(options.T_cam_imu, T)


def test_static_transforms_chain_and_unlinked_frames():
    def T(angle, t):
        out = np.eye(4)
        out[:3, :3] = cv2.Rodrigues(np.array([0.0, 0.0, angle]))[0]
        out[:3, 3] = t
        return out
    T_base_imu, T_base_mount, T_mount_cam = T(0.1, [1, 0, 0]), T(-0.4, [0, 2, 0]), T(0.7, [0, 0, 3])
    edges = {"imu": ("base", T_base_imu), "mount": ("base", T_base_mount), "cam": ("mount", T_mount_cam),
             "other": ("elsewhere", np.eye(4))}
    expected = se3_inverse(T_base_mount @ T_mount_cam) @ T_base_imu
    np.testing.assert_allclose(rosbag.lookup_static(edges, "cam", "imu"), expected, atol=1e-12)
    assert rosbag.lookup_static(edges, "cam", "other") is None



def _bag_with_one_image(path: Path, image_msg_of, info_size=(8, 6), topic_type="sensor_msgs/msg/Image") -> Path:
    """tiny_bag's IMU and camera info around one image message made by image_msg_of(writer, t_ns)."""
    w = BagWriter(path, 2)
    for k in range(3):
        t = T0_NS + k * 50_000_000
        w.add("/cam/image_raw", topic_type, t, image_msg_of(w, t))
        w.add("/cam/camera_info", "sensor_msgs/msg/CameraInfo", t, w.camera_info(
            t, *info_size, [[5.0, 0, 4.0], [0, 5.0, 3.0], [0, 0, 1]], [0.0] * 5,
            [[4.0, 0, 4.5, 0], [0, 4.0, 3.5, 0], [0, 0, 1, 0]]))
    for k in range(31):
        w.add("/imu", "sensor_msgs/msg/Imu", T0_NS + k * 5_000_000,
              w.imu(T0_NS + k * 5_000_000, [0.0, 0.0, 0.0], [0.0, 0.0, 9.81]))
    return w.write()


def test_a_short_mono16_image_and_an_empty_compressed_image_are_one_line_errors(tmp_path, capsys):
    def short_mono16(w, t):
        msg = w.image(t, np.full((6, 8), 1000, np.uint16), "mono16")
        msg.data = msg.data[:-4]
        return msg

    def empty_png(w, t):
        msg = w.compressed(t, np.zeros((6, 8), np.uint8))
        msg.data = np.zeros(0, np.uint8)
        return msg
    for name, make, kind, says in (("mono16", short_mono16, "sensor_msgs/msg/Image", "image data holds 92 bytes"),
                                   ("png", empty_png, "sensor_msgs/msg/CompressedImage", "cannot be decoded")):
        rc, out = _cli(tmp_path, _bag_with_one_image(tmp_path / name, make, topic_type=kind),
                       out=tmp_path / f"out_{name}")
        assert rc == 2
        _one_line_error(capsys, "message 0", says)
        assert not out.exists()


def test_a_camera_info_without_a_size_takes_the_images_size(tmp_path, capsys):
    bag = _bag_with_one_image(tmp_path / "bag", lambda w, t: w.image(t, np.full((6, 8), 90, np.uint8), "mono8"),
                              info_size=(0, 0))
    rc, out = _cli(tmp_path, bag)
    assert rc == 0, capsys.readouterr().err
    assert load_yaml_mapping(out / "mav0" / "cam0" / "sensor.yaml")["resolution"] == [8, 6]
    assert len(load_euroc(out).cam_t_s) == 3


def test_the_stage_of_a_killed_conversion_does_not_block_the_same_command(tmp_path, capsys):
    import subprocess
    import sys
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    out = tmp_path / "out"
    stale = out / f".mav0.partial-{int(dead.stdout)}"  # what SIGKILL leaves: the stage of a process now gone
    (stale / "cam0" / "data").mkdir(parents=True)
    rc, _ = _cli(tmp_path, tiny_bag(tmp_path / "bag"), out=out)
    assert rc == 0, capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["mav0"]


def test_clip_to_gt_needs_a_ground_truth_topic_and_intrinsics_are_checked_first(tmp_path, capsys, monkeypatch):
    bag = tiny_bag(tmp_path / "bag", camera_info=False)
    rc, out = _cli(tmp_path, bag, "--clip-to-gt")
    assert rc == 2
    _one_line_error(capsys, "--clip-to-gt needs the ground truth", "--gt-topic")
    monkeypatch.setattr(rosbag, "_read_small_topics", lambda *a, **k: pytest.fail("the bag was read"))
    rc, out = _cli(tmp_path, bag, "--intrinsics", "5", "6", "nan", "3")
    assert rc == 2
    _one_line_error(capsys, "--intrinsics must be finite")
    assert not out.exists()


@pytest.mark.parametrize("kind", ["mono16", "png16"])
def test_dark_16_bit_images_get_a_warning_and_convert_with_their_bit_depth(tmp_path, caplog, kind):
    pixels = np.tile(np.array([0, 1000, 2000, 4000], np.uint16), (6, 2))  # 12-bit content, 8x6

    def image(w, t):
        if kind == "mono16":
            return w.image(t, pixels, "mono16")
        return w.compressed(t, pixels)  # a 16-bit PNG
    topic_type = "sensor_msgs/msg/Image" if kind == "mono16" else "sensor_msgs/msg/CompressedImage"
    bag = _bag_with_one_image(tmp_path / "bag", image, topic_type=topic_type)
    for bits, out in ((16, tmp_path / "out16"), (12, tmp_path / "out12")):
        caplog.clear()
        rc, _ = _cli(tmp_path, bag, "--mono16-bits", str(bits), out=out)
        assert rc == 0
        dark = [r.getMessage() for r in caplog.records if "16-bit images reach at most 4000" in r.getMessage()]
        assert len(dark) == (1 if bits == 16 else 0)
        first = sorted((out / "mav0" / "cam0" / "data").iterdir())[0]
        grey = cv2.imread(str(first), cv2.IMREAD_UNCHANGED)
        assert grey.max() == (4000 >> (bits - 8))  # 15 at 16 bits: nearly black; 250 at 12
