"""The fusion noise models that `hybrid-vio fit-fusion` compared on validation, evaluated on other sequences.

Reads the table a checkpoint stores (`fusion_fit`, written by fit-fusion on the checkpoint's validation sequences),
runs the network once over the given sequences, replays the fused graph under each model and prints, per model,
the fused online t_rel / r_rel (per sequence and pooled), the share of the network's errors inside the 95% ellipse
of the variance the model implies, and the graph's own 1 s relative-motion consistency. Reporting only: nothing
is fitted or chosen here, so it may read test sequences.

Usage: python benchmarks/fusion_models.py --checkpoint CKPT --data DIR --seqs 09 10 [--models summary|all]
       [--model NAME ...] [--by-turn] [--json] [--threads N]
  summary: the per-frame baseline, the autocorrelation inflation, the best inflated grid point and the best
  correlated model (best by the validation score), and the chosen model. --model: these rows of the table instead
  (their names, e.g. "grid txy1 tz1000 r1000").
  --by-turn: then, per model and sequence, the fused step error on straight stretches, gentle curves and turns:
  frames binned by how much the ground truth turns in the TURN_WINDOW_S around them
  (`metrics.rotation_around_pairs`). A model that trusts the network's translation across the optical axis far
  more than along it jumps most on gentle curves (docs/experiments.md).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

TURN_WINDOW_S = 3.0
TURN_BINS_RAD = (0.0, 0.01, 0.03, 0.1, float("inf"))


def summary_rows(table: list[dict]) -> list[dict]:
    """The rows of the validation table (the chosen one first) that summarise the comparison: the chosen, the
    baselines, and per family (grid, correlated) the best score and the best robust score (a family the fit's
    grid did not hold, as the decades grid holds no correlated models, is left out)."""
    picks = [table[0]]
    for wanted in ("per_frame", "autocorrelation"):
        picks += [r for r in table if r["name"] == wanted]
    for prefix in ("grid", "correlated"):
        family = [r for r in table if r["name"].startswith(prefix)]
        if not family:
            continue
        picks += [min(family, key=lambda r: r["score"])]
        picks += [min((r for r in family if r.get("robust", True)), key=lambda r: r["score"], default=family[0])]
    unique = {r["name"]: r for r in picks}
    return list(unique.values())


def named_rows(table: list[dict], names: list[str]) -> list[dict]:
    """The rows of the table with these names, in the order given; an unknown name is an error naming a few."""
    from hybrid_vio.errors import HybridVioError
    by_name = {r["name"]: r for r in table}
    missing = [n for n in names if n not in by_name]
    if missing:
        raise HybridVioError(f"no model {missing[0]!r} in the checkpoint's fusion_fit table (it has "
                             f"{', '.join(list(by_name)[:4])}, ...; {len(by_name)} in all)")
    return [by_name[n] for n in names]


def step_error_by_turn(seq, trajectory, window_s: float = TURN_WINDOW_S, edges=TURN_BINS_RAD) -> list[dict]:
    """Per bin of `metrics.rotation_around_pairs` over window_s (lo, hi rad): the frame pairs in it, the RMS
    step error (m), the mean true step (m) and the step error %."""
    import numpy as np

    from hybrid_vio.metrics import frame_step_errors, rotation_around_pairs, step_error_pct
    step, dist = frame_step_errors(seq.gt, trajectory)
    frames = int(round(window_s / np.median(np.diff(seq.cam_t_s))))
    turn = rotation_around_pairs(seq.gt, frames)
    out = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (turn >= lo) & (turn < hi) & np.isfinite(step)
        out.append({"lo_rad": lo, "hi_rad": hi, "pairs": int(m.sum()),
                    "rms_step_error_m": float(np.sqrt(np.mean(step[m] ** 2))) if m.any() else float("nan"),
                    "mean_step_m": float(dist[m].mean()) if m.any() else float("nan"),
                    "step_error_pct": step_error_pct(step[m], dist[m])})
    return out


def _turn_tables(cached, rows) -> dict:
    """{model name: {sequence: step_error_by_turn}} of the fused online estimate, each cached sequence replayed."""
    from hybrid_vio.fusion_fit import ReplaySource
    from hybrid_vio.fusion_noise import FusionNoiseModel
    from hybrid_vio.pipeline import run_sequence
    out = {}
    for row in rows:
        model = FusionNoiseModel.from_dict(row["model"])
        out[row["name"]] = {c.seq.name: step_error_by_turn(c.seq, run_sequence(
            c.seq, "fused", graph_config=c.graph_config, source=ReplaySource(c.pose6, c.var),
            fusion_noise=model).trajectory) for c in cached}
    return out


def _print_turn_tables(tables: dict) -> None:
    print(f"\nfused step error % by how much the ground truth turns in the {TURN_WINDOW_S:g} s around each frame "
          "(pairs, rms step error m / mean step m):")
    for name, per_seq in tables.items():
        for seq, bins in per_seq.items():
            print(f"  {name:<26} {seq:<4}" + "".join(
                f"  {b['lo_rad']:g}-{b['hi_rad']:g} rad: {b['step_error_pct']:5.1f}% "
                f"({b['pairs']}, {b['rms_step_error_m']:.2f} / {b['mean_step_m']:.2f})" for b in bins))


def main(argv=None) -> int:
    from hybrid_vio.resources import user_checkpoint
    from hybrid_vio.threads import add_threads_argument, parse_args_setting_threads
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True, type=user_checkpoint)
    parser.add_argument("--data", required=True)
    parser.add_argument("--seqs", nargs="+", required=True)
    parser.add_argument("--models", choices=("summary", "all"), default="summary")
    parser.add_argument("--model", action="append", metavar="NAME",
                        help="a row of the checkpoint's table by name (repeatable; instead of --models)")
    parser.add_argument("--by-turn", action="store_true",
                        help="also the fused step error on straight stretches, gentle curves and turns")
    parser.add_argument("--json", action="store_true")
    add_threads_argument(parser)
    args = parse_args_setting_threads(parser, argv)
    from hybrid_vio.errors import GraphDiverged, HybridVioError
    from hybrid_vio.fusion_fit import cache_network_outputs, evaluate_model
    from hybrid_vio.fusion_noise import FusionNoiseModel
    from hybrid_vio.checkpoint import load_checkpoint, load_network
    try:
        ckpt = load_checkpoint(args.checkpoint)
        if "fusion_fit" not in ckpt:
            raise HybridVioError("no fusion_fit table: run hybrid-vio fit-fusion first", path=args.checkpoint)
        table = [row for row in ckpt["fusion_fit"]["table"] if "diverged" not in row]  # no figures to compare
        if args.model:
            rows = named_rows(table, args.model)
        else:
            rows = table if args.models == "all" else summary_rows(table)
        cached = cache_network_outputs(load_network(args.checkpoint), Path(args.data), args.seqs)
        out = []
        for row in rows:
            try:
                result = evaluate_model(cached, FusionNoiseModel.from_dict(row["model"]), consistency=True)
            except GraphDiverged as err:  # a result about this model, not a reason to lose the others
                print(f"fusion_models: {row['name']} left out: {err}", file=sys.stderr)
                continue
            out.append({"name": row["name"], "validation": {k: row.get(k) for k in (
                "t_rel_pct", "r_rel_deg_per_100m", "step_error_pct", "score", "network_errors_in_95_ellipse",
                "graph_relative_in_95_ellipse")}, "evaluated": result})
        if not out:
            raise HybridVioError(f"the graph diverged with every one of the {len(rows)} models on {' '.join(args.seqs)}")
        turns = _turn_tables(cached, rows) if args.by_turn else None
        if turns is not None:
            for entry in out:
                entry["by_turn"] = turns[entry["name"]]
    except HybridVioError as err:
        print(f"fusion_models: {err}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(out))
        return 0
    seqs = list(out[0]["evaluated"]["per_seq"])
    header = f"{'model':<26}{'val t_rel':>10}{'val r_rel':>10}{'val step':>10}" + "".join(
        f"{s + ' t_rel':>10}{s + ' r_rel':>10}{s + ' step':>10}" for s in seqs) + f"{'net in 95%':>12}{'graph 1 s in 95%':>18}"
    print(header)
    for r in out:
        v, e = r["validation"], r["evaluated"]
        val_step = "-" if v["step_error_pct"] is None else f"{v['step_error_pct']:.3f}"  # older tables lack it
        print(f"{r['name']:<26}{v['t_rel_pct']:>10.3f}{v['r_rel_deg_per_100m']:>10.3f}{val_step:>10}" + "".join(
            f"{e['per_seq'][s]['t_rel_pct']:>10.3f}{e['per_seq'][s]['r_rel_deg_per_100m']:>10.3f}"
            f"{e['per_seq'][s]['step_error_pct']:>10.3f}" for s in seqs)
            + f"{100 * e['network_errors_in_95_ellipse']:>11.1f}%{100 * e['graph_relative_in_95_ellipse']:>17.1f}%")
    first = "" if args.model else ("first row: the model fit-fusion chose (best validation score among the robust "
                                   "candidates); ")
    print(f"{first}evaluated on {' '.join(seqs)} of {args.data}: fused online devkit t_rel % / r_rel deg/100 m / "
          f"step error % (frame-to-frame translation error over the distance per frame)")
    if turns is not None:
        _print_turn_tables(turns)
    return 0


if __name__ == "__main__":
    from hybrid_vio.cli import exit_code
    sys.exit(exit_code("fusion_models.py", main))
