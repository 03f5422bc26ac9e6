"""The calibration routine: postures held on the robot, then a slow swing.

With the subject relaxed and the foot off the ground, the robot's posture control
(:meth:`exo_core.rig.rig.Rig.hold_postures`) moves the leg slowly through a grid of hip
and knee postures inside the range of motion and holds each; the second half of every
hold is averaged (the leg has settled on the cuffs by then). A slow swing of both joints
follows, for the frame's friction. Every command passes the safety supervisor like any
other; the routine ends at the pose it started from, where the subject takes the leg
back. :class:`CalibrationRun` drives a :class:`~exo_core.rig.rig.Rig` tick by tick
(:meth:`CalibrationRun.step` after each of its ticks), so the same routine runs in the
server's rig process and headless; :mod:`exo_core.calibration.identify` turns what it
collected into the leg's parameters.

The plan: the robot takes the leg's weight where it is and the subject relaxes (2 s);
16 postures, hip -15..60 degrees and knee -5..-80 degrees by 25 (inside the
supervisor's default range, -40..69 and -109..9 degrees), visited column by column so
each move changes one joint; moves follow a quintic at no more than 0.6 rad/s; holds
1.5 s; a swing of 2 cycles at 0.4 Hz. 58 s in all, under :data:`MAX_DURATION_S`. The
hip's range matters most: with its top at 44 degrees instead of 60 the hip's mass moment
came out within 3.6 % (10 simulated subjects) instead of 0.4 %, since the passive
moments' exponential shapes are told from gravity's sine over a wider arc.
"""

import math
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from exo_core.rig.controller import smoothstep
from exo_core.rig.layout import S
from exo_core.rig.safety import SafetyState

HIP_POSTURES_RAD = tuple(math.radians(d) for d in (-15.0, 10.0, 35.0, 60.0))
KNEE_POSTURES_RAD = tuple(math.radians(d) for d in (-5.0, -30.0, -55.0, -80.0))
HOLD_S = 1.5
AVERAGED_S = 0.75  # the end of each hold
MOVE_SPEED_RAD_S = 0.6  # the quintic's peak
MOVE_MIN_S = 0.8
SWING_CENTRE_RAD = (0.30, -0.75)
SWING_AMPLITUDE_RAD = (0.20, 0.30)  # each joint swings from its start to twice this
SWING_HZ = 0.4
SWING_CYCLES = 2
MAX_DURATION_S = 60.0
# First the robot takes the leg's weight where it is (the torque fades in over the
# controller's engage time, 1 s); then the subject relaxes, and the leg settles.
RELAX_AT_S = 1.2
SETTLE_S = 2.0


class Phase(StrEnum):
    RUNNING = "running"
    DONE = "done"  # collected everything; identify next
    ABORTED = "aborted"


@dataclass(frozen=True, slots=True)
class Segment:
    """One part of the plan: a move between poses, a hold, or the swing."""

    kind: str  # "move", "hold", "swing"
    start_s: float
    duration_s: float
    pose: tuple[float, float]  # a hold's pose, a move's or a swing's start
    to: tuple[float, float] = (0.0, 0.0)  # a move's end
    index: int = -1  # a hold's number

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s


def _move_time(a: tuple[float, float], b: tuple[float, float]) -> float:
    distance = max(abs(a[0] - b[0]), abs(a[1] - b[1]))
    return max(MOVE_MIN_S, 1.875 * distance / MOVE_SPEED_RAD_S)


def postures() -> list[tuple[float, float]]:
    """The held postures in the order visited (column by column, snaking)."""
    order = []
    for i, hip in enumerate(HIP_POSTURES_RAD):
        knees = KNEE_POSTURES_RAD if i % 2 == 0 else tuple(reversed(KNEE_POSTURES_RAD))
        order += [(hip, knee) for knee in knees]
    return order


def plan(home: tuple[float, float]) -> list[Segment]:
    """The routine from the pose ``home`` (rad) back to it."""
    segments = [Segment("settle", 0.0, SETTLE_S, home)]
    t, here = SETTLE_S, home

    def move(to: tuple[float, float]) -> None:
        nonlocal t, here
        duration = _move_time(here, to)
        segments.append(Segment("move", t, duration, here, to))
        t, here = t + duration, to

    for n, pose in enumerate(postures()):
        move(pose)
        segments.append(Segment("hold", t, HOLD_S, pose, index=n))
        t += HOLD_S
    move(SWING_CENTRE_RAD)
    swing_s = SWING_CYCLES / SWING_HZ
    segments.append(Segment("swing", t, swing_s, SWING_CENTRE_RAD))
    t += swing_s
    move(home)
    return segments


def pose_at(segment: Segment, t_s: float):
    """(pose, velocity, acceleration) of ``segment`` at ``t_s`` into the plan, each a
    pair (hip, knee) in rad, rad/s, rad/s^2."""
    u = min(max((t_s - segment.start_s) / segment.duration_s, 0.0), 1.0)
    if segment.kind in ("hold", "settle"):
        return segment.pose, (0.0, 0.0), (0.0, 0.0)
    if segment.kind == "move":
        T = segment.duration_s
        s = smoothstep(u)
        ds = 30.0 * u * u * (1.0 - u) ** 2 / T
        dds = 60.0 * u * (1.0 - u) * (1.0 - 2.0 * u) / (T * T)
        a, b = segment.pose, segment.to
        return (
            tuple(p + (q - p) * s for p, q in zip(a, b, strict=True)),
            tuple((q - p) * ds for p, q in zip(a, b, strict=True)),
            tuple((q - p) * dds for p, q in zip(a, b, strict=True)),
        )
    w = 2.0 * math.pi * SWING_HZ
    phase = w * (t_s - segment.start_s)
    # From the start and back each cycle, at rest at both ends: A (1 - cos).
    amp = SWING_AMPLITUDE_RAD
    signs = (1.0, -1.0)  # the hip forward, the knee into flexion
    return (
        tuple(
            c + g * a * (1.0 - math.cos(phase))
            for c, a, g in zip(segment.pose, amp, signs, strict=True)
        ),
        tuple(g * a * w * math.sin(phase) for a, g in zip(amp, signs, strict=True)),
        tuple(g * a * w * w * math.cos(phase) for a, g in zip(amp, signs, strict=True)),
    )


