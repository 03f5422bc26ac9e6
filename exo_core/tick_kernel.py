"""The rig's steady tick, compiled: read, controller, safety, write and plant in one call.

:class:`exo_core.rig.Rig` ticks the Python objects of :mod:`exo_core.plant`,
:mod:`exo_core.subject`, :mod:`exo_core.controller` and :mod:`exo_core.safety` whenever
anything out of the ordinary happens: a limit acts, a reading is broken, late or
implausible, a fault is injected or being counted, the drives were cut, the
configuration is one this kernel does not cover. The rest of the time (a subject
walking in a world, or standing, or a stop ramping down: nearly every tick) this module
runs the same tick on one flat array of numbers.

It works on a copy of the state and commits the copy only if the tick was nominal. If
anything would have made the supervisor act (a fault, a limit, a broken command), it
returns without touching the state, and the Rig runs that tick in Python, where the
event is handled and logged. So every event, transition and log line still comes from
the Python supervisor; this kernel only ever produces ticks in which nothing happened.

The arithmetic follows the Python objects operation by operation (a test holds the two
paths together over walking, world changes, stops and faults), calling the same leaf
functions (gravity, drag, ground reaction, forward dynamics, soft limit, shaping),
compiled from the same source (:mod:`exo_core.compiled`). The layout of the arrays is
named by :class:`S` (state) and :class:`K` (constants); tables follow the named scalars.
"""

import enum
import math
import operator

import numba
import numpy as np

from exo_core.compiled import JIT as _JIT
from exo_core.compiled import LEG_DTYPE
from exo_core.compiled import frame_accelerations as _frame_accelerations
from exo_core.compiled import frame_compensation as _frame_compensation
from exo_core.compiled import gravity as _gravity
from exo_core.compiled import grf_torques as _grf_torques
from exo_core.compiled import leg_accelerations as _leg_accelerations
from exo_core.compiled import passive_drag as _drag
from exo_core.compiled import shape_active as _shape_active
from exo_core.compiled import smoothstep as _smoothstep
from exo_core.compiled import soft_limit as _soft_limit
from exo_core.compiled import stance_fraction as _stance
from exo_core.controller import AIR, WorldController
from exo_core.environments import EARTH_G_M_S2
from exo_core.plant import NOISE_BLOCK, PlantTruth, SimulatedRobot
from exo_core.robot import CommandFrame, SensorFrame
from exo_core.safety import SafetyState, SafetySupervisor
from exo_core.subject import LEARNING_LEAD_S, PHASE_BINS, SMOOTHING_BINS

NOMINAL = 0
"""Returned when the tick ran and was committed; anything else: run this tick in Python."""


@enum.unique  # an overlapping range would alias two fields
class S(enum.IntEnum):
    """Scalar state, in the units of the objects it mirrors (SI, rad)."""

    # plant: the leg (h), the frame (r), drives, sensors
    TH1, TH2, OM1, OM2 = range(4)
    Q1, Q2, W1, W2 = range(4, 8)
    MOTOR1, MOTOR2, T, ENC_SEQ, LC_SEQ, ENC1, ENC2, VEL1, VEL2 = range(8, 17)
    CMD1, CMD2, SUPPORT, NOISE_AT = range(17, 21)
    # the plant's truth of the last step
    ALPHA1, ALPHA2, MUSCLE1, MUSCLE2, CUFF1, CUFF2, FORCE = range(21, 28)
    # the sensor frame the next tick reads
    F_T, F_TH1, F_TH2, F_OM1, F_OM2, F_TI1, F_TI2, F_GRF = range(28, 36)
    F_ENC_SEQ, F_LC_SEQ, F_TM1, F_TM2 = range(36, 40)
    # subject
    CADENCE, PHASE, WALKING, STRIDE_T, HIST_COUNT, HIST_HEAD, STRIDES = range(40, 47)
    TGT0, TGT1, TGT2, TGT3, TGT4, TGT5, EXPECT_G, EXPECT_RATIO = range(47, 55)
    # controller: the world, the blend from the sources (a table), filters, outputs
    BLEND_START, BLEND, WORLD_G, WORLD_RATIO, WORLD_DRAG, SOURCE_COUNT = range(55, 61)
    PREV_OM1, PREV_OM2, PREV_REF1, PREV_REF2, ACC1, ACC2, LEAD1, LEAD2 = range(61, 69)
    PREV_ERR1, PREV_ERR2, GRF, ENGAGE_START, ERR_RATE1, ERR_RATE2 = range(69, 75)
    REF1, REF2, GRAV1, GRAV2, BUOY1, BUOY2, DRAG1, DRAG2 = range(75, 83)
    LIMITED, LIMITED_EVER, GRF_STAGE, PREV_CMD1, PREV_CMD2 = range(83, 88)
    # supervisor
    OUT1, OUT2, ENC_PREV, LC_PREV, SAFETY_T, PRED1, PRED2 = range(88, 95)
    SHAPING, RAMP_LEFT, RAMP_FROM1, RAMP_FROM2, DRIVES_ON = range(95, 100)
    COUNT = 100


# Tables after the scalars: the subject's learned torque, feedback sums and counts, its
# internal model; the worlds a blend comes from (rows of g, g rho_F / rho_H, rho_F C_D and
# weight, in the controller's order); then the delayed-feedback ring (HISTORY_CAP rows of 4).
MAX_SOURCES = 8
SCALARS = int(S.COUNT)
LEARNED = SCALARS
FB_SUM = LEARNED + 2 * (PHASE_BINS + 1)
FB_COUNT = FB_SUM + 2 * PHASE_BINS
MODEL = FB_COUNT + PHASE_BINS
SOURCES = MODEL + 2 * (PHASE_BINS + 1)
HISTORY = SOURCES + 4 * MAX_SOURCES


def state_size(history_cap: int) -> int:
    return HISTORY + 4 * history_cap


