"""ROS 1 `.bag` files and ROS 2 bag folders -> the EuRoC ASL layout that `hybrid_vio.datasets.euroc.load_euroc` reads.

Read with the `rosbags` library (pure Python; the optional `bags` extra). What goes where:

    image topic      sensor_msgs/msg/Image or CompressedImage  -> mav0/cam0/data/<t_ns>.png (8-bit grey), data.csv
    IMU topic        sensor_msgs/msg/Imu                       -> mav0/imu0/data.csv: t_ns, gyro x y z [rad/s],
                                                                  accel x y z [m/s^2], values exact
    ground truth     geometry_msgs/msg/PoseStamped, PoseWithCovarianceStamped, TransformStamped, nav_msgs/msg/Odometry
                                                               -> mav0/state_groundtruth_estimate0/data.csv: t_ns,
                                                                  p x y z, q w x y z (the 8 pose columns; the bag
                                                                  holds no IMU biases for the other 9)
    camera info      sensor_msgs/msg/CameraInfo                -> mav0/cam0/sensor.yaml: intrinsics, resolution,
                                                                  distortion model and coefficients
    /tf_static       tf2_msgs/msg/TFMessage                    -> cam0 T_BS, when it links the IMU's and the
                                                                  camera's header frame_id (else an option, else I)

Frames: EuRoC's body frame B is the IMU frame (imu0's T_BS is the identity); cam0's T_BS is T_imu_cam =
inverse(T_cam_imu). Ground-truth poses are written as the bag has them; `load_euroc` reads them as T_world_imu.
Time: the header stamps in ns (default) or the bag's receive time. Messages are sorted by that time; a repeated time
keeps the first message (each is reported).

Grey conversion: mono8 / 8UC1 as they are; mono16 / 16UC1 by `pixel >> (bits - 8)` (clipped at 255) for a sensor
of `bits` bits in the 16-bit container; rgb8, bgr8, rgba8, bgra8 by OpenCV's luma weights; bayer_*8 by OpenCV's
demosaicing to grey; yuv422 (UYVY) and yuv422_yuy2 by their Y plane; CompressedImage by OpenCV's decoder, a
16-bit one (PNG) as mono16.

Everything is written into a hidden folder next to OUT/mav0 and renamed to OUT/mav0 when complete, so an
interrupted or failed conversion leaves no partial mav0/ (and, with overwrite, the old one intact).
"""
from __future__ import annotations

import dataclasses
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hybrid_vio.errors import HybridVioError
from hybrid_vio.io_utils import ascii_digits

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
IMU_TYPES = ("sensor_msgs/msg/Imu",)
GT_TYPES = ("geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped",
            "geometry_msgs/msg/TransformStamped", "nav_msgs/msg/Odometry")
CAMERA_INFO_TYPES = ("sensor_msgs/msg/CameraInfo",)
TF_STATIC_TOPIC = "/tf_static"
TF_TYPES = ("tf2_msgs/msg/TFMessage",)
TIME_SOURCES = ("header", "receive")
ENCODINGS = ("mono8", "8UC1", "mono16", "16UC1", "rgb8", "bgr8", "rgba8", "bgra8", "bayer_rggb8", "bayer_bggr8",
             "bayer_gbrg8", "bayer_grbg8", "yuv422", "yuv422_yuy2")
INSTALL_HINT = "pip install rosbags (the project's `bags` extra: pip install -e '.[bags]' in the repository)"
ACCEL_NORM_RANGE_M_S2 = (4.0, 20.0)  # median |accel| outside this: the driver's unit is probably not m/s^2


@dataclass(frozen=True)
class BagTopics:
    """The topics to read. camera_info None: `<namespace>/camera_info` next to the image topic, when the bag has it."""

    image: str
    imu: str
    gt: str | None = None
    camera_info: str | None = None


@dataclass(frozen=True)
class ConvertOptions:
    """How to convert (see the module docstring)."""

    time_source: str = "header"
    """"header": the messages' header stamps; "receive": the time the bag recorded each message."""
    T_cam_imu: np.ndarray | None = None
    """(4, 4) maps IMU-frame points into the camera frame; None: from /tf_static if it links the frames, else I."""
    T_cam_imu_source: str = ""
    """Where T_cam_imu came from (written into cam0/sensor.yaml's comment)."""
    intrinsics: tuple[float, float, float, float] | None = None
    """(fx, fy, cx, cy) in pixels: used when the bag has no CameraInfo (overrides it when it has one)."""
    distortion: tuple[float, ...] = ()
    """radial-tangential k1 k2 p1 p2 [k3], with `intrinsics`."""
    imu_noise: dict | None = None
    """The EuRoC noise keys (gyroscope_noise_density, ...) for imu0/sensor.yaml."""
    rectified: bool | None = None
    """Intrinsics from CameraInfo's P without distortion; None: True for topics named image_rect*."""
    mono16_bits: int = 16
    """Bit depth of mono16 / 16UC1 images (e.g. 10 or 12 for such sensors in a 16-bit container)."""
    clip_to_gt: bool = False
    """Write only the images inside the ground truth's time span (load_euroc leaves the others out, with a
    warning)."""
    overwrite: bool = False
    """Replace OUT/mav0 when OUT is not empty."""
    progress: bool = False


@dataclass
class TopicSummary:
    """What was read from one topic: messages read and written, their time span [ns], receive - header latency."""

    role: str
    topic: str
    msgtype: str
    read: int = 0
    written: int = 0
    t_first_ns: int | None = None
    t_last_ns: int | None = None
    median_rate_hz: float = float("nan")
    latency_ms: float = float("nan")
    detail: str = ""


@dataclass
class ConversionReport:
    bag: str
    ros_version: int
    out: Path
    topics: list[TopicSummary]
    camera_source: str
    extrinsic_source: str
    warnings: list[str] = field(default_factory=list)
    wall_s: float = 0.0

    @property
    def messages(self) -> int:
        return sum(t.read for t in self.topics)

    @property
    def span_s(self) -> float:
        firsts = [t.t_first_ns for t in self.topics if t.t_first_ns is not None]
        lasts = [t.t_last_ns for t in self.topics if t.t_last_ns is not None]
        return (max(lasts) - min(firsts)) * 1e-9 if firsts else 0.0


