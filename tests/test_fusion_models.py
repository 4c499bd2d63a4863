"""benchmarks/fusion_models.py: which rows of a fit's table it evaluates."""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from fusion_models import summary_rows  # noqa: E402


def _row(name, score, robust=True):
    return {"name": name, "score": score, "robust": robust}


def test_summary_keeps_the_chosen_the_baselines_and_each_familys_best_and_best_robust():
    table = [_row("grid t10 r100", 1.0), _row("correlated L50 t1 r10", 0.9, robust=False),
             _row("correlated L20 t3 r10", 1.2), _row("grid t1 r1", 1.5), _row("per_frame", 3.0),
             _row("autocorrelation", 2.0)]
    names = [r["name"] for r in summary_rows(table)]
    assert names == ["grid t10 r100", "per_frame", "autocorrelation", "correlated L50 t1 r10",
                     "correlated L20 t3 r10"]


def test_summary_of_a_table_without_correlated_models():
    """The decades grid (the KITTI train config's fusion fit) holds no correlated models."""
    table = [_row("grid txy1 tz100 r10", 0.8), _row("grid t10 r10", 1.0), _row("per_frame", 3.0),
             _row("autocorrelation", 2.0)]
    assert [r["name"] for r in summary_rows(table)] == ["grid txy1 tz100 r10", "per_frame", "autocorrelation"]