@enum.unique
class K(enum.IntEnum):
    """Constants: the rig's configuration and the filter gains the objects compute."""

    DT, A_GRF, A_ACC, A_LEAD, A_VEL, A_MOTOR, A_DRIVE = range(7)
    EST_K1, EST_K2, RENDER1, RENDER2, INERTIA_COMP = range(7, 12)
    EST_COUL1, EST_COUL2, EST_VISC1, EST_VISC2, LEAD_TC, KP, KD = range(12, 19)
    BLEND_TIME, ENGAGE_TIME, AIR_WEIGHT, AIR_DRAG = range(19, 23)
    TMAX1, TMAX2, STEP1, STEP2, VMAX1, VMAX2 = range(23, 29)
    AMIN1, AMAX1, AMIN2, AMAX2, PMIN1, PMAX1, PMIN2, PMAX2 = range(29, 37)
    PVEL, PTAU, PGRF_MIN, PGRF_MAX, OVERRUN, DRIVE_TOL = range(37, 43)
    HISTORY_CAP, STIFF1, STIFF2, DAMP1, DAMP2, RKP1, RKP2, RKD1, RKD2 = range(43, 52)
    STRENGTH1, STRENGTH2, ADAPT_GAIN, START_STOP = range(52, 56)
    SAT1, SAT2, SUBSTEPS, CK1, CK2, CC1, CC2 = range(56, 63)
    COUL1, COUL2, VISC1, VISC2, ENC_STEP, BIAS1, BIAS2 = range(63, 70)
    LC_NOISE, INSOLE_NOISE, AIR_BUOY, BODY_MASS, RAMP_TICKS, DAMPING, CMD_STEP = range(70, 77)
    COUNT = 77


# The gait reference over phase at unit stride time, (theta, omega, alpha) x bins x joints.
REFERENCE = int(K.COUNT)
CONSTANTS_SIZE = REFERENCE + 3 * (PHASE_BINS + 1) * 2

# The legs the kernel reads: the true leg, the true frame, the controller's estimates.
TRUE_LEG, TRUE_LINKS, EST_LEG, EST_LINKS = range(4)


@numba.njit(inline="always", **_JIT)
def _reference(s, k, phase):
    """subject.VirtualSubject.reference at ``phase`` (6 values)."""
    x = phase * PHASE_BINS
    i = min(int(x), PHASE_BINS - 1)
    f = x - i
    rate = s[S.CADENCE] / s[S.STRIDE_T]
    rate2 = rate * rate
    out = np.empty(6)
    for j in range(2):
        base = REFERENCE + 2 * i + j
        th0, th1 = k[base], k[base + 2]
        om0, om1 = k[base + 2 * (PHASE_BINS + 1)], k[base + 2 * (PHASE_BINS + 1) + 2]
        al0, al1 = k[base + 4 * (PHASE_BINS + 1)], k[base + 4 * (PHASE_BINS + 1) + 2]
        out[j] = th0 + f * (th1 - th0)
        out[2 + j] = rate * (om0 + f * (om1 - om0))
        out[4 + j] = rate2 * (al0 + f * (al1 - al0))
    return out


@numba.njit(inline="always", **_JIT)
def _learn(s, k):
    """subject.VirtualSubject._learn on the tables in ``s``."""
    gain = k[K.ADAPT_GAIN]
    shift = round(LEARNING_LEAD_S / s[S.STRIDE_T] * PHASE_BINS)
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
        width = 2 * SMOOTHING_BINS + 1
        for i in range(PHASE_BINS):
            for c in range(2):
                total = 0.0
                for w in range(i - SMOOTHING_BINS, i + SMOOTHING_BINS + 1):
                    total += updated[w % PHASE_BINS, c]
                s[LEARNED + 2 * i + c] = total / width
        s[LEARNED + 2 * PHASE_BINS] = s[LEARNED]
        s[LEARNED + 2 * PHASE_BINS + 1] = s[LEARNED + 1]
        s[S.STRIDES] += 1.0
    for i in range(2 * PHASE_BINS):
        s[FB_SUM + i] = 0.0
    for i in range(PHASE_BINS):
        s[FB_COUNT + i] = 0.0


@numba.njit(inline="always", **_JIT)
def _subject(s, k, legs):
    """subject.VirtualSubject.update: advance the phase, return the muscle torque."""
    dt = k[K.DT]
    step = dt / k[K.START_STOP]
    if s[S.WALKING] != 0.0:
        s[S.CADENCE] = min(1.0, s[S.CADENCE] + step)
    else:
        s[S.CADENCE] = max(0.0, s[S.CADENCE] - step)
    s[S.PHASE] += s[S.CADENCE] * dt / s[S.STRIDE_T]
    if s[S.PHASE] >= 1.0:
        s[S.PHASE] -= 1.0
        _learn(s, k)
    ref = _reference(s, k, s[S.PHASE])
    for j in range(6):
        s[S.TGT0 + j] = ref[j]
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
        g1, g2 = _gravity(legs[TRUE_LEG], ref[0], ref[1], s[S.EXPECT_G])
        ratio = 1.0 - s[S.EXPECT_RATIO]
        c = cadence * cadence
        ff1 = ratio * g1 + c * (ff1 - ratio * g1)
        ff2 = ratio * g2 + c * (ff2 - ratio * g2)
    if cadence >= 1.0:
        s[FB_SUM + 2 * i] += fb1
        s[FB_SUM + 2 * i + 1] += fb2
        s[FB_COUNT + i] += 1.0
    s1, s2 = k[K.STRENGTH1], k[K.STRENGTH2]
    return max(-s1, min(s1, ff1 + fb1)), max(-s2, min(s2, ff2 + fb2))