# ---------------------------------------------------------------- opening the bag
def _rosbags():
    try:
        from rosbags.highlevel import AnyReader, AnyReaderError
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise HybridVioError(f"ROS bags need the rosbags package: {INSTALL_HINT}") from None
    return AnyReader, AnyReaderError, Stores, get_typestore


def bag_paths(paths: list[str | Path]) -> list[Path]:
    """The paths AnyReader opens: ROS 1 `.bag` files (several for a split recording) or one ROS 2 bag folder (its
    `.db3` / `.mcap` file is taken for its folder)."""
    out = []
    for raw in paths:
        path = Path(raw)
        if not path.exists():
            raise HybridVioError("bag not found", path=path)
        if path.is_file() and path.suffix in (".db3", ".mcap"):
            path = path.parent
        if path.is_dir() and not (path / "metadata.yaml").is_file():
            raise HybridVioError("not a ROS 2 bag folder (no metadata.yaml)", path=path)
        if path.is_file() and path.suffix != ".bag":
            raise HybridVioError("not a ROS bag: expected a ROS 1 .bag file or a ROS 2 bag folder", path=path)
        out.append(path)
    if len(out) > 1 and any(p.is_dir() for p in out):
        raise HybridVioError("several bags are only supported for ROS 1 (.bag files of one split recording)",
                             path=next(p for p in out if p.is_dir()))
    return out


def _connections(reader, topic: str, allowed: tuple[str, ...], role: str, bag: str, *, required: bool = True):
    """(connections, message type, message count) of a topic, checked against the allowed types."""
    conns = [c for c in reader.connections if c.topic == topic]
    if not conns:
        if not required:
            return None
        available = sorted({c.topic for c in reader.connections})
        listing = ", ".join(f"{c} ({_type_of(reader, c)})" for c in available[:12])
        more = f" and {len(available) - 12} more" if len(available) > 12 else ""
        raise HybridVioError(f"{role} topic {topic!r} is not in the bag; it has: {listing or 'no topics'}{more}",
                             path=bag)
    types = sorted({c.msgtype for c in conns})
    if len(types) != 1 or types[0] not in allowed:
        raise HybridVioError(f"{role} topic {topic!r} has type {', '.join(types)}; expected "
                             f"{' or '.join(allowed)}", path=bag)
    count = sum(c.msgcount for c in conns)
    if count == 0:
        if not required:
            return None
        raise HybridVioError(f"{role} topic {topic!r} holds no messages", path=bag)
    return conns, types[0], count


def _type_of(reader, topic: str) -> str:
    return next(c.msgtype for c in reader.connections if c.topic == topic)


def sibling_camera_info(reader, image_topic: str) -> str | None:
    """`<ns>/camera_info` for image topic `<ns>/image_raw` (or `<ns>/image_raw/compressed`, ...), nearest first."""
    topics = {c.topic for c in reader.connections if c.msgtype in CAMERA_INFO_TYPES and c.msgcount > 0}
    parts = image_topic.rstrip("/").split("/")
    for k in range(len(parts) - 1, 0, -1):
        candidate = "/".join(parts[:k]) + "/camera_info"
        if candidate in topics:
            return candidate
    return None


# ---------------------------------------------------------------- messages
def header_stamp_ns(msg) -> int:
    stamp = msg.header.stamp
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _field(msg, *names):
    """The first of `names` that the message has (ROS 1 CameraInfo spells K, D, P; ROS 2 k, d, p)."""
    for name in names:
        if hasattr(msg, name):
            return getattr(msg, name)
    raise AttributeError(names[0])


def image_to_grey(msg, mono16_bits: int = 16) -> np.ndarray:
    """sensor_msgs/msg/Image -> (H, W) uint8 grey (the conversions of the module docstring)."""
    import cv2
    h, w, step, enc = int(msg.height), int(msg.width), int(msg.step), str(msg.encoding)
    data = np.asarray(msg.data, dtype=np.uint8)
    if h <= 0 or w <= 0:
        raise HybridVioError(f"image is {w}x{h}")
    if data.size < step * h:
        raise HybridVioError(f"image data holds {data.size} bytes, step x height is {step * h}")
    channels = {"mono8": 1, "8UC1": 1, "mono16": 2, "16UC1": 2, "rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4,
                "yuv422": 2, "yuv422_yuy2": 2}.get(enc, 1 if enc.startswith("bayer_") and enc.endswith("8") else 0)
    if enc not in ENCODINGS:
        raise HybridVioError(f"image encoding {enc!r} is not supported (supported: {', '.join(ENCODINGS)})")
    if step < w * channels:
        raise HybridVioError(f"image step {step} is less than width x bytes per pixel = {w * channels}")
    rows = data[:step * h].reshape(h, step)[:, :w * channels]
    if enc in ("mono8", "8UC1"):
        return np.ascontiguousarray(rows)
    if enc in ("mono16", "16UC1"):
        values = rows.copy().view(">u2" if msg.is_bigendian else "<u2").astype(np.uint32)
        return np.minimum(values >> (mono16_bits - 8), 255).astype(np.uint8)
    if enc.startswith("bayer_"):
        # OpenCV names Bayer patterns by the second row's first two pixels: ROS rggb is OpenCV's BG, and so on
        code = {"bayer_rggb8": cv2.COLOR_BayerBG2GRAY, "bayer_bggr8": cv2.COLOR_BayerRG2GRAY,
                "bayer_gbrg8": cv2.COLOR_BayerGR2GRAY, "bayer_grbg8": cv2.COLOR_BayerGB2GRAY}[enc]
        return cv2.cvtColor(np.ascontiguousarray(rows), code)
    pixels = np.ascontiguousarray(rows).reshape(h, w, channels)
    code = {"rgb8": cv2.COLOR_RGB2GRAY, "bgr8": cv2.COLOR_BGR2GRAY, "rgba8": cv2.COLOR_RGBA2GRAY,
            "bgra8": cv2.COLOR_BGRA2GRAY, "yuv422": cv2.COLOR_YUV2GRAY_UYVY,
            "yuv422_yuy2": cv2.COLOR_YUV2GRAY_YUY2}[enc]
    return cv2.cvtColor(pixels, code)


