"""The closed loop for many subjects at once: one compiled kernel over a batch axis.

The throughput path of the blind-test campaign. Each batch element is one subject
walking in one world on its own simulated exoskeleton; the physics, the subject, the
controller and the safety shaping are those of the scalar rig (:mod:`exo_core.plant`,
:mod:`exo_core.subject`, :mod:`exo_core.controller`, :mod:`exo_core.safety`), run for
every element by one numba-compiled loop. With the sensor noise off a batch of one
follows the scalar rig to round-off (a test holds them together). What the campaign
does not need is left out: fault injection, world changes after the start, e-stop (a
batch is never worn), and the event log.

The kernel calls the scalar rig's own leaf functions (gravity, strip integrals, forward
dynamics, soft limit, GRF torques, the supervisor's shaping), compiled from the same
source; legs are numpy records whose field names are :class:`LegModel`'s, so those
functions read them as they read a leg. The stance profile is tabulated. Learning, once
a stride, stays in numpy. (The rig's own tick is compiled in :mod:`exo_core.tick_kernel`.)
"""

import itertools
import math
import os
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from functools import cache
from typing import NamedTuple

import numba
import numpy as np

from exo_core import dynamics, grf
from exo_core.body import LegModel
from exo_core.compiled import JIT as _JIT  # the leaves: see exo_core.compiled on their cache
from exo_core.compiled import LEG_DTYPE
from exo_core.compiled import accelerations as _accelerations
from exo_core.compiled import frame_compensation as _frame_compensation
from exo_core.compiled import gravity as _gravity
from exo_core.compiled import grf_torques as _grf_torques
from exo_core.compiled import passive_drag as _drag
from exo_core.compiled import shape_active as _shape_active
from exo_core.compiled import soft_limit as _soft_limit
from exo_core.controller import smoothstep
from exo_core.environments import EARTH_G_M_S2, PRESETS, World
from exo_core.gait import normal_gait
from exo_core.rig import RigConfig, _mismatched
from exo_core.subject import LEARNING_LEAD_S, PHASE_BINS, SMOOTHING_BINS

WORLD_DTYPE = np.dtype([("weight", np.float64), ("drag_factor", np.float64)])
# grf.vertical_grf_fraction tabulated finely: a lookup costs a tenth of its sine series
# and differs from it by under 1e-5 of body weight.
_STANCE_STEPS = 20000
_STANCE_TABLE = np.array(
    [grf.vertical_grf_fraction(p / _STANCE_STEPS) for p in range(_STANCE_STEPS + 1)]
)


@numba.njit(inline="always", **_JIT)
def _stance_fraction(phase):
    x = phase * _STANCE_STEPS
    b = min(int(x), _STANCE_STEPS - 1)
    return _STANCE_TABLE[b] + (x - b) * (_STANCE_TABLE[b + 1] - _STANCE_TABLE[b])


# Below this many elements a tick costs less than handing it to threads.
THREADED_MIN_ELEMENTS = 512


@cache
def _workers() -> ThreadPoolExecutor:
    return ThreadPoolExecutor(max(1, (os.cpu_count() or 1) - 1), thread_name_prefix="batch-rig")


def _leg_records(legs: Sequence) -> np.ndarray:
    return np.array([tuple(getattr(leg, f) for f in LEG_DTYPE.names) for leg in legs], LEG_DTYPE)


def _link_records(legs: Sequence[LegModel], exo, scale_x1: float, scale_x2: float) -> np.ndarray:
    """The frames' links in LegModel's names (no cylinders, no body), mass moments scaled."""
    records = np.zeros(len(legs), LEG_DTYPE)
    for k, leg in enumerate(legs):
        link = exo.links(leg.thigh_length_m, leg.shank_length_m)
        records[k] = (
            link.thigh_length_m,
            leg.shank_length_m,
            link.x1 * scale_x1,
            link.y1,
            link.x2 * scale_x2,
            link.y2,
            link.j1,
            link.j2,
            0.0,
            0.0,
            0.0,
        )
    return records