@numba.njit(inline="always", **_JIT)
def _controller(s, k, legs, tables):
    """controller.WorldController.update on the frame in ``s``; returns the command."""
    dt = k[K.DT]
    ti1, ti2 = s[S.F_TI1], s[S.F_TI2]
    th1 = s[S.F_TH1] - ti1 / k[K.EST_K1]
    th2 = s[S.F_TH2] - ti2 / k[K.EST_K2]
    om1, om2 = s[S.F_OM1], s[S.F_OM2]
    blend = _smoothstep((s[S.F_T] - s[S.BLEND_START]) / k[K.BLEND_TIME])
    s[S.BLEND] = blend
    leg = legs[EST_LEG]
    gu1, gu2 = _gravity(leg, th1, th2, 1.0)
    du1, du2 = _drag(leg, th2, om1, om2, 1.0)
    gravity = s[S.WORLD_G] * blend
    buoyancy = -s[S.WORLD_RATIO] * gravity
    drag = s[S.WORLD_DRAG] * blend
    if blend >= 1.0:
        s[S.SOURCE_COUNT] = 0.0
    else:
        rest = 1.0 - blend
        for q in range(int(s[S.SOURCE_COUNT])):
            row = SOURCES + 4 * q
            weight = tables[row + 3] * rest
            gravity += tables[row] * weight
            buoyancy -= tables[row + 1] * weight
            drag += tables[row + 2] * weight
    g1, g2 = gravity * gu1, gravity * gu2
    b1, b2 = buoyancy * gu1, buoyancy * gu2
    d1, d2 = drag * du1, drag * du2
    s[S.GRAV1], s[S.GRAV2], s[S.BUOY1], s[S.BUOY2], s[S.DRAG1], s[S.DRAG2] = g1, g2, b1, b2, d1, d2
    air = k[K.AIR_WEIGHT]
    ag1, ag2 = air * gu1, air * gu2
    ad1, ad2 = k[K.AIR_DRAG] * du1, k[K.AIR_DRAG] * du2
    s[S.GRF_STAGE] += k[K.A_GRF] * (s[S.F_GRF] - s[S.GRF_STAGE])
    s[S.GRF] += k[K.A_GRF] * (s[S.GRF_STAGE] - s[S.GRF])
    f1, f2 = _grf_torques(leg.thigh_length_m, leg.shank_length_m, th1, th2, s[S.GRF])
    raw1 = ag1 + ad1 - (g1 + b1 + d1) - f1
    raw2 = ag2 + ad2 - (g2 + b2 + d2) - f2
    ref1 = _soft_limit(raw1, k[K.RENDER1])
    ref2 = _soft_limit(raw2, k[K.RENDER2])
    limited = ref1 != raw1 or ref2 != raw2
    s[S.LIMITED] = 1.0 if limited else 0.0
    if limited:
        s[S.LIMITED_EVER] = 1.0
    s[S.REF1], s[S.REF2] = ref1, ref2

    th1, th2 = s[S.F_TH1], s[S.F_TH2]
    a_acc, a_lead = k[K.A_ACC], k[K.A_LEAD]
    s[S.ACC1] += a_acc * ((om1 - s[S.PREV_OM1]) / dt - s[S.ACC1])
    s[S.ACC2] += a_acc * ((om2 - s[S.PREV_OM2]) / dt - s[S.ACC2])
    s[S.LEAD1] += a_lead * ((ref1 - s[S.PREV_REF1]) / dt - s[S.LEAD1])
    s[S.LEAD2] += a_lead * ((ref2 - s[S.PREV_REF2]) / dt - s[S.LEAD2])
    s[S.PREV_OM1], s[S.PREV_OM2], s[S.PREV_REF1], s[S.PREV_REF2] = om1, om2, ref1, ref2

    comp1, comp2 = _frame_compensation(
        legs[EST_LINKS],
        th1,
        th2,
        om1,
        om2,
        k[K.INERTIA_COMP] * s[S.ACC1],
        k[K.INERTIA_COMP] * s[S.ACC2],
        (k[K.EST_COUL1], k[K.EST_COUL2]),
        (k[K.EST_VISC1], k[K.EST_VISC2]),
    )
    e1 = ref1 - ti1
    e2 = ref2 - ti2
    s[S.ERR_RATE1] += a_lead * ((e1 - s[S.PREV_ERR1]) / dt - s[S.ERR_RATE1])
    s[S.ERR_RATE2] += a_lead * ((e2 - s[S.PREV_ERR2]) / dt - s[S.ERR_RATE2])
    s[S.PREV_ERR1], s[S.PREV_ERR2] = e1, e2
    tc = k[K.LEAD_TC]
    u1 = comp1 + ref1 + tc * s[S.LEAD1] + k[K.KP] * e1 + k[K.KD] * s[S.ERR_RATE1]
    u2 = comp2 + ref2 + tc * s[S.LEAD2] + k[K.KP] * e2 + k[K.KD] * s[S.ERR_RATE2]
    if not math.isnan(s[S.ENGAGE_START]):
        fade = _smoothstep((s[S.F_T] - s[S.ENGAGE_START]) / k[K.ENGAGE_TIME])
        if fade >= 1.0:
            s[S.ENGAGE_START] = math.nan
        u1 *= fade
        u2 *= fade
    if not math.isnan(s[S.PREV_CMD1]):
        step = k[K.CMD_STEP]
        u1 = min(max(u1, s[S.PREV_CMD1] - step), s[S.PREV_CMD1] + step)
        u2 = min(max(u2, s[S.PREV_CMD2] - step), s[S.PREV_CMD2] + step)
    s[S.PREV_CMD1], s[S.PREV_CMD2] = u1, u2
    return u1, u2