def compressed_to_grey(msg, mono16_bits: int = 16) -> np.ndarray:
    """sensor_msgs/msg/CompressedImage (jpeg, png, ...) -> (H, W) uint8 grey."""
    return decoded_to_grey(decode_compressed(msg), mono16_bits)


def decode_compressed(msg) -> np.ndarray:
    """sensor_msgs/msg/CompressedImage -> its pixels as stored: (H, W) or (H, W, 3|4), uint8 or uint16."""
    import cv2
    fmt = str(msg.format)
    if "compressedDepth" in fmt:
        raise HybridVioError(f"compressed depth images ({fmt!r}) are not camera images")
    data = np.asarray(msg.data, dtype=np.uint8)
    try:
        image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    except cv2.error:
        image = None
    if image is None:
        raise HybridVioError(f"compressed image (format {fmt!r}) cannot be decoded")
    return image


def decoded_to_grey(image: np.ndarray, mono16_bits: int = 16) -> np.ndarray:
    """Pixels of `decode_compressed` -> (H, W) uint8 grey; 16-bit values are read as mono16_bits deep."""
    import cv2
    if image.dtype == np.uint16:
        image = np.minimum(image.astype(np.uint32) >> (mono16_bits - 8), 255).astype(np.uint8)
    elif image.dtype != np.uint8:
        raise HybridVioError(f"compressed image decodes to {image.dtype} pixels; expected 8 or 16 bits")
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY if image.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    return image


def _vector(v) -> list[float]:
    return [float(v.x), float(v.y), float(v.z)]


def pose_of(msg, msgtype: str) -> tuple[list[float], list[float]]:
    """Position [x, y, z] and quaternion [w, x, y, z] of a ground-truth message."""
    if msgtype == "geometry_msgs/msg/TransformStamped":
        p, q = msg.transform.translation, msg.transform.rotation
    elif msgtype == "geometry_msgs/msg/PoseStamped":
        p, q = msg.pose.position, msg.pose.orientation
    else:  # PoseWithCovarianceStamped, Odometry
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
    return _vector(p), [float(q.w), float(q.x), float(q.y), float(q.z)]


@dataclass(frozen=True)
class CameraModel:
    """What cam0/sensor.yaml gets: pinhole intrinsics [px], resolution, distortion, and where they came from."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int | None
    height: int | None
    distortion_model: str
    distortion: tuple[float, ...]
    source: str

    def __post_init__(self):
        from hybrid_vio.sequence import check_distortion, check_intrinsics
        what = f"intrinsics from {self.source}"
        check_intrinsics(self.fx, self.fy, self.cx, self.cy, self.distortion, what)
        check_distortion(self.distortion_model, self.distortion, what)


def camera_from_info(msg, rectified: bool, topic: str) -> CameraModel:
    """sensor_msgs/msg/CameraInfo -> CameraModel (K and D, or P and no distortion for rectified images)."""
    from hybrid_vio.sequence import check_distortion
    K = np.asarray(_field(msg, "k", "K"), dtype=float)
    P = np.asarray(_field(msg, "p", "P"), dtype=float)
    D = tuple(float(v) for v in _field(msg, "d", "D"))
    if K.size != 9 or P.size != 12 or not np.all(np.isfinite(K)) or not np.all(np.isfinite(P)):
        raise HybridVioError(f"camera info {topic!r}: K / P are not 9 / 12 finite numbers")
    if int(msg.binning_x) > 1 or int(msg.binning_y) > 1 or int(msg.roi.width) or int(msg.roi.height):
        raise HybridVioError(f"camera info {topic!r} has binning or a region of interest; pass --intrinsics for "
                             "the images as recorded")
    if rectified:
        fx, cx, fy, cy = P[0], P[2], P[5], P[6]
        model, coeffs, what = "none", (), "P (rectified images, no distortion)"
    else:
        fx, cx, fy, cy = K[0], K[2], K[4], K[5]
        ros_model = str(msg.distortion_model)
        coeffs = D if any(D) else ()
        model = check_distortion(ros_model, coeffs, f"camera info {topic!r}") if coeffs else "none"
        if model == "radial-tangential" and len(coeffs) == 5 and coeffs[4] == 0.0:
            coeffs = coeffs[:4]  # EuRoC / Kalibr radial-tangential is k1 k2 p1 p2
        what = f"K and D ({ros_model or 'no model'})"
    if not (fx > 0 and fy > 0):
        raise HybridVioError(f"camera info {topic!r} has no calibration (focal length {fx:g}, {fy:g}); pass "
                             "--intrinsics FX FY CX CY")
    return CameraModel(float(fx), float(fy), float(cx), float(cy), int(msg.width) or None, int(msg.height) or None,
                       model, coeffs, f"{topic} {what}")


def _info_key(msg) -> tuple:
    return (tuple(np.asarray(_field(msg, "k", "K")).tolist()), tuple(np.asarray(_field(msg, "d", "D")).tolist()),
            int(msg.width), int(msg.height))


# ---------------------------------------------------------------- transforms from /tf_static
def _frame(name: str) -> str:
    return str(name).lstrip("/")


def transform_matrix(translation, rotation) -> np.ndarray:
    """geometry_msgs Vector3 + Quaternion (x, y, z, w) -> (4, 4)."""
    from hybrid_vio.conventions import make_transform, quat_xyzw_to_matrix
    q = np.array([rotation.x, rotation.y, rotation.z, rotation.w], dtype=float)
    if not np.all(np.isfinite(q)) or abs(np.linalg.norm(q) - 1.0) > 1e-3:
        raise HybridVioError(f"transform quaternion (x y z w) {q.tolist()} is not a unit quaternion")
    return make_transform(quat_xyzw_to_matrix(q), _vector(translation))


def lookup_static(edges: dict[str, tuple[str, np.ndarray]], target: str, source: str) -> np.ndarray | None:
    """T_target_source from static edges {child: (parent, T_parent_child)}, or None when the frames are not linked."""
    from hybrid_vio.conventions import se3_inverse

    def to_root(frame: str) -> tuple[str, np.ndarray]:
        T = np.eye(4)
        for _ in range(len(edges) + 1):
            if frame not in edges:
                return frame, T
            parent, T_parent_child = edges[frame]
            T, frame = T_parent_child @ T, parent
        raise HybridVioError(f"/tf_static has a cycle through frame {frame!r}")

    root_s, T_root_source = to_root(source)
    root_t, T_root_target = to_root(target)
    return se3_inverse(T_root_target) @ T_root_source if root_s == root_t else None


# ---------------------------------------------------------------- conversion
def _sorted_unique(t_ns: np.ndarray) -> tuple[np.ndarray, int, int]:
    """(indices that sort t_ns keeping the first of equal times, count out of order, count of repeats)."""
    order = np.argsort(t_ns, kind="stable")
    sorted_t = t_ns[order]
    keep = np.ones(len(sorted_t), dtype=bool)
    keep[1:] = sorted_t[1:] != sorted_t[:-1]
    return order[keep], int(np.sum(np.diff(t_ns) < 0)), int(np.sum(~keep))


def _span(summary: TopicSummary, t_ns: np.ndarray, latency_ns: np.ndarray) -> None:
    if len(t_ns):
        summary.t_first_ns, summary.t_last_ns = int(t_ns[0]), int(t_ns[-1])
    if len(t_ns) > 1:
        summary.median_rate_hz = float(1e9 / np.median(np.diff(t_ns)))
    if len(latency_ns):
        summary.latency_ms = float(np.median(latency_ns) * 1e-6)


def _stale_stage(path: Path) -> bool:
    """Whether path is the stage (`_Stage`) of a conversion that was killed: .mav0.partial-PID of no live process."""
    prefix = ".mav0.partial-"
    pid = path.name[len(prefix):]
    if not path.name.startswith(prefix) or not ascii_digits(pid):
        return False
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return True
    except (OverflowError, OSError):  # a live process of another user (PermissionError), or no such number
        pass
    return False


def check_output_folder(out: Path, overwrite: bool, bags: list[Path]) -> None:
    """Refuse a non-empty OUT without overwrite, and an OUT/mav0 that would replace the bag itself."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise HybridVioError("output exists and is not a folder", path=out)
    if out.is_dir() and any(p for p in out.iterdir() if not _stale_stage(p)) and not overwrite:
        raise HybridVioError("output folder is not empty (pass --overwrite to replace its mav0/)", path=out)
    mav0 = (out / "mav0").resolve()
    for bag in bags:
        if bag.resolve() == mav0 or mav0 in bag.resolve().parents:
            raise HybridVioError("the bag lies inside the mav0/ folder the conversion would replace", path=bag)


