"""The figures each shipped checkpoint gives (README's result tables), kept next to it as NAME.json.

For every sequence of a checkpoint's test set: t_rel % and r_rel deg/100 m of the three modes, the fused ATE and
horizontal error (m), and the share of the network's relative-pose errors inside its 95% ellipse, from
`hybrid_vio.reporting.compare` (what `hybrid-vio demo` / `hybrid-vio compare` print). README quotes these files;
`tests/test_checkpoints.py` checks that README does and (slow) that a fresh run reproduces them within the file's
tolerance.

Usage: python benchmarks/checkpoint_figures.py ema_vio_synthetic [--data DIR] [--write] [--json]
       python benchmarks/checkpoint_figures.py ema_vio_kitti_motion --data data/kitti_motion [--write]
       (ema_vio_synthetic: the demo's test set, built into runs/demo/data if --data is not given; ema_vio_kitti_motion:
       a folder with KITTI-motion sequences 09 and 10, or --kitti ../shared/data/kitti to render them into
       runs/checkpoint_figures/kitti_motion first). Without --write: the run against the file, exit 1 on a
       difference beyond the tolerance. --write: replace the file's figures by this run's.

The figures hold for the IMU the file names (`imu_source`: the simulated one for both test sets here). --kitti
renders 09 and 10 with the simulated IMU even where the KITTI folder holds their real IMU (the acceptance
machines); --data with another IMU than the file's is not compared (exit 2) and --json prints its figures instead.
A run whose graph diverges ends the check with exit 2 (`reporting.raise_for_divergence`).
"""
from __future__ import annotations

import argparse
import datetime
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

TEST_SETS = {
    "ema_vio_synthetic": {
        "sequences": ["00", "01", "02"],
        "command": "hybrid-vio demo --json",
        "data": "the demo's synthetic test set (configs/synthetic/default_test.yaml, rendered by the demo)"},
    "ema_vio_kitti_motion": {
        "sequences": ["09", "10"],
        "command": "hybrid-vio generate --kitti-motion ../shared/data/kitti --seqs 09 10 --out data/kitti_motion && "
                   "hybrid-vio compare --data data/kitti_motion --seqs 09 10 --checkpoint ema_vio_kitti_motion.pt "
                   "--json",
        "data": "KITTI motion 09 and 10: rendered images along the real ground truth, simulated IMU"},
}
IMU_SOURCE = "simulated"  # the IMU --kitti renders 09 and 10 with: that of the shipped figures
# Same code, same data: the figures repeat to the digit with 1 or 2 threads here; the tolerance leaves room for
# other CPUs and library builds (a different last bit can flip one gate decision).
TOLERANCE = {"relative": 0.03, "absolute": 0.03}


def figures(report: dict) -> dict:
    """Per sequence, from a compare report: {seq: {mode: {t_rel_pct, r_rel_deg_per_100m}, 'fused_ate_m',
    'fused_hpe_m', 'share_in_95_ellipse'}}."""
    from hybrid_vio.online import MODES  # here: numpy loads only after main() has set the threads
    out = {}
    for seq, row in report["per_seq"].items():
        entry = {mode: {k: _round(row[mode][k]) for k in ("t_rel_pct", "r_rel_deg_per_100m")} for mode in MODES}
        entry["fused_ate_m"] = _round(row["fused"]["ate_m"])
        entry["fused_hpe_m"] = _round(row["fused"]["hpe_m"])
        share = (row.get("network_covariance") or {}).get("share_in_95_ellipse")
        entry["share_in_95_ellipse"] = None if share is None else round(float(share), 4)
        out[seq] = entry
    return out


def _round(value):
    return None if value is None else round(float(value), 5)  # 5: README quotes 3 decimals, rounded once


def differences(expected: dict, got: dict, tolerance: dict) -> list[str]:
    """'seq key: expected x, got y' for every figure outside abs + rel * |expected|."""
    out = []

    def walk(exp, val, where):
        if isinstance(exp, dict):
            for k, v in exp.items():
                walk(v, (val or {}).get(k), f"{where} {k}".strip())
            return
        if exp is None or val is None:
            if exp != val:
                out.append(f"{where}: expected {exp}, got {val}")
            return
        if abs(val - exp) > tolerance["absolute"] + tolerance["relative"] * abs(exp):
            out.append(f"{where}: expected {exp}, got {val}")

    walk(expected, got, "")
    return out


def figures_path(name: str) -> Path:
    from hybrid_vio.resources import checkpoint_figures_path, checkpoint_path
    return checkpoint_figures_path(checkpoint_path(name))


