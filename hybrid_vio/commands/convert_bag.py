"""`hybrid-vio convert-bag`: a ROS 1 or ROS 2 bag -> the EuRoC ASL layout (`hybrid_vio.datasets.rosbag`)."""
from __future__ import annotations

import argparse
import logging


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "convert-bag", help="convert a ROS 1 / ROS 2 bag into the EuRoC ASL layout",
        description="Reads the image, IMU and (optional) ground-truth topics of a ROS 1 .bag (several for a split "
                    "recording) or a ROS 2 bag folder and writes OUT/mav0 in the EuRoC ASL layout: cam0 grey PNGs "
                    "named by their ns time, imu0/data.csv, state_groundtruth_estimate0/data.csv, and sensor.yaml "
                    "files (intrinsics from the CameraInfo next to the image topic, T_BS from /tf_static or "
                    "--T-cam-imu). `hybrid-vio run --data OUT` reads the result. Needs the rosbags package.")
    p.add_argument("bag", nargs="+", metavar="BAG", help="ROS 1 .bag file(s) or a ROS 2 bag folder")
    p.add_argument("--image-topic", required=True, help="sensor_msgs/Image or CompressedImage topic (cam0)")
    p.add_argument("--imu-topic", required=True, help="sensor_msgs/Imu topic")
    p.add_argument("--gt-topic", default=None,
                   help="ground truth: PoseStamped, PoseWithCovarianceStamped, TransformStamped or Odometry topic")
    p.add_argument("--camera-info-topic", default=None,
                   help="sensor_msgs/CameraInfo topic (default: <namespace>/camera_info next to the image topic)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (gets DIR/mav0)")
    p.add_argument("--overwrite", action="store_true", help="replace DIR/mav0 when DIR is not empty")
    p.add_argument("--time-source", choices=("header", "receive"), default="header",
                   help="message times: header stamps (default) or the time the bag received each message")
    p.add_argument("--T-cam-imu", dest="T_cam_imu", default=None, metavar="'16 NUMBERS'|YAML",
                   help="camera-IMU extrinsic (maps IMU-frame points into the camera frame): 16 numbers, row-major, "
                        "in ONE quoted argument (spaces or commas: --T-cam-imu '1 0 0 0 ...'), or a YAML file "
                        "(Kalibr camchain-imucam.yaml, a file with T_cam_imu, or a EuRoC cam0 sensor.yaml's T_BS); "
                        "default: /tf_static, else the identity with a warning")
    p.add_argument("--intrinsics", type=float, nargs=4, default=None, metavar=("FX", "FY", "CX", "CY"),
                   help="pinhole intrinsics [px] for bags without CameraInfo (overrides it)")
    p.add_argument("--distortion", type=float, nargs="+", default=(), metavar="K",
                   help="with --intrinsics: radial-tangential k1 k2 p1 p2 [k3]")
    p.add_argument("--rectified", action=argparse.BooleanOptionalAction, default=None,
                   help="intrinsics from CameraInfo's P without distortion (default: for image_rect* topics)")
    p.add_argument("--imu-noise", default=None, metavar="YAML",
                   help="IMU noise densities / random walks for imu0/sensor.yaml (EuRoC sensor.yaml or Kalibr "
                        "imu.yaml keys)")
    p.add_argument("--mono16-bits", type=int, default=16, metavar="N",
                   help="bit depth of mono16 images and 16-bit PNGs (10, 12, ...): grey = pixel >> (N - 8); default 16")
    p.add_argument("--clip-to-gt", action="store_true",
                   help="write only the images inside the ground truth's time span")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args) -> int:
    from hybrid_vio.datasets.rosbag import (BagTopics, ConvertOptions, convert_bag, parse_T_cam_imu,
                                            read_imu_noise_file)
    from hybrid_vio.errors import HybridVioError

    if args.distortion and args.intrinsics is None:
        raise HybridVioError("--distortion needs --intrinsics")
    T_cam_imu, T_source = parse_T_cam_imu(args.T_cam_imu) if args.T_cam_imu else (None, "")
    options = ConvertOptions(
        time_source=args.time_source, T_cam_imu=T_cam_imu, T_cam_imu_source=T_source,
        intrinsics=tuple(args.intrinsics) if args.intrinsics else None, distortion=tuple(args.distortion),
        imu_noise=read_imu_noise_file(args.imu_noise) if args.imu_noise else None, rectified=args.rectified,
        mono16_bits=args.mono16_bits, clip_to_gt=args.clip_to_gt, overwrite=args.overwrite,
        progress=not args.no_progress)
    topics = BagTopics(args.image_topic, args.imu_topic, args.gt_topic, args.camera_info_topic)
    report = convert_bag(args.bag, args.out, topics, options)

    for warning in report.warnings:
        logging.getLogger(__name__).warning(warning)
    print(f"converted {report.bag} (ROS {report.ros_version}): {report.messages} messages in {report.wall_s:.1f} s "
          f"({report.messages / max(report.wall_s, 1e-9):.0f} messages/s), {report.span_s:.3f} s of data")
    for t in report.topics:
        rate = f", {t.median_rate_hz:.1f} Hz" if t.median_rate_hz == t.median_rate_hz else ""
        latency = f", receive - header {t.latency_ms:.1f} ms" if t.latency_ms == t.latency_ms else ""
        detail = f" ({t.detail})" if t.detail else ""
        print(f"  {t.role:<11} {t.topic}: {t.read} read, {t.written} written{rate}{latency}{detail}")
    print(f"  intrinsics: {report.camera_source}; cam0 T_BS: {report.extrinsic_source}")
    print(f"written to {report.out / 'mav0'}")
    return 0
