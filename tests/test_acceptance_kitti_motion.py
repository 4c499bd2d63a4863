"""benchmarks/acceptance_kitti_motion.py: its targets at their boundaries, and bad input in one line."""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from acceptance_kitti_motion import check, main  # noqa: E402


def _figures(**changes):
    figures = {seq: {"imu_source": "simulated", "t_rel_pct": 7.0, "r_rel_deg_per_100m": 3.0, "forward_slope": 0.15,
                     "share_in_95_ellipse": 0.93, "share_interval": [0.91, 0.95]} for seq in ("07", "09", "10")}
    for key, (seq, value) in changes.items():
        figures[seq][key] = value
    return figures


def _missed(figures) -> list[str]:
    return [row["target"] for row in check(figures) if not row["met"]]


def test_every_target_met_at_its_bound():
    assert _missed(_figures()) == []
    assert len(check(_figures())) == 7  # 2 drift means, 3 slopes, 2 shares


def test_each_target_is_missed_just_past_its_bound():
    assert _missed(_figures(t_rel_pct=("09", 7.2))) == ["mean t_rel 09, 10"]  # mean 7.1 over 09, 10
    assert _missed(_figures(t_rel_pct=("07", 30.0))) == []  # 07 is validation: no drift target
    assert _missed(_figures(r_rel_deg_per_100m=("10", 3.2))) == ["mean r_rel 09, 10"]
    assert _missed(_figures(forward_slope=("07", -0.16))) == ["forward slope 07"]
    assert _missed(_figures(share_in_95_ellipse=("10", 0.929))) == ["in 95% ellipse 10"]
    assert _missed(_figures(share_in_95_ellipse=("09", 0.971))) == ["in 95% ellipse 09"]
    assert _missed(_figures(share_in_95_ellipse=("09", 0.97))) == []


def test_a_test_sequence_too_short_for_an_interval_is_judged_on_its_share():
    rows = {row["target"]: row for row in check(_figures(share_interval=("10", None)))}
    assert rows["in 95% ellipse 10"]["value"] == "93.0% (too short for an interval)"
    assert rows["in 95% ellipse 10"]["met"]
    assert rows["in 95% ellipse 09"]["value"] == "93.0% (95% interval 91.0-95.0)"


def test_missing_sequences_are_one_line_and_exit_2(tmp_path, capsys):
    assert main(["--data", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("acceptance_kitti_motion:") and "07" in err