@numba.njit(inline="always", **_JIT)
def _frame_nominal(s, k, tick_late_s):
    """Whether SafetySupervisor.filter would find nothing wrong with this frame."""
    if s[S.F_ENC_SEQ] == s[S.ENC_PREV] or s[S.F_LC_SEQ] == s[S.LC_PREV]:
        return False
    th1, th2, om1, om2 = s[S.F_TH1], s[S.F_TH2], s[S.F_OM1], s[S.F_OM2]
    ti1, ti2, grf_n = s[S.F_TI1], s[S.F_TI2], s[S.F_GRF]
    total = s[S.F_T] + th1 + th2 + om1 + om2 + ti1 + ti2 + grf_n + tick_late_s
    if total - total != 0.0:
        return False
    if not (
        k[K.PMIN1] <= th1 <= k[K.PMAX1]
        and k[K.PMIN2] <= th2 <= k[K.PMAX2]
        and -k[K.PVEL] <= om1 <= k[K.PVEL]
        and -k[K.PVEL] <= om2 <= k[K.PVEL]
        and -k[K.PTAU] <= ti1 <= k[K.PTAU]
        and -k[K.PTAU] <= ti2 <= k[K.PTAU]
        and k[K.PGRF_MIN] <= grf_n <= k[K.PGRF_MAX]
        and tick_late_s <= k[K.OVERRUN]
    ):
        return False
    tol = k[K.DRIVE_TOL]
    return abs(s[S.F_TM1] - s[S.PRED1]) <= tol and abs(s[S.F_TM2] - s[S.PRED2]) <= tol


@numba.njit(inline="always", **_JIT)
def _plant(s, k, legs, noise):
    """plant.SimulatedRobot.step and its sensors (drives powered, no faults injected)."""
    dt = k[K.DT]
    leg, links = legs[TRUE_LEG], legs[TRUE_LINKS]
    tau_m1, tau_m2 = _subject(s, k, legs)
    force = _stance(s[S.PHASE]) * k[K.BODY_MASS] * EARTH_G_M_S2 * (1.0 - s[S.SUPPORT])
    d1, d2 = _drag(leg, s[S.TH2], s[S.OM1], s[S.OM2], k[K.AIR_DRAG])
    cmd1 = cmd2 = 0.0
    if s[S.DRIVES_ON] != 0.0:
        cmd1 = max(-k[K.SAT1], min(k[K.SAT1], s[S.CMD1]))
        cmd2 = max(-k[K.SAT2], min(k[K.SAT2], s[S.CMD2]))
    n = int(k[K.SUBSTEPS])
    h = dt / n
    lag = k[K.A_MOTOR]
    buoy = k[K.AIR_BUOY]
    coulomb, viscous = (k[K.COUL1], k[K.COUL2]), (k[K.VISC1], k[K.VISC2])
    a1 = a2 = cuff1 = cuff2 = 0.0
    for _ in range(n):
        th1, th2, om1, om2 = s[S.TH1], s[S.TH2], s[S.OM1], s[S.OM2]
        q1, q2, w1, w2 = s[S.Q1], s[S.Q2], s[S.W1], s[S.W2]
        s[S.MOTOR1] += lag * (cmd1 - s[S.MOTOR1])
        s[S.MOTOR2] += lag * (cmd2 - s[S.MOTOR2])
        cuff1 = k[K.CK1] * (q1 - th1) + k[K.CC1] * (w1 - om1)
        cuff2 = k[K.CK2] * (q2 - th2) + k[K.CC2] * (w2 - om2)
        a1, a2 = _leg_accelerations(
            leg, th1, th2, om1, om2, tau_m1 + cuff1, tau_m2 + cuff2, force, buoy, d1, d2
        )
        om1 += a1 * h
        om2 += a2 * h
        s[S.TH1], s[S.TH2], s[S.OM1], s[S.OM2] = th1 + om1 * h, th2 + om2 * h, om1, om2
        b1, b2 = _frame_accelerations(
            links, q1, q2, w1, w2, s[S.MOTOR1], s[S.MOTOR2], cuff1, cuff2, coulomb, viscous
        )
        w1 += b1 * h
        w2 += b2 * h
        s[S.Q1], s[S.Q2], s[S.W1], s[S.W2] = q1 + w1 * h, q2 + w2 * h, w1, w2
    s[S.T] += dt
    s[S.ALPHA1], s[S.ALPHA2], s[S.MUSCLE1], s[S.MUSCLE2] = a1, a2, tau_m1, tau_m2
    s[S.CUFF1], s[S.CUFF2], s[S.FORCE] = cuff1, cuff2, force

    step = k[K.ENC_STEP]
    for j in range(2):
        reading = round(s[S.Q1 + j] / step) * step
        s[S.VEL1 + j] += k[K.A_VEL] * ((reading - s[S.ENC1 + j]) / dt - s[S.VEL1 + j])
        s[S.ENC1 + j] = reading
    s[S.ENC_SEQ] += 1.0
    at = int(s[S.NOISE_AT])
    lc1 = cuff1 + k[K.BIAS1] + k[K.LC_NOISE] * noise[at]
    lc2 = cuff2 + k[K.BIAS2] + k[K.LC_NOISE] * noise[at + 1]
    at += 2
    s[S.LC_SEQ] += 1.0
    insole = 0.0
    if force > 0:
        insole = max(0.0, force + k[K.INSOLE_NOISE] * noise[at])
        at += 1
    s[S.NOISE_AT] = at
    s[S.F_T], s[S.F_TH1], s[S.F_TH2] = s[S.T], s[S.ENC1], s[S.ENC2]
    s[S.F_OM1], s[S.F_OM2], s[S.F_TI1], s[S.F_TI2] = s[S.VEL1], s[S.VEL2], lc1, lc2
    s[S.F_GRF], s[S.F_ENC_SEQ], s[S.F_LC_SEQ] = insole, s[S.ENC_SEQ], s[S.LC_SEQ]
    s[S.F_TM1], s[S.F_TM2] = s[S.MOTOR1], s[S.MOTOR2]


@numba.njit(inline="always", **_JIT)
def _shaped(s, k, u1, u2):
    """SafetySupervisor.filter's ACTIVE output; NaN when a limit acts (Python's to log)."""
    out1, acted1 = _shape_active(
        u1, s[S.OUT1], s[S.F_TH1], s[S.F_OM1], k[K.TMAX1], k[K.AMIN1], k[K.AMAX1],
        k[K.VMAX1], k[K.STEP1],
    )  # fmt: skip
    out2, acted2 = _shape_active(
        u2, s[S.OUT2], s[S.F_TH2], s[S.F_OM2], k[K.TMAX2], k[K.AMIN2], k[K.AMAX2],
        k[K.VMAX2], k[K.STEP2],
    )  # fmt: skip
    if acted1 or acted2:
        return math.nan, math.nan
    return out1, out2