def _world_records(envs: Sequence[World]) -> np.ndarray:
    """Each world's G + B + D as weight * G(g=1) + drag_factor * D(rho C_D = 1)."""
    return np.array(
        [(e.g_m_s2 * (1.0 - e.buoyancy_ratio), e.drag_factor) for e in envs], WORLD_DTYPE
    )


class Constants(NamedTuple):
    """Every scalar the kernel needs, from the rig's configuration (SI units)."""

    dt: float
    # controller
    est_cuff_k: tuple[float, float]
    render_limit: tuple[float, float]
    a_grf: float
    a_acc: float
    a_lead: float
    inertia_compensation: float
    est_coulomb: tuple[float, float]
    est_viscous: tuple[float, float]
    lead_time_s: float
    torque_kp: float
    torque_kd_s: float
    command_step: float  # the controller's slew limit over one tick
    # safety (the supervisor's ACTIVE shaping)
    torque_max: tuple[float, float]
    angle_min: tuple[float, float]
    angle_max: tuple[float, float]
    velocity_max: tuple[float, float]
    torque_step: tuple[float, float]
    # subject
    stiffness: tuple[float, float]
    damping: tuple[float, float]
    reflex_kp: tuple[float, float]
    reflex_kd: tuple[float, float]
    strength: tuple[float, float]
    # plant and sensors
    saturation: tuple[float, float]
    a_motor: float
    cuff_k: tuple[float, float]
    cuff_c: tuple[float, float]
    coulomb: tuple[float, float]
    viscous: tuple[float, float]
    a_velocity: float
    encoder_step: float
    bias: tuple[float, float]
    support: float
    air: tuple[float, float]  # (weight, drag_factor) of the air the subject walks in

    @classmethod
    def of(cls, config: RigConfig) -> "Constants":
        c, lim, p, exo, dt = (
            config.controller,
            config.limits,
            config.subject,
            config.exo,
            config.dt_s,
        )
        earth = PRESETS["earth"]

        def lag(hz: float) -> float:
            return 1.0 - math.exp(-2.0 * math.pi * hz * dt)

        return cls(
            dt=dt,
            est_cuff_k=(c.cuff_stiffness_hip_nm_rad, c.cuff_stiffness_knee_nm_rad),
            render_limit=(c.render_limit_hip_nm, c.render_limit_knee_nm),
            a_grf=lag(2.0 * c.grf_filter_hz),
            a_acc=lag(c.acceleration_filter_hz),
            a_lead=lag(c.lead_filter_hz),
            inertia_compensation=c.inertia_compensation,
            est_coulomb=(c.coulomb_hip_nm, c.coulomb_knee_nm),
            est_viscous=(c.viscous_hip_nm_s_rad, c.viscous_knee_nm_s_rad),
            lead_time_s=1.0 / (2.0 * math.pi * c.actuator_bandwidth_hz),
            torque_kp=c.torque_kp,
            torque_kd_s=c.torque_kd_s,
            command_step=c.command_rate_max_nm_s * dt,
            torque_max=(lim.hip_torque_max_nm, lim.knee_torque_max_nm),
            angle_min=(lim.hip_angle_min_rad, lim.knee_angle_min_rad),
            angle_max=(lim.hip_angle_max_rad, lim.knee_angle_max_rad),
            velocity_max=(lim.hip_velocity_max_rad_s, lim.knee_velocity_max_rad_s),
            torque_step=(lim.hip_torque_rate_max_nm_s * dt, lim.knee_torque_rate_max_nm_s * dt),
            stiffness=(p.stiffness_hip, p.stiffness_knee),
            damping=(p.damping_hip, p.damping_knee),
            reflex_kp=(p.reflex_kp_hip, p.reflex_kp_knee),
            reflex_kd=(p.reflex_kd_hip, p.reflex_kd_knee),
            strength=(p.strength_hip_nm, p.strength_knee_nm),
            saturation=(exo.saturation_hip_nm, exo.saturation_knee_nm),
            a_motor=lag(exo.actuator_bandwidth_hz),
            cuff_k=(exo.cuff_stiffness_hip_nm_rad, exo.cuff_stiffness_knee_nm_rad),
            cuff_c=(exo.cuff_damping_hip_nm_s_rad, exo.cuff_damping_knee_nm_s_rad),
            coulomb=(exo.coulomb_hip_nm, exo.coulomb_knee_nm),
            viscous=(exo.viscous_hip_nm_s_rad, exo.viscous_knee_nm_s_rad),
            a_velocity=lag(exo.velocity_filter_hz),
            encoder_step=2.0 * math.pi / exo.encoder_counts_per_rev,
            bias=(exo.loadcell_bias_hip_nm, exo.loadcell_bias_knee_nm),
            support=config.body_weight_support,
            air=(earth.g_m_s2 * (1.0 - earth.buoyancy_ratio), earth.drag_factor),
        )


