"""What the safety supervisor enforces: its limits, validated when they are made."""

import math
from dataclasses import dataclass
from typing import Literal

from exo_core.errors import ParameterError, check_number

HIP_ACTUATOR_SATURATION_NM = 80.0
"""Hip actuator peak torque (Nm); the hip limit must stay at or below it so a clamp is real."""
KNEE_ACTUATOR_SATURATION_NM = 60.0
"""Knee actuator peak torque (Nm); the knee limit must stay at or below it."""


def _require(
    field: str,
    value: object,
    lo: float,
    hi: float,
    unit: str,
    *,
    lo_closed: bool = False,
    hi_closed: bool = False,
) -> None:
    """The core's range check, with the supervisor's open intervals by default."""
    check_number(field, value, lo, hi, unit, open_low=not lo_closed, open_high=not hi_closed)


@dataclass(frozen=True, slots=True)
class SafetyLimits:
    """Limits the supervisor enforces, per joint where the joints differ.

    Torque (Nm), torque rate (Nm/s), velocity (rad/s), angles (rad, convention of
    :mod:`exo_core.model.kinematics`), load-cell torque (Nm), ground reaction force (N), times (s),
    damping (Nm s/rad). Soft limits shape the torque; plausibility bounds, well outside them,
    mark a reading no healthy sensor can produce, which is a FAULT.

    sensor_stale_frames: FAULT once ``encoder_seq`` or ``loadcell_seq`` has not advanced for
    this many consecutive frames. ramp_time_s: time over which a stop brings the output
    linearly to zero; it must be long enough that the ramp never outruns the rate limit.
    stop_mode: after the ramp, "zero" holds 0 Nm, "damping" applies ``-damping * omega``.
    actuator_tolerance_nm: FAULT (with the drives powered off) when a drive's reported
    torque strays this far from what a first-order drive of ``actuator_bandwidth_hz``
    would produce from the supervisor's own output: a drive stuck at saturation, say.
    None turns the check off (for a robot whose drives report no torque).
    """

    hip_torque_max_nm: float = 70.0
    knee_torque_max_nm: float = 50.0
    hip_torque_rate_max_nm_s: float = 4000.0
    knee_torque_rate_max_nm_s: float = 4000.0
    hip_velocity_max_rad_s: float = 5.0
    knee_velocity_max_rad_s: float = 8.0
    hip_angle_min_rad: float = -0.7
    hip_angle_max_rad: float = 1.2
    knee_angle_min_rad: float = -1.9
    knee_angle_max_rad: float = 0.15
    hip_angle_plausible_min_rad: float = -1.2
    hip_angle_plausible_max_rad: float = 1.9
    knee_angle_plausible_min_rad: float = -2.6
    knee_angle_plausible_max_rad: float = 0.5
    velocity_plausible_max_rad_s: float = 25.0
    loadcell_torque_plausible_max_nm: float = 200.0
    grf_plausible_min_n: float = -50.0
    grf_plausible_max_n: float = 5000.0
    sensor_stale_frames: int = 2
    ramp_time_s: float = 0.2
    stop_mode: Literal["zero", "damping"] = "zero"
    damping_nm_s_rad: float = 2.0
    actuator_tolerance_nm: float | None = 12.0
    actuator_bandwidth_hz: float = 30.0

    def __post_init__(self) -> None:
        inf = math.inf
        _require(
            "hip_torque_max_nm",
            self.hip_torque_max_nm,
            0.0,
            HIP_ACTUATOR_SATURATION_NM,
            "Nm",
            hi_closed=True,
        )
        _require(
            "knee_torque_max_nm",
            self.knee_torque_max_nm,
            0.0,
            KNEE_ACTUATOR_SATURATION_NM,
            "Nm",
            hi_closed=True,
        )
        _require("hip_torque_rate_max_nm_s", self.hip_torque_rate_max_nm_s, 0.0, inf, "Nm/s")
        _require("knee_torque_rate_max_nm_s", self.knee_torque_rate_max_nm_s, 0.0, inf, "Nm/s")
        _require(
            "velocity_plausible_max_rad_s", self.velocity_plausible_max_rad_s, 0.0, inf, "rad/s"
        )
        for joint in ("hip", "knee"):
            _require(
                f"{joint}_velocity_max_rad_s",
                getattr(self, f"{joint}_velocity_max_rad_s"),
                0.0,
                self.velocity_plausible_max_rad_s,
                "rad/s (below the plausible bound)",
            )
            # Plausible bounds first, so the soft limits are checked against validated values.
            p_lo = getattr(self, f"{joint}_angle_plausible_min_rad")
            _require(f"{joint}_angle_plausible_min_rad", p_lo, -inf, inf, "rad")
            p_hi = getattr(self, f"{joint}_angle_plausible_max_rad")
            _require(f"{joint}_angle_plausible_max_rad", p_hi, p_lo, inf, "rad")
            lo = getattr(self, f"{joint}_angle_min_rad")
            _require(f"{joint}_angle_min_rad", lo, p_lo, p_hi, "rad (inside the plausible bounds)")
            _require(
                f"{joint}_angle_max_rad",
                getattr(self, f"{joint}_angle_max_rad"),
                lo,
                p_hi,
                "rad (above the minimum, below the plausible bound)",
            )
        _require(
            "loadcell_torque_plausible_max_nm",
            self.loadcell_torque_plausible_max_nm,
            0.0,
            inf,
            "Nm",
        )
        _require("grf_plausible_min_n", self.grf_plausible_min_n, -inf, inf, "N")
        _require(
            "grf_plausible_max_n", self.grf_plausible_max_n, self.grf_plausible_min_n, inf, "N"
        )
        if (
            not isinstance(self.sensor_stale_frames, int)
            or isinstance(self.sensor_stale_frames, bool)
            or self.sensor_stale_frames < 1
        ):
            raise ParameterError(
                "sensor_stale_frames", f"must be an integer >= 1, got {self.sensor_stale_frames!r}"
            )
        # The ramp must never step faster than the rate limit allows from a full-torque start.
        ramp_min_s = max(
            self.hip_torque_max_nm / self.hip_torque_rate_max_nm_s,
            self.knee_torque_max_nm / self.knee_torque_rate_max_nm_s,
        )
        _require(
            "ramp_time_s",
            self.ramp_time_s,
            ramp_min_s,
            inf,
            "s (at least torque_max / torque_rate_max)",
            lo_closed=True,
        )
        if self.stop_mode not in ("zero", "damping"):
            raise ParameterError(
                "stop_mode", f"must be 'zero' or 'damping', got {self.stop_mode!r}"
            )
        _require("damping_nm_s_rad", self.damping_nm_s_rad, 0.0, inf, "Nm s/rad", lo_closed=True)
        if self.actuator_tolerance_nm is not None:
            _require("actuator_tolerance_nm", self.actuator_tolerance_nm, 0.0, inf, "Nm")
        _require("actuator_bandwidth_hz", self.actuator_bandwidth_hz, 0.0, inf, "Hz")