class _Stamper:
    """The time of a message (header stamp or receive time) and the receive - header latency."""

    def __init__(self, source: str, topic: str):
        if source not in TIME_SOURCES:
            raise HybridVioError(f"time source {source!r} unknown; allowed: {', '.join(TIME_SOURCES)}")
        self.source, self.topic, self.index = source, topic, 0

    def __call__(self, msg, receive_ns: int) -> tuple[int, int]:
        header_ns = header_stamp_ns(msg)
        self.index += 1
        if header_ns == 0 and self.source == "header":
            raise HybridVioError(f"topic {self.topic!r} message {self.index - 1}: header stamp is 0 (not set by the "
                                 "driver?); use --time-source receive")
        return (header_ns if self.source == "header" else int(receive_ns)), int(receive_ns) - header_ns


def convert_bag(bags: list[str | Path], out: str | Path, topics: BagTopics,
                options: ConvertOptions = ConvertOptions()) -> ConversionReport:
    """Convert a ROS 1 or ROS 2 bag into OUT/mav0 (EuRoC ASL layout); see the module docstring."""
    AnyReader, AnyReaderError, Stores, get_typestore = _rosbags()
    start = time.perf_counter()
    paths = bag_paths(bags)
    bag = str(paths[0]) if len(paths) == 1 else f"{paths[0]} (+{len(paths) - 1} more)"
    out = Path(out)
    check_output_folder(out, options.overwrite, paths)
    if options.clip_to_gt and not topics.gt:
        raise HybridVioError("--clip-to-gt needs the ground truth: name its topic (--gt-topic)")
    if options.intrinsics is not None:  # before the bag is read, not at its first image
        from hybrid_vio.sequence import check_distortion, check_intrinsics
        check_intrinsics(*(float(v) for v in options.intrinsics), options.distortion, "intrinsics from --intrinsics")
        check_distortion("radial-tangential", options.distortion, "--distortion (k1 k2 p1 p2 [k3])")
    if not 9 <= options.mono16_bits <= 16:
        raise HybridVioError(f"mono16 bit depth must be 9 to 16, got {options.mono16_bits}")
    from rosbags.rosbag1 import ReaderError as ReaderError1
    from rosbags.rosbag2 import ReaderError as ReaderError2
    try:
        # bags from ROS 2 before Iron hold no message definitions: the standard ones are the same in every release
        reader = AnyReader(paths, default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except Exception as err:  # whatever rosbags finds wrong in the files is bad input, not a failure here
        raise HybridVioError(f"cannot open the bag ({type(err).__name__}: {err})", path=bag) from None
    try:
        return _convert(reader, bag, out, topics, options, start)
    except (AnyReaderError, ReaderError1, ReaderError2) as err:
        raise HybridVioError(f"cannot read the bag ({err})", path=bag) from None
    except HybridVioError as err:
        if err.path is not None:  # a file of the options (--T-cam-imu, --imu-noise) or the bag already
            raise
        raise HybridVioError(err.what, path=bag, line=err.line, frame=err.frame, key=err.key) from None
    finally:
        reader.close()


def _convert(reader, bag: str, out: Path, topics: BagTopics, options: ConvertOptions, start: float):
    ros_version = 2 if reader.is2 else 1
    image_conns, image_type, image_count = _connections(reader, topics.image, IMAGE_TYPES, "image", bag)
    imu_conns, _, imu_count = _connections(reader, topics.imu, IMU_TYPES, "IMU", bag)
    gt = _connections(reader, topics.gt, GT_TYPES, "ground-truth", bag) if topics.gt else None
    info_topic = topics.camera_info or sibling_camera_info(reader, topics.image)
    info = _connections(reader, info_topic, CAMERA_INFO_TYPES, "camera info", bag,
                        required=topics.camera_info is not None) if info_topic else None
    tf = _connections(reader, TF_STATIC_TOPIC, TF_TYPES, "tf_static", bag, required=False) \
        if options.T_cam_imu is None else None

    warnings: list[str] = []
    total = image_count + imu_count + sum(x[2] for x in (gt, info, tf) if x)
    from tqdm import tqdm

    from hybrid_vio.progress import progress_bar
    bar = progress_bar(total, "convert-bag", unit="msg", enabled=options.progress, leave=False) or tqdm(disable=True)
    try:
        small = _read_small_topics(reader, topics, imu_conns, gt, info, tf, info_topic, options, bar, warnings)
        report = _write(reader, bag, out, topics, options, image_conns, image_type, small, bar, warnings)
    finally:
        bar.close()
    report.ros_version = ros_version
    report.wall_s = time.perf_counter() - start
    return report


@dataclass
class _SmallTopics:
    imu: TopicSummary
    imu_t_ns: np.ndarray
    imu_frame: str
    gyro: np.ndarray
    accel: np.ndarray
    gt: TopicSummary | None = None
    gt_t_ns: np.ndarray | None = None
    gt_p: np.ndarray | None = None
    gt_q_wxyz: np.ndarray | None = None
    info: TopicSummary | None = None
    info_msg: object = None
    tf_edges: dict = field(default_factory=dict)


def _read_small_topics(reader, topics, imu_conns, gt, info, tf, info_topic, options, bar, warnings) -> _SmallTopics:
    """One pass over every topic but the images: IMU rows, ground-truth rows, camera info, static transforms."""
    conns = list(imu_conns) + [c for x in (gt, info, tf) if x for c in x[0]]
    stamp = {topics.imu: _Stamper(options.time_source, topics.imu)}
    if gt:
        stamp[topics.gt] = _Stamper(options.time_source, topics.gt)
    imu_rows, imu_latency, gt_rows, gt_latency, infos, edges = [], [], [], [], [], {}
    imu_frame = None
    for conn, receive_ns, raw in reader.messages(connections=conns):
        msg = reader.deserialize(raw, conn.msgtype)
        bar.update()
        if conn.topic == topics.imu:
            t_ns, latency = stamp[conn.topic](msg, receive_ns)
            if float(msg.angular_velocity_covariance[0]) == -1.0 or \
                    float(msg.linear_acceleration_covariance[0]) == -1.0:
                raise HybridVioError(f"IMU topic {topics.imu!r} message {len(imu_rows)}: covariance -1 marks the "
                                     "gyro or the accelerometer as not provided")
            imu_rows.append((t_ns, *_vector(msg.angular_velocity), *_vector(msg.linear_acceleration)))
            imu_latency.append(latency)
            imu_frame = imu_frame if imu_frame is not None else _frame(msg.header.frame_id)
        elif gt and conn.topic == topics.gt:
            t_ns, latency = stamp[conn.topic](msg, receive_ns)
            p, q = pose_of(msg, gt[1])
            gt_rows.append((t_ns, *p, *q))
            gt_latency.append(latency)
        elif info and conn.topic == info_topic:
            infos.append(msg)
        else:
            for tr in msg.transforms:
                edges[_frame(tr.child_frame_id)] = (_frame(tr.header.frame_id),
                                                    transform_matrix(tr.transform.translation, tr.transform.rotation))

    imu = TopicSummary("imu", topics.imu, IMU_TYPES[0], read=len(imu_rows))
    t_ns = np.array([r[0] for r in imu_rows], dtype=np.int64)
    values = np.array([r[1:] for r in imu_rows], dtype=float)
    bad = np.flatnonzero(~np.isfinite(values).all(axis=1))
    if bad.size:
        raise HybridVioError(f"IMU topic {topics.imu!r} message {int(bad[0])}: a value is NaN or infinite")
    keep = _keep(t_ns, topics.imu, warnings)
    if len(keep) < 2:
        raise HybridVioError(f"IMU topic {topics.imu!r}: fewer than 2 samples with distinct times")
    small = _SmallTopics(imu, t_ns[keep], imu_frame or "", values[keep, :3], values[keep, 3:])
    imu.written = len(keep)
    _span(imu, small.imu_t_ns, np.array(imu_latency)[keep])
    norm = float(np.median(np.linalg.norm(small.accel, axis=1)))
    imu.detail = f"median |accel| {norm:.2f} m/s^2"
    if not ACCEL_NORM_RANGE_M_S2[0] <= norm <= ACCEL_NORM_RANGE_M_S2[1]:
        warnings.append(f"IMU topic {topics.imu!r}: median |accel| is {norm:.3g} m/s^2, not about 9.81 (does the "
                        "driver publish g instead of m/s^2?)")

    if gt:
        gt_t = np.array([r[0] for r in gt_rows], dtype=np.int64)
        gt_v = np.array([r[1:] for r in gt_rows], dtype=float)
        if not np.all(np.isfinite(gt_v)):
            k = int(np.flatnonzero(~np.isfinite(gt_v).all(axis=1))[0])
            raise HybridVioError(f"ground-truth topic {topics.gt!r} message {k}: a value is NaN or infinite")
        norms = np.linalg.norm(gt_v[:, 3:], axis=1)
        if np.any(np.abs(norms - 1.0) > 1e-3):
            k = int(np.flatnonzero(np.abs(norms - 1.0) > 1e-3)[0])
            raise HybridVioError(f"ground-truth topic {topics.gt!r} message {k}: quaternion norm is "
                                 f"{norms[k]:.6g}, not 1")
        keep = _keep(gt_t, topics.gt, warnings)
        small.gt = TopicSummary("gt", topics.gt, gt[1], read=len(gt_rows), written=len(keep))
        small.gt_t_ns, small.gt_p, small.gt_q_wxyz = gt_t[keep], gt_v[keep, :3], gt_v[keep, 3:]
        _span(small.gt, small.gt_t_ns, np.array(gt_latency)[keep])
    if infos:
        small.info = TopicSummary("camera_info", info_topic, CAMERA_INFO_TYPES[0], read=len(infos), written=1)
        small.info_msg = infos[0]
        if any(_info_key(m) != _info_key(infos[0]) for m in infos[1:]):
            warnings.append(f"camera info {info_topic!r} changes during the bag; the first message is used")
    small.tf_edges = edges
    return small


def _keep(t_ns: np.ndarray, topic: str, warnings: list[str]) -> np.ndarray:
    keep, unsorted, repeats = _sorted_unique(t_ns)
    if unsorted:
        warnings.append(f"topic {topic!r}: {unsorted} messages out of time order in the bag (sorted)")
    if repeats:
        warnings.append(f"topic {topic!r}: {repeats} messages repeat an earlier time stamp (dropped)")
    return keep


def _camera_model(small: _SmallTopics, topics: BagTopics, options: ConvertOptions, width: int, height: int,
                  bag: str) -> CameraModel:
    rectified = options.rectified if options.rectified is not None else "image_rect" in topics.image
    if options.intrinsics is not None:
        fx, fy, cx, cy = (float(v) for v in options.intrinsics)
        model = "radial-tangential" if options.distortion else "none"
        camera = CameraModel(fx, fy, cx, cy, width, height, model, tuple(options.distortion), "--intrinsics")
    elif small.info_msg is not None:
        camera = camera_from_info(small.info_msg, rectified, small.info.topic)
    else:
        raise HybridVioError(f"no camera info for {topics.image!r} (looked for a CameraInfo topic next to it); pass "
                             "--camera-info-topic or --intrinsics FX FY CX CY", path=bag)
    if camera.width is None or camera.height is None:  # a CameraInfo that leaves the size out: the first image's
        return dataclasses.replace(camera, width=width, height=height)
    if (camera.width, camera.height) != (width, height):
        raise HybridVioError(f"camera info {camera.source.split()[0]!r} is for {camera.width}x{camera.height} images,"
                             f" the images are {width}x{height}")
    return camera


def _extrinsic(small: _SmallTopics, options: ConvertOptions, camera_frame: str, warnings: list[str]):
    """(T_cam_imu (4, 4), where it came from)."""
    if options.T_cam_imu is not None:
        return np.asarray(options.T_cam_imu, dtype=float), options.T_cam_imu_source or "given"
    if small.tf_edges and small.imu_frame and camera_frame:
        T = lookup_static(small.tf_edges, camera_frame, small.imu_frame)
        if T is not None:
            return T, f"/tf_static ({small.imu_frame} -> {camera_frame})"
    why = (f"/tf_static does not link IMU frame {small.imu_frame!r} and camera frame {camera_frame!r}"
           if small.tf_edges else "the bag has no /tf_static")
    warnings.append(f"camera-IMU extrinsic unknown ({why}): cam0 T_BS is the identity; pass --T-cam-imu "
                    "(16 numbers or a YAML file) for fused runs")
    return np.eye(4), "identity (unknown: not given and not in /tf_static)"


def _decode(msg, image_type: str, mono16_bits: int, images: _Images) -> np.ndarray:
    """The message's (H, W) uint8 grey; the brightest 16-bit value so far goes into images.brightest_16bit."""
    if image_type == IMAGE_TYPES[0]:
        grey = image_to_grey(msg, mono16_bits)  # first: it checks the message's data against its size
        if str(msg.encoding) in ("mono16", "16UC1"):
            images.brightest_16bit = max(images.brightest_16bit, _mono16_max(msg))
        return grey
    pixels = decode_compressed(msg)
    if pixels.dtype == np.uint16:
        images.brightest_16bit = max(images.brightest_16bit, int(pixels.max(initial=0)))
    return decoded_to_grey(pixels, mono16_bits)


def _mono16_max(msg) -> int:
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    rows = np.asarray(msg.data, dtype=np.uint8)[:step * h].reshape(h, step)[:, :2 * w]
    return int(rows.copy().view(">u2" if msg.is_bigendian else "<u2").max(initial=0))


@dataclass
class _Images:
    """The images written into the stage and what the first one fixed (camera model, extrinsic)."""

    summary: TopicSummary
    t_ns: list[int] = field(default_factory=list)
    latency_ns: list[int] = field(default_factory=list)
    camera: CameraModel | None = None
    T_cam_imu: np.ndarray | None = None
    extrinsic_source: str = ""
    encoding: str = ""
    repeats: int = 0
    outside_gt: int = 0
    brightest_16bit: int = 0
    """The largest value of any 16-bit image so far (mono16 Image or 16-bit CompressedImage); 0: none was."""


def _write(reader, bag, out, topics, options, image_conns, image_type, small: _SmallTopics, bar, warnings):
    from hybrid_vio.conventions import se3_inverse
    from hybrid_vio.datasets import euroc
    from hybrid_vio.formats import write_euroc_gt_rows

    with _Stage(out, options.overwrite) as stage:
        images = _stream_images(reader, bag, topics, options, image_conns, image_type, small, bar, warnings, stage)
        cam_t_ns = np.array(sorted(images.t_ns), dtype=np.int64)
        _check_images(images, cam_t_ns, small, options, topics, warnings, bag)
        euroc.write_image_list(stage.path / "cam0" / "data.csv", cam_t_ns)
        euroc.write_imu_csv(stage.path / "imu0" / "data.csv", small.imu_t_ns, small.gyro, small.accel)
        _write_sensor_yamls(stage.path, bag, topics, images.camera, se3_inverse(images.T_cam_imu),
                            images.extrinsic_source, images.summary, small, options)
        if small.gt is not None:
            write_euroc_gt_rows(stage.path / "state_groundtruth_estimate0" / "data.csv", small.gt_t_ns, small.gt_p,
                                small.gt_q_wxyz)
        stage.publish()
    summaries = [images.summary, small.imu] + [s for s in (small.gt, small.info) if s is not None]
    return ConversionReport(bag, 0, out, summaries, images.camera.source, images.extrinsic_source, warnings)


def _stream_images(reader, bag, topics, options, image_conns, image_type, small, bar, warnings, stage) -> _Images:
    """Decode every image message and write it as OUT/.../cam0/data/<t_ns>.png; the first image is checked with the
    calibration before the stage (the first file) is made."""
    import cv2
    images = _Images(TopicSummary("image", topics.image, image_type))
    stamper = _Stamper(options.time_source, topics.image)
    gt_span = (int(small.gt_t_ns[0]), int(small.gt_t_ns[-1])) if small.gt is not None and options.clip_to_gt \
        else None
    for conn, receive_ns, raw in reader.messages(connections=image_conns):
        msg = reader.deserialize(raw, conn.msgtype)
        bar.update()
        index = images.summary.read
        images.summary.read += 1
        t_ns, latency = stamper(msg, receive_ns)
        try:
            grey = _decode(msg, image_type, options.mono16_bits, images)
        except HybridVioError as err:
            raise HybridVioError(f"image topic {topics.image!r} message {index}: {err.what}", path=bag) from None
        if images.camera is None:
            images.encoding = str(msg.encoding) if image_type == IMAGE_TYPES[0] else str(msg.format)
            images.camera = _camera_model(small, topics, options, grey.shape[1], grey.shape[0], bag)
            images.T_cam_imu, images.extrinsic_source = _extrinsic(small, options, _frame(msg.header.frame_id),
                                                                   warnings)
            stage.open()
        elif grey.shape != (images.camera.height, images.camera.width):
            raise HybridVioError(f"image topic {topics.image!r} message {index} is {grey.shape[1]}x{grey.shape[0]}, "
                                 f"the first was {images.camera.width}x{images.camera.height}", path=bag)
        if t_ns in stage.written:
            images.repeats += 1
            continue
        if gt_span is not None and not gt_span[0] <= t_ns <= gt_span[1]:
            images.outside_gt += 1
            continue
        ok, png = cv2.imencode(".png", grey)
        if not ok:
            raise HybridVioError(f"image topic {topics.image!r} message {index}: PNG encoding failed", path=bag)
        stage.write_image(t_ns, png.tobytes())
        images.t_ns.append(t_ns)
        images.latency_ns.append(latency)
    return images


def _check_images(images: _Images, cam_t_ns, small, options, topics, warnings, bag) -> None:
    """The images against the IMU and ground truth spans; the summary and warnings of the image topic."""
    if not len(cam_t_ns):
        raise HybridVioError(f"no image of {topics.image!r} lies inside the ground truth's time span", path=bag)
    _check_overlap(cam_t_ns, small, options, warnings, topics)
    if images.repeats:
        warnings.append(f"topic {topics.image!r}: {images.repeats} messages repeat an earlier time stamp (dropped)")
    if images.brightest_16bit and options.mono16_bits == 16 and images.brightest_16bit < 4096:
        warnings.append(f"16-bit images reach at most {images.brightest_16bit} of 65535, so the grey images are "
                        "nearly black: convert again with --mono16-bits for the sensor's bit depth (e.g. 10 or 12)")
    summary = images.summary
    summary.written = len(cam_t_ns)
    clipped = f"{images.outside_gt} outside the ground truth not written; " if images.outside_gt else ""
    summary.detail = f"{clipped}{images.camera.width}x{images.camera.height} {images.encoding}"
    _span(summary, cam_t_ns, np.array(images.latency_ns))


class _Stage:
    """OUT/.mav0.partial-PID, the new mav0 while it is written: made by `open`, renamed to OUT/mav0 by `publish`,
    removed on any failure (and OUT with it when this conversion made OUT and it is left empty)."""

    def __init__(self, out: Path, overwrite: bool):
        self.out, self.overwrite, self.made_out = out, overwrite, not out.exists()
        self.path: Path | None = None
        self.written: set[int] = set()

    def open(self) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        for stale in self.out.glob(".mav0.partial-*"):  # stages left by killed conversions (any, with overwrite)
            if self.overwrite or _stale_stage(stale):
                shutil.rmtree(stale, ignore_errors=True)
        self.path = self.out / f".mav0.partial-{os.getpid()}"
        shutil.rmtree(self.path, ignore_errors=True)
        (self.path / "cam0" / "data").mkdir(parents=True)
        (self.path / "imu0").mkdir()

    def write_image(self, t_ns: int, png: bytes) -> None:
        # not one atomic_write (and fsync) per image: the whole stage becomes visible at once, by one rename
        (self.path / "cam0" / "data" / f"{t_ns}.png").write_bytes(png)
        self.written.add(t_ns)

    def publish(self) -> None:
        """Rename the complete stage to OUT/mav0, replacing an old mav0 only once the new one is complete."""
        target, old = self.out / "mav0", None
        if target.exists():
            old = self.out / f".mav0.old-{os.getpid()}"
            os.replace(target, old)
        os.replace(self.path, target)
        self.path = None
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)

    def __enter__(self) -> "_Stage":
        return self

    def __exit__(self, *exc) -> None:
        if self.path is not None:
            shutil.rmtree(self.path, ignore_errors=True)
        if self.made_out and self.out.is_dir() and not any(self.out.iterdir()):
            self.out.rmdir()


