"""How much of a world the hardware can render, predicted before anything moves.

For a world, a walking speed and a body-weight support, the controller's own estimates
(its leg and frame, friction, drag model and filters) give, over one cycle of the
subject's reference gait:

- the rendered interaction torque of Eq. 6, tau_ref(a) = (G_H + B_H + D_H)^ - W(a) -
  (J^T F_GRF)^, with the world at intensity a (Earth's torque plus a times the world's
  difference from it) and the insole's force at that support, through the controller's
  filter;
- the motor command of Eq. 5 and Fig. 3: the frame's own compensation (inertia from the
  10 Hz-filtered acceleration, Coriolis, gravity, friction), tau_ref, and the lead that
  cancels the actuator lag. The PD term acts on the tracking error alone and is left out.

Both are affine in a at every sample, so the largest intensity that keeps every sample
within bounds follows in closed form. ``a_max`` keeps, with ``margin`` to spare:

- the rendered torque under the point where the controller's soft limit starts to bend
  (80 % of its render limit), so nothing is clipped;
- the motor command under the supervisor's torque limits, so no limit event is logged;
- the leg's buoyant lift (a negative apparent weight) under ``MAX_LIFT`` times its Earth
  weight, beyond which the subject's knee is pushed into its hyperextension limit.

The filters are applied as first-order low-passes on the periodic cycle (in the
frequency domain), which is what they settle to over a steady walk.
"""

import math
from dataclasses import dataclass, field

import numpy as np

from exo_core.errors import ParameterError
from exo_core.model import dynamics, grf
from exo_core.model.environments import EARTH_G_M_S2, INTENSITY_RANGE, Environment
from exo_core.model.gait import normal_gait
from exo_core.rig.controller import AIR, frame_compensation
from exo_core.rig.rig import RigConfig, controller_estimates

AUTO = "auto"  # the intensity that renders all of a world, or as much as fits
DEFAULT_MARGIN = 0.10
SAMPLES = 1000
SOFT_LIMIT_KNEE = 0.8  # controller.soft_limit is the identity below this share of its limit
# In a world denser than the body the leg floats. Floating with more than about 0.43 of
# its Earth weight, a subject who still expects Earth lets the rendered lift push its
# knee into the supervisor's hyperextension limit in its first strides (the virtual
# subject, 150 random worlds at their torque bounds: from 0.43 on). The bound keeps
# 10 % under that; it cuts such events by a third, not to none (a fast, thin, floating
# world can still do it). Honey, the paper's most buoyant world, floats at 0.36.
MAX_LIFT = 0.38
JOINTS = ("hip", "knee")


def _low_pass(x: np.ndarray, dt_s: float, cutoff_hz: float) -> np.ndarray:
    """A first-order low-pass's steady response to the periodic signal ``x`` (n, ...)."""
    freq = np.fft.rfftfreq(len(x), dt_s)
    gain = 1.0 / (1.0 + 1j * freq / cutoff_hz)
    return np.fft.irfft(np.fft.rfft(x, axis=0) * gain.reshape(-1, *([1] * (x.ndim - 1))), len(x), 0)


def _derivative(x: np.ndarray, dt_s: float) -> np.ndarray:
    """Central difference on a periodic signal."""
    return (np.roll(x, -1, axis=0) - np.roll(x, 1, axis=0)) / (2.0 * dt_s)


@dataclass(frozen=True)
class Feasibility:
    """A world's prediction at one speed and support. Pairs are (hip, knee), in Nm."""

    environment: str
    walking_speed_m_s: float
    body_weight_support: float
    margin: float
    a_max: float  # the largest intensity in [0, 1] within the bounds (0 if none is)
    feasible: bool  # False: not even the transparent robot stays within them
    motor_limit: tuple[float, float]  # the supervisor's torque limits
    render_limit: tuple[float, float]  # where the controller's soft limit starts to bend
    binding: str  # what sets a_max: "motor", "rendered", "lift" or "none" (a_max = 1)
    # Over the cycle, the motor command is motor_base + a * motor_gain and the rendered
    # torque rendered_base + a * rendered_gain: (samples, 2) in Nm.
    motor_base: np.ndarray = field(repr=False, compare=False)
    motor_gain: np.ndarray = field(repr=False, compare=False)
    rendered_base: np.ndarray = field(repr=False, compare=False)
    rendered_gain: np.ndarray = field(repr=False, compare=False)

    @property
    def auto_intensity(self) -> float:
        """The intensity "auto" stands for: all of the world, or as much as fits."""
        return min(1.0, self.a_max)

    def motor_peak(self, intensity: float) -> tuple[float, float]:
        """The predicted peak |motor command| at ``intensity``."""
        return _peak(self.motor_base, self.motor_gain, intensity)

    def rendered_peak(self, intensity: float) -> tuple[float, float]:
        """The predicted peak |tau_ref| at ``intensity``."""
        return _peak(self.rendered_base, self.rendered_gain, intensity)

    @property
    def motor_peak_full(self) -> tuple[float, float]:
        return self.motor_peak(1.0)

    @property
    def motor_peak_at_max(self) -> tuple[float, float]:
        return self.motor_peak(self.a_max)

    @property
    def rendered_peak_full(self) -> tuple[float, float]:
        return self.rendered_peak(1.0)

    @property
    def rendered_peak_at_max(self) -> tuple[float, float]:
        return self.rendered_peak(self.a_max)

    def to_dict(self) -> dict:
        pairs = (
            "motor_peak_full",
            "motor_peak_at_max",
            "rendered_peak_full",
            "rendered_peak_at_max",
            "motor_limit",
            "render_limit",
        )
        out = {
            "environment": self.environment,
            "walking_speed_m_s": self.walking_speed_m_s,
            "body_weight_support": self.body_weight_support,
            "margin": self.margin,
            "a_max": self.a_max,
            "feasible": self.feasible,
            "binding": self.binding,
        }
        for key in pairs:
            out[key] = dict(zip(JOINTS, getattr(self, key), strict=True))
        return out