class State(NamedTuple):
    """Per-element state and outputs, each of shape (batch, ...); the kernel writes in place."""

    h: np.ndarray  # the leg: theta1, theta2, omega1, omega2
    r: np.ndarray  # the frame, the same
    motor: np.ndarray
    enc: np.ndarray
    vel: np.ndarray
    tau_int: np.ndarray
    insole: np.ndarray
    grf_stage: np.ndarray  # the controller's insole filter, first stage
    grf: np.ndarray  # the controller's filtered insole force
    alpha: np.ndarray  # its filtered acceleration estimate
    lead: np.ndarray
    err_rate: np.ndarray
    prev_omega: np.ndarray
    prev_ref: np.ndarray
    prev_err: np.ndarray
    prev_command: np.ndarray  # the controller's last command (NaN: none since engaging)
    out: np.ndarray  # the command after the safety shaping
    tau_ref: np.ndarray
    target: np.ndarray
    tau_muscle: np.ndarray
    alpha_h: np.ndarray
    tau_cuff: np.ndarray
    phase: np.ndarray
    rate: np.ndarray  # cadence / stride time, 1/s


@numba.njit(inline="always", **_JIT)
def _unit_loads(leg, th1, th2, om1, om2):
    """Gravity at g = 1 and passive drag at rho C_D = 1.

    Every world's G + B + D is then weight * G1 + drag_factor * D1 (Eqs. 9-11 and the
    passive drag are linear in g and in rho_F C_D), so one evaluation serves all.
    """
    g1, g2 = _gravity(leg, th1, th2, 1.0)
    d1, d2 = _drag(leg, th2, om1, om2, 1.0)
    return g1, g2, d1, d2


@numba.njit(inline="always", **_JIT)
def _shape(u, prev, theta, omega, j, k):
    """The supervisor's ACTIVE shaping of joint ``j``, with the rig's limits."""
    out, _ = _shape_active(
        u,
        prev,
        theta,
        omega,
        k.torque_max[j],
        k.angle_min[j],
        k.angle_max[j],
        k.velocity_max[j],
        k.torque_step[j],
    )
    return out


