"""hybrid_vio.uncertainty.share_interval against closed forms: the binomial interval of independent pairs, and the
wider one of errors that come in stretches."""
from __future__ import annotations

import math

import numpy as np
import pytest

from hybrid_vio.uncertainty import share_interval


@pytest.mark.slow  # about 2.3 s
def test_independent_pairs_give_the_binomial_interval():
    rng = np.random.default_rng(1)
    n, p = 20000, 0.95
    inside = rng.random(n) < p
    lo, hi = share_interval(inside, block=1)
    half = 1.959964 * math.sqrt(p * (1 - p) / n)  # normal approximation, fine at n p (1 - p) = 950
    assert abs((hi - lo) / 2 - half) < 0.1 * half
    assert lo < inside.mean() < hi


@pytest.mark.slow  # about 3.5 s of bootstrap
def test_errors_in_stretches_widen_the_interval_by_the_root_of_the_stretch_length():
    rng = np.random.default_rng(2)
    stretch, n_stretches = 100, 400
    inside = np.repeat(rng.random(n_stretches) < 0.95, stretch)  # every pair of a stretch alike
    lo1, hi1 = share_interval(inside, block=1)
    lo, hi = share_interval(inside, block=stretch)
    # a block of a whole stretch counts it once: the interval of 400 independent trials, sqrt(100) = 10x wider
    p = inside.mean()
    half = 1.959964 * math.sqrt(p * (1 - p) / n_stretches)
    assert abs((hi - lo) / 2 - half) < 0.2 * half
    assert 6 < (hi - lo) / (hi1 - lo1) < 14


def test_all_inside_gives_a_point_and_the_seed_fixes_the_interval():
    assert share_interval(np.ones(500, bool)) == (1.0, 1.0)
    inside = np.random.default_rng(3).random(1200) < 0.9
    assert share_interval(inside) == share_interval(inside)
    assert share_interval(inside, seed=1) != share_interval(inside, seed=2)


def test_misses_at_the_ends_count_as_much_as_in_the_middle():
    """The bootstrap wraps round the series' end: moving the same misses from its start to its middle gives the
    same interval (without the wrap, pairs near the ends fall in fewer blocks and the interval leans to 100%)."""
    inside = np.ones(1300, bool)
    inside[:40] = False  # 96.9% inside, every miss in the first 40 pairs
    at_start, in_middle = share_interval(inside), share_interval(np.roll(inside, 600))
    assert np.allclose(at_start, in_middle, atol=0.01)  # without the wrap: 94.4 against 91.1 at the low end
    assert at_start[0] < inside.mean() < at_start[1]


def test_a_series_of_fewer_than_four_blocks_has_no_interval():
    assert share_interval(np.ones(199, bool), block=50) is None
    assert share_interval(np.ones(200, bool), block=50) == (1.0, 1.0)
    assert share_interval(np.array([], bool)) is None


def test_the_compare_table_prints_the_step_errors_and_the_share_with_its_interval_or_a_dash():
    from hybrid_vio.reporting import MODES, format_compare_table
    metrics = {"t_rel_pct": 1.0, "r_rel_deg_per_100m": 0.1, "ate_m": 2.0, "hpe_m": 1.5}
    per_seq = {"07": {m: dict(metrics) for m in MODES}, "09": {m: dict(metrics) for m in MODES}}
    per_seq["07"]["network_covariance"] = {"share_in_95_ellipse": 0.979, "share_in_95_ellipse_interval": [0.958, 0.994]}
    per_seq["09"]["network_covariance"] = {"share_in_95_ellipse": 0.95, "share_in_95_ellipse_interval": None}
    per_seq["07"]["network"]["step_error_pct"], per_seq["07"]["fused"]["step_error_pct"] = 9.5, 4.1
    report = {m: dict(metrics) for m in MODES} | {"per_seq": per_seq}
    rows = {line.split()[0]: line for line in format_compare_table(report).splitlines()[2:4]}
    assert rows["07"].split()[-4:] == ["9.50", "4.10", "97.9%", "(95.8-99.4)"]
    assert rows["09"].split()[-4:] == ["-", "-", "95.0%", "-"]  # no step error (a report made before it existed)


