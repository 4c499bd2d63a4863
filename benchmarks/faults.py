"""Fault suite: `run --mode fused` on a synthetic test sequence, clean and under each injected fault.

Faults are injected in memory by `hybrid_vio/faults.py` (pure functions returning a modified `Sequence`), or, for
outlier measurements, by `run_sequence(..., measurement_filter=...)` between the network and the graph. Faults a
valid `Sequence` cannot hold (repeated camera timestamps, NaN IMU samples) go through the boundary sanitisers of
`hybrid_vio/faults.py`, which drop them with a warning.

Scenarios (times from the first frame; the default test sequence is 50 s, 501 frames, 10 Hz camera, 100 Hz IMU):
    clean                  no fault
    single_drops_5pct      5% of the images missing, isolated (no two adjacent), seeded
    burst_drop_2s          every image of [20 s, 22 s) missing
    imu_gap_0.1s/0.5s/1s   the IMU samples of [20 s, 20 s + d) removed
    blackout_2s            the images of [30 s, 32 s) all zeros
    overexposed_2s         the images of [30 s, 32 s) times 6, clipped at 255
    ..._no_content_check   the two above with the pipeline's frame-content check off (`NetworkSource(
                           content_check=False)`): the network's measurements reach the gate, and its learned
                           variance (trained with blinding) has to say they are worth little
    outliers_5pct          5% of the network's measurements (seeded) moved by 0.5-2 m along and rotated by
                           0.05-0.3 rad about random axes, with the network's own variance kept (overconfident)
    duplicated_frames      1% of the frames delivered twice (same time, same image): the duplicate is dropped
    duplicated_timestamps  1% of the frames delivered with the previous frame's timestamp (a stuck clock): those
                           frames are dropped at the boundary (the sequence has fewer frames)
    jitter_2ms / jitter_10ms  camera timestamps with Gaussian jitter (sigma 2 / 10 ms), IMU on the true clock
    nan_imu_1pct           1% of the IMU samples hold a NaN: dropped at the boundary; a lone missing sample is
                           bridged, two or more in a row make the interval an IMU gap

Per scenario: completed (no exception), frames with a finite estimate / frames, KITTI devkit t_rel (%) of the
online fused trajectory (and ratio to the clean run's), plus ATE (m, no alignment) and per-frame RPE (m), since
a 50 s sequence holds only the devkit's shorter segments (100-400 m of a 450 m path). For the image faults: the
network's predicted translation variance inside the faulty stretch against elsewhere, and the gate's decisions
(accepted / gated, median squared Mahalanobis innovation) inside against elsewhere: which mechanism handled it.
For outliers: the share of corrupted and of clean measurements the gate rejected. The largest per-frame position
step error |dp_est - dp_gt| (m) shows a jump, if any. A scenario is "ok" (`graceful`) when it completed, every frame
has an estimate and t_rel is within GRACEFUL_RATIO (2x) of the clean run's; the exit status is 0 when all are ok.

Usage: python benchmarks/faults.py [--json] [--checkpoint CKPT] [--data DIR --seq NN] [--scenarios a b ...]
--json prints one object keyed by scenario (completed, frames_estimated, frames_total, t_rel_pct, and more).
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
import traceback
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

THREADS = 1  # the default of --threads: 1 keeps runs comparable on a busy machine

if __name__ == "__main__":  # OpenMP and BLAS read their settings once, when they load: set them from --threads first
    from hybrid_vio.threads import early_threads_from_argv
    early_threads_from_argv(sys.argv[1:], default=THREADS)

import numpy as np  # noqa: E402

from hybrid_vio.resources import checkpoint_path, config_path  # noqa: E402

DEFAULT_CHECKPOINT = checkpoint_path("ema_vio_synthetic.pt")
DEFAULT_SYNTHETIC = config_path("synthetic/default_test.yaml")
FAULT_START_S = 20.0
IMAGE_FAULT_START_S = 30.0
SEED = 7
NO_CHECK = "_no_content_check"  # scenario suffix: NetworkSource(content_check=False)
GRACEFUL_RATIO = 2.0  # a scenario "degrades gracefully" if t_rel stays within this factor of the clean run's


def default_cache() -> Path:
    base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
    return base / "hybrid-vio" / "faults" / "default_test"


def ensure_data(seq_name: str) -> Path:
    """Generate sequence seq_name of configs/synthetic/default_test.yaml into the cache (once); returns the root."""
    import hashlib

    from hybrid_vio.config import load_config
    from hybrid_vio.errors import HybridVioError
    from hybrid_vio.io_utils import write_json
    from hybrid_vio.synthetic.config import SyntheticDatasetConfig
    from hybrid_vio.synthetic.generate import generate_sequence

    root = default_cache()
    text = DEFAULT_SYNTHETIC.read_text()
    digest = hashlib.sha256(text.encode()).hexdigest()[:16]
    marker = root / f"{seq_name}.done.json"
    if marker.is_file() and json.loads(marker.read_text()).get("config_sha256") == digest:
        return root
    ds = load_config(DEFAULT_SYNTHETIC, SyntheticDatasetConfig)
    seq_cfg = next((s for s in ds.sequences if s.name == seq_name), None)
    if seq_cfg is None:
        raise HybridVioError(f"no sequence {seq_name} in the config", path=DEFAULT_SYNTHETIC)
    print(f"generating synthetic test sequence {seq_name} into {root} ...", file=sys.stderr)
    summary = generate_sequence(root, seq_cfg, ds, progress=False)
    write_json(marker, {"config": str(DEFAULT_SYNTHETIC), "config_sha256": digest, "summary": summary})
    return root


# ---------------------------------------------------------------- scenarios
def build_scenarios(seq):
    """name -> (sequence, measurement filter or None, image-fault frame mask or None)."""
    from hybrid_vio import faults as F
    n = len(seq)
    image_stretch = F.frames_between(seq, IMAGE_FAULT_START_S, 2.0)
    scen = {"clean": lambda: (seq, None, None),
            "single_drops_5pct": lambda: (F.drop_frames(seq, F.single_drop_frames(n, 0.05, SEED)), None, None),
            "burst_drop_2s": lambda: (F.drop_frame_burst(seq, FAULT_START_S, 2.0), None, None)}
    for d in (0.1, 0.5, 1.0):
        scen[f"imu_gap_{d:g}s"] = (lambda d=d: (F.remove_imu(seq, FAULT_START_S, d), None, None))
    scen["blackout_2s"] = lambda: (F.blackout(seq, IMAGE_FAULT_START_S, 2.0), None, image_stretch)
    scen["overexposed_2s"] = lambda: (F.overexpose(seq, IMAGE_FAULT_START_S, 2.0, gain=6.0), None, image_stretch)
    # the same without the frame-content check: what the network's learned variance and the gate do on their own
    scen[f"blackout_2s{NO_CHECK}"] = scen["blackout_2s"]
    scen[f"overexposed_2s{NO_CHECK}"] = scen["overexposed_2s"]
    scen["outliers_5pct"] = lambda: (seq, F.OutlierInjector(0.05, SEED), None)
    some = np.random.default_rng(SEED).choice(np.arange(1, n), size=max(1, n // 100), replace=False)
    scen["duplicated_frames"] = lambda: (F.sanitize_camera_stream(F.duplicate_frames(seq, some)), None, None)
    scen["duplicated_timestamps"] = lambda: (F.sanitize_camera_stream(F.repeat_timestamps(seq, some)),
                                             None, None)
    scen["jitter_2ms"] = lambda: (F.jitter_timestamps(seq, 0.002, SEED), None, None)
    scen["jitter_10ms"] = lambda: (F.jitter_timestamps(seq, 0.010, SEED), None, None)
    scen["nan_imu_1pct"] = lambda: (F.sanitize_imu(seq, F.nan_imu_samples(seq, 0.01, SEED)), None, None)
    return scen


# ---------------------------------------------------------------- one scenario
def gate_threshold(graph_config) -> float:
    """The gate's chi-square threshold (6 dof) of the squared Mahalanobis innovation."""
    from scipy.stats import chi2
    return float(chi2.ppf(graph_config.gate_probability, 6))