@numba.njit(inline="always", **_JIT)
def _controller(i, k, s, engage, first, est, links_est, world, st):
    """Eqs. 5-6 and the torque loop for element ``i`` (see controller.WorldController);
    returns the command before the safety shaping."""
    enc = (st.enc[i, 0], st.enc[i, 1])
    vel = (st.vel[i, 0], st.vel[i, 1])
    tau_int = (st.tau_int[i, 0], st.tau_int[i, 1])
    # The leg's angles: the encoders less the cuffs' deflection.
    th1 = enc[0] - tau_int[0] / k.est_cuff_k[0]
    th2 = enc[1] - tau_int[1] / k.est_cuff_k[1]
    ug1, ug2, ud1, ud2 = _unit_loads(est[i], th1, th2, vel[0], vel[1])
    air1 = k.air[0] * ug1 + k.air[1] * ud1
    air2 = k.air[0] * ug2 + k.air[1] * ud2
    w, d = world[i].weight, world[i].drag_factor
    world1 = s * (w * ug1 + d * ud1) + (1.0 - s) * air1
    world2 = s * (w * ug2 + d * ud2) + (1.0 - s) * air2
    st.grf_stage[i] += k.a_grf * (st.insole[i] - st.grf_stage[i])
    st.grf[i] += k.a_grf * (st.grf_stage[i] - st.grf[i])
    leg = est[i]
    grf1, grf2 = _grf_torques(leg.thigh_length_m, leg.shank_length_m, th1, th2, st.grf[i])
    ref = (
        _soft_limit(air1 - world1 - grf1, k.render_limit[0]),
        _soft_limit(air2 - world2 - grf2, k.render_limit[1]),
    )
    for j in range(2):
        if not first:
            st.alpha[i, j] += k.a_acc * ((vel[j] - st.prev_omega[i, j]) / k.dt - st.alpha[i, j])
            st.lead[i, j] += k.a_lead * ((ref[j] - st.prev_ref[i, j]) / k.dt - st.lead[i, j])
        st.prev_omega[i, j] = vel[j]
        st.prev_ref[i, j] = ref[j]
        st.tau_ref[i, j] = ref[j]

    comp1, comp2 = _frame_compensation(
        links_est[i],
        enc[0],
        enc[1],
        vel[0],
        vel[1],
        k.inertia_compensation * st.alpha[i, 0],
        k.inertia_compensation * st.alpha[i, 1],
        k.est_coulomb,
        k.est_viscous,
    )
    u1 = engage * _torque_loop(i, 0, k, comp1, ref[0], tau_int[0], st)
    u2 = engage * _torque_loop(i, 1, k, comp2, ref[1], tau_int[1], st)
    prev = st.prev_command[i]
    if not math.isnan(prev[0]):
        u1 = min(max(u1, prev[0] - k.command_step), prev[0] + k.command_step)
        u2 = min(max(u2, prev[1] - k.command_step), prev[1] + k.command_step)
    prev[0], prev[1] = u1, u2
    return u1, u2


@numba.njit(inline="always", **_JIT)
def _torque_loop(i, j, k, comp, ref, tau_int, st):
    """Fig. 3's PD loop on tau_ref - tau_int, with the compensation and the lead."""
    err = ref - tau_int
    st.err_rate[i, j] += k.a_lead * ((err - st.prev_err[i, j]) / k.dt - st.err_rate[i, j])
    st.prev_err[i, j] = err
    return (
        comp
        + ref
        + k.lead_time_s * st.lead[i, j]
        + k.torque_kp * err
        + k.torque_kd_s * st.err_rate[i, j]
    )


@numba.njit(inline="always", **_JIT)
def _subject(i, k, cadence, learning, leg, gait, table, fb_sum, fb_count, history, slots, st):
    """Element ``i``'s muscle torque (see subject.VirtualSubject): feedforward from its
    table, intrinsic feedback now and reflexes ``slots[1]`` ticks back."""
    now, then = slots
    x = st.phase[i] * PHASE_BINS
    b = min(int(x), PHASE_BINS - 1)
    f = x - b
    for j in range(2):
        theta = gait[0, b, j] + f * (gait[0, b + 1, j] - gait[0, b, j])
        omega = st.rate[i] * (gait[1, b, j] + f * (gait[1, b + 1, j] - gait[1, b, j]))
        st.target[i, j] = theta
        history[now, i, j] = theta - st.h[i, j]
        history[now, i, 2 + j] = omega - st.h[i, 2 + j]
    # Starting and stopping, the feedforward fades from standing's static load.
    static = _gravity(leg[i], st.target[i, 0], st.target[i, 1], k.air[0])  # Earth's weight
    for j in range(2):
        fb = (
            k.stiffness[j] * history[now, i, j]
            + k.damping[j] * history[now, i, 2 + j]
            + k.reflex_kp[j] * history[then, i, j]
            + k.reflex_kd[j] * history[then, i, 2 + j]
        )
        ff = table[i, b, j] + f * (table[i, b + 1, j] - table[i, b, j])
        if learning:
            fb_sum[i, b, j] += fb
        else:
            ff = static[j] + cadence * cadence * (ff - static[j])
        st.tau_muscle[i, j] = min(max(ff + fb, -k.strength[j]), k.strength[j])
    if learning:
        fb_count[i, b] += 1.0