def _pair(values) -> tuple[float, float]:
    return float(values[0]), float(values[1])


def _peak(base: np.ndarray, gain: np.ndarray, intensity: float) -> tuple[float, float]:
    return _pair(np.abs(base + intensity * gain).max(axis=0))


def _apparent_weight(env: Environment) -> float:
    """The leg's weight per unit mass in ``env`` (m/s^2): g (1 - rho_F / rho_H)."""
    return env.g_m_s2 * (1.0 - env.buoyancy_ratio)


def _lift_bound(env: Environment) -> float:
    """The largest intensity at which the leg's buoyant lift stays within MAX_LIFT."""
    earth, world = _apparent_weight(AIR), _apparent_weight(env)
    if world >= earth:
        return 1.0
    return min(1.0, earth * (1.0 + MAX_LIFT) / (earth - world))


def _largest(c0: np.ndarray, c1: np.ndarray, bound: np.ndarray) -> tuple[float, float]:
    """The interval of a in [0, 1] with |c0 + a c1| <= bound at every sample and joint."""
    lo, hi = 0.0, 1.0
    with np.errstate(divide="ignore", invalid="ignore"):
        a = (-bound - c0) / c1
        b = (bound - c0) / c1
    moving = c1 != 0.0
    if np.any(~moving & (np.abs(c0) > bound)):
        return 1.0, 0.0  # empty: a sample out of bounds whatever the intensity
    if np.any(moving):
        lo = max(lo, float(np.max(np.minimum(a, b)[moving])))
        hi = min(hi, float(np.min(np.maximum(a, b)[moving])))
    return lo, hi


