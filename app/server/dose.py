"""The walking dose: how long, how many strides and how far the subject walked.

Therapy is prescribed and reported as dose (time walked, steps, distance), so the console
counts it from the rig's own ticks: a tick counts when the subject walks with the drives
active (not standing, stopping, in a fault or stopped); a stride ends where the gait
phase wraps from 1 to 0; distance is the treadmill's belt speed times the time walked.
The tracking error (how far each joint is from its target angle, RMS over the last
couple of strides) comes with it: it tells how hard the subject finds the world.
"""

import threading
from dataclasses import dataclass
from datetime import UTC, datetime

import numpy as np

ACTIVE = 1.0  # SAFETY_STATES' code of ACTIVE in the ring
TRACKING_WINDOW_S = 3.0  # about two strides: the error of the walk now, not of the day


@dataclass(frozen=True, slots=True)
class Dose:
    walking_time_s: float
    strides: int
    distance_m: float
    since: datetime  # when counting began (the server's start)

    def minus(self, earlier: "Dose") -> dict[str, float]:
        """What was walked between ``earlier`` and this one, as stored with a session."""
        return {
            "walking_time_s": self.walking_time_s - earlier.walking_time_s,
            "strides": self.strides - earlier.strides,
            "distance_m": self.distance_m - earlier.distance_m,
        }


class DoseCounter:
    """Adds up the dose from the ticks the housekeeper reads, a batch at a time."""

    def __init__(self, dt_s: float):
        self._dt_s = dt_s
        self._lock = threading.Lock()
        self._walking_time_s = 0.0
        self._strides = 0
        self._distance_m = 0.0
        self._last_phase: float | None = None
        self._since = datetime.now(UTC)
        self._mean_square = np.full(2, np.nan)  # per joint, rad^2, while walking

    def add(
        self,
        walking: np.ndarray,
        safety: np.ndarray,
        phase: np.ndarray,
        speed: float,
        error: np.ndarray | None = None,
    ):
        """One batch of consecutive ticks: walking flags, safety codes, gait phases and,
        if given, each tick's (hip, knee) angle minus its target (rad, shape (n, 2))."""
        if not len(phase):
            return
        counted = (walking > 0.5) & (safety == ACTIVE)
        previous = np.concatenate(([phase[0] if self._last_phase is None else self._last_phase],
                                   phase[:-1]))  # fmt: skip
        # A wrap is a drop of more than half a cycle; only while walking, so standing
        # still (phase held) or a restart at 0 after a stop counts no stride.
        wraps = counted & (previous - phase > 0.5)
        time_s = float(np.count_nonzero(counted)) * self._dt_s
        if error is not None and counted.any():
            square = np.nanmean(error[counted] ** 2, axis=0)
            weight = min(1.0, time_s / TRACKING_WINDOW_S)
            old = self._mean_square
            self._mean_square = np.where(np.isnan(old), square, old + weight * (square - old))
        with self._lock:
            self._walking_time_s += time_s
            self._strides += int(np.count_nonzero(wraps))
            self._distance_m += time_s * speed
            self._last_phase = float(phase[-1])

    def now(self) -> Dose:
        with self._lock:
            return Dose(self._walking_time_s, self._strides, self._distance_m, self._since)

    def tracking_error_rad(self) -> tuple[float | None, float | None]:
        """RMS of (angle - target) per joint over the last strides walked; None before."""
        rms = np.sqrt(self._mean_square)
        return tuple(None if np.isnan(x) else float(x) for x in rms)