@numba.njit(inline="always", **_JIT)
def _stopped(s, k):
    """SafetySupervisor._stopped_output for a good frame: the ramp, then zero or damping."""
    if s[S.RAMP_LEFT] > 0.0:
        s[S.RAMP_LEFT] -= 1.0
        fraction = s[S.RAMP_LEFT] / k[K.RAMP_TICKS]
        return s[S.RAMP_FROM1] * fraction, s[S.RAMP_FROM2] * fraction
    damping = k[K.DAMPING]
    if math.isnan(damping):  # stop_mode "zero"
        return 0.0, 0.0
    prev1, prev2 = s[S.OUT1], s[S.OUT2]
    tmax1, tmax2, step1, step2 = k[K.TMAX1], k[K.TMAX2], k[K.STEP1], k[K.STEP2]
    want1 = min(tmax1, max(-tmax1, -damping * s[S.F_OM1], prev1 - step1), prev1 + step1)
    want2 = min(tmax2, max(-tmax2, -damping * s[S.F_OM2], prev2 - step2), prev2 + step2)
    return want1, want2


@numba.njit(**_JIT)
def tick(state, work, k, legs, noise, tick_late_s):
    """One nominal tick on ``state``; NOMINAL if it ran, else 1 with ``state`` as it was.

    ``work`` is scratch of the scalars' size: the tick runs on it, and it is copied back
    only when nothing in it would have made the supervisor act.
    """
    n = SCALARS
    work[:] = state[:n]
    if not _frame_nominal(work, k, tick_late_s):
        return 1
    u1, u2 = _controller(work, k, legs, state)
    if not (math.isfinite(u1) and math.isfinite(u2)):
        return 1
    if work[S.SHAPING] != 0.0:
        out1, out2 = _shaped(work, k, u1, u2)
        if math.isnan(out1):
            return 1
    else:
        out1, out2 = _stopped(work, k)
    # From here on the tick is nominal: commit, then the plant (and the subject's tables,
    # which only the plant step writes) run on the state itself.
    work[S.ENC_PREV], work[S.LC_PREV] = work[S.F_ENC_SEQ], work[S.F_LC_SEQ]
    work[S.SAFETY_T] = work[S.F_T]
    if out1 != work[S.OUT1] or out2 != work[S.OUT2]:
        # As the supervisor: an equal output keeps the held frame (a -0.0 stays -0.0).
        work[S.OUT1], work[S.OUT2] = out1, out2
    gain = k[K.A_DRIVE]
    work[S.PRED1] += gain * (out1 - work[S.PRED1])
    work[S.PRED2] += gain * (out2 - work[S.PRED2])
    work[S.CMD1], work[S.CMD2] = work[S.OUT1], work[S.OUT2]
    state[:n] = work
    _plant(state, k, legs, noise)
    return NOMINAL


# ---------------------------------------------------------------- the Python side


def covers(robot: SimulatedRobot, controller: WorldController) -> bool:
    """Whether this kernel implements the configuration (else the rig stays in Python)."""
    return not robot.exo.transparent and controller.params.drag_model == "passive"


def _legs(robot: SimulatedRobot, controller: WorldController) -> np.ndarray:
    legs = np.zeros(4, LEG_DTYPE)
    for row, leg in (
        (TRUE_LEG, robot.leg),
        (TRUE_LINKS, robot.links),
        (EST_LEG, controller.leg),
        (EST_LINKS, controller.links),
    ):
        legs[row] = tuple(getattr(leg, name, 0.0) for name in LEG_DTYPE.names)
    legs[TRUE_LINKS]["shank_length_m"] = robot.leg.shank_length_m
    legs[EST_LINKS]["shank_length_m"] = controller.leg.shank_length_m
    return legs


