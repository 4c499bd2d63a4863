"""Outputs of `run` and `compare`: trajectory files, covariances, summary JSON, the paper-style table, plots."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from hybrid_vio.errors import GraphDiverged, HybridVioError
from hybrid_vio.formats import write_kitti_poses, write_tum
from hybrid_vio.fusion_noise import for_network
from hybrid_vio.io_utils import ascii_digits, check_output_dir, write_json
from hybrid_vio.online import MODES
from hybrid_vio.pipeline import (RESTART_NEEDS_FUSED, RunResult, checked_request, default_graph_config,
                                 diverged_stats, load_graph_config, run_sequence)

PAPER_KITTI = {"09": {"t_rel_pct": 8.68, "r_rel_deg_per_100m": 1.54},
               "10": {"t_rel_pct": 7.46, "r_rel_deg_per_100m": 2.26}}  # EMA-VIO, Table I of the paper


def vertical_axis(seq) -> int:
    """The world axis normal to the ground: y for KITTI's camera-0 world, else the one along gravity."""
    return int(np.argmax(np.abs(seq.gravity_world_m_s2)))


def _model(checkpoint, device: str = "cpu"):
    """The LoadedNetwork of a checkpoint (None for none) on `device` (a --device name)."""
    if checkpoint is None:
        return None
    from hybrid_vio.checkpoint import load_network
    from hybrid_vio.devices import resolve_device
    return load_network(checkpoint, resolve_device(device))


def _channels(net) -> int:
    return 1 if net is None else net.cfg.visual.image_channels


def _config_for(seq, data: Path, graph_config):
    """The EstimatorConfig that a `run` or `compare` of seq gives its graph modes: the YAML graph_config names,
    else the sequence's default (`default_graph_config`); `run_sequence` then applies the IMU-gap rule."""
    return load_graph_config(Path(graph_config) if graph_config else default_graph_config(seq, data))


def summarize(seq, result: RunResult) -> dict:
    """Metrics (with ground truth), run statistics, and the network covariance consistency."""
    from hybrid_vio.metrics import evaluate, four_dof_ups
    from hybrid_vio.uncertainty import consistency
    summary = {"sequence": seq.name, "mode": result.mode, "stats": result.stats}
    if seq.gt is not None:
        ups = up_directions(seq, _init_used(result.stats))
        up_gt, up_est = four_dof_ups(vertical_axis(seq), **ups)
        # what the 4-DoF ATE took (evaluate's --gt-up / --est-up reproduce it from the trajectory files)
        summary["up_directions"] = {"ground_truth": up_gt.tolist(),
                                    "estimate": up_est.tolist() if np.isfinite(up_est).all() else None}
        summary["metrics"] = evaluate(seq.gt, result.trajectory, vertical_axis(seq), **ups).as_dict()
        if result.smoothed is not None:
            summary["metrics_smoothed"] = evaluate(seq.gt, result.smoothed, vertical_axis(seq), **ups).as_dict()
        _leave_out_unaligned(summary)
        if result.net_pose6 is not None:
            c = consistency(result.net_pose6, result.net_var, seq.gt)
            c.pop("nees", None)
            summary["network_covariance"] = c
    return summary


UNALIGNED_METRICS = ("ate_m", "hpe_m")  # compare the estimate's world with the ground truth's as they are


GROUND_TRUTH_WORLD_STARTS = (None, "known")  # init_used of an estimate in the ground truth's world


def up_directions(seq, init_used: str | None) -> dict:
    """`metrics.evaluate`'s up_gt / up_est (3,) for an estimate of `seq` after the start `init_used` (a run's
    stats["init"]["used"], `OnlineVio.init_used`): up_gt against the sequence's gravity; up_est None for the ground
    truth's world (a known start), z for the gravity-aligned world of a still or moving start, NaN for network
    mode's camera-aligned one (no up known: no 4-DoF ATE)."""
    g = np.asarray(seq.gravity_world_m_s2, dtype=float)
    if init_used in GROUND_TRUTH_WORLD_STARTS:
        up_est = None
    elif init_used in ("static", "moving"):
        from graph.initialization import Z_UP
        up_est = Z_UP
    else:
        up_est = np.full(3, np.nan)
    return {"up_gt": -g / np.linalg.norm(g), "up_est": up_est}