def _check_overlap(cam_t_ns, small, options, warnings, topics) -> None:
    imu0, imu1 = int(small.imu_t_ns[0]), int(small.imu_t_ns[-1])
    if cam_t_ns[-1] < imu0 or cam_t_ns[0] > imu1:
        raise HybridVioError(f"the images ({cam_t_ns[0]}..{cam_t_ns[-1]} ns) and the IMU ({imu0}..{imu1} ns) do not "
                             f"overlap in time (clocks differ? try --time-source receive)")
    outside = int(np.sum((cam_t_ns < imu0) | (cam_t_ns > imu1)))
    if outside:
        warnings.append(f"{outside} images lie outside the IMU's time span")
    if small.gt is not None and not options.clip_to_gt:
        outside = int(np.sum((cam_t_ns < small.gt_t_ns[0]) | (cam_t_ns > small.gt_t_ns[-1])))
        if outside:
            warnings.append(f"{outside} of {len(cam_t_ns)} images lie outside the ground truth of {topics.gt!r}, "
                            "which load_euroc leaves out (--clip-to-gt does not write them)")


def _write_sensor_yamls(stage, bag, topics, camera: CameraModel, T_imu_cam, extrinsic_source, image, small,
                        options) -> None:
    from hybrid_vio.datasets import euroc
    rate = round(image.median_rate_hz, 3) if np.isfinite(image.median_rate_hz) else None
    euroc.write_sensor_yaml(stage / "cam0" / "sensor.yaml", {
        "sensor_type": "camera",
        "comment": f"hybrid-vio convert-bag {bag} {topics.image}; intrinsics: {camera.source}; "
                   f"T_BS (T_imu_cam): {extrinsic_source}",
        "rate_hz": rate, "resolution": [camera.width, camera.height], "camera_model": "pinhole",
        "intrinsics": [camera.fx, camera.fy, camera.cx, camera.cy],
        "distortion_model": camera.distortion_model, "distortion_coefficients": list(camera.distortion)},
        T_imu_cam)
    noise = dict(options.imu_noise or {})
    imu_rate = round(small.imu.median_rate_hz, 3)
    euroc.write_sensor_yaml(stage / "imu0" / "sensor.yaml", {
        "sensor_type": "imu",
        "comment": f"hybrid-vio convert-bag {bag} {topics.imu}; body frame = IMU frame "
                   f"{small.imu_frame or '(no frame_id)'}" + ("" if noise else "; noise densities not given"),
        "rate_hz": imu_rate, **{k: float(noise[k]) for k in euroc.IMU_NOISE_KEYS if k in noise}}, np.eye(4))
    if small.gt is not None:
        euroc.write_sensor_yaml(stage / "state_groundtruth_estimate0" / "sensor.yaml", {
            "sensor_type": "visual-inertial", "comment": f"hybrid-vio convert-bag {bag} {topics.gt} "
                                                         f"({small.gt.msgtype}), written as T_world_imu"}, np.eye(4))