def gate_split(result, stretch: np.ndarray, threshold: float, gt=None) -> dict:
    """Network variance and gate decisions for pairs ending inside `stretch` (N,) bool frames against elsewhere.
    forced: accepted although outside the gate (the estimator's gate_max_consecutive rule). With the ground truth
    `gt` (Trajectory): also the share of the network's errors inside its 95% ellipse (is the variance honest?)."""
    from scipy.stats import chi2

    from hybrid_vio.uncertainty import pose6_errors
    pair_in = stretch[1:]  # pair (k-1, k) belongs to frame k
    var_t = result.net_var[:, :3].sum(axis=1)
    var_r = result.net_var[:, 3:].sum(axis=1)
    nees = np.full(len(var_t), np.nan)
    if gt is not None:
        nees = np.sum(pose6_errors(result.net_pose6, gt) ** 2 / result.net_var, axis=1)
    out = {}
    log = result.gate_log if result.gate_log is not None else np.zeros((0, 4))
    j = log[:, 1].astype(int)
    for name, mask in (("inside", pair_in), ("elsewhere", ~pair_in)):
        ok = mask & np.isfinite(var_t)
        in_log = mask[j - 1] if len(j) else np.zeros(0, bool)
        entries = log[in_log]
        out[name] = {"pairs": int(mask.sum()), "measurements": int(ok.sum()),
                     "net_var_trans_m2_median": float(np.median(var_t[ok])) if ok.any() else None,
                     "net_var_rot_rad2_median": float(np.median(var_r[ok])) if ok.any() else None,
                     "accepted": int((entries[:, 3] > 0.5).sum()), "gated": int((entries[:, 3] < 0.5).sum()),
                     "forced": int(((entries[:, 3] > 0.5) & (entries[:, 2] > threshold)).sum()),
                     "mahalanobis2_median": float(np.median(entries[:, 2])) if len(entries) else None,
                     "net_errors_in_95_ellipse": (float(np.mean(nees[ok] <= chi2.ppf(0.95, 6)))
                                                  if ok.any() and gt is not None else None)}
    return out