def _init_used(stats: dict) -> str | None:
    return (stats.get("init") or {}).get("used")


def in_ground_truth_world(stats: dict) -> bool:
    """Whether a run's `stats` say it started in the ground truth's world (a known start), not in one of its own
    (still, moving, network mode's identity: gravity-aligned or camera-aligned, the first camera at the origin)."""
    return _init_used(stats) in GROUND_TRUTH_WORLD_STARTS


def _leave_out_unaligned(summary: dict) -> None:
    """After a start in its own world the unaligned ATE and horizontal error compare two different worlds: null,
    and `unaligned_metrics` says why."""
    if in_ground_truth_world(summary["stats"]):
        return
    for key in ("metrics", "metrics_smoothed"):
        for name in UNALIGNED_METRICS:
            if key in summary:
                summary[key][name] = None
    summary["unaligned_metrics"] = (f"left out: the {summary['stats']['init']['used']} start put the estimate in a "
                                    "world of its own; ate_se3_m, ate_sim3_m and ate_4dof_m are aligned, t_rel / "
                                    "r_rel and the RPE relative")


TRAJECTORY_FILES = ("trajectory_kitti.txt", "trajectory.tum")  # the online estimate: KITTI poses, TUM
SMOOTHED_FILES = ("smoothed_kitti.txt", "smoothed.tum")  # the smoothed one (graph modes), the same formats
RUN_FILES = (*TRAJECTORY_FILES, *SMOOTHED_FILES, "covariances.npz")


def write_run(out: Path, seq, result: RunResult, summary: dict) -> None:
    """KITTI + TUM trajectories (online, and smoothed for graph modes), covariances.npz, summary.json."""
    out.mkdir(parents=True, exist_ok=True)
    _write_trajectory(out, TRAJECTORY_FILES, result.trajectory)
    if result.smoothed is not None:
        _write_trajectory(out, SMOOTHED_FILES, result.smoothed)
    else:  # an earlier graph mode's, in a folder used again, would pass for this run's
        for name in SMOOTHED_FILES:
            (out / name).unlink(missing_ok=True)
    arrays = {"t_s": seq.cam_t_s}
    if result.cov_pose_body is not None:
        arrays["cov_pose_body_rot_trans"] = result.cov_pose_body
    if result.net_pose6 is not None:
        arrays["network_pose6"] = result.net_pose6
        arrays["network_var_pose6"] = result.net_var
    from hybrid_vio.io_utils import atomic_write
    with atomic_write(out / "covariances.npz", "wb") as handle:
        np.savez(handle, **arrays)
    write_json(out / "summary.json", {**summary, "out_dir": str(out)})


def _write_trajectory(out: Path, names: tuple[str, str], trajectory) -> None:
    kitti, tum = names
    write_kitti_poses(out / kitti, trajectory.poses)
    write_tum(out / tum, trajectory)


def write_run_without_result(out: Path, seq, mode: str, diverged: dict, stats: dict | None = None) -> None:
    """The folder of a run that diverged before it had frames to keep: summary.json with `stats.diverged` (and
    `stats`' other keys), and none of `write_run`'s other files (an earlier run's are removed: they would
    contradict it)."""
    out.mkdir(parents=True, exist_ok=True)
    for name in RUN_FILES:
        (out / name).unlink(missing_ok=True)
    write_json(out / "summary.json", {"sequence": seq.name, "mode": mode,
                                      "stats": {**(stats or {}), "diverged": diverged}, "out_dir": str(out)})


WORLD_FOLDER = "world_{}"  # the folder of world N >= 1 of a run with restarts, in the run's folder (world 0's)


def world_folder(out: Path, world: int) -> Path:
    return out if world == 0 else out / WORLD_FOLDER.format(world)


