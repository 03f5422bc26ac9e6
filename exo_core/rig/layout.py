"""The rig's state layout: every number a tick reads or writes, by name.

One tick (:mod:`exo_core.rig.tick`) is a handful of compiled stages (the controller, the
supervisor, the plant with its subject) that all work on one flat float64 array, the
state ``s``, and read one array of constants ``k``. This module declares both layouts,
so each stage names its slots (``s[S.PHASE]``, ``k[K.DT]``) and no two stages can
disagree about where a number lives. The Python objects (``WorldController``,
``VirtualSubject``, ``SimulatedRobot``, ``SafetySupervisor``) are views over the same
array: what they show is what the compiled stages wrote, with nothing to copy back.

Scalars come first (:class:`S`); the tables follow, at the offsets named below. A rig is
one row of these; the batch rig is many rows. Adding a stage: declare its slots here,
fill its constants in its own module (``*_constants``), write the stage as a compiled
function over ``(s, k, ...)``, call it from :func:`exo_core.rig.tick.tick`; see
docs/architecture.md, "The tick".
"""

import enum

import numpy as np

PHASE_BINS = 100
"""Bins of the gait cycle the subject's tables are kept in (101 knots: the cycle closes)."""


def _numbered(name: str, groups: str) -> type[enum.IntEnum]:
    """An IntEnum numbering the whitespace-separated names in order, from 0, with COUNT."""
    names = groups.split()
    return enum.unique(enum.IntEnum(name, {n: i for i, n in enumerate([*names, "COUNT"])}))


S = _numbered(
    "S",
    # plant: the leg (theta, omega), the frame (q, w), drives, sensors, clock
    "TH1 TH2 OM1 OM2 Q1 Q2 W1 W2 MOTOR1 MOTOR2 T ENC_SEQ LC_SEQ ENC1 ENC2 VEL1 VEL2"
    " CMD1 CMD2 CMD_AGE TIMED_OUT DRIVES_ON SUPPORT NOISE_AT"
    # plant: the simulated faults (NaN or 0: none)
    " FROZEN1 FROZEN2 LC_BIAS1 LC_BIAS2 LC_NAN1 LC_NAN2 STUCK1 STUCK2"
    # plant: the truth of the last step
    " ALPHA1 ALPHA2 MUSCLE1 MUSCLE2 CUFF1 CUFF2 FORCE"
    # the sensor frame the next tick reads
    " F_T F_TH1 F_TH2 F_OM1 F_OM2 F_TI1 F_TI2 F_GRF F_ENC_SEQ F_LC_SEQ F_TM1 F_TM2 F_TIMED_OUT"
    # subject
    " CADENCE PHASE WALKING STRIDE_T HIST_COUNT HIST_HEAD STRIDES"
    " TGT0 TGT1 TGT2 TGT3 TGT4 TGT5 EXPECT_G EXPECT_RATIO"
    # controller: the world (target: g, rho_F / rho_H, rho_F C_D), the mix a blend
    # starts from (source: g, g rho_F / rho_H, rho_F C_D), the blend, filters, outputs
    " BLEND_START BLEND WORLD_G WORLD_RATIO WORLD_DRAG SOURCE_G SOURCE_RG SOURCE_DRAG"
    " PRIMED PREV_OM1 PREV_OM2 PREV_REF1 PREV_REF2 ACC1 ACC2 LEAD1 LEAD2"
    " PREV_ERR1 PREV_ERR2 GRF_STAGE GRF ENGAGE_START ERR_RATE1 ERR_RATE2 PREV_CMD1 PREV_CMD2"
    " REF1 REF2 GRAV1 GRAV2 BUOY1 BUOY2 DRAG1 DRAG2 AIR1 AIR2 GRFT1 GRFT2 LIMITED LIMITED_EVER"
    # posture control (a calibration): on or off, the frame's target pose and velocity;
    # the subject relaxed (foot off the ground), and what it pushes with if it does not
    " POSTURE POSE1 POSE2 POSE_VEL1 POSE_VEL2 RELAX PUSH1 PUSH2 VRATE1 VRATE2"
    # supervisor: state, output, stop ramp, sensor freshness, limit latching, drives
    " SAFETY OUT1 OUT2 RAMP_LEFT RAMP_FROM1 RAMP_FROM2 ENC_PREV LC_PREV ENC_STILL LC_STILL"
    " SAFETY_T FAULT_KEY_PREV LATCHED1 LATCHED2 QUIET1 QUIET2 PRED1 PRED2 POWER_OFF CMD_T"
    # supervisor: what this tick found, for the Python side to log (EVENT: anything)
    " EVENT EV_CHECK EV_FROM EV_T EV_VALUE EV_EXPECTED EV_LIMIT1 EV_LIMIT2"
    " EV_TH1 EV_TH2 EV_OM1 EV_OM2",
)
"""Scalar state, in SI units and radians."""