# ---------------------------------------------------------------- inputs the bag does not hold
def parse_T_cam_imu(value: str) -> tuple[np.ndarray, str]:
    """The camera-IMU extrinsic T_cam_imu (4, 4) (maps IMU-frame points into the camera frame) and its source, from
    16 numbers (row-major; commas or spaces) or a YAML file holding `T_cam_imu` (top level or under `cam0`, as in
    Kalibr's camchain-imucam.yaml; 16 numbers or 4 rows of 4) or EuRoC's cam0 `T_BS` (T_imu_cam, inverted here)."""
    from hybrid_vio.config import load_yaml_mapping
    from hybrid_vio.conventions import se3_inverse
    from hybrid_vio.trajectory import check_rotations

    tokens = value.replace(",", " ").split()
    path = Path(value)
    if len(tokens) > 1 or not path.is_file():
        raw, key, invert, source = tokens, None, False, "--T-cam-imu"
    else:
        data = load_yaml_mapping(path)
        if isinstance(data.get("cam0"), dict) and "T_cam_imu" in data["cam0"]:
            raw, key, invert = data["cam0"]["T_cam_imu"], "cam0.T_cam_imu", False
        elif "T_cam_imu" in data:
            raw, key, invert = data["T_cam_imu"], "T_cam_imu", False
        elif isinstance(data.get("T_BS"), dict) and "data" in data["T_BS"]:
            raw, key, invert = data["T_BS"]["data"], "T_BS", True
        else:
            raise HybridVioError("no T_cam_imu (top level or under cam0) and no T_BS.data", path=path)
        source = f"{path} {key}" + (" (inverted)" if invert else "")
    try:
        T = np.array(raw, dtype=float).reshape(4, 4)
    except (TypeError, ValueError):
        where = dict(path=path, key=key) if key else {}
        raise HybridVioError("--T-cam-imu needs 16 numbers (row-major 4x4) or an existing YAML file that holds "
                             "them", **where) from None
    if not np.all(np.isfinite(T)) or not np.allclose(T[3], [0, 0, 0, 1]):
        raise HybridVioError(f"T_cam_imu must be finite with last row 0 0 0 1, got {T[3].tolist()}")
    check_rotations(T[None, :3, :3], "T_cam_imu rotation")
    return (se3_inverse(T) if invert else T), source


def read_imu_noise_file(path: str | Path) -> dict:
    """The noise densities and random walks of an IMU YAML (EuRoC's imu0/sensor.yaml and Kalibr's imu.yaml use the
    same keys: gyroscope_noise_density [rad/s/sqrt(Hz)], gyroscope_random_walk, accelerometer_noise_density
    [m/s^2/sqrt(Hz)], accelerometer_random_walk)."""
    from hybrid_vio.config import load_yaml_mapping
    from hybrid_vio.datasets.euroc import IMU_NOISE_KEYS
    data = load_yaml_mapping(path)
    noise = {}
    for key in IMU_NOISE_KEYS:
        if key in data:
            try:
                noise[key] = float(data[key])
            except (TypeError, ValueError):
                raise HybridVioError(f"not a number: {data[key]!r}", path=path, key=key) from None
            if not (np.isfinite(noise[key]) and noise[key] > 0):
                raise HybridVioError(f"must be a positive number, got {noise[key]}", path=path, key=key)
    if not noise:
        raise HybridVioError(f"holds none of {', '.join(IMU_NOISE_KEYS)}", path=path)
    return noise
