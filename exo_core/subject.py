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
"""

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from exo_core import dynamics
from exo_core.body import LegModel
from exo_core.environments import PRESETS, Environment
from exo_core.errors import ParameterError
from exo_core.gait import FourierGait

PHASE_BINS = 100
LEARNING_LEAD_S = 0.12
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


class VirtualSubject:
    """Muscle torque of a walking subject, computed once per control tick (``dt_s``)."""

    def __init__(
        self,
        leg: LegModel,
        gait: FourierGait,
        params: SubjectParameters = SubjectParameters(),
        dt_s: float = 0.001,
        expected_world: Environment = PRESETS["earth"],
    ):
        self.leg = leg
        self.params = params
        self.dt_s = dt_s
        self._delay_ticks = round(params.feedback_delay_s / dt_s)
        # Reference over phase at unit stride time; velocities and accelerations are
        # rescaled by 1/T and 1/T^2, so a new walking speed needs no refit.
        phase = np.arange(PHASE_BINS + 1) / PHASE_BINS
        unit = gait.with_stride_time(1.0)
        theta, omega, alpha = unit.evaluate(phase)
        self._ref_theta = theta.tolist()
        self._ref_omega_unit = omega.tolist()
        self._ref_alpha_unit = alpha.tolist()
        self._theta_np, self._omega_np, self._alpha_np = theta, omega, alpha
        self._learned = [[0.0, 0.0] for _ in range(PHASE_BINS + 1)]
        self._fb_sum = [[0.0, 0.0] for _ in range(PHASE_BINS)]
        self._fb_count = [0] * PHASE_BINS
        # Tracking errors as sensed, oldest first: the feedback acts on the oldest.
        self._history: deque[tuple[float, float, float, float]] = deque(
            maxlen=self._delay_ticks + 1
        )
        self.phase = 0.0
        self.target = (0.0,) * 6  # the reference at the current phase, as last used
        self.cadence = 0.0  # 0 standing .. 1 walking at the reference stride time
        self.walking = False
        self.strides_completed = 0
        self.expected_world = expected_world
        self.set_stride_time(gait.stride_time_s)
        self.target = self.reference(0.0)

    # -- configuration --------------------------------------------------------------

    def set_stride_time(self, stride_time_s: float) -> None:
        """Walk at a new stride time (s); the internal model is rebuilt for it."""
        self.stride_time_s = stride_time_s
        self._rebuild_feedforward()

    def expect_world(self, env: Environment) -> None:
        """Tell the subject which world it is in (unblinded familiarisation)."""
        self.expected_world = env
        self._rebuild_feedforward()

    def _rebuild_feedforward(self) -> None:
        t = self.stride_time_s
        tau = dynamics.inverse_dynamics(
            self.leg,
            self._theta_np,
            self._omega_np / t,
            self._alpha_np / (t * t),
            self.expected_world,
        )
        self._model = tau.tolist()

    # -- reference --------------------------------------------------------------------

    def reference(self, phase: float) -> tuple[float, float, float, float, float, float]:
        """(theta1, theta2, omega1, omega2, alpha1, alpha2) of the reference at ``phase``,
        at the current cadence (velocities scale with it; standing still gives zero)."""
        x = phase * PHASE_BINS
        i = min(int(x), PHASE_BINS - 1)
        f = x - i
        th0, th1 = self._ref_theta[i], self._ref_theta[i + 1]
        om0, om1 = self._ref_omega_unit[i], self._ref_omega_unit[i + 1]
        al0, al1 = self._ref_alpha_unit[i], self._ref_alpha_unit[i + 1]
        rate = self.cadence / self.stride_time_s
        rate2 = rate * rate
        return (
            th0[0] + f * (th1[0] - th0[0]),
            th0[1] + f * (th1[1] - th0[1]),
            rate * (om0[0] + f * (om1[0] - om0[0])),
            rate * (om0[1] + f * (om1[1] - om0[1])),
            rate2 * (al0[0] + f * (al1[0] - al0[0])),
            rate2 * (al0[1] + f * (al1[1] - al0[1])),
        )

    # -- the tick ---------------------------------------------------------------------

    def update(
        self, theta1: float, theta2: float, omega1: float, omega2: float
    ) -> tuple[float, float]:
        """Advance the gait phase by one tick and return the muscle torque (Nm)."""
        p = self.params
        step = self.dt_s / p.start_stop_time_s
        self.cadence = (
            min(1.0, self.cadence + step) if self.walking else max(0.0, self.cadence - step)
        )
        self.phase += self.cadence * self.dt_s / self.stride_time_s
        if self.phase >= 1.0:
            self.phase -= 1.0
            self._learn()

        # What the subject senses now, it acts on after the delay.
        ref = self.reference(self.phase)
        self.target = ref
        e1, e2 = ref[0] - theta1, ref[1] - theta2
        de1, de2 = ref[2] - omega1, ref[3] - omega2
        self._history.append((e1, e2, de1, de2))
        r1, r2, dr1, dr2 = self._history[0]
        fb1 = (
            p.stiffness_hip * e1
            + p.damping_hip * de1
            + p.reflex_kp_hip * r1
            + p.reflex_kd_hip * dr1
        )
        fb2 = (
            p.stiffness_knee * e2
            + p.damping_knee * de2
            + p.reflex_kp_knee * r2
            + p.reflex_kd_knee * dr2
        )

        x = self.phase * PHASE_BINS
        i = min(int(x), PHASE_BINS - 1)
        f = x - i
        m0, m1 = self._model[i], self._model[i + 1]
        l0, l1 = self._learned[i], self._learned[i + 1]
        # Standing, only the static part of the model (gravity) is needed; the dynamic
        # part fades with cadence like the motion itself.
        ff1 = m0[0] + f * (m1[0] - m0[0]) + l0[0] + f * (l1[0] - l0[0])
        ff2 = m0[1] + f * (m1[1] - m0[1]) + l0[1] + f * (l1[1] - l0[1])
        if self.cadence < 1.0:
            g1, g2 = dynamics.gravity_scalar(self.leg, ref[0], ref[1], self.expected_world.g_m_s2)
            ratio = 1.0 - self.expected_world.buoyancy_ratio
            c = self.cadence * self.cadence
            ff1 = ratio * g1 + c * (ff1 - ratio * g1)
            ff2 = ratio * g2 + c * (ff2 - ratio * g2)

        if self.cadence >= 1.0:
            self._fb_sum[i][0] += fb1
            self._fb_sum[i][1] += fb2
            self._fb_count[i] += 1
        s1, s2 = p.strength_hip_nm, p.strength_knee_nm
        return max(-s1, min(s1, ff1 + fb1)), max(-s2, min(s2, ff2 + fb2))

    def _learn(self) -> None:
        """End of a stride: fold the mean feedback of each phase bin into the model."""
        gain = self.params.adaptation_gain
        counts = self._fb_count
        # Feedback answers errors that the torque caused earlier (the reflex delay plus
        # the leg's response), so its lesson belongs that much earlier in the cycle.
        shift = round(LEARNING_LEAD_S / self.stride_time_s * PHASE_BINS)
        if min(counts) > 0:
            updated = [[0.0, 0.0] for _ in range(PHASE_BINS)]
            for i in range(PHASE_BINS):
                j = (i - shift) % PHASE_BINS
                updated[j][0] = self._learned[j][0] + gain * self._fb_sum[i][0] / counts[i]
                updated[j][1] = self._learned[j][1] + gain * self._fb_sum[i][1] / counts[i]
            # The learning filter (ILC's Q-filter): a circular moving average over the
            # whole learned torque, so what changes faster than a few bins never builds
            # up from stride to stride.
            width = 2 * SMOOTHING_BINS + 1
            for i in range(PHASE_BINS):
                window = range(i - SMOOTHING_BINS, i + SMOOTHING_BINS + 1)
                self._learned[i][0] = sum(updated[k % PHASE_BINS][0] for k in window) / width
                self._learned[i][1] = sum(updated[k % PHASE_BINS][1] for k in window) / width
            self._learned[PHASE_BINS] = list(self._learned[0])  # the cycle closes
            self.strides_completed += 1
        self._fb_sum = [[0.0, 0.0] for _ in range(PHASE_BINS)]
        self._fb_count = [0] * PHASE_BINS