def _constants(
    robot: SimulatedRobot, controller: WorldController, supervisor: SafetySupervisor
) -> np.ndarray:
    """Every constant, computed by the expressions the objects use, so the bits agree."""
    k = np.zeros(CONSTANTS_SIZE)
    dt = robot.dt_s
    exo, c, lim = robot.exo, controller.params, supervisor.limits
    p, subject = robot.subject.params, robot.subject

    def lag(hz: float, step: float = dt) -> float:
        return 1.0 - math.exp(-2.0 * math.pi * hz * step)

    values = {
        K.DT: dt,
        K.A_GRF: lag(2.0 * c.grf_filter_hz),
        K.A_ACC: lag(c.acceleration_filter_hz),
        K.A_LEAD: lag(c.lead_filter_hz),
        K.A_VEL: lag(exo.velocity_filter_hz),
        K.A_MOTOR: lag(exo.actuator_bandwidth_hz, dt / exo.substeps),
        K.A_DRIVE: lag(lim.actuator_bandwidth_hz),
        K.EST_K1: c.cuff_stiffness_hip_nm_rad,
        K.EST_K2: c.cuff_stiffness_knee_nm_rad,
        K.RENDER1: c.render_limit_hip_nm,
        K.RENDER2: c.render_limit_knee_nm,
        K.INERTIA_COMP: c.inertia_compensation,
        K.EST_COUL1: c.coulomb_hip_nm,
        K.EST_COUL2: c.coulomb_knee_nm,
        K.EST_VISC1: c.viscous_hip_nm_s_rad,
        K.EST_VISC2: c.viscous_knee_nm_s_rad,
        K.LEAD_TC: 1.0 / (2.0 * math.pi * c.actuator_bandwidth_hz),
        K.KP: c.torque_kp,
        K.KD: c.torque_kd_s,
        K.CMD_STEP: c.command_rate_max_nm_s * dt,
        K.BLEND_TIME: c.blend_time_s,
        K.ENGAGE_TIME: c.engage_time_s,
        K.AIR_WEIGHT: AIR.g_m_s2 * (1.0 - AIR.buoyancy_ratio),
        K.AIR_DRAG: AIR.drag_factor,
        K.TMAX1: lim.hip_torque_max_nm,
        K.TMAX2: lim.knee_torque_max_nm,
        K.STEP1: lim.hip_torque_rate_max_nm_s * dt,
        K.STEP2: lim.knee_torque_rate_max_nm_s * dt,
        K.VMAX1: lim.hip_velocity_max_rad_s,
        K.VMAX2: lim.knee_velocity_max_rad_s,
        K.AMIN1: lim.hip_angle_min_rad,
        K.AMAX1: lim.hip_angle_max_rad,
        K.AMIN2: lim.knee_angle_min_rad,
        K.AMAX2: lim.knee_angle_max_rad,
        K.PMIN1: lim.hip_angle_plausible_min_rad,
        K.PMAX1: lim.hip_angle_plausible_max_rad,
        K.PMIN2: lim.knee_angle_plausible_min_rad,
        K.PMAX2: lim.knee_angle_plausible_max_rad,
        K.PVEL: lim.velocity_plausible_max_rad_s,
        K.PTAU: lim.loadcell_torque_plausible_max_nm,
        K.PGRF_MIN: lim.grf_plausible_min_n,
        K.PGRF_MAX: lim.grf_plausible_max_n,
        K.OVERRUN: lim.tick_overrun_max_s,
        K.DRIVE_TOL: math.inf if lim.actuator_tolerance_nm is None else lim.actuator_tolerance_nm,
        K.HISTORY_CAP: subject._history.maxlen,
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
        K.SAT1: exo.saturation_hip_nm,
        K.SAT2: exo.saturation_knee_nm,
        K.SUBSTEPS: exo.substeps,
        K.CK1: exo.cuff_stiffness_hip_nm_rad,
        K.CK2: exo.cuff_stiffness_knee_nm_rad,
        K.CC1: exo.cuff_damping_hip_nm_s_rad,
        K.CC2: exo.cuff_damping_knee_nm_s_rad,
        K.COUL1: exo.coulomb_hip_nm,
        K.COUL2: exo.coulomb_knee_nm,
        K.VISC1: exo.viscous_hip_nm_s_rad,
        K.VISC2: exo.viscous_knee_nm_s_rad,
        K.ENC_STEP: 2.0 * math.pi / exo.encoder_counts_per_rev,
        K.BIAS1: exo.loadcell_bias_hip_nm,
        K.BIAS2: exo.loadcell_bias_knee_nm,
        K.LC_NOISE: exo.loadcell_noise_nm,
        K.INSOLE_NOISE: exo.insole_noise_n,
        K.AIR_BUOY: 1.0 - AIR.buoyancy_ratio,
        K.BODY_MASS: robot.leg.body_mass_kg,
        K.RAMP_TICKS: supervisor._ramp_ticks,
        K.DAMPING: math.nan if supervisor._damping is None else supervisor._damping,
    }
    assert len(values) == K.COUNT, "every constant is set"
    for index, value in values.items():
        k[index] = value
    reference = np.array(
        [subject._ref_theta, subject._ref_omega_unit, subject._ref_alpha_unit]
    )  # (3, bins + 1, 2)
    k[REFERENCE:] = reference.ravel()
    return k