def _remove_other_worlds(out: Path, written: set[int]) -> None:
    """An earlier run's world folders in out that this run did not write: their run files go (they would pass for
    this run's), and the folder with them where nothing else is in it."""
    for folder in out.glob(WORLD_FOLDER.format("*")):
        number = folder.name[len(WORLD_FOLDER.format("")):]
        if not folder.is_dir() or not ascii_digits(number) or str(int(number)) != number \
                or int(number) in written:
            continue
        for name in (*RUN_FILES, "summary.json"):
            (folder / name).unlink(missing_ok=True)
        if not any(folder.iterdir()):
            folder.rmdir()


def run_and_write(data: Path, seq_name, mode, checkpoint, graph_config, imu_timing, out: Path, progress=True,
                  device: str = "cpu", init=None, restart: bool = False) -> dict:
    """`hybrid-vio run`: one mode on one sequence, its files in out; restart: start again after a divergence
    (`_write_worlds`). Returns the summary (with out_dir) of the first world kept."""
    from hybrid_vio.datasets import load_sequence
    check_output_dir(out)
    if restart and mode != "fused":
        raise HybridVioError(f"--restart-on-divergence: {RESTART_NEEDS_FUSED}")
    if mode != "imu" and checkpoint is None:
        raise HybridVioError(f"--mode {mode} needs --checkpoint")
    if mode == "imu":  # no network to run on it, but a device that is not there is still an error
        from hybrid_vio.devices import resolve_device
        resolve_device(device)
    # in imu mode too (on the CPU, and not used): a checkpoint given that is not one is an error all the same
    model = _model(checkpoint, device if mode != "imu" else "cpu")
    seq = load_sequence(data, seq_name, imu_timing, _channels(model if mode != "imu" else None))
    if init == "gt" and seq.gt is None:
        raise HybridVioError(f"--init gt needs ground truth, and sequence {seq.name} has none (use static, moving "
                             "or auto)", path=data)
    result = _run_or_divergence(seq, mode, model,
                                _config_for(seq, data, graph_config) if mode != "network" else None, progress, init,
                                restart)
    if isinstance(result, RunResult) and "worlds" in result.stats:  # it restarted
        return _write_worlds(out, seq, model, result)
    _remove_other_worlds(out, set())
    if isinstance(result, GraphDiverged):  # too early to keep frames: the folder says so, and holds no earlier run's
        write_run_without_result(out, seq, mode, diverged_without_result(seq, result))
        raise GraphDiverged(f"{result.what}; no frames kept ({out / 'summary.json'}: stats.diverged)",
                            frame=result.frame)
    summary = _score_and_write(out, seq, result, _fusion_noise_of(model, result))
    diverged = result.stats.get("diverged")
    if diverged is not None:  # what came before is written, and the run still fails
        first = result.stats["init"]["frames_before_start"]
        filled = f", those before frame {first} filled from the first estimate" if first else ""
        raise GraphDiverged(f"{diverged['why']}; frames 0-{len(result.trajectory) - 1} are written to {out}{filled} "
                            "(summary.json: stats.diverged)", frame=diverged["frame"])
    return {**summary, "out_dir": str(out)}


def _score_and_write(out: Path | None, seq, result: RunResult, fusion_noise: dict | None = None) -> dict:
    """The summary of result, scored on the frames it covers (with fusion_noise, the fused mode's model, where
    given), and its files in out (`write_run`; none without out)."""
    scored = frames_estimated(seq, result)
    summary = summarize(scored, result)
    if fusion_noise is not None:
        summary["fusion_noise"] = fusion_noise
    if out is not None:
        write_run(out, scored, result, summary)
    return summary


def _fusion_noise_of(model, result: RunResult) -> dict | None:
    """What `run` writes of the fusion noise model into a fused run's summary (None in the other modes)."""
    return for_network(model).to_dict() if result.mode == "fused" else None


def _write_worlds(out: Path, seq, model, result: RunResult) -> dict:
    """The files of a run that restarted: each world's in `world_folder` (world 0's in out) as `write_run` writes a
    run, scored on its own frames; a world that diverged before it kept enough estimates gets its summary.json
    only, one that never started (or started too near the stream's end) no folder. Every summary.json has
    `stats.worlds`. Returns the first world kept's summary, with next_worlds: the later ones'. A world folder
    another run left (`world_N` for a world this run did not write) loses its run files."""
    summaries, written = [], set()
    for world, outcome in world_outcomes(result):
        folder = world_folder(out, world)
        if isinstance(outcome, RunResult):
            summaries.append({**_score_and_write(folder, seq, outcome, _fusion_noise_of(model, outcome)),
                              "out_dir": str(folder)})
        else:
            write_run_without_result(folder, seq, result.mode, diverged_without_result(seq, outcome),
                                     {"world": world, "worlds": result.stats["worlds"]})
        written.add(world)
    _remove_other_worlds(out, written)
    return {**summaries[0], "next_worlds": summaries[1:]}