SCALARS = int(S.COUNT)
# Tables after the scalars: the subject's learned torque (knots x joints), its feedback
# sums and counts per bin, its internal model; then the delayed-feedback ring of tracking
# errors (history_cap rows of 4).
LEARNED = SCALARS
FB_SUM = LEARNED + 2 * (PHASE_BINS + 1)
FB_COUNT = FB_SUM + 2 * PHASE_BINS
MODEL = FB_COUNT + PHASE_BINS
HISTORY = MODEL + 2 * (PHASE_BINS + 1)


def state_size(history_cap: int) -> int:
    return HISTORY + 4 * history_cap


K = _numbered(
    "K",
    "DT A_GRF A_ACC A_LEAD A_VEL A_MOTOR A_DRIVE"
    " EST_K1 EST_K2 RENDER1 RENDER2 INERTIA_COMP EST_COUL1 EST_COUL2 EST_VISC1 EST_VISC2"
    " LEAD_TC KP KD CMD_STEP BLEND_TIME ENGAGE_TIME AIR_WEIGHT AIR_DRAG DRAG_MODEL"
    " TMAX1 TMAX2 STEP1 STEP2 VMAX1 VMAX2 AMIN1 AMAX1 AMIN2 AMAX2 PMIN1 PMAX1 PMIN2 PMAX2"
    " PVEL PTAU PGRF_MIN PGRF_MAX STALE DRIVE_TOL RAMP_TICKS DAMPING REARM"
    " HISTORY_CAP STIFF1 STIFF2 DAMP1 DAMP2 RKP1 RKP2 RKD1 RKD2 STRENGTH1 STRENGTH2"
    " ADAPT_GAIN START_STOP LEARN_LEAD"
    " SAT1 SAT2 SUBSTEPS CK1 CK2 CC1 CC2 COUL1 COUL2 VISC1 VISC2 ENC_STEP BIAS1 BIAS2"
    " LC_NOISE INSOLE_NOISE AIR_BUOY REAL_AIR_DRAG TRANSPARENT CMD_TIMEOUT"
    " POSE_KP1 POSE_KP2 POSE_KD1 POSE_KD2 VEL_LEAD A_VLEAD",
)
"""Constants: the configuration and the filter gains derived from it."""

# The gait reference over phase at unit stride time, (theta, omega, alpha) x knots x joints.
REFERENCE = int(K.COUNT)
CONSTANTS_SIZE = REFERENCE + 3 * (PHASE_BINS + 1) * 2


def new_constants(dt_s: float) -> np.ndarray:
    """A constants array for a tick of ``dt_s``; each stage's ``*_constants`` fills its own."""
    k = np.zeros(CONSTANTS_SIZE)
    k[K.DT] = dt_s
    return k


def fill(k: np.ndarray, values: dict) -> None:
    """Write ``{K.name: value}`` into the constants ``k``."""
    for index, value in values.items():
        k[index] = value


# The legs a tick reads (records of compiled.LEG_DTYPE): the true leg, the true frame,
# the controller's estimates of both.
TRUE_LEG, TRUE_LINKS, EST_LEG, EST_LINKS = range(4)

# The supervisor's states as stored in s[S.SAFETY] (safety.SafetyState's order).
IDLE, ACTIVE, FAULT, ESTOP = range(4)


class Slot:
    """A view's attribute that is one scalar of the state: ``phase = Slot(S.PHASE)``.

    Read as ``kind`` (float, bool or int); ``settable`` ones write the state back (as a
    float). The index is kept as a plain int: a member of an IntEnum costs a quarter of
    a microsecond each time Python reads it, and the rig process reads these every tick.
    The view keeps its state as ``_s``.
    """

    def __init__(self, index: int, kind: type = float, *, settable: bool = False, doc: str = ""):
        self.index, self.kind, self.settable = int(index), kind, settable
        self.__doc__ = doc

    def __set_name__(self, owner, name: str) -> None:
        self.name = name

    def __get__(self, view, owner=None):
        return self if view is None else self.kind(view._s[self.index])

    def __set__(self, view, value) -> None:
        if not self.settable:
            raise AttributeError(f"{self.name} is the tick's to change")
        view._s[self.index] = float(value)


class Pair(Slot):
    """Two consecutive scalars of the state (hip, knee) as a tuple of floats."""

    def __get__(self, view, owner=None):
        if view is None:
            return self
        s, i = view._s, self.index
        return float(s[i]), float(s[i + 1])