class Predictor:
    """Feasibility of any world on one rig configuration at one speed and support.

    The world-independent parts (the frame's compensation, the ground reaction, the
    unit-world torques) are computed once, so each world costs a few array operations.
    """

    def __init__(
        self,
        config: RigConfig,
        walking_speed_m_s: float,
        body_weight_support: float,
        margin: float = DEFAULT_MARGIN,
        samples: int = SAMPLES,
    ):
        if not 0.0 <= margin < 1.0:
            raise ValueError(f"margin must be in [0, 1), got {margin!r}")
        c = config.controller
        self.config, self.margin = config, margin
        self.speed, self.support = float(walking_speed_m_s), float(body_weight_support)
        leg, links = controller_estimates(config)
        self._leg = leg
        gait = normal_gait(walking_speed_m_s, config.leg.stature_m)
        t, theta, omega, alpha = gait.cycle(samples)
        self._dt = dt = float(t[1] - t[0])
        self._theta, self._omega = theta, omega
        phase = t / gait.stride_time_s
        force = np.array([grf.vertical_grf_fraction(p) for p in phase])
        # The insole weighs the real subject; the controller filters what it reads.
        force *= config.leg.body_mass_kg * EARTH_G_M_S2 * (1.0 - body_weight_support)
        force = _low_pass(_low_pass(force, dt, 2.0 * c.grf_filter_hz), dt, 2.0 * c.grf_filter_hz)
        self._grf_torque = np.array(
            [
                grf.grf_joint_torques(leg.thigh_length_m, leg.shank_length_m, *th, f)
                for th, f in zip(theta, force, strict=True)
            ]
        )
        acc = c.inertia_compensation * _low_pass(alpha, dt, c.acceleration_filter_hz)
        coulomb = (c.coulomb_hip_nm, c.coulomb_knee_nm)
        viscous = (c.viscous_hip_nm_s_rad, c.viscous_knee_nm_s_rad)
        self._compensation = np.array(
            [
                frame_compensation(links, *th, *om, *al, coulomb, viscous)
                for th, om, al in zip(theta, omega, acc, strict=True)
            ]
        )
        self._air = self._world_torque(AIR)
        self._lead_s = 1.0 / (2.0 * math.pi * c.actuator_bandwidth_hz)
        knee = SOFT_LIMIT_KNEE * np.array([c.render_limit_hip_nm, c.render_limit_knee_nm])
        limits = config.limits
        self.render_limit = _pair(knee)
        self.motor_limit = (limits.hip_torque_max_nm, limits.knee_torque_max_nm)

    def _world_torque(self, env: Environment) -> np.ndarray:
        leg, theta = self._leg, self._theta
        model = self.config.controller.drag_model
        return (
            dynamics.gravity(leg, theta, env.g_m_s2)
            + dynamics.buoyancy(leg, theta, env)
            + dynamics.drag(leg, theta, self._omega, env, model)
        )

    def _with_lead(self, ref: np.ndarray) -> np.ndarray:
        c = self.config.controller
        rate = _low_pass(_derivative(ref, self._dt), self._dt, c.lead_filter_hz)
        return ref + self._lead_s * rate

    def of(self, env: Environment) -> Feasibility:
        """The prediction for ``env`` as declared (intensity 1) and at its ``a_max``."""
        # tau_ref(a) = air - (W_E + a (W_W - W_E)) - F, and the controller's estimate of
        # the air is Earth (AIR): at a = 0 only the ground reaction is left.
        ref0 = -self._grf_torque
        ref1 = -(self._world_torque(env) - self._air)
        motor0 = self._compensation + self._with_lead(ref0)
        motor1 = self._with_lead(ref1)
        scale = 1.0 - self.margin
        render_bound = scale * np.array(self.render_limit)
        motor_bound = scale * np.array(self.motor_limit)
        r_lo, r_hi = _largest(ref0, ref1, render_bound)
        m_lo, m_hi = _largest(motor0, motor1, motor_bound)
        l_hi = _lift_bound(env)
        feasible = max(r_lo, m_lo) <= 0.0 <= min(r_hi, m_hi)
        a_max = max(0.0, min(r_hi, m_hi, l_hi)) if feasible else 0.0
        bounds = {"rendered": r_hi, "motor": m_hi, "lift": l_hi}
        binding = "none" if a_max >= 1.0 else min(bounds, key=bounds.get)

        return Feasibility(
            environment=env.slug,
            walking_speed_m_s=self.speed,
            body_weight_support=self.support,
            margin=self.margin,
            a_max=a_max,
            feasible=feasible,
            motor_limit=self.motor_limit,
            render_limit=self.render_limit,
            binding=binding,
            motor_base=motor0,
            motor_gain=motor1,
            rendered_base=ref0,
            rendered_gain=ref1,
        )


def predict(
    env: Environment,
    config: RigConfig = RigConfig(),
    walking_speed_m_s: float | None = None,
    body_weight_support: float | None = None,
    margin: float = DEFAULT_MARGIN,
) -> Feasibility:
    """The feasibility of ``env`` on ``config``'s rig (at its speed and support unless given)."""
    speed = config.walking_speed_m_s if walking_speed_m_s is None else walking_speed_m_s
    support = config.body_weight_support if body_weight_support is None else body_weight_support
    return Predictor(config, speed, support, margin).of(env)


def choose_intensity(requested: float | str, feasibility: Feasibility) -> float:
    """The intensity to render: "auto" is min(1, a_max); a number must lie in [0, a_max].

    Raises ParameterError (field "intensity") naming a_max for a number above it.
    """
    if requested == AUTO:
        return feasibility.auto_intensity
    low, high = INTENSITY_RANGE
    if (
        isinstance(requested, bool)
        or not isinstance(requested, int | float)
        or not (low <= requested <= high)
    ):
        raise ParameterError(
            "intensity", f'must be a number in [{low:g}, {high:g}] or "auto", got {requested!r}'
        )
    # A hair of round-off: a_max itself, sent back as printed, must be accepted.
    if requested > feasibility.a_max + 1e-9:
        f = feasibility
        shown = math.floor(f.a_max * 1000.0) / 1000.0  # never above a_max as printed
        why = {
            "lift": "the leg would float so strongly that its knee is pushed into hyperextension",
            "motor": f"the motor torque would come within {100 * f.margin:.0f} % of the "
            "safety limit",
        }.get(
            f.binding,
            f"the rendered torque would come within {100 * f.margin:.0f} % of the soft limit",
        )
        raise ParameterError(
            "intensity",
            f"{requested:g} is above a_max = {f.a_max:.4f} for {f.environment} at "
            f"{f.walking_speed_m_s:.2f} m/s and {100 * f.body_weight_support:.0f} % support "
            f'(beyond it {why}), so use at most {shown:.3f} or "auto"',
        )
    return float(requested)
