"""The KITTI-motion network against the targets of its acceptance (issue 15), on 07, 09 and 10 as --data holds them.

One network pass per sequence (`run_sequence(mode="network")`, the ground-truth start, as `hybrid-vio compare`),
then the targets:
- mean t_rel over 09 and 10 at most 7%, mean r_rel at most 3 deg/100 m (KITTI devkit, no alignment);
- the forward error's slope against the true forward motion (`covariance_analysis.analyse`, here on the pairs of
  the network run, as compare has them) within +-0.15 on 07, 09 and 10 (-1: the network predicts one speed
  whatever the true one);
- 93-97% of the network's relative-pose errors inside its 95% ellipse on 09 and on 10. Printed with the share's
  95% interval (`uncertainty.share_interval`): a road of 1,200-1,600 pairs measures the share to about +-2 points.
Each sequence's IMU is named (calib.yaml `imu_source`): on these machines 09 and 10 carry the simulated IMU, and the
acceptance check runs the same command on a folder rendered with their real IMU (`hybrid-vio generate
--kitti-motion KITTI --seqs 07 09 10 --out DIR`, with KITTI/imu/09.mat and 10.mat in place).

Usage: python benchmarks/acceptance_kitti_motion.py --data DIR [--checkpoint ema_vio_kitti_motion.pt] [--json]
       [--threads N]
Exit 0: every target met; 1: some target missed; 2: bad input (one line).
"""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
for path in (REPO, REPO / "benchmarks"):
    if str(path) not in sys.path:
        sys.path.insert(0, str(path))

if __name__ == "__main__":  # BLAS reads its thread count once, when numpy loads: set it from --threads first
    from hybrid_vio.threads import early_threads_from_argv
    early_threads_from_argv(sys.argv[1:])

import numpy as np  # noqa: E402

VALIDATION, TEST = ("07",), ("09", "10")


@dataclass(frozen=True)
class Targets:
    """Issue 15, criterion 5."""

    max_mean_t_rel_pct: float = 7.0
    max_mean_r_rel_deg_per_100m: float = 3.0
    max_abs_forward_slope: float = 0.15
    share_in_95_ellipse: tuple[float, float] = (0.93, 0.97)


def measure(data: Path, checkpoint: str, seqs=VALIDATION + TEST) -> dict:
    """{seq: {'imu_source', 't_rel_pct', 'r_rel_deg_per_100m', 'forward_slope', 'share_in_95_ellipse',
    'share_interval'}} of the network alone on each sequence of data."""
    from covariance_analysis import analyse
    from hybrid_vio.checkpoint import load_network
    from hybrid_vio.conventions import matrix_to_pose6
    from hybrid_vio.datasets import load_sequence
    from hybrid_vio.datasets.kitti import imu_source
    from hybrid_vio.errors import HybridVioError
    from hybrid_vio.pipeline import run_sequence
    from hybrid_vio.reporting import summarize
    net = load_network(checkpoint)
    sequences = [load_sequence(data, name, None, net.cfg.visual.image_channels) for name in seqs]
    out = {}
    for name, seq in zip(seqs, sequences):
        if seq.gt is None:
            raise HybridVioError(f"sequence {name} has no ground truth", path=data)
        result = run_sequence(seq, "network", model=net)
        summary = summarize(seq, result)
        cov = summary["network_covariance"]
        if summary["metrics"]["t_rel_pct"] is None or cov["pairs"] < 3:
            raise HybridVioError(f"sequence {name} is too short for the targets ({cov['pairs']} network pairs; "
                                 "the drift needs 100 m of it)", path=data)
        fit = analyse(result.net_pose6, result.net_var, matrix_to_pose6(seq.gt.relative()))["forward_fit"]
        out[name] = {"imu_source": imu_source(data, name), "t_rel_pct": summary["metrics"]["t_rel_pct"],
                     "r_rel_deg_per_100m": summary["metrics"]["r_rel_deg_per_100m"], "forward_slope": fit["slope"],
                     "share_in_95_ellipse": cov["share_in_95_ellipse"],
                     "share_interval": cov["share_in_95_ellipse_interval"]}
    return out


def check(figures: dict, targets: Targets = Targets()) -> list[dict]:
    """One row per target: {'target', 'value', 'wanted', 'met'}; figures as `measure` returns them."""
    mean_t = float(np.mean([figures[s]["t_rel_pct"] for s in TEST]))
    mean_r = float(np.mean([figures[s]["r_rel_deg_per_100m"] for s in TEST]))
    lo, hi = targets.share_in_95_ellipse
    rows = [{"target": "mean t_rel 09, 10", "value": f"{mean_t:.2f}%", "wanted": f"<= {targets.max_mean_t_rel_pct:g}%",
             "met": mean_t <= targets.max_mean_t_rel_pct},
            {"target": "mean r_rel 09, 10", "value": f"{mean_r:.2f} deg/100 m",
             "wanted": f"<= {targets.max_mean_r_rel_deg_per_100m:g}",
             "met": mean_r <= targets.max_mean_r_rel_deg_per_100m}]
    for seq in VALIDATION + TEST:
        slope = figures[seq]["forward_slope"]
        rows.append({"target": f"forward slope {seq}", "value": f"{slope:+.2f}",
                     "wanted": f"within +-{targets.max_abs_forward_slope:g}",
                     "met": abs(slope) <= targets.max_abs_forward_slope})
    for seq in TEST:
        share, interval = figures[seq]["share_in_95_ellipse"], figures[seq]["share_interval"]
        bounds = (f"95% interval {100 * interval[0]:.1f}-{100 * interval[1]:.1f}" if interval
                  else "too short for an interval")
        rows.append({"target": f"in 95% ellipse {seq}", "value": f"{100 * share:.1f}% ({bounds})",
                     "wanted": f"{100 * lo:g}-{100 * hi:g}%", "met": lo <= share <= hi})
    return rows


def main(argv=None) -> int:
    from hybrid_vio.errors import HybridVioError
    from hybrid_vio.resources import user_checkpoint
    from hybrid_vio.threads import add_threads_argument, parse_args_setting_threads
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", required=True, help="KITTI-layout folder with KITTI motion 07, 09 and 10")
    parser.add_argument("--checkpoint", default="ema_vio_kitti_motion.pt", type=user_checkpoint)
    parser.add_argument("--json", action="store_true", help="print the figures and the targets as one JSON object")
    add_threads_argument(parser)
    args = parse_args_setting_threads(parser, argv)
    try:
        figures = measure(Path(args.data), args.checkpoint)
    except HybridVioError as err:
        print(f"acceptance_kitti_motion: {err}", file=sys.stderr)
        return 2
    rows = check(figures)
    if args.json:
        print(json.dumps({"figures": figures, "targets": rows}))
    else:
        print("IMU: " + ", ".join(f"{seq} {f['imu_source']}" for seq, f in figures.items()))
        for row in rows:
            print(f"{row['target']:<20} {row['value']:<34} wanted {row['wanted']:<14} "
                  f"{'met' if row['met'] else 'MISSED'}")
    return 0 if all(row["met"] for row in rows) else 1


if __name__ == "__main__":
    from hybrid_vio.cli import exit_code
    sys.exit(exit_code("acceptance_kitti_motion.py", main))