@numba.njit(inline="always", **_JIT)
def _plant(i, k, leg, links, command, noise_tau, noise_insole, st):
    """One step of element ``i``'s leg and frame (semi-implicit Euler), then its sensors."""
    h, r, motor = st.h[i], st.r[i], st.motor[i]
    body, frame = leg[i], links[i]
    force = _stance_fraction(st.phase[i]) * body.body_mass_kg * EARTH_G_M_S2 * (1.0 - k.support)
    ug1, ug2, ud1, ud2 = _unit_loads(body, h[0], h[1], h[2], h[3])
    air = (k.air[0] * ug1 + k.air[1] * ud1, k.air[0] * ug2 + k.air[1] * ud2)
    grf_torque = _grf_torques(body.thigh_length_m, body.shank_length_m, h[0], h[1], force)
    frame_gravity = _gravity(frame, r[0], r[1], EARTH_G_M_S2)
    for j in range(2):
        u = min(max(command[j], -k.saturation[j]), k.saturation[j])
        motor[j] += k.a_motor * (u - motor[j])
        st.tau_cuff[i, j] = k.cuff_k[j] * (r[j] - h[j]) + k.cuff_c[j] * (r[2 + j] - h[2 + j])
    cuff1, cuff2 = st.tau_cuff[i, 0], st.tau_cuff[i, 1]
    a1, a2 = _accelerations(
        body,
        h[1],
        h[2],
        h[3],
        st.tau_muscle[i, 0] + cuff1 + grf_torque[0] - air[0],
        st.tau_muscle[i, 1] + cuff2 + grf_torque[1] - air[1],
    )
    friction1 = k.coulomb[0] * math.tanh(r[2] / 0.05) + k.viscous[0] * r[2]
    friction2 = k.coulomb[1] * math.tanh(r[3] / 0.05) + k.viscous[1] * r[3]
    b1, b2 = _accelerations(
        frame,
        r[1],
        r[2],
        r[3],
        motor[0] - friction1 - cuff1 - frame_gravity[0],
        motor[1] - friction2 - cuff2 - frame_gravity[1],
    )
    h[2] += a1 * k.dt
    h[3] += a2 * k.dt
    h[0] += h[2] * k.dt
    h[1] += h[3] * k.dt
    r[2] += b1 * k.dt
    r[3] += b2 * k.dt
    r[0] += r[2] * k.dt
    r[1] += r[3] * k.dt
    st.alpha_h[i, 0] = a1
    st.alpha_h[i, 1] = a2
    for j in range(2):
        reading = round(r[j] / k.encoder_step) * k.encoder_step
        st.vel[i, j] += k.a_velocity * ((reading - st.enc[i, j]) / k.dt - st.vel[i, j])
        st.enc[i, j] = reading
        st.tau_int[i, j] = st.tau_cuff[i, j] + k.bias[j] + noise_tau[i, j]
    st.insole[i] = max(force + noise_insole[i], 0.0) if force > 0.0 else 0.0