def run_scenario(name, make, model, graph_config, clean_t_rel=None) -> dict:
    from hybrid_vio.logs import WarningCollector
    from hybrid_vio.metrics import evaluate
    from hybrid_vio.pipeline import run_sequence
    from hybrid_vio.reporting import vertical_axis
    collector = WarningCollector()
    warnings = collector.messages
    row = {"completed": False, "frames_estimated": 0, "frames_total": None, "t_rel_pct": None}
    start = time.perf_counter()
    try:
        seq, measurement_filter, stretch = make()
        row["frames_total"] = len(seq)
        from hybrid_vio.fusion_noise import for_network
        from hybrid_vio.pipeline import NetworkSource
        source = NetworkSource(model, seq, content_check=not name.endswith(NO_CHECK))
        result = run_sequence(seq, "fused", source=source, graph_config=graph_config,
                              measurement_filter=measurement_filter, fusion_noise=for_network(model))
        finite = np.isfinite(result.trajectory.poses).all(axis=(1, 2))
        row.update(completed=True, frames_estimated=int(finite.sum()))
        m = evaluate(seq.gt, result.trajectory, vertical_axis(seq)).as_dict()
        row.update(t_rel_pct=m["t_rel_pct"], r_rel_deg_per_100m=m["r_rel_deg_per_100m"], segments=m["segments"],
                   ate_m=m["ate_m"], rpe_trans_m=m["rpe_trans_m"], path_length_m=m["path_length_m"])
        step_error = np.linalg.norm(np.diff(result.trajectory.positions, axis=0)
                                    - np.diff(seq.gt.positions, axis=0), axis=1)
        row["max_step_error_m"] = float(step_error.max())
        s = result.stats
        row.update(measurements=s.get("measurements", s.get("network_predictions")), accepted=s["accepted"],
                   gated=s["gated"], rebuilds=s["rebuilds"], imu_gap_intervals=s["imu_gap_intervals"],
                   frames_per_s=round(s["frames_per_s"], 1))
        if stretch is not None:
            row["stretch"] = gate_split(result, stretch, gate_threshold(graph_config), seq.gt)
        if measurement_filter is not None:
            row["outliers"] = outlier_split(result, measurement_filter.corrupted, gate_threshold(graph_config))
        log = result.gate_log if result.gate_log is not None else np.zeros((0, 4))
        row["gate_forced"] = int(((log[:, 3] > 0.5) & (log[:, 2] > gate_threshold(graph_config))).sum())
    except Exception as err:  # a fault suite reports a crash instead of dying on it
        row["error"] = f"{type(err).__name__}: {err}"
        row["traceback"] = traceback.format_exc(limit=4)
    collector.close()
    row["warnings"] = len(warnings)
    if warnings:
        row["first_warning"] = warnings[0]
    if clean_t_rel and row["t_rel_pct"] is not None:
        row["t_rel_vs_clean"] = row["t_rel_pct"] / clean_t_rel
    row["graceful"] = bool(row["completed"] and row["frames_estimated"] == row["frames_total"]
                           and row["t_rel_pct"] is not None
                           and (clean_t_rel is None or row["t_rel_pct"] <= GRACEFUL_RATIO * clean_t_rel))
    row["wall_s"] = round(time.perf_counter() - start, 1)
    return row


