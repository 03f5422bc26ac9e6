"""The virtual subject's stage on its own: phase, feedforward, feedback, learning."""

import numpy as np
import pytest

from exo_core.model import dynamics
from exo_core.model.body import PAPER_SUBJECT
from exo_core.model.environments import PRESETS
from exo_core.model.gait import normal_gait
from exo_core.rig.compiled import LEG_DTYPE, leg_record
from exo_core.rig.layout import LEARNED, PHASE_BINS, TRUE_LEG, S, new_constants, state_size
from exo_core.rig.subject import SubjectParameters, VirtualSubject, history_cap, subject_stage

DT = 0.001
PARAMS = SubjectParameters()
GAIT = normal_gait(1.0)


def _subject():
    s, k = np.zeros(state_size(history_cap(PARAMS, DT))), new_constants(DT)
    subject = VirtualSubject(s, k, PAPER_SUBJECT, GAIT, PARAMS, DT)
    legs = np.zeros(4, LEG_DTYPE)
    legs[TRUE_LEG] = leg_record(PAPER_SUBJECT)
    return subject, s, k, legs


def _on_reference(s, subject, offset=(0.0, 0.0)):
    """Put the leg where the subject aims (its target now), off by ``offset`` (rad)."""
    target = subject.target
    s[S.TH1], s[S.TH2] = target[0] + offset[0], target[1] + offset[1]
    s[S.OM1], s[S.OM2] = target[2], target[3]


def test_standing_on_the_reference_the_muscles_hold_the_legs_weight_and_no_more():
    subject, s, k, legs = _subject()
    _on_reference(s, subject)
    tau = subject_stage(s, k, legs)
    earth = PRESETS["earth"]
    g = dynamics.gravity_scalar(PAPER_SUBJECT, *subject.target[:2], earth.g_m_s2)
    assert tau == pytest.approx(np.multiply(1.0 - earth.buoyancy_ratio, g), rel=1e-12)
    assert subject.phase == 0.0 and subject.cadence == 0.0


def test_walking_the_cadence_ramps_up_and_the_phase_advances_with_it():
    subject, s, k, legs = _subject()
    subject.walking = True
    ramp = round(PARAMS.start_stop_time_s / DT)
    for _ in range(ramp):
        _on_reference(s, subject)
        subject_stage(s, k, legs)
    assert subject.cadence == pytest.approx(1.0)
    # Over the ramp the phase covered half a ramp's worth of strides (cadence rose linearly).
    half = 0.5 * PARAMS.start_stop_time_s / GAIT.stride_time_s
    assert subject.phase == pytest.approx(half, rel=2e-3)
    before = subject.phase
    subject_stage(s, k, legs)
    assert subject.phase - before == pytest.approx(DT / GAIT.stride_time_s)


def test_a_leg_off_the_reference_is_pushed_back_by_stiffness_now_and_reflexes_later():
    subject, s, k, legs = _subject()
    _on_reference(s, subject)
    baseline = subject_stage(s, k, legs)
    _on_reference(s, subject, offset=(-0.05, 0.0))  # the hip behind its target
    now = subject_stage(s, k, legs)
    assert now[0] - baseline[0] == pytest.approx(PARAMS.stiffness_hip * 0.05, rel=1e-6)
    for _ in range(round(PARAMS.feedback_delay_s / DT)):
        _on_reference(s, subject, offset=(-0.05, 0.0))
        later = subject_stage(s, k, legs)
    gain = PARAMS.stiffness_hip + PARAMS.reflex_kp_hip
    assert later[0] - baseline[0] == pytest.approx(gain * 0.05, rel=1e-6)


def test_after_a_stride_off_the_reference_the_feedforward_learns_the_difference():
    subject, s, k, legs = _subject()
    subject.walking = True
    s[S.CADENCE] = 1.0
    ticks = 0
    while subject.strides_completed == 0 and ticks < 3 * round(GAIT.stride_time_s / DT):
        # Where the reference will be after this tick's step, less 0.02 rad at the hip.
        ahead = (subject.phase + DT / GAIT.stride_time_s) % 1.0
        target = subject.reference(ahead)
        s[S.TH1], s[S.TH2] = target[0] - 0.02, target[1]
        s[S.OM1], s[S.OM2] = target[2], target[3]
        subject_stage(s, k, legs)
        ticks += 1
    assert subject.strides_completed == 1
    learned = s[LEARNED : LEARNED + 2 * PHASE_BINS].reshape(PHASE_BINS, 2)
    # A constant error's feedback, shifted and smoothed, is the same in every bin: the
    # gain's share of it is learned everywhere, at the hip alone.
    fb = (PARAMS.stiffness_hip + PARAMS.reflex_kp_hip) * 0.02
    assert learned[:, 0] == pytest.approx(PARAMS.adaptation_gain * fb, rel=1e-6)
    assert learned[:, 1] == pytest.approx(0.0, abs=1e-9)


def test_the_muscles_never_exceed_their_strength():
    subject, s, k, legs = _subject()
    _on_reference(s, subject, offset=(-3.0, 3.0))
    tau = subject_stage(s, k, legs)
    assert tau == (PARAMS.strength_hip_nm, -PARAMS.strength_knee_nm)
