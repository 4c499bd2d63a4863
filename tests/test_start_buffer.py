"""StartBuffer: the runs it finds and the frames it lets go, on hand-made frame lists."""
from types import SimpleNamespace

import pytest

from hybrid_vio.start_buffer import StartBuffer

MEASURED = "a relative pose"


def _frame(t_s: float, imu_valid: bool = True, imu_gap: bool = False):
    return SimpleNamespace(t_s=t_s, imu_valid=imu_valid, imu_gap=imu_gap)


def _buffer(frames, measured=None):
    """A buffer of frames at 0.1-s steps (or the given ones); measured[i]: whether pair (i-1, i) has a pose."""
    counts = {"frames_before_start": 0}
    buffer = StartBuffer(counts)
    for i, f in enumerate(frames):
        buffer.append(f, MEASURED if i > 0 and (measured is None or measured[i]) else None)
    return buffer, counts


def test_the_run_starts_after_the_last_imu_gap_flagged_or_found_in_the_samples():
    frames = [_frame(0.1 * i) for i in range(10)]
    frames[3] = _frame(0.3, imu_valid=False)
    frames[6] = _frame(0.6, imu_gap=True)
    buffer, _ = _buffer(frames)
    assert buffer.run_start(max_bridge_s=1.0) == 6


def test_a_stretch_without_poses_is_bridged_up_to_max_bridge_s_and_breaks_the_run_beyond():
    # pairs 3..5 have no pose: the stretch runs from frame 2 (0.2 s) on; frame 5 is 0.3 s after it
    measured = [True] * 10
    measured[3:6] = [False, False, False]
    frames = [_frame(0.1 * i) for i in range(10)]
    assert _buffer(frames, measured)[0].run_start(max_bridge_s=0.3) == 0  # exactly the limit: bridged
    assert _buffer(frames, measured)[0].run_start(max_bridge_s=0.25) == 5  # the first frame past it starts the run


def test_keep_last_run_lets_go_of_the_frames_before_the_break_and_remembers_the_run_they_made():
    frames = [_frame(0.1 * i) for i in range(10)]
    frames[4] = _frame(0.4, imu_gap=True)
    buffer, counts = _buffer(frames)
    assert buffer.keep_last_run(max_bridge_s=1.0, max_span_s=10.0)
    assert buffer.first.t_s == 0.4 and len(buffer) == 6
    assert counts["frames_before_start"] == 4
    assert buffer.longest_broken_run_s == pytest.approx(0.3)
    assert not buffer.keep_last_run(max_bridge_s=1.0, max_span_s=10.0)  # nothing more to let go


def test_keep_within_keeps_the_newest_frame_and_counts_what_it_lets_go():
    buffer, counts = _buffer([_frame(0.0), _frame(0.5), _frame(1.0), _frame(2.5)])
    buffer.keep_within(1.5)
    assert buffer.times_s() == [1.0, 2.5] and counts["frames_before_start"] == 2
    buffer.keep_within(0.0)
    assert buffer.times_s() == [2.5] and counts["frames_before_start"] == 3


def test_take_empties_the_buffer_without_counting_and_let_go_counts_every_frame():
    buffer, counts = _buffer([_frame(0.1 * i) for i in range(5)])
    assert [f.t_s for f, _ in buffer.take()] == [0.1 * i for i in range(5)]
    assert len(buffer) == 0 and counts["frames_before_start"] == 0 and buffer.span_s() == 0.0
    buffer.append(_frame(1.0), None)
    buffer.append(_frame(1.1), MEASURED)
    assert buffer.measured_pairs() == 1 and buffer.older_than(0.05) == 1
    buffer.let_go()
    assert len(buffer) == 0 and counts["frames_before_start"] == 2
