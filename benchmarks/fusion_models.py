"""The fusion noise models that `hybrid-vio fit-fusion` compared on validation, evaluated on other sequences.

Reads the table a checkpoint stores (`fusion_fit`, written by fit-fusion on the checkpoint's validation sequences),
runs the network once over the given sequences, replays the fused graph under each model and prints, per model,
the fused online t_rel / r_rel (per sequence and pooled), the share of the network's errors inside the 95% ellipse
of the variance the model implies, and the graph's own 1 s relative-motion consistency. Reporting only: nothing
is fitted or chosen here, so it may read test sequences.

Usage: python benchmarks/fusion_models.py --checkpoint CKPT --data DIR --seqs 09 10 [--models summary|all] [--json]
  summary: the per-frame baseline, the autocorrelation inflation, the best inflated grid point and the best
  correlated model (best by the validation score), and the chosen model.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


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


def main(argv=None) -> int:
    from hybrid_vio.resources import user_checkpoint
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True, type=user_checkpoint)
    parser.add_argument("--data", required=True)
    parser.add_argument("--seqs", nargs="+", required=True)
    parser.add_argument("--models", choices=("summary", "all"), default="summary")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    from hybrid_vio.errors import HybridVioError
    from hybrid_vio.fusion_fit import cache_network_outputs, evaluate_model
    from hybrid_vio.fusion_noise import FusionNoiseModel
    from hybrid_vio.checkpoint import load_checkpoint, load_network
    try:
        ckpt = load_checkpoint(args.checkpoint)
        if "fusion_fit" not in ckpt:
            raise HybridVioError("no fusion_fit table: run hybrid-vio fit-fusion first", path=args.checkpoint)
        table = ckpt["fusion_fit"]["table"]
        rows = table if args.models == "all" else summary_rows(table)
        cached = cache_network_outputs(load_network(args.checkpoint), Path(args.data), args.seqs)
        out = []
        for row in rows:
            result = evaluate_model(cached, FusionNoiseModel.from_dict(row["model"]), consistency=True)
            out.append({"name": row["name"], "validation": {k: row.get(k) for k in (
                "t_rel_pct", "r_rel_deg_per_100m", "step_error_pct", "score", "network_errors_in_95_ellipse",
                "graph_relative_in_95_ellipse")}, "evaluated": result})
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
    print(f"first row: the model fit-fusion chose (best validation score among the robust candidates); evaluated "
          f"on {' '.join(seqs)} of {args.data}: fused online devkit t_rel % / r_rel deg/100 m / step error % "
          f"(frame-to-frame translation error over the distance per frame)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