@dataclass
class Collected:
    """What the routine measured, from the encoders, load cells and drives only.

    ``holds``: per hold, the means over its averaged part of the frame's angles (rad),
    the load cells (Nm) and the velocity (rad/s), the load cells' standard deviation
    (Nm) and the pose the leg was to hold (rad), rows of (q1, q2, tau1, tau2, omega1,
    omega2, sd1, sd2, target1, target2). ``swing``: per
    tick of the swing, (q1, q2, w1, w2, tau_int1, tau_int2, motor1, motor2, the plan's
    acceleration alpha1, alpha2).
    """

    holds: np.ndarray
    swing: np.ndarray
    duration_s: float


@dataclass
class CalibrationRun:
    """The routine on ``rig``, a tick at a time; see the module docstring.

    ``start`` enters posture control (refused while the subject walks, or from FAULT
    or ESTOP); call ``step`` after every tick until ``phase`` is no longer RUNNING. An
    e-stop, a fault, or anything that takes the supervisor out of ACTIVE aborts it at
    once (the supervisor has already stopped the torque); ``abort`` does so on request.
    """

    rig: object
    segments: list[Segment] = field(default_factory=list)
    phase: Phase = Phase.RUNNING
    why: str = ""
    _t0: float = 0.0
    _at: int = 0
    _hold_rows: list = field(default_factory=list)
    _hold_samples: list = field(default_factory=list)
    _swing_rows: list = field(default_factory=list)

    def start(self) -> None:
        rig = self.rig
        rig.hold_postures()
        self.segments = plan((float(rig.state[S.POSE1]), float(rig.state[S.POSE2])))
        self._t0 = rig.t_s

    @property
    def duration_s(self) -> float:
        return self.segments[-1].end_s if self.segments else 0.0

    @property
    def elapsed_s(self) -> float:
        return min(self.rig.t_s - self._t0, self.duration_s)

    @property
    def progress(self) -> float:
        return 1.0 if self.phase is Phase.DONE else self.elapsed_s / self.duration_s

    @property
    def step_name(self) -> str:
        """What the routine does now, in words for the operator."""
        if self.phase is not Phase.RUNNING:
            return self.phase.value
        segment = self.segments[self._at]
        holds = sum(1 for s in self.segments if s.kind == "hold")
        if segment.kind == "settle":
            return "taking the leg's weight; the subject relaxes"
        if segment.kind == "hold":
            return f"holding posture {segment.index + 1} of {holds}"
        if segment.kind == "swing":
            return "slow swing (frame friction)"
        return "moving to the next posture" if self._at < len(self.segments) - 1 else "returning"

    def abort(self, why: str) -> None:
        """Stop the routine: the subject takes the leg back and the torque ramps out."""
        if self.phase is Phase.RUNNING:
            self.phase, self.why = Phase.ABORTED, why
            self.rig.release_postures()

    def step(self) -> None:
        """After each tick of the rig: check, measure, set the next target."""
        if self.phase is not Phase.RUNNING:
            return
        rig = self.rig
        state, cause = rig.safety_state
        if state is not SafetyState.ACTIVE:
            name = "e-stop" if state is SafetyState.ESTOP else state.name.lower()
            self.abort(f"{name}: {cause}" if cause else name)
            return
        s = rig.state
        t = rig.t_s - self._t0
        if t >= RELAX_AT_S and not rig.robot.subject.relaxed:
            rig.robot.subject.relaxed = True
        segments = self.segments
        while self._at < len(segments) - 1 and t >= segments[self._at].end_s:
            self._close(segments[self._at])
            self._at += 1
        segment = segments[self._at]
        if t >= segment.end_s:  # the last move is over: back home
            rig.release_postures()
            self.phase = Phase.DONE
            return
        if segment.kind == "hold" and t >= segment.end_s - AVERAGED_S:
            self._hold_samples.append(
                (s[S.F_TH1], s[S.F_TH2], s[S.F_TI1], s[S.F_TI2], s[S.F_OM1], s[S.F_OM2])
            )
        pose, velocity, _ = pose_at(segment, t + rig.dt_s)
        if segment.kind == "swing":
            acceleration = pose_at(segment, t)[2]  # of the frame now, as planned
            self._swing_rows.append(
                (
                    s[S.F_TH1],
                    s[S.F_TH2],
                    s[S.F_OM1],
                    s[S.F_OM2],
                    s[S.F_TI1],
                    s[S.F_TI2],
                    s[S.F_TM1],
                    s[S.F_TM2],
                    *acceleration,
                )
            )
        rig.set_pose(pose, velocity)

    def _close(self, segment: Segment) -> None:
        if segment.kind != "hold":
            return
        a = np.array(self._hold_samples)
        self._hold_samples = []
        mean = a.mean(axis=0)
        spread = a[:, 2:4].std(axis=0)
        self._hold_rows.append((*mean, *spread, *segment.pose))

    def collected(self) -> Collected:
        """What a finished routine measured."""
        if self.phase is not Phase.DONE:
            raise RuntimeError("the routine has not finished")
        return Collected(np.array(self._hold_rows), np.array(self._swing_rows), self.duration_s)