def outlier_split(result, corrupted: list[int], threshold: float) -> dict:
    """Gate decisions on the corrupted measurements and on the others; outside: d^2 above the threshold (gated
    or force-accepted)."""
    log = result.gate_log if result.gate_log is not None else np.zeros((0, 4))
    j = log[:, 1].astype(int)
    bad = np.isin(j, corrupted)
    return {"corrupted": len(corrupted), "corrupted_gated": int((log[bad, 3] < 0.5).sum()),
            "corrupted_outside_gate": int((log[bad, 2] > threshold).sum()),
            "clean_measurements": int((~bad).sum()), "clean_gated": int((log[~bad, 3] < 0.5).sum()),
            "clean_outside_gate": int((log[~bad, 2] > threshold).sum())}


# ---------------------------------------------------------------- main
def _sci(v) -> str:
    return "-" if v is None else f"{v:.2e}"


def _pct(v) -> str:
    return "-" if v is None else f"{100 * v:.0f}%"


def format_table(rows: dict) -> str:
    head = (f"{'scenario':<24}{'done':>5}{'frames':>10}{'t_rel %':>9}{'x clean':>8}{'ATE m':>8}{'RPE m':>8}"
            f"{'jump m':>8}{'meas':>6}{'gated':>6}{'forced':>7}{'gaps':>5}{'warn':>5}{'ok':>4}")
    lines = [head, "-" * len(head)]

    def f(v, w, d=2):
        return f"{v:>{w}.{d}f}" if isinstance(v, (int, float)) and v is not None and np.isfinite(v) else f"{'-':>{w}}"
    for name, r in rows.items():
        frames = f"{r['frames_estimated']}/{r['frames_total']}"
        lines.append(f"{name:<24}{('yes' if r['completed'] else 'NO'):>5}{frames:>10}{f(r['t_rel_pct'], 9)}"
                     f"{f(r.get('t_rel_vs_clean'), 8)}{f(r.get('ate_m'), 8)}{f(r.get('rpe_trans_m'), 8, 3)}"
                     f"{f(r.get('max_step_error_m'), 8, 3)}"
                     f"{r.get('measurements', '-'):>6}{r.get('gated', '-'):>6}{r.get('gate_forced', '-'):>7}"
                     f"{r.get('imu_gap_intervals', '-'):>5}"
                     f"{r['warnings']:>5}{('yes' if r['graceful'] else 'NO'):>4}")
        if "error" in r:
            lines.append(f"    error: {r['error']}")
        if "stretch" in r:
            s = r["stretch"]
            for part in ("inside", "elsewhere"):
                p = s[part]
                lines.append(f"    {part:<9} pairs {p['pairs']:>4}, measurements {p['measurements']:>4}, network var "
                             f"trans {f(p['net_var_trans_m2_median'], 0, 4).strip()} m^2 rot "
                             f"{_sci(p['net_var_rot_rad2_median'])} rad^2, in 95% ellipse "
                             f"{_pct(p['net_errors_in_95_ellipse'])}, gate accepted "
                             f"{p['accepted']} (forced {p['forced']}) gated {p['gated']}, median d^2 "
                             f"{f(p['mahalanobis2_median'], 0, 1).strip()}")
        if "outliers" in r:
            o = r["outliers"]
            lines.append(f"    gate rejected {o['corrupted_gated']} of {o['corrupted']} corrupted measurements "
                         f"({o['corrupted_outside_gate']} outside the gate) and {o['clean_gated']} of "
                         f"{o['clean_measurements']} clean ones ({o['clean_outside_gate']} outside)")
    lines.append("t_rel: KITTI devkit, online fused trajectory (a 50 s sequence has only the 100-400 m segments); "
                 "x clean: ratio to the clean run; ATE without alignment; RPE per frame (translation); jump: largest "
                 "per-frame position step error |dp_est - dp_gt|; meas: network measurements; gated: rejected by "
                 "the chi-square gate; forced: accepted outside the gate after gate_max_consecutive rejections; "
                 "gaps: IMU-gap intervals; ok: completed, every frame estimated, t_rel within "
                 f"{GRACEFUL_RATIO:g}x the clean run's")
    return "\n".join(lines)