def world_outcomes(result: RunResult) -> list[tuple[int, RunResult | GraphDiverged]]:
    """(world, outcome) of each world of a run that restarted that started: its RunResult, or the GraphDiverged of
    one that diverged before it kept enough estimates; a world that never started, or started too near the
    stream's end, is left out. World 0 comes first: it started, since a restart follows its divergence."""
    kept = {r.world: r for r in (result, *result.next_worlds)}
    outcomes = []
    for entry in result.stats["worlds"]:
        world = entry["world"]
        if world in kept:
            outcomes.append((world, kept[world]))
        elif entry["ended"] is not None:
            outcomes.append((world, GraphDiverged(entry["ended"], frame=entry["diverged_at_frame"])))
    return outcomes


def frames_estimated(seq, result: RunResult):
    """The part of `seq` that `result` covers: all of it, frames 0..k-1 of a run that a divergence ended
    (`run_sequence(partial_on_divergence=True)`), or one world's frames of a run that restarted, which its metrics
    are scored on."""
    first, done = result.first_frame, len(result.trajectory)
    return seq if (first, done) == (0, len(seq)) else seq.frames(first, first + done)


# ---------------------------------------------------------------- compare
COMPARE_REPORT = "compare.json"  # in compare's --out, written once every run is done


def compare(data: Path, seq_names, checkpoint, graph_config=None, imu_timing=None, out: Path | None = None,
            progress=True, device: str = "cpu", restart: bool = False) -> dict:
    """Run network, fused and imu on each sequence; returns the JSON object of `compare --json`. restart: the
    fused runs start again after a divergence (`_restarted_row`)."""
    from hybrid_vio.datasets import load_sequence
    if out is not None:
        check_output_dir(out)
    model = _model(checkpoint, device)
    sequences = [load_sequence(data, name, imu_timing, _channels(model), seq_option="--seqs")  # checked before work
                 for name in seq_names]
    configs = []
    for name, seq in zip(seq_names, sequences):
        if seq.gt is None:
            raise HybridVioError(f"sequence {name} has no ground truth to compare against", path=data)
        for mode in MODES:  # what each mode needs (images, IMU), before any run or file
            checked_request(seq, mode, model if mode != "imu" else None, None, None)
        configs.append(_config_for(seq, data, graph_config))
    per_seq, runs = {}, {}
    if out is not None:  # an earlier report would stand beside this run's files if the run stops half-way
        (out / COMPARE_REPORT).unlink(missing_ok=True)
    for seq, cfg in zip(sequences, configs):
        results, per_seq[seq.name] = _compare_modes(seq, model, cfg, progress, out, restart)
        runs[seq.name] = (seq, results)
    report = {mode: _average(per_seq, mode) for mode in MODES}
    report["per_seq"] = per_seq
    # a run that restarted went on to the sequence's end: not a failure, but its row scores world 0 only
    report["diverged"] = [{"sequence": name, "mode": mode, **row[mode]["diverged"]} for name, row in per_seq.items()
                          for mode in MODES if "diverged" in row[mode] and "worlds" not in row[mode]]
    report["restarted"] = [{"sequence": name, "mode": mode, "worlds": row[mode]["worlds"]}
                           for name, row in per_seq.items() for mode in MODES if "worlds" in row[mode]]
    report["fusion_noise"] = for_network(model).to_dict()
    if out is not None:
        report["plots"] = write_compare_plots(out, runs, per_seq)
        write_json(out / COMPARE_REPORT, report)
    return report


