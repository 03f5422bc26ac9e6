"""The virtual subject: a person walking actively in the exoskeleton, in simulation.

Its muscle torque is a feedforward internal model plus feedback toward the gait
reference, within a strength limit:

    tau_M(t) = clip(ff(phase) + Ki e(t) + Bi de(t) + Kr e(t - delay) + Br de(t - delay),
                    +-strength)

where e is the tracking error. The undelayed part is the muscles' intrinsic impedance
(short-range stiffness and damping); the delayed part is reflex feedback. Both matter:
with all the feedback delayed, gains stiff enough to walk make the leg oscillate.

The feedforward starts as the inverse dynamics (Eq. 2) of the reference motion in the
world the subject expects (Earth at first), and it learns stride by stride: after each
stride the mean feedback torque in every phase bin is added, times a gain, to that bin's
learned part (iterative learning, the form force-field adaptation takes in motor
control; Shadmehr and Mussa-Ivaldi 1994, J. Neurosci. 14:3208). So the first strides in
a new world show larger errors, and they shrink as the subject adapts.

The subject owns the gait phase: it is the one walking, and the ankle target shown to
it (the paper's visual feedback) is the reference at that phase.

The tick is :func:`subject_stage`, compiled, over the rig's state (:mod:`exo_core.rig.layout`);
:class:`VirtualSubject` is the view of that state the rest of the code reads and sets.
"""

import math
from dataclasses import dataclass

import numpy as np

from exo_core.errors import ParameterError
from exo_core.model import dynamics
from exo_core.model.body import LegModel
from exo_core.model.environments import PRESETS, Environment
from exo_core.model.gait import FourierGait
from exo_core.model.passive import passive_torques
from exo_core.rig.compiled import gravity as _gravity
from exo_core.rig.compiled import passive_torques as _passive
from exo_core.rig.compiled import stage
from exo_core.rig.layout import (
    FB_COUNT,
    FB_SUM,
    HISTORY,
    LEARNED,
    MODEL,
    PHASE_BINS,
    REFERENCE,
    TRUE_LEG,
    K,
    S,
    Slot,
    fill,
)

__all__ = ["PHASE_BINS", "SubjectParameters", "VirtualSubject"]

LEARNING_LEAD_S = 0.12
# A subject asked to relax who does not: a slow voluntary push (Hz), hip and knee out of
# phase, the way a tense person keeps adjusting.
PUSH_HZ = 0.35
# The learning filter's half-width (ILC's Q-filter, a circular moving average of 11 bins).
# With 7 bins the learning diverged slowly from 0.8 m/s up (in Earth at 1 m/s the knee
# drifted 36 degrees past straight after 60 strides, over a hundred safety events in
# 200); with 11 it holds at 0.3-1.5 m/s for 300-600 strides and adapts as fast.
SMOOTHING_BINS = 5


