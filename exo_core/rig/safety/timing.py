"""The timing policy of the control loop: late is not lost.

A soft real-time loop on a PC is sometimes late, whatever its priority; what protects the
wearer from a stalled loop is the drives' own command timeout (they cut their torque) and
the limits that hold on every tick that does run. So lateness is graded, as the field's
controllers grade it (ros2_control logs an overrun and carries on; Project March warns
when over 5 % of cycles in 10 s are late):

- a tick more than ``late_s`` late is counted (the ticks it missed are dropped and the
  robot coasts through them): no state change;
- **timing degraded**, a warning: more than ``late_share`` of the ticks of the last
  ``window_s`` late, or a stall over ``stall_s`` in that window. An episode has a start
  and an end; it begins at the stall that causes it and ends once the window is clean;
- **control lost**, a protective stop: the drives went longer than their command
  timeout without a command (the supervisor's stage latches that from the drives'
  report), or the loop ran at most ``min_rate_share`` of its rate for ``rate_window_s``
  (:meth:`LoopTiming.control_lost`, which the loop hands to ``Rig.lose_control``).

:class:`LoopTiming` is fed one call per tick that ran, from the loop's own clock; it is
plain Python (a few attribute updates a tick) so a hardware driver's loop uses it too.
"""

import math
from dataclasses import dataclass

from exo_core.errors import check_number

DEGRADED_HINT = "close other programs; on the rig's PC use a real-time kernel"


@dataclass(frozen=True, slots=True)
class TimingPolicy:
    """The thresholds of the module docstring (s, or a share of ticks)."""

    late_s: float = 0.001
    window_s: float = 10.0
    late_share: float = 0.05
    stall_s: float = 0.010
    rate_window_s: float = 1.0
    min_rate_share: float = 0.5

    def __post_init__(self) -> None:
        check_number("late_s", self.late_s, 0.0, 1.0, "s", open_low=True)
        check_number("window_s", self.window_s, 1.0, 600.0, "s")
        check_number("late_share", self.late_share, 0.0, 1.0, "", open_low=True)
        check_number("stall_s", self.stall_s, self.late_s, 10.0, "s")
        check_number("rate_window_s", self.rate_window_s, 0.1, 60.0, "s")
        check_number("min_rate_share", self.min_rate_share, 0.0, 1.0, "", open_low=True)


@dataclass(frozen=True, slots=True)
class TimingChange:
    """An episode of degraded timing began (``degraded``) or ended, with its figures: the
    worst stall and the share of late ticks in the window (at its end, the worst of the
    whole episode) and, at its end, how long it lasted (s)."""

    degraded: bool
    worst_stall_s: float
    late_share: float
    duration_s: float = 0.0

    @property
    def cause(self) -> str:
        """The sentence the safety log keeps."""
        figures = (
            f"worst stall {self.worst_stall_s * 1e3:.1f} ms, "
            f"{100 * self.late_share:.2f} % of ticks late"
        )
        if self.degraded:
            return f"timing degraded: {figures}; {DEGRADED_HINT}"
        return f"timing recovered after {self.duration_s:.1f} s: {figures}"