def _compare_modes(seq, model, graph_config, progress: bool, out: Path | None, restart: bool = False
                   ) -> tuple[dict, dict]:
    """The three modes on one sequence: {mode: RunResult} of the runs that kept frames (world 0 of a run that
    restarted), and the sequence's rows of the report; with out, each mode's files in out/SEQ/MODE (`write_run`,
    or `write_run_without_result`; world N >= 1 of a run that restarted in its `world_folder`)."""
    results, rows, summaries = {}, {}, {}
    for mode in MODES:
        outcome = _run_or_divergence(seq, mode, model, graph_config, progress, restart=restart and mode == "fused")
        folder = out / seq.name / mode if out is not None else None
        restarted = isinstance(outcome, RunResult) and "worlds" in outcome.stats
        worlds = world_outcomes(outcome) if restarted else [(0, outcome)]
        figures = {}  # world -> its `_world_row` (a run that restarted)
        for world, world_outcome in worlds:
            where = world_folder(folder, world) if folder is not None else None
            row, summary = _compare_row(seq, mode, world_outcome, where,
                                        {"world": world, "worlds": outcome.stats["worlds"]} if restarted else None)
            if world == 0:
                rows[mode] = row
                if summary is not None:
                    summaries[mode], results[mode] = summary, world_outcome
            if restarted:
                figures[world] = _world_row(row, summary)
        if restarted:
            rows[mode]["worlds"] = _restarted_row(outcome.stats["worlds"], figures)
        if folder is not None:
            _remove_other_worlds(folder, {world for world, _ in worlds})
    rows["network_covariance"] = summaries.get("network", {}).get("network_covariance")
    return results, rows


def _compare_row(seq, mode: str, outcome: RunResult | GraphDiverged, folder: Path | None, stats: dict | None = None
                 ) -> tuple[dict, dict | None]:
    """(report row, summary) of one run or world of `compare`, scored on the frames it covers (summary None for one
    that diverged before it kept frames, whose summary.json gets `stats` besides); with a folder, its files
    there."""
    if isinstance(outcome, GraphDiverged):
        diverged = diverged_without_result(seq, outcome)
        if folder is not None:
            write_run_without_result(folder, seq, mode, diverged, stats)
        return _row_without_result(diverged), None
    summary = _score_and_write(folder, seq, outcome)
    return _row(summary), summary


WORLD_ROW_METRICS = ("t_rel_pct", "r_rel_deg_per_100m", "ate_se3_m", "ate_4dof_m", "rpe_trans_m", "rpe_rot_deg")


def _world_row(row: dict, summary: dict | None) -> dict:
    """What a restarted run's `worlds` list holds of one world's row and summary: its metrics on its own frames
    (`WORLD_ROW_METRICS`, which need no common world: relative or aligned), None for one that kept no frames."""
    metrics = (summary or {}).get("metrics") or {}
    return {**{k: metrics.get(k) for k in WORLD_ROW_METRICS}, "segments": row["segments"]}


def _restarted_row(entries: list, figures: dict) -> list:
    """A restarted run's `worlds`: each of `stats.worlds` (start, frames, where it ended) with its figures
    ({world: `_world_row`}; a world that never started gets those of one that kept no frames)."""
    no_figures = _world_row({"segments": 0}, None)
    return [{**entry, **figures.get(entry["world"], no_figures)} for entry in entries]


def _run_or_divergence(seq, mode: str, model, graph_config, progress: bool, init=None, restart: bool = False
                       ) -> RunResult | GraphDiverged:
    """One mode's run of `run` or `compare` (model and graph_config given to the modes that use them): what came
    before a divergence (`run_sequence(partial_on_divergence=True)`), or the GraphDiverged of a run that diverged
    before it had enough estimates to keep; restart: a run that starts again after each divergence
    (`run_sequence(restart_on_divergence=True)`)."""
    try:
        return run_sequence(seq, mode, model=model if mode != "imu" else None,
                            graph_config=graph_config if mode != "network" else None, progress=progress,
                            init=init, partial_on_divergence=True, restart_on_divergence=restart)
    except GraphDiverged as err:
        return err