@dataclass(frozen=True, slots=True)
class SubjectParameters:
    """How the virtual subject moves. Torques in Nm, gains in Nm/rad and Nm s/rad.

    The 40 ms delay is a spinal-to-long-latency reflex loop; the strength limits are
    conservative maximal voluntary torques of healthy young adults.
    """

    feedback_delay_s: float = 0.040
    stiffness_hip: float = 60.0  # intrinsic, undelayed
    stiffness_knee: float = 30.0
    damping_hip: float = 5.0
    damping_knee: float = 2.5
    reflex_kp_hip: float = 30.0  # delayed
    reflex_kp_knee: float = 15.0
    reflex_kd_hip: float = 1.0
    reflex_kd_knee: float = 0.5
    strength_hip_nm: float = 120.0
    strength_knee_nm: float = 100.0
    adaptation_gain: float = 0.25
    start_stop_time_s: float = 1.0  # to reach or leave walking cadence

    def __post_init__(self) -> None:
        for name in (
            "stiffness_hip",
            "stiffness_knee",
            "damping_hip",
            "damping_knee",
            "strength_hip_nm",
            "strength_knee_nm",
            "start_stop_time_s",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ParameterError(name, f"must be finite and > 0, got {value!r}")
        if not 0.0 <= self.feedback_delay_s <= 0.2:
            raise ParameterError("feedback_delay_s", "must be in [0, 0.2] s")
        if not 0.0 <= self.adaptation_gain <= 1.0:
            raise ParameterError("adaptation_gain", "must be in [0, 1]")


def subject_constants(k: np.ndarray, params: SubjectParameters, gait: FourierGait, dt_s: float):
    """Fill the subject's constants in ``k``: its gains and the reference at unit stride
    time (velocities and accelerations rescale by 1/T and 1/T^2, so a new walking speed
    needs no refit)."""
    p = params
    values = {
        K.HISTORY_CAP: history_cap(p, dt_s),
        K.STIFF1: p.stiffness_hip,
        K.STIFF2: p.stiffness_knee,
        K.DAMP1: p.damping_hip,
        K.DAMP2: p.damping_knee,
        K.RKP1: p.reflex_kp_hip,
        K.RKP2: p.reflex_kp_knee,
        K.RKD1: p.reflex_kd_hip,
        K.RKD2: p.reflex_kd_knee,
        K.STRENGTH1: p.strength_hip_nm,
        K.STRENGTH2: p.strength_knee_nm,
        K.ADAPT_GAIN: p.adaptation_gain,
        K.START_STOP: p.start_stop_time_s,
        K.LEARN_LEAD: LEARNING_LEAD_S,
    }
    fill(k, values)
    k[REFERENCE:] = np.array(_unit_reference(gait)).ravel()


def history_cap(params: SubjectParameters, dt_s: float) -> int:
    """Tracking errors the subject keeps: the feedback acts on the oldest."""
    return round(params.feedback_delay_s / dt_s) + 1


def _unit_reference(gait: FourierGait) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(theta, omega, alpha) at the knots at unit stride time, each (knots, 2)."""
    return gait.with_stride_time(1.0).evaluate(np.arange(PHASE_BINS + 1) / PHASE_BINS)


@stage
def reference(s, k, phase):
    """The reference (theta1, theta2, omega1, omega2, alpha1, alpha2) at ``phase`` and the
    current cadence (velocities scale with it; standing still gives zero)."""
    x = phase * PHASE_BINS
    i = min(int(x), PHASE_BINS - 1)
    f = x - i
    rate = s[S.CADENCE] / s[S.STRIDE_T]
    rate2 = rate * rate
    knots = PHASE_BINS + 1
    theta, omega, alpha = (
        REFERENCE + 2 * i,
        REFERENCE + 2 * (knots + i),
        REFERENCE + 2 * (2 * knots + i),
    )
    # Two joints side by side: a tuple, so the 1 kHz tick allocates nothing.
    return (
        k[theta] + f * (k[theta + 2] - k[theta]),
        k[theta + 1] + f * (k[theta + 3] - k[theta + 1]),
        rate * (k[omega] + f * (k[omega + 2] - k[omega])),
        rate * (k[omega + 1] + f * (k[omega + 3] - k[omega + 1])),
        rate2 * (k[alpha] + f * (k[alpha + 2] - k[alpha])),
        rate2 * (k[alpha + 1] + f * (k[alpha + 3] - k[alpha + 1])),
    )


@stage
def learn(s, k):
    """End of a stride: fold the mean feedback of each phase bin into the learned torque."""
    gain = k[K.ADAPT_GAIN]
    # Feedback answers errors that the torque caused earlier (the reflex delay plus the
    # leg's response), so its lesson belongs that much earlier in the cycle.
    shift = round(k[K.LEARN_LEAD] / s[S.STRIDE_T] * PHASE_BINS)
    ready = True
    for i in range(PHASE_BINS):
        if s[FB_COUNT + i] <= 0.0:
            ready = False
    if ready:
        updated = np.empty((PHASE_BINS, 2))
        for i in range(PHASE_BINS):
            j = (i - shift) % PHASE_BINS
            for c in range(2):
                updated[j, c] = (
                    s[LEARNED + 2 * j + c] + gain * s[FB_SUM + 2 * i + c] / s[FB_COUNT + i]
                )
        # The learning filter (ILC's Q-filter): a circular moving average over the whole
        # learned torque, so what changes faster than a few bins never builds up from
        # stride to stride.
        width = 2 * SMOOTHING_BINS + 1
        for i in range(PHASE_BINS):
            for c in range(2):
                total = 0.0
                for w in range(i - SMOOTHING_BINS, i + SMOOTHING_BINS + 1):
                    total += updated[w % PHASE_BINS, c]
                s[LEARNED + 2 * i + c] = total / width
        s[LEARNED + 2 * PHASE_BINS] = s[LEARNED]  # the cycle closes
        s[LEARNED + 2 * PHASE_BINS + 1] = s[LEARNED + 1]
        s[S.STRIDES] += 1.0
    for i in range(2 * PHASE_BINS):
        s[FB_SUM + i] = 0.0
    for i in range(PHASE_BINS):
        s[FB_COUNT + i] = 0.0


@stage
def subject_stage(s, k, legs):
    """Advance the gait phase by one tick; return the muscle torque (Nm) on the leg as it
    is in ``s``."""
    dt = k[K.DT]
    step = dt / k[K.START_STOP]
    if s[S.WALKING] != 0.0:
        s[S.CADENCE] = min(1.0, s[S.CADENCE] + step)
    else:
        s[S.CADENCE] = max(0.0, s[S.CADENCE] - step)
    s[S.PHASE] += s[S.CADENCE] * dt / s[S.STRIDE_T]
    if s[S.PHASE] >= 1.0:
        s[S.PHASE] -= 1.0
        learn(s, k)
    # What the subject senses now, it acts on after the delay.
    ref = reference(s, k, s[S.PHASE])
    s[S.TGT0], s[S.TGT1], s[S.TGT2], s[S.TGT3], s[S.TGT4], s[S.TGT5] = ref
    cap = int(k[K.HISTORY_CAP])
    head = int(s[S.HIST_HEAD])
    row = HISTORY + 4 * head
    s[row] = ref[0] - s[S.TH1]
    s[row + 1] = ref[1] - s[S.TH2]
    s[row + 2] = ref[2] - s[S.OM1]
    s[row + 3] = ref[3] - s[S.OM2]
    head = (head + 1) % cap
    s[S.HIST_HEAD] = head
    count = min(int(s[S.HIST_COUNT]) + 1, cap)
    s[S.HIST_COUNT] = count
    oldest = HISTORY + 4 * (head if count == cap else 0)
    fb1 = (
        k[K.STIFF1] * s[row]
        + k[K.DAMP1] * s[row + 2]
        + k[K.RKP1] * s[oldest]
        + k[K.RKD1] * s[oldest + 2]
    )
    fb2 = (
        k[K.STIFF2] * s[row + 1]
        + k[K.DAMP2] * s[row + 3]
        + k[K.RKP2] * s[oldest + 1]
        + k[K.RKD2] * s[oldest + 3]
    )
    x = s[S.PHASE] * PHASE_BINS
    i = min(int(x), PHASE_BINS - 1)
    f = x - i
    m, lr = MODEL + 2 * i, LEARNED + 2 * i
    ff1 = s[m] + f * (s[m + 2] - s[m]) + s[lr] + f * (s[lr + 2] - s[lr])
    ff2 = s[m + 1] + f * (s[m + 3] - s[m + 1]) + s[lr + 1] + f * (s[lr + 3] - s[lr + 1])
    cadence = s[S.CADENCE]
    if cadence < 1.0:
        # Standing, only the static part of the model (gravity less the leg's passive
        # moments) is needed; the dynamic part fades with cadence like the motion itself.
        g1, g2 = _gravity(legs[TRUE_LEG], ref[0], ref[1], s[S.EXPECT_G])
        p1, p2 = _passive(legs[TRUE_LEG], ref[0], ref[1])
        ratio = 1.0 - s[S.EXPECT_RATIO]
        c = cadence * cadence
        ff1 = ratio * g1 - p1 + c * (ff1 - ratio * g1 + p1)
        ff2 = ratio * g2 - p2 + c * (ff2 - ratio * g2 + p2)
    if cadence >= 1.0:
        s[FB_SUM + 2 * i] += fb1
        s[FB_SUM + 2 * i + 1] += fb2
        s[FB_COUNT + i] += 1.0
    if s[S.RELAX] != 0.0:
        # Relaxed for a calibration, the muscles do nothing but what the subject pushes
        # with despite being asked not to (0 for a relaxed subject).
        wave = 2.0 * math.pi * PUSH_HZ * s[S.T]
        return s[S.PUSH1] * math.sin(wave), s[S.PUSH2] * math.cos(wave)
    s1, s2 = k[K.STRENGTH1], k[K.STRENGTH2]
    return max(-s1, min(s1, ff1 + fb1)), max(-s2, min(s2, ff2 + fb2))


class VirtualSubject:
    """The subject's part of a rig's state ``s`` (constants ``k``), seen as an object.

    Constructing it fills the subject's constants and starts it standing at phase 0
    with nothing learned; the compiled tick moves it on.
    """

    def __init__(
        self,
        s: np.ndarray,
        k: np.ndarray,
        leg: LegModel,
        gait: FourierGait,
        params: SubjectParameters = SubjectParameters(),
        dt_s: float = 0.001,
        expected_world: Environment = PRESETS["earth"],
    ):
        self._s, self._k = s, k
        self.leg = leg
        self.params = params
        self.dt_s = dt_s
        subject_constants(k, params, gait, dt_s)
        self._unit = _unit_reference(gait)
        s[S.STRIDE_T] = gait.stride_time_s
        self.expect_world(expected_world)
        s[S.TGT0 : S.TGT5 + 1] = self.reference(0.0)

    # -- configuration --------------------------------------------------------------

    walking = Slot(S.WALKING, bool, settable=True, doc="Whether the subject walks (or stands).")
    relaxed = Slot(
        S.RELAX,
        bool,
        settable=True,
        doc="Relaxed, foot off the ground, for a calibration: the muscles do nothing but "
        "the push below.",
    )

    def push(self, hip_nm: float, knee_nm: float) -> None:
        """Make a relaxed subject keep pushing (amplitudes of a slow wave, Nm): one who
        does not relax when asked. 0, 0: relaxed."""
        self._s[S.PUSH1], self._s[S.PUSH2] = float(hip_nm), float(knee_nm)

    stride_time_s = Slot(S.STRIDE_T, doc="The stride time walked at (s).")

    def set_stride_time(self, stride_time_s: float) -> None:
        """Walk at a new stride time (s); the internal model is rebuilt for it."""
        self._s[S.STRIDE_T] = stride_time_s
        self._rebuild_feedforward()

    def expect_world(self, env: Environment) -> None:
        """Tell the subject which world it is in (unblinded familiarisation)."""
        self.expected_world = env
        self._s[S.EXPECT_G] = env.g_m_s2
        self._s[S.EXPECT_RATIO] = env.buoyancy_ratio
        self._rebuild_feedforward()

    def _rebuild_feedforward(self) -> None:
        t = self.stride_time_s
        theta, omega, alpha = self._unit
        tau = dynamics.inverse_dynamics(
            self.leg, theta, omega / t, alpha / (t * t), self.expected_world
        )
        # The subject knows its own body: its passive moments help or hinder the muscles.
        passive = passive_torques(self.leg.passive.factors(), theta[:, 0], theta[:, 1])
        self._s[MODEL:HISTORY] = np.ravel(tau - np.stack(passive, axis=-1))

    # -- what the tick moved on ------------------------------------------------------

    phase = Slot(S.PHASE, doc="The gait phase, 0 at heel strike .. 1.")
    cadence = Slot(S.CADENCE, doc="0 standing .. 1 walking at the reference stride time.")
    strides_completed = Slot(S.STRIDES, int, doc="Strides completed since the start.")

    @property
    def target(self) -> tuple[float, ...]:
        """The reference at the current phase, as last used (see :meth:`reference`)."""
        return tuple(self._s[S.TGT0 : S.TGT5 + 1].tolist())

    def reference(self, phase: float) -> tuple[float, float, float, float, float, float]:
        """(theta1, theta2, omega1, omega2, alpha1, alpha2) of the reference at ``phase``,
        at the current cadence."""
        return tuple(float(x) for x in reference(self._s, self._k, phase))