class LoopTiming:
    """The policy's bookkeeping for one loop of period ``period_ns`` started at
    ``start_ns`` (its clock's nanoseconds). The window is kept in one-second buckets,
    so the degraded rule's "last 10 s" is the last 9 to 10 s; the rate rule is exact:
    the loop's last ticks' times in a ring."""

    def __init__(self, period_ns: int, start_ns: int, policy: TimingPolicy = TimingPolicy()):
        self.policy = policy
        self._late_ns = round(policy.late_s * 1e9)
        self._stall_ns = round(policy.stall_s * 1e9)
        self._bucket_ns = 1_000_000_000
        buckets = max(1, round(policy.window_s))
        self._ticks = [0] * buckets
        self._late = [0] * buckets
        self._worst = [0] * buckets
        self._bucket = 0
        self._bucket_end = start_ns + self._bucket_ns
        # The rate rule: the tick ``needed`` ticks ago must lie within the rate window.
        self._rate_window_ns = round(policy.rate_window_s * 1e9)
        needed = max(1, math.ceil(policy.min_rate_share * self._rate_window_ns / period_ns))
        self._times = [start_ns] * needed
        self._at = 0
        self._oldest = start_ns
        self.late_ticks = 0
        self.episodes = 0
        self.degraded_since_ns: int | None = None
        self.degraded_ns = 0  # in episodes that ended
        self.window_worst_stall_ns = 0
        self.window_late_share = 0.0
        self._episode_worst_ns = 0
        self._episode_share = 0.0
        self.change: TimingChange | None = None

    @property
    def degraded(self) -> bool:
        return self.degraded_since_ns is not None

    def tick(self, now_ns: int, late_ns: int) -> bool:
        """One tick ran at ``now_ns``, ``late_ns`` after its deadline (its lateness is the
        loop's stall before it). True when an episode began or ended: its
        :class:`TimingChange` is then in :attr:`change`."""
        changed = False
        b = self._bucket
        self._ticks[b] += 1
        if late_ns > self._late_ns:
            self._late[b] += 1
            self.late_ticks += 1
            if late_ns > self._worst[b]:
                self._worst[b] = late_ns
            if late_ns > self._stall_ns and self.degraded_since_ns is None:
                self._evaluate()
                changed = self._begin(now_ns)
        times, at = self._times, self._at
        self._oldest = times[at]
        times[at] = now_ns
        self._at = at + 1 if at + 1 < len(times) else 0
        if now_ns >= self._bucket_end:
            changed = self._rotate(now_ns) or changed
        return changed

    def control_lost(self, now_ns: int) -> str | None:
        """Why control is lost by the rate rule, on every tick while it is (call it after
        :meth:`tick`); None while the loop keeps more than its minimum rate."""
        span = now_ns - self._oldest
        if span <= self._rate_window_ns:
            return None
        needed = len(self._times)
        window = self._rate_window_ns / 1e9
        return (
            f"control lost: the loop ran {needed} ticks in {span / 1e9:.2f} s, at most "
            f"{100 * self.policy.min_rate_share:.0f} % of its rate for over {window:g} s"
        )

    def degraded_s(self, now_ns: int) -> float:
        """Seconds spent degraded so far, the episode running included."""
        running = 0 if self.degraded_since_ns is None else now_ns - self.degraded_since_ns
        return (self.degraded_ns + running) / 1e9

    # -- the window ---------------------------------------------------------------------

    def _rotate(self, now_ns: int) -> bool:
        """A bucket is full: start the next one (those the loop slept through are empty,
        and the oldest drops out), then judge the window."""
        n = len(self._ticks)
        while self._bucket_end <= now_ns:
            self._bucket = (self._bucket + 1) % n
            b = self._bucket
            self._ticks[b] = self._late[b] = self._worst[b] = 0
            self._bucket_end += self._bucket_ns
        self._evaluate()
        if self.degraded_since_ns is None:
            return self._is_degraded() and self._begin(now_ns)
        return not self._is_degraded() and self._end(now_ns)

    def _evaluate(self) -> None:
        ticks = sum(self._ticks)
        self.window_late_share = sum(self._late) / ticks if ticks else 0.0
        self.window_worst_stall_ns = max(self._worst)
        if self.degraded_since_ns is not None:
            self._episode_worst_ns = max(self._episode_worst_ns, self.window_worst_stall_ns)
            self._episode_share = max(self._episode_share, self.window_late_share)

    def _is_degraded(self) -> bool:
        return (
            self.window_late_share > self.policy.late_share
            or self.window_worst_stall_ns > self._stall_ns
        )

    def _begin(self, now_ns: int) -> bool:
        self.degraded_since_ns = now_ns
        self.episodes += 1
        self._episode_worst_ns = self.window_worst_stall_ns
        self._episode_share = self.window_late_share
        self.change = TimingChange(True, self.window_worst_stall_ns / 1e9, self.window_late_share)
        return True

    def _end(self, now_ns: int) -> bool:
        since = self.degraded_since_ns
        self.degraded_since_ns = None
        self.degraded_ns += now_ns - since
        self.change = TimingChange(
            False, self._episode_worst_ns / 1e9, self._episode_share, (now_ns - since) / 1e9
        )
        return True