def raise_for_divergence(report: dict, out: Path | None = None) -> None:
    """GraphDiverged in one line naming every run of a `compare` report that diverged, once its table and files are
    out (nothing where none did)."""
    if not report["diverged"]:
        return
    runs = "; ".join(f"sequence {d['sequence']} {d['mode']} mode, {_kept(d)}" for d in report["diverged"])
    where = f"{out / COMPARE_REPORT}" if out is not None else "--json"
    raise GraphDiverged(f"{len(report['diverged'])} run(s) diverged: {runs}; a row scores the frames it kept, the "
                        f"averages leave those modes out ({where}: 'diverged')")


def _kept(diverged: dict) -> str:
    """'frames 0-42 of 1000 kept (at frame 43)' from a row's `diverged`."""
    at = "at the stream's end" if diverged["frame"] is None else f"at frame {diverged['frame']}"
    return f"{_frames_kept_text(diverged)} of {diverged['frames_in_sequence']} kept ({at})"


def _frames_kept_text(diverged: dict) -> str:
    """'frames 0-42' (or 'no frames') from a row's `diverged`."""
    kept = diverged["frames_kept"]
    return f"frames 0-{kept - 1}" if kept else "no frames"


ROW_METRICS = ("t_rel_pct", "r_rel_deg_per_100m", "ate_m", "hpe_m", "step_error_pct")
DIVERGED_KEYS = ("frame", "frames_kept", "frames_in_sequence", "why")  # what a row keeps of `diverged_stats`


def _row(summary: dict) -> dict:
    m = summary["metrics"]
    row = {k: m[k] for k in (*ROW_METRICS, "segments")}
    row["per_length"] = m["per_length"]
    for k in ("frames_per_s", "real_time_factor", "gated", "accepted", "latency_ms_median"):
        if k in summary["stats"]:
            row[k] = summary["stats"][k]
    if "metrics_smoothed" in summary:
        row["t_rel_pct_smoothed"] = summary["metrics_smoothed"]["t_rel_pct"]
    if "diverged" in summary["stats"]:  # the metrics above score frames 0..frames_kept-1
        row["diverged"] = _row_diverged(summary["stats"]["diverged"])
    return row


def _row_diverged(diverged: dict) -> dict:
    return {k: diverged[k] for k in DIVERGED_KEYS}


def diverged_without_result(seq, err: GraphDiverged) -> dict:
    """stats["diverged"] of a run that diverged before it had estimates enough to keep."""
    return diverged_stats(err, 0, len(seq), 0)


def _row_without_result(diverged: dict) -> dict:
    """The row of a run that diverged before it had estimates enough to keep (its `diverged_without_result`): no
    metrics, and where and why."""
    return {**dict.fromkeys(ROW_METRICS), "segments": 0, "per_length": [], "diverged": _row_diverged(diverged)}


def _average(per_seq: dict, mode: str) -> dict:
    """The paper's 'average' row of one mode: the mean of the per-sequence values (not the devkit's pooled
    segments); None where the mode diverged on a sequence (`diverged_on` names them), since an average over
    fewer or shorter sequences than the other modes' would not compare with theirs."""
    rows = [row[mode] for row in per_seq.values()]
    diverged_on = [name for name, row in per_seq.items() if "diverged" in row[mode]]
    if diverged_on:
        return {**dict.fromkeys(ROW_METRICS), "diverged_on": diverged_on}
    out = {}
    for k in ROW_METRICS:
        values = [r[k] for r in rows if r[k] is not None]
        out[k] = float(np.mean(values)) if values else None
    return out


def _fmt(value, width: int, digits: int = 2) -> str:
    return f"{value:>{width}.{digits}f}" if value is not None and np.isfinite(value) else f"{'-':>{width}}"


def _fmt_share(covariance: dict) -> str:
    """'  97.9%  (96.5-99.0)' from a `consistency` dict; '-' where the run had no network covariances."""
    share, interval = covariance.get("share_in_95_ellipse"), covariance.get("share_in_95_ellipse_interval")
    if share is None:
        return f"{'-':>12}{'':16}"
    bounds = f"({100 * interval[0]:.1f}-{100 * interval[1]:.1f})" if interval else "-"
    return f"{share * 100:>11.1f}%{bounds:>16}"


