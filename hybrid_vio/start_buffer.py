"""The frames an `OnlineVio` has seen before its graph starts: the still start's window and the moving start's run.

The buffer keeps, oldest first, each frame (without its image) with the relative pose of the pair that ends at it
(None where there is none). The frames it lets go (those that can no longer be part of a start, and at the
stream's end those still waiting) are counted in the stream's counts["frames_before_start"]; the frames it hands
to a start (`take`) are the stream's to account for.
"""
from __future__ import annotations

TIME_TOLERANCE_S = 1e-9
"""Two times closer than this are one: frame times and window spans are float sums and differences, and a window
that is exactly long enough must count as long enough."""


def reaches(value_s: float, limit_s: float) -> bool:
    """Whether a time or a span value_s is at least limit_s, to TIME_TOLERANCE_S."""
    return value_s >= limit_s - TIME_TOLERANCE_S


class StartBuffer:
    """(frame, measurement) entries in time order: frame an `online._Frame` (t_s, imu_valid, imu_gap: an IMU gap
    since the buffer's previous frame), measurement the pair (previous frame, frame)'s relative pose or None.
    counts: the stream's counts, whose "frames_before_start" the frames let go are added to."""

    def __init__(self, counts: dict):
        self._entries: list[tuple[object, object]] = []
        self._counts = counts
        self.longest_broken_run_s = 0.0  # the longest run of frames that a break cut (`keep_last_run`)

    def __len__(self) -> int:
        return len(self._entries)

    def __iter__(self):
        return iter(self._entries)

    def append(self, frame, measurement) -> None:
        self._entries.append((frame, measurement))

    @property
    def first(self):
        return self._entries[0][0]

    @property
    def last(self):
        return self._entries[-1][0]

    def times_s(self) -> list[float]:
        return [f.t_s for f, _ in self._entries]

    def span_s(self) -> float:
        """How long the frames span, s (0 when empty)."""
        return self.last.t_s - self.first.t_s if self._entries else 0.0

    def measured_pairs(self) -> int:
        """How many pairs have a relative pose (a moving start's alignment needs 2)."""
        return sum(m is not None for _, m in self._entries[1:])

    def pairs(self):
        """(earlier frame, later frame, the later frame's measurement) of each pair of neighbouring frames."""
        return ((a, b, m) for (a, _), (b, m) in zip(self._entries[:-1], self._entries[1:]))

    def run_start(self, max_bridge_s: float) -> int:
        """The index of the first frame of the last run: after the last IMU gap (a frame whose IMU is not valid, or
        that has a gap since the previous frame), and after the last stretch without relative poses longer than
        max_bridge_s (a lost image or a few are bridged by the IMU; a blind camera is not)."""
        start, missing_since = 0, None
        for i in range(1, len(self._entries)):
            frame, m = self._entries[i]
            if not frame.imu_valid or frame.imu_gap:
                start, missing_since = i, None
            elif m is not None:
                missing_since = None
            else:
                missing_since = self._entries[i - 1][0].t_s if missing_since is None else missing_since
                if frame.t_s - missing_since > max_bridge_s + TIME_TOLERANCE_S:
                    start = i
        return start

    def keep_last_run(self, max_bridge_s: float, max_span_s: float) -> bool:
        """Let go of the frames before the last run (`run_start`): they can never be part of one; then keep the run
        within max_span_s. Whether a break was let go (what was built on the frames before it is stale)."""
        first = self.run_start(max_bridge_s)
        if first > 0:
            self.longest_broken_run_s = max(self.longest_broken_run_s,
                                            self._entries[first - 1][0].t_s - self.first.t_s)
            self.drop_oldest(first)
        self.keep_within(max_span_s)
        return first > 0

    def keep_within(self, span_s: float) -> None:
        """Let go of the oldest frames until the rest span at most span_s, with no tolerance: a frame just over
        span_s before the newest one goes, where `older_than` would not count it (the newest frame always stays)."""
        if not self._entries:
            return
        newest = self.last.t_s
        drop = 0
        while drop < len(self._entries) - 1 and newest - self._entries[drop][0].t_s > span_s:
            drop += 1
        self.drop_oldest(drop)

    def older_than(self, span_s: float) -> int:
        """How many frames lie more than span_s before the newest one."""
        newest = self.last.t_s
        return sum(newest - f.t_s > span_s + TIME_TOLERANCE_S for f, _ in self._entries)

    def drop_oldest(self, n: int) -> None:
        if n > 0:
            del self._entries[:n]
            self._counts["frames_before_start"] += n

    def let_go(self) -> None:
        """Let go of every frame (a stream that ended before its start)."""
        self.drop_oldest(len(self._entries))

    def take(self) -> list[tuple[object, object]]:
        """Every entry, for the start made from them; the buffer is then empty (nothing counted: the start's frames
        get estimates)."""
        entries, self._entries = self._entries, []
        return entries