class Kernel:
    """The compiled tick for one rig: its arrays, and the moves between them and the
    objects. ``export`` before the first compiled tick, ``restore`` before the objects
    are used again."""

    def __init__(
        self, robot: SimulatedRobot, controller: WorldController, supervisor: SafetySupervisor
    ):
        self.robot, self.controller, self.supervisor = robot, controller, supervisor
        cap = robot.subject._history.maxlen
        self.cap = cap
        self.state = np.zeros(state_size(cap))
        self.work = np.zeros(int(S.COUNT))
        self.constants = _constants(robot, controller, supervisor)
        self.legs = _legs(robot, controller)
        # Compile (or load from the cache) now, not in the first tick that uses it: that
        # takes from a quarter of a second to many, far past a tick's deadline. On zeros
        # the tick stops at its first check and changes nothing.
        tick(self.state, self.work, self.constants, self.legs, robot.noise, 0.0)

    def run(self, tick_late_s: float) -> bool:
        """One compiled tick; False, the state as it was, when Python must take it."""
        state, robot = self.state, self.robot
        if state[_NOISE_AT] > _NOISE_REFILL_AT:
            robot.noise_at = int(state[_NOISE_AT])
            robot.refill_noise()
            state[_NOISE_AT] = 0
        code = tick(state, self.work, self.constants, self.legs, robot.noise, tick_late_s)
        return code == NOMINAL

    # What the rig reads while the arrays hold the state.

    @property
    def t_s(self) -> float:
        return float(self.state[_T])

    @property
    def strides_completed(self) -> int:
        return int(self.state[_STRIDES])

    @property
    def command(self) -> CommandFrame:
        """What the latest compiled tick sent to the robot (Nm)."""
        return CommandFrame(float(self.state[_OUT1]), float(self.state[_OUT2]))

    def truth(self) -> PlantTruth:
        return truth_of(self.state[:SCALARS].tolist())

    def published(self) -> tuple:
        """The console's numbers, in _PUBLISHED's order."""
        return _PUBLISHED(self.state[:SCALARS].tolist())

    def ready(self) -> bool:
        """Whether the objects are in a state the kernel covers: no limit latched, no
        fault pending or being counted (a sensor's stale frames included), nothing
        injected, drives not powered off by a fault, filters primed, a blend from at most
        MAX_SOURCES worlds; any supervisor state (outside ACTIVE the output is the stop
        ramp, then zero or damping). ``restore`` relies on it: what it does not copy back
        is what this requires, and a compiled tick keeps it so."""
        sup, robot, c = self.supervisor, self.robot, self.controller
        return (
            not (sup._latched[0] or sup._latched[1])
            and not sup.power_off_requested
            and sup._enc_prev is not None
            and sup._lc_prev is not None
            and sup._enc_still == 0
            and sup._lc_still == 0
            and sup._fault_key_prev is None
            and not robot._faults
            and c._prev_omega is not None
            and c._prev_ref is not None
            and len(c._sources) <= MAX_SOURCES
        )

    def export(self) -> None:
        """Objects -> arrays."""
        s, robot, c, sup = self.state, self.robot, self.controller, self.supervisor
        subject, truth, frame = robot.subject, robot._truth, robot._frame
        s[S.TH1 : S.OM2 + 1] = robot._h
        s[S.Q1 : S.W2 + 1] = robot._r
        s[S.MOTOR1], s[S.MOTOR2], s[S.T] = robot._motor[0], robot._motor[1], robot._t
        s[S.ENC_SEQ], s[S.LC_SEQ] = robot._enc_seq, robot._lc_seq
        s[S.ENC1], s[S.ENC2], s[S.VEL1], s[S.VEL2] = *robot._enc, *robot._vel
        s[S.CMD1], s[S.CMD2] = robot._command
        s[S.SUPPORT], s[S.NOISE_AT] = robot.body_weight_support, robot.noise_at
        s[S.ALPHA1], s[S.ALPHA2] = truth.alpha1, truth.alpha2
        s[S.MUSCLE1], s[S.MUSCLE2] = truth.tau_muscle1, truth.tau_muscle2
        s[S.CUFF1], s[S.CUFF2], s[S.FORCE] = truth.tau_cuff1, truth.tau_cuff2, truth.grf_n
        s[S.F_T : S.F_TM2 + 1] = (
            frame.t_s,
            frame.theta1,
            frame.theta2,
            frame.omega1,
            frame.omega2,
            frame.tau_int1,
            frame.tau_int2,
            frame.grf_n,
            frame.encoder_seq,
            frame.loadcell_seq,
            frame.tau_motor1,
            frame.tau_motor2,
        )
        s[S.CADENCE], s[S.PHASE], s[S.WALKING] = subject.cadence, subject.phase, subject.walking
        s[S.STRIDE_T], s[S.STRIDES] = subject.stride_time_s, subject.strides_completed
        s[S.TGT0 : S.TGT5 + 1] = subject.target
        s[S.EXPECT_G] = subject.expected_world.g_m_s2
        s[S.EXPECT_RATIO] = subject.expected_world.buoyancy_ratio
        history = list(subject._history)
        s[S.HIST_COUNT], s[S.HIST_HEAD] = len(history), len(history) % self.cap
        if history:
            s[HISTORY : HISTORY + 4 * len(history)] = np.ravel(history)
        s[LEARNED:FB_SUM] = np.ravel(subject._learned)
        s[FB_SUM:FB_COUNT] = np.ravel(subject._fb_sum)
        s[FB_COUNT:MODEL] = subject._fb_count
        s[MODEL:SOURCES] = np.ravel(subject._model)

        world = c._target
        s[S.BLEND_START], s[S.BLEND] = c._blend_start, c._blend
        s[S.WORLD_G], s[S.WORLD_RATIO] = world.g_m_s2, world.buoyancy_ratio
        s[S.WORLD_DRAG] = world.drag_factor
        s[S.SOURCE_COUNT] = len(c._sources)
        for q, (e, w) in enumerate(c._sources):
            s[SOURCES + 4 * q : SOURCES + 4 * q + 4] = (
                e.g_m_s2,
                e.buoyancy_ratio * e.g_m_s2,
                e.drag_factor,
                w,
            )
        s[S.PREV_OM1], s[S.PREV_OM2] = c._prev_omega
        s[S.PREV_REF1], s[S.PREV_REF2] = c._prev_ref
        s[S.ACC1], s[S.ACC2], s[S.LEAD1], s[S.LEAD2] = *c._alpha, *c._lead
        s[S.PREV_ERR1], s[S.PREV_ERR2], s[S.GRF] = *c._prev_err, c._grf
        s[S.GRF_STAGE] = c._grf_stage
        s[S.PREV_CMD1], s[S.PREV_CMD2] = (
            (math.nan, math.nan) if c._prev_command is None else c._prev_command
        )
        s[S.ENGAGE_START] = math.nan if c._engage_start is None else c._engage_start
        s[S.ERR_RATE1], s[S.ERR_RATE2] = c._err_rate
        s[S.REF1], s[S.REF2] = c.tau_ref
        s[S.GRAV1], s[S.GRAV2], s[S.BUOY1], s[S.BUOY2] = *c.gravity, *c.buoyancy
        s[S.DRAG1], s[S.DRAG2] = c.drag
        s[S.LIMITED], s[S.LIMITED_EVER] = c.limited, c.limited_ever

        s[S.OUT1], s[S.OUT2] = sup._out1, sup._out2
        s[S.SHAPING] = sup._state is SafetyState.ACTIVE
        s[S.RAMP_LEFT], s[S.RAMP_FROM1], s[S.RAMP_FROM2] = (
            sup._ramp_left,
            sup._ramp_from1,
            sup._ramp_from2,
        )
        s[S.DRIVES_ON] = robot._active
        s[S.ENC_PREV], s[S.LC_PREV], s[S.SAFETY_T] = sup._enc_prev, sup._lc_prev, sup._t_s
        s[S.PRED1], s[S.PRED2] = sup._drive_pred1, sup._drive_pred2

    def restore(self) -> None:
        """Arrays -> objects, after ``export`` and any number of compiled ticks."""
        s, robot, c, sup = self.state, self.robot, self.controller, self.supervisor
        subject = robot.subject
        v = s[: int(S.COUNT)].tolist()
        robot._h = v[S.TH1 : S.OM2 + 1]
        robot._r = v[S.Q1 : S.W2 + 1]
        robot._motor = [v[S.MOTOR1], v[S.MOTOR2]]
        robot._t = v[S.T]
        robot._enc_seq, robot._lc_seq = int(v[S.ENC_SEQ]), int(v[S.LC_SEQ])
        robot._enc, robot._vel = [v[S.ENC1], v[S.ENC2]], [v[S.VEL1], v[S.VEL2]]
        robot._command = (v[S.CMD1], v[S.CMD2])
        robot._command_age_s = 0.0  # every compiled tick wrote a fresh command
        robot.noise_at = int(v[S.NOISE_AT])
        robot._truth = truth_of(v)
        robot._frame = frame_of(v)
        subject.cadence, subject.phase = v[S.CADENCE], v[S.PHASE]
        subject.strides_completed = int(v[S.STRIDES])
        subject.target = tuple(v[S.TGT0 : S.TGT5 + 1])
        count, head = int(v[S.HIST_COUNT]), int(v[S.HIST_HEAD])
        rows = s[HISTORY : HISTORY + 4 * self.cap].reshape(self.cap, 4).tolist()
        ordered = rows[:count] if count < self.cap else rows[head:] + rows[:head]
        subject._history.clear()
        subject._history.extend(tuple(row) for row in ordered)
        subject._learned = s[LEARNED:FB_SUM].reshape(PHASE_BINS + 1, 2).tolist()
        subject._fb_sum = s[FB_SUM:FB_COUNT].reshape(PHASE_BINS, 2).tolist()
        subject._fb_count = [int(n) for n in s[FB_COUNT:MODEL]]

        c._blend = v[S.BLEND]
        if not v[S.SOURCE_COUNT]:
            c._sources = []
        c._prev_omega = (v[S.PREV_OM1], v[S.PREV_OM2])
        c._prev_ref = (v[S.PREV_REF1], v[S.PREV_REF2])
        c._alpha, c._lead = [v[S.ACC1], v[S.ACC2]], [v[S.LEAD1], v[S.LEAD2]]
        c._prev_err, c._grf = [v[S.PREV_ERR1], v[S.PREV_ERR2]], v[S.GRF]
        c._grf_stage = v[S.GRF_STAGE]
        c._prev_command = None if math.isnan(v[S.PREV_CMD1]) else (v[S.PREV_CMD1], v[S.PREV_CMD2])
        c._engage_start = None if math.isnan(v[S.ENGAGE_START]) else v[S.ENGAGE_START]
        c._err_rate = [v[S.ERR_RATE1], v[S.ERR_RATE2]]
        c.tau_ref = (v[S.REF1], v[S.REF2])
        c.gravity, c.buoyancy = (v[S.GRAV1], v[S.GRAV2]), (v[S.BUOY1], v[S.BUOY2])
        c.drag = (v[S.DRAG1], v[S.DRAG2])
        c.limited, c.limited_ever = bool(v[S.LIMITED]), bool(v[S.LIMITED_EVER])

        if (sup._out1, sup._out2) != (v[S.OUT1], v[S.OUT2]):
            sup._out1, sup._out2 = v[S.OUT1], v[S.OUT2]
            sup._last_output = CommandFrame(sup._out1, sup._out2)
        sup._enc_prev, sup._lc_prev = int(v[S.ENC_PREV]), int(v[S.LC_PREV])
        sup._enc_still = sup._lc_still = 0
        sup._t_s, sup._fault_key_prev = v[S.SAFETY_T], None
        sup._drive_pred1, sup._drive_pred2 = v[S.PRED1], v[S.PRED2]
        sup._ramp_left = int(v[S.RAMP_LEFT])