def test_a_restarted_runs_lines_say_where_each_world_ended_and_give_its_own_figures():
    """`restarts_line` names each world's frames and end: a frame, the stream's end (a smoothed estimate that ran
    away at finalize(): no frame), or none; `_world_figures` gives t_rel / r_rel only with 100-m segments."""
    from hybrid_vio.reporting import _world_figures, restarts_line
    worlds = [{"world": 0, "start": "known", "frames": [0, 120], "diverged_at_frame": 121, "ended": "ran away"},
              {"world": 1, "start": None, "frames": None, "diverged_at_frame": None, "ended": None},
              {"world": 2, "start": "moving", "frames": None, "diverged_at_frame": 140, "ended": "ran away"},
              {"world": 3, "start": "moving", "frames": [150, 400], "diverged_at_frame": None, "ended": "ran away"}]
    assert restarts_line(worlds, "here") == (
        "restarted 3 time(s) after a divergence: world 0 (frames 0-120, diverged at frame 121); world 1 (no start); "
        "world 2 (too few frames to keep, diverged at frame 140); world 3 (frames 150-400, diverged at the stream's "
        "end) (here)")
    figures = {"t_rel_pct": 1.234, "r_rel_deg_per_100m": 0.5, "ate_se3_m": 0.0123, "rpe_trans_m": 0.01,
               "rpe_rot_deg": 0.002}
    assert _world_figures({**worlds[3], **figures, "segments": 4}) == (
        "world 3 (moving start, frames 150-400): t_rel 1.23 %, r_rel 0.500 deg/100 m, ATE 0.012 m SE(3)-aligned, "
        "RPE 0.0100 m / 0.0020 deg per frame")
    assert _world_figures({**worlds[3], **figures, "segments": 0}).startswith(
        "world 3 (moving start, frames 150-400): ATE 0.012 m")


def test_the_compare_table_marks_a_run_that_diverged_and_leaves_its_figures_out():
    """A diverged row's figures score fewer frames than the others': the table prints 'diverged' and '-' where they
    would stand (the fused ATE too), and one line below says where and why."""
    from hybrid_vio.reporting import MODES, format_compare_table
    metrics = {"t_rel_pct": 1.0, "r_rel_deg_per_100m": 0.1, "ate_m": 2.0, "hpe_m": 1.5, "step_error_pct": 4.0}
    per_seq = {"07": {m: dict(metrics) for m in MODES}}
    diverged = {"frame": 43, "frames_kept": 43, "frames_in_sequence": 151, "why": "sequence 07, fused mode: ran away"}
    per_seq["07"]["fused"]["diverged"] = diverged
    report = {"network": dict(metrics), "fused": {**dict.fromkeys(metrics), "diverged_on": ["07"]},
              "imu": dict(metrics), "per_seq": per_seq, "diverged": [{"sequence": "07", "mode": "fused", **diverged}]}
    lines = format_compare_table(report).splitlines()
    assert lines[2].split() == ["07", "1.00", "0.100", "diverged", "-", "1.00", "0.100", "-", "-", "4.00", "-", "-"]
    assert lines[3].split() == ["avg", "1.00", "0.100", "-", "-", "1.00", "0.100", "-", "-", "4.00", "-"]
    assert lines[5] == ("diverged: sequence 07, fused mode: ran away; frames 0-42 of 151 kept (at frame 43), its row "
                        "scores them, left out of the fused average")


def test_the_compare_table_keeps_its_columns_for_long_sequence_names():
    """A name longer than the column (EuRoC's V1_01_clip) widens the column; every value keeps its place after it."""
    from hybrid_vio.reporting import MODES, format_compare_table
    metrics = {"t_rel_pct": 1.0, "r_rel_deg_per_100m": 0.1, "ate_m": 2.0, "hpe_m": 1.5}
    share = {"share_in_95_ellipse": 0.95, "share_in_95_ellipse_interval": [0.93, 0.97]}

    def table(names):
        per_seq = {name: {m: dict(metrics) for m in MODES} | {"network_covariance": share} for name in names}
        return format_compare_table({m: dict(metrics) for m in MODES} | {"per_seq": per_seq}).splitlines()

    short, long = table(["07"]), table(["07", "V1_01_clip"])
    assert long[2].startswith("07 ") and long[3].startswith("V1_01_clip ")
    # header, both rows and avg: the same text after the name, moved by the 5 characters the column grew
    for wide, narrow in [(long[0], short[0]), (long[2], short[2]), (long[3], short[2]), (long[4], short[3])]:
        assert wide[11:] == narrow[6:]