@numba.njit(**_JIT)
def _step(k, phase_inputs, leg, est, links, links_est, world, subject_tables, noise, st, rows):
    """One tick of elements ``rows[0]`` to ``rows[1] - 1``: controller, safety shaping,
    subject, plant. It holds no GIL, so threads may run disjoint rows at once."""
    s, engage, first, cadence, learning, slots = phase_inputs
    gait, table, fb_sum, fb_count, history = subject_tables
    noise_tau, noise_insole = noise
    for i in range(rows[0], rows[1]):
        u1, u2 = _controller(i, k, s, engage, first, est, links_est, world, st)
        out1 = _shape(u1, st.out[i, 0], st.enc[i, 0], st.vel[i, 0], 0, k)
        out2 = _shape(u2, st.out[i, 1], st.enc[i, 1], st.vel[i, 1], 1, k)
        # A non-finite command or reading ramps that element's drives to zero within the
        # rate limit, as a FAULT does.
        finite = (
            math.isfinite(u1)
            and math.isfinite(u2)
            and math.isfinite(st.tau_int[i, 0])
            and math.isfinite(st.tau_int[i, 1])
        )
        st.out[i, 0] = out1 if finite else _shape(0.0, st.out[i, 0], 0.0, 0.0, 0, k)
        st.out[i, 1] = out2 if finite else _shape(0.0, st.out[i, 1], 0.0, 0.0, 1, k)
        _subject(i, k, cadence, learning, leg, gait, table, fb_sum, fb_count, history, slots, st)
        _plant(i, k, leg, links, (st.out[i, 0], st.out[i, 1]), noise_tau, noise_insole, st)