def format_compare_table(report: dict) -> str:
    w = max([6] + [len(name) + 1 for name in report["per_seq"]])  # the names' column: 6 unless a name is longer
    header = f"{'seq':<{w}}" + "".join(f"{m + ' t_rel%':>15}{m + ' r_rel':>14}" for m in MODES) + \
             f"{'fused ATE m':>13}{'fused HPE m':>13}{'network step%':>15}{'fused step%':>13}{'cov in 95%':>12}" \
             f"{'(95% interval)':>16}"
    lines = [header, "-" * len(header)]

    def drift(row):  # r_rel to 3 decimals: a fused run's is 0.06-0.3 deg/100 m
        return "".join(f"{'restarted' if 'worlds' in row[m] else 'diverged':>15}{'-':>14}" if "diverged" in row[m]
                       else _fmt(row[m]["t_rel_pct"], 15) + _fmt(row[m]["r_rel_deg_per_100m"], 14, 3)
                       for m in MODES)

    def fused(row, key):  # a fused run that diverged scores fewer frames: not comparable, left out
        return None if "diverged" in row["fused"] else row["fused"].get(key)
    for name, row in report["per_seq"].items():
        lines.append(f"{name:<{w}}" + drift(row)
                     + _fmt(fused(row, "ate_m"), 13) + _fmt(fused(row, "hpe_m"), 13)
                     + _fmt(row["network"].get("step_error_pct"), 15) + _fmt(fused(row, "step_error_pct"), 13)
                     + _fmt_share(row.get("network_covariance") or {}))
    lines.append(f"{'avg':<{w}}" + drift(report)
                 + _fmt(report["fused"]["ate_m"], 13) + _fmt(report["fused"]["hpe_m"], 13)
                 + _fmt(report["network"].get("step_error_pct"), 15) + _fmt(report["fused"].get("step_error_pct"), 13))
    lines.append("t_rel in %, r_rel in deg/100 m (KITTI devkit, no alignment); avg = mean over sequences as in the "
                 "paper; step% = RMS frame-to-frame translation error over the mean distance per frame "
                 "(`metrics.step_error_pct`); cov in 95% = share of the network's relative-pose errors inside its 95% ellipse, with "
                 "its 95% interval (block bootstrap, `uncertainty.share_interval`)")
    for d in report.get("diverged", []):
        scored = "its row scores them" if d["frames_kept"] else "its row has no figures"
        lines.append(f"diverged: {d['why']}; {_kept(d)}, {scored}, left out of the {d['mode']} average")
    for r in report.get("restarted", []):
        lines.append(f"sequence {r['sequence']} {r['mode']} "
                     + restarts_line(r["worlds"], f"the report's per_seq.{r['sequence']}.{r['mode']}.worlds")
                     + f"; left out of the {r['mode']} average")
        lines += [f"  {_world_figures(w)}" for w in r["worlds"] if w["frames"] is not None]
    if "fusion_noise" in report:
        noise = report["fusion_noise"]
        lines.append(f"fused with the checkpoint's fusion noise model: {noise['label'] or noise['kind']}")
    return "\n".join(lines)


def restarts_line(worlds: list, where: str = "summary.json: stats.worlds") -> str:
    """'restarted 1 time(s) after a divergence: world 0 (frames 0-120, diverged at frame 121); world 1 (...) (where)'
    from a run's stats.worlds (a last world whose smoothed estimate ran away at finalize(): 'diverged at the
    stream's end')."""
    parts = []
    for w in worlds:
        frames = f"frames {w['frames'][0]}-{w['frames'][1]}" if w["frames"] else \
            ("no start" if w["start"] is None else "too few frames to keep")
        end = "" if w["ended"] is None else (", diverged at the stream's end" if w["diverged_at_frame"] is None
                                             else f", diverged at frame {w['diverged_at_frame']}")
        parts.append(f"world {w['world']} ({frames}{end})")
    return f"restarted {len(worlds) - 1} time(s) after a divergence: {'; '.join(parts)} ({where})"