# The tick reads up to three normals: with fewer left, the block is refilled.
_NOISE_REFILL_AT = NOISE_BLOCK - 3
# Python reads members of an IntEnum slowly (a quarter of a microsecond each); the
# readers below, used on every published tick, take plain indices once.
_TRUTH = operator.itemgetter(
    *(
        int(i)
        for i in (
            *(S.T, S.TH1, S.TH2, S.OM1, S.OM2, S.ALPHA1, S.ALPHA2, S.MUSCLE1, S.MUSCLE2),
            *(S.CUFF1, S.CUFF2, S.MOTOR1, S.MOTOR2, S.FORCE),
        )
    )
)
_NOISE_AT, _T, _STRIDES, _OUT1, _OUT2 = (
    int(i) for i in (S.NOISE_AT, S.T, S.STRIDES, S.OUT1, S.OUT2)
)
_FRAME = operator.itemgetter(*range(int(S.F_T), int(S.F_TM2) + 1))
_PUBLISHED = operator.itemgetter(
    *(
        int(i)
        for i in (
            *(S.T, S.TH1, S.TH2, S.OM1, S.OM2, S.TGT0, S.TGT1, S.F_TI1, S.F_TI2, S.REF1),
            *(S.REF2, S.MOTOR1, S.MOTOR2, S.MUSCLE1, S.MUSCLE2, S.GRAV1, S.GRAV2, S.BUOY1),
            *(S.BUOY2, S.DRAG1, S.DRAG2, S.F_GRF, S.LIMITED, S.BLEND, S.PHASE),
        )
    )
)
"""What the console's snapshot shows, from a state's scalars as a list: t, theta1,
theta2, omega1, omega2, the target's theta1 and theta2, tau_int, tau_ref, tau_motor,
tau_muscle (pairs), G, B, D (pairs), grf, limited, blend, phase."""


def truth_of(v) -> PlantTruth:
    """The plant's truth from a state's scalars (as a list)."""
    return PlantTruth(*_TRUTH(v))


def frame_of(v) -> SensorFrame:
    """The sensor frame the next tick reads, from a state's scalars (as a list)."""
    values = list(_FRAME(v))
    values[8], values[9] = int(values[8]), int(values[9])  # the sample counters
    return SensorFrame(*values)