class BatchRig:
    """``len(legs)`` subjects, each in its own world, walking from heel strike at rest.

    The per-element arrays of :class:`State` read as attributes (``rig.h``,
    ``rig.tau_muscle``, ...); the kernel updates them in place.
    """

    def __init__(
        self,
        legs: Sequence[LegModel],
        worlds: Sequence[World],
        config: RigConfig = RigConfig(),
        seed: int = 0,
        noise: bool = True,
    ):
        if len(legs) != len(worlds):
            raise ValueError("one world per leg")
        n = len(legs)
        self.n = n
        self.config = config
        self.dt_s = config.dt_s
        self.rng = np.random.default_rng(seed)
        self.noise = noise
        self.legs = list(legs)
        self._constants = Constants.of(config)
        m = config.parameter_mismatch
        self._leg = _leg_records(legs)
        self._est = _leg_records([_mismatched(leg, m) for leg in legs])
        self._links = _link_records(legs, config.exo, 1.0, 1.0)
        self._links_est = _link_records(legs, config.exo, 1.0 - m, 1.0 + m)
        self._world = _world_records(worlds)

        gait = normal_gait(config.walking_speed_m_s)
        self.stride_time_s = np.full(n, gait.stride_time_s)
        phase = np.arange(PHASE_BINS + 1) / PHASE_BINS
        unit_theta, unit_omega, unit_alpha = gait.with_stride_time(1.0).evaluate(phase)
        self._gait = np.ascontiguousarray(np.stack([unit_theta, unit_omega]))
        t = gait.stride_time_s
        self._model = np.stack(
            [
                dynamics.inverse_dynamics(
                    leg, unit_theta, unit_omega / t, unit_alpha / t**2, PRESETS["earth"]
                )
                for leg in legs
            ]
        )  # (n, bins + 1, 2): each subject expects Earth
        self._learned = np.zeros((n, PHASE_BINS + 1, 2))
        self._table = self._model.copy()  # model + learned, refreshed after each stride
        self._fb_sum = np.zeros((n, PHASE_BINS, 2))
        self._fb_count = np.zeros((n, PHASE_BINS))
        self._delay = round(config.subject.feedback_delay_s / self.dt_s)
        self._history = np.zeros((self._delay + 1, n, 4))
        self._history_filled = 0
        self._slot = 0
        self.cadence = 0.0
        self.strides = np.zeros(n, dtype=int)
        self.t_s = 0.0
        self._first = True
        self._quiet = (np.zeros((n, 2)), np.zeros(n))
        threads = (os.cpu_count() or 1) if n >= THREADED_MIN_ELEMENTS else 1
        bounds = np.linspace(0, n, threads + 1).astype(int)
        self._rows = [(int(lo), int(hi)) for lo, hi in itertools.pairwise(bounds)]

        pairs = {name: np.zeros((n, 2)) for name in State._fields}
        start = np.concatenate([np.tile(unit_theta[0], (n, 1)), np.zeros((n, 2))], axis=1)
        step = self._constants.encoder_step
        self.state = State(
            **{
                **pairs,
                "h": start,
                "r": start.copy(),
                "enc": np.round(start[:, :2] / step) * step,
                "insole": np.zeros(n),
                "grf_stage": np.zeros(n),
                "prev_command": np.full((n, 2), np.nan),
                "grf": np.zeros(n),
                "phase": np.zeros(n),
                "rate": np.zeros(n),
            }
        )

    def __getattr__(self, name: str):
        # Only reached for names the instance lacks: the state's arrays.
        state = self.__dict__.get("state")
        if state is not None and name in State._fields:
            return getattr(state, name)
        raise AttributeError(name)

    def step(self) -> None:
        """Controller, safety shaping, subject and plant, for every element."""
        config, dt, st = self.config, self.dt_s, self.state
        c = config.controller
        self.cadence = min(1.0, self.cadence + dt / config.subject.start_stop_time_s)
        st.phase[:] += self.cadence * dt / self.stride_time_s
        wrapped = st.phase >= 1.0
        if wrapped.any():
            st.phase[wrapped] -= 1.0
            self._learn(wrapped)
        st.rate[:] = self.cadence / self.stride_time_s
        now = self._slot
        self._slot = (self._slot + 1) % (self._delay + 1)
        self._history_filled = min(self._history_filled + 1, self._delay + 1)
        then = self._slot if self._history_filled == self._delay + 1 else 0
        phase_inputs = (
            smoothstep(self.t_s / c.blend_time_s),  # every trial blends in from Earth
            smoothstep(self.t_s / c.engage_time_s),
            self._first,
            self.cadence,
            self.cadence >= 1.0,
            (now, then),
        )
        if self.noise:
            exo = config.exo
            noise = (
                self.rng.normal(0.0, exo.loadcell_noise_nm, (self.n, 2)),
                self.rng.normal(0.0, exo.insole_noise_n, self.n),
            )
        else:
            noise = self._quiet
        args = (
            self._constants,
            phase_inputs,
            self._leg,
            self._est,
            self._links,
            self._links_est,
            self._world,
            (self._gait, self._table, self._fb_sum, self._fb_count, self._history),
            noise,
            st,
        )
        # The other threads take the other rows; this one takes the first.
        others = [_workers().submit(_step, *args, rows) for rows in self._rows[1:]]
        _step(*args, self._rows[0])
        for done in others:
            done.result()
        self._first = False
        self.t_s += dt

    def _learn(self, which: np.ndarray) -> None:
        """After a stride: the feedforward moves toward the mean feedback (subject._learn)."""
        counts = self._fb_count[which]
        ready = counts.min(axis=1) > 0
        idx = np.flatnonzero(which)[ready]
        if idx.size:
            gain = self.config.subject.adaptation_gain
            mean = self._fb_sum[idx] / self._fb_count[idx][:, :, None]
            shift = np.round(LEARNING_LEAD_S / self.stride_time_s[idx] * PHASE_BINS).astype(int)
            updated = np.empty((idx.size, PHASE_BINS, 2))
            for k, s in enumerate(shift):
                updated[k] = self._learned[idx[k], :PHASE_BINS] + gain * np.roll(
                    mean[k], -s, axis=0
                )
            width = 2 * SMOOTHING_BINS + 1
            smooth = sum(
                np.roll(updated, o, axis=1) for o in range(-SMOOTHING_BINS, SMOOTHING_BINS + 1)
            )
            self._learned[idx, :PHASE_BINS] = smooth / width
            self._learned[idx, PHASE_BINS] = self._learned[idx, 0]
            self._table[idx] = self._model[idx] + self._learned[idx]
            self.strides[idx] += 1
        self._fb_sum[which] = 0.0
        self._fb_count[which] = 0.0