def _world_figures(world: dict) -> str:
    """'world 1 (moving start, frames 25-80): t_rel 1.23 %, ATE 0.012 m SE(3)-aligned, RPE ...' of a restarted
    run's world: its own frames' figures, none of which needs the ground truth's world."""
    line = f"world {world['world']} ({world['start']} start, frames {world['frames'][0]}-{world['frames'][1]}):"
    figures = []
    if world["segments"] and world["t_rel_pct"] is not None:
        figures.append(f"t_rel {world['t_rel_pct']:.2f} %, r_rel {world['r_rel_deg_per_100m']:.3f} deg/100 m")
    if world["ate_se3_m"] is not None:
        figures.append(f"ATE {world['ate_se3_m']:.3f} m SE(3)-aligned")
    if world["rpe_trans_m"] is not None:
        figures.append(f"RPE {world['rpe_trans_m']:.4f} m / {world['rpe_rot_deg']:.4f} deg per frame")
    return f"{line} {', '.join(figures) or 'no figures'}"


def write_compare_plots(out: Path, runs: dict, per_seq: dict) -> list[str]:
    """Per sequence: top view and error vs distance of all modes; one figure of covariance calibration."""
    from hybrid_vio.plots import _pyplot, plot_errors_per_length, plot_top_view, save_figure
    from hybrid_vio.uncertainty import K_SIGMAS, consistency
    plt = _pyplot()
    written = []
    colors = {mode: f"C{i}" for i, mode in enumerate(MODES)}  # a mode's colour in every panel, whatever is missing
    for name, (seq, results) in runs.items():
        fig, axes = plt.subplots(1, 3, figsize=(17, 5))
        labels = {m: _plot_label(m, per_seq[name][m]) for m in results}
        plot_top_view(axes[0], {"ground truth": seq.gt, **{labels[m]: r.trajectory for m, r in results.items()}},
                      vertical_axis(seq), colors={labels[m]: colors[m] for m in results})
        axes[0].set_title(f"sequence {name}: top view")
        for mode in MODES:
            if per_seq[name][mode]["per_length"]:
                plot_errors_per_length(axes[1], axes[2], per_seq[name][mode]["per_length"], mode, colors[mode])
        axes[1].set_title("translation error vs segment length")
        axes[2].set_title("rotation error vs segment length")
        path = out / f"{name}_trajectories.png"
        save_figure(fig, path)
        plt.close(fig)
        written.append(str(path))
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    ks = np.array(K_SIGMAS)
    axes[0].plot(ks, [2 * _phi(k) - 1 for k in ks], "k--", label="Gaussian expectation")
    for name, (seq, results) in runs.items():
        if "network" not in results:
            continue
        c = consistency(results["network"].net_pose6, results["network"].net_var, seq.gt)
        if not c.get("pairs"):
            continue
        axes[0].plot(ks, [c["share_within_k_sigma"][f"{k:g}"] for k in ks], "o-", label=f"{name}")
        axes[1].hist(np.clip(c["nees"], 0, 60), bins=60, density=True, histtype="step", label=f"{name}")
    from scipy.stats import chi2
    x = np.linspace(0, 60, 300)
    axes[1].plot(x, chi2.pdf(x, 6), "k--", label="chi-square, 6 dof")
    axes[0].set_xlabel("k")
    axes[0].set_ylabel("share of errors within k sigma")
    axes[0].set_title("network covariance calibration (per component)")
    axes[1].set_xlabel("NEES of the relative pose (6 dof)")
    axes[1].set_title("NEES distribution")
    for ax in axes:
        ax.legend(fontsize=8)
        ax.grid(True, alpha=0.3)
    path = out / "covariance_calibration.png"
    save_figure(fig, path)
    plt.close(fig)
    written.append(str(path))
    return written


def _plot_label(mode: str, row: dict) -> str:
    """'imu', 'imu (diverged: frames 0-42)' for a run that a divergence cut short, or 'fused (world 0: frames 0-42,
    restarted)' for one that restarted (the top view draws world 0, in the ground truth's world)."""
    if "worlds" in row:
        return f"{mode} (world 0: {_frames_kept_text(row['diverged'])}, restarted)"
    return f"{mode} (diverged: {_frames_kept_text(row['diverged'])})" if "diverged" in row else mode


def _phi(k: float) -> float:
    import math
    return 0.5 * (1 + math.erf(k / math.sqrt(2)))
