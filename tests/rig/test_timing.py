"""The timing policy's rules on a loop's tick times (exo_core/rig/safety/timing.py): late
ticks are counted, a stall over 10 ms or 5 % of 10 s late is a degraded episode with a
start and an end, and a loop at half its rate for a second has lost control."""

import pytest

from exo_core.errors import ParameterError
from exo_core.rig.safety.timing import DEGRADED_HINT, LoopTiming, TimingPolicy

MS = 1_000_000
PERIOD = MS


class Loop:
    """A 1 kHz loop's ticks: on time unless told how late."""

    def __init__(self):
        self.now = 5_000 * MS
        self.timing = LoopTiming(PERIOD, self.now)
        self.changes = []

    def run(self, ticks: int, late_ns: int = 0, every: int = 1) -> None:
        """``ticks`` ticks; every ``every``-th of them starts ``late_ns`` late."""
        for n in range(ticks):
            late = late_ns if n % every == every - 1 else 0
            self.now += PERIOD if late == 0 else late + PERIOD
            if self.timing.tick(self.now, late):
                self.changes.append(self.timing.change)

    def stall(self, late_ns: int) -> None:
        self.run(1, late_ns)


def test_a_12_ms_stall_is_a_degraded_episode_at_once_that_clears_when_the_window_is_clean():
    loop = Loop()
    loop.run(3000)
    assert not loop.changes and loop.timing.late_ticks == 0
    loop.stall(12 * MS)
    assert [c.degraded for c in loop.changes] == [True]
    began = loop.changes[0]
    assert began.worst_stall_s == pytest.approx(0.012)
    assert began.cause.startswith("timing degraded: worst stall 12.0 ms")
    assert began.cause.endswith(DEGRADED_HINT)
    assert loop.timing.degraded and loop.timing.late_ticks == 1
    assert loop.timing.control_lost(loop.now) is None
    loop.run(8000)  # the stall is still in the last 10 s
    assert loop.timing.degraded
    loop.run(3000)
    assert [c.degraded for c in loop.changes] == [True, False]
    ended = loop.changes[1]
    assert 9.0 <= ended.duration_s <= 10.5
    assert ended.cause.startswith(f"timing recovered after {ended.duration_s:.1f} s")
    assert "worst stall 12.0 ms" in ended.cause  # the episode's worst, not the clean window's
    assert loop.timing.episodes == 1
    assert loop.timing.degraded_s(loop.now) == pytest.approx(ended.duration_s)


def test_a_stall_under_10_ms_is_only_counted():
    loop = Loop()
    loop.run(2000)
    loop.stall(9 * MS)
    loop.run(2000)
    assert loop.changes == [] and loop.timing.late_ticks == 1
    assert loop.timing.window_worst_stall_ns == 9 * MS


def test_more_than_5_percent_of_10_s_late_is_degraded_and_4_percent_is_not():
    four = Loop()
    four.run(20_000, late_ns=2 * MS, every=25)  # 4 %
    assert four.changes == []
    assert four.timing.window_late_share == pytest.approx(0.04, abs=0.002)
    six = Loop()
    six.run(20_000, late_ns=2 * MS, every=16)  # 6.25 %
    assert [c.degraded for c in six.changes] == [True]
    assert six.changes[0].late_share > 0.05
    six.run(12_000)  # then on time: the window cleans
    assert [c.degraded for c in six.changes] == [True, False]


def test_a_loop_at_half_its_rate_for_a_second_has_lost_control():
    slow = Loop()
    slow.run(1000)
    for _ in range(600):  # 2.1 ms a tick: each 1.1 ms late, none near a drive timeout
        slow.now += 2_100_000
        slow.timing.tick(slow.now, 1_100_000)
    cause = slow.timing.control_lost(slow.now)
    assert cause is not None and cause.startswith("control lost: the loop ran 500 ticks in 1.05")
    steady = Loop()
    steady.run(1000)
    for _ in range(3000):  # 1.9 ms a tick: above half the rate
        steady.now += 1_900_000
        steady.timing.tick(steady.now, 900_000)
        assert steady.timing.control_lost(steady.now) is None


def test_the_policy_refuses_thresholds_that_make_no_sense():
    with pytest.raises(ParameterError, match="late_share"):
        TimingPolicy(late_share=0.0)
    with pytest.raises(ParameterError, match="stall_s"):
        TimingPolicy(stall_s=0.0005)  # below the lateness that counts