def main(argv=None) -> int:
    from hybrid_vio.resources import user_checkpoint
    from hybrid_vio.threads import add_threads_argument, parse_args_setting_threads
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--json", action="store_true", help="print one JSON object keyed by scenario")
    p.add_argument("--checkpoint", default=None, type=user_checkpoint,
                   help=f"network checkpoint (default: {DEFAULT_CHECKPOINT})")
    p.add_argument("--data", default=None, help="KITTI-layout folder (default: generate default_test.yaml's "
                                                "sequence into ~/.cache/hybrid-vio/faults)")
    p.add_argument("--seq", default=None, help="sequence of --data (default: 00; a EuRoC folder's own)")
    p.add_argument("--graph-config", default=None)
    p.add_argument("--scenarios", nargs="+", default=None, help="run only these scenarios (clean always runs)")
    add_threads_argument(p, default=THREADS)
    args = parse_args_setting_threads(p, argv)

    from hybrid_vio.datasets import load_sequence, sequence_or_default
    from hybrid_vio.errors import HybridVioError
    from hybrid_vio.pipeline import default_graph_config, load_graph_config
    from hybrid_vio.checkpoint import load_network
    try:
        checkpoint = Path(args.checkpoint) if args.checkpoint else DEFAULT_CHECKPOINT
        if not checkpoint.is_file():
            raise HybridVioError("checkpoint not found (train one, or give --checkpoint)", path=checkpoint)
        data = Path(args.data) if args.data else ensure_data(args.seq or "00")
        seq = load_sequence(data, sequence_or_default(data, args.seq), None)
        model = load_network(checkpoint)
        graph_config = load_graph_config(Path(args.graph_config) if args.graph_config
                                         else default_graph_config(seq, data))
    except HybridVioError as err:
        print(f"faults: error: {err}", file=sys.stderr)
        return 2
    boundary_warnings = _BoundaryWarnings()
    logging.getLogger("hybrid_vio.sanitize").addHandler(boundary_warnings)
    scenarios = build_scenarios(seq)
    names = list(scenarios) if args.scenarios is None else ["clean"] + [s for s in args.scenarios if s != "clean"]
    unknown = [s for s in names if s not in scenarios]
    if unknown:
        print(f"faults: error: unknown scenario(s) {', '.join(unknown)}; known: {', '.join(scenarios)}",
              file=sys.stderr)
        return 2
    rows = {}
    for name in names:
        before = len(boundary_warnings.messages)
        rows[name] = run_scenario(name, scenarios[name], model, graph_config,
                                  rows["clean"]["t_rel_pct"] if "clean" in rows else None)
        extra = boundary_warnings.messages[before:]
        if extra:
            rows[name]["warnings"] += len(extra)
            rows[name]["boundary_warning"] = extra[0]
        rows[name].pop("traceback", None) if rows[name]["completed"] else None
        print(f"{name}: {'completed' if rows[name]['completed'] else 'FAILED'} in {rows[name]['wall_s']} s",
              file=sys.stderr)
    if args.json:
        print(json.dumps(rows))
    else:
        print(f"fault suite: sequence {seq.name} of {data}, checkpoint {checkpoint}, fused mode")
        print(format_table(rows))
    return 0 if all(r["graceful"] for r in rows.values()) else 1


class _BoundaryWarnings(logging.Handler):
    """Collects the boundary sanitisers' warnings (one per dropped kind of sample), for the table's count."""

    def __init__(self):
        super().__init__(logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())


if __name__ == "__main__":
    from hybrid_vio.cli import exit_code
    sys.exit(exit_code("faults.py", main))