def measure(name: str, data: Path) -> dict:
    """Run compare with the shipped checkpoint on its test set in data; returns `figures`."""
    from hybrid_vio.reporting import compare, raise_for_divergence
    from hybrid_vio.resources import checkpoint_path
    report = compare(data, TEST_SETS[name]["sequences"], str(checkpoint_path(name)), progress=False)
    raise_for_divergence(report)  # figures of runs cut short would not compare with the file's
    return figures(report)


def demo_data(root: Path) -> Path:
    from hybrid_vio.commands.demo import DEMO_DATASET_CONFIG, ensure_dataset
    from hybrid_vio.resources import user_config
    ensure_dataset(user_config(DEMO_DATASET_CONFIG), root, progress=False)
    return root


def imu_sources(data: Path, seqs) -> dict:
    """{seq: 'real' | 'simulated' | 'none'} of the sequences of data (`datasets.kitti.imu_source`); HybridVioError
    naming the first one data does not hold."""
    from hybrid_vio.datasets.kitti import check_sequences_exist, imu_source
    check_sequences_exist(data, seqs, "test sequence")
    return {seq: imu_source(data, seq) for seq in seqs}


def kitti_motion_data(kitti_dir: Path, root: Path) -> Path:
    """KITTI motion 09 and 10 rendered into root with the simulated IMU, as the file's figures, whatever
    kitti_dir/imu holds (an empty folder stands in for it); an earlier render there is reused if it matches."""
    from hybrid_vio.synthetic.generate import generate_kitti_motion
    seqs = TEST_SETS["ema_vio_kitti_motion"]["sequences"]
    rendered = all((root / "poses" / f"{s}.txt").is_file() for s in seqs)
    if not rendered or set(imu_sources(root, seqs).values()) != {IMU_SOURCE}:
        no_imu = root / "no_real_imu"
        no_imu.mkdir(parents=True, exist_ok=True)
        generate_kitti_motion(kitti_dir, seqs, root, imu_dir=no_imu, progress=False, overwrite=True)
    return root


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("name", choices=sorted(TEST_SETS))
    parser.add_argument("--data", default=None, help="folder holding the test sequences")
    parser.add_argument("--kitti", default=None, help="KITTI folder (poses/) to render KITTI motion 09/10 from")
    parser.add_argument("--write", action="store_true", help="write this run's figures into NAME.json")
    parser.add_argument("--json", action="store_true")
    from hybrid_vio.threads import add_threads_argument, parse_args_setting_threads
    add_threads_argument(parser)
    args = parse_args_setting_threads(parser, argv)
    if args.data:
        data = Path(args.data)
    elif args.name == "ema_vio_synthetic":
        data = demo_data(REPO / "runs" / "demo" / "data")
    elif args.kitti:
        data = kitti_motion_data(Path(args.kitti), REPO / "runs" / "checkpoint_figures" / "kitti_motion")
    else:
        parser.error("ema_vio_kitti_motion needs --data or --kitti")
    from hybrid_vio.errors import HybridVioError
    path = figures_path(args.name)
    expected = json.loads(path.read_text())
    try:
        sources = imu_sources(data, TEST_SETS[args.name]["sequences"])
    except HybridVioError as err:
        print(f"checkpoint_figures: {err}", file=sys.stderr)
        return 2
    other_imu = {seq: source for seq, source in sources.items() if source != expected["imu_source"][seq]}
    if other_imu and (args.write or not args.json):
        found = " ".join(f"{seq} ({source} IMU)" for seq, source in other_imu.items())
        wanted = " ".join(f"{seq} {expected['imu_source'][seq]}" for seq in other_imu)
        print(f"checkpoint_figures: {found} in {data}: the figures of {path.name} are for another IMU ({wanted}), so "
              "there is nothing to compare or write (--json prints this data's figures)", file=sys.stderr)
        return 2
    got = measure(args.name, data)
    if args.write:
        from hybrid_vio.io_utils import write_json
        write_json(path, {"checkpoint": f"{args.name}.pt", "command": TEST_SETS[args.name]["command"],
                          "data": TEST_SETS[args.name]["data"], "imu_source": sources,
                          "measured": datetime.date.today().isoformat(), "tolerance": TOLERANCE, "figures": got})
        print(f"wrote {path}")
        return 0
    diff = differences(expected["figures"], got, expected["tolerance"]) if not other_imu else None
    if args.json:
        print(json.dumps({"figures": got, "imu_source": sources, "differences": diff}))
    else:
        print("\n".join(diff) if diff else f"{args.name}: every figure of {path.name} reproduced")
    return 1 if diff else 0


if __name__ == "__main__":
    from hybrid_vio.cli import exit_code
    sys.exit(exit_code("checkpoint_figures.py", main))
