"""Calibration on simulated subjects: people who differ, a routine under the supervisor,
and a fit that finds each leg or says why it will not."""

import dataclasses
import math

import numpy as np
import pytest

from exo_core.calibration import (
    CalibrationRefused,
    CalibrationRun,
    Phase,
    calibrate,
    identify_run,
)
from exo_core.calibration.identify import (
    FIELDS,
    HOLD_SD_MAX_NM,
    estimate_from,
    hold_model,
    identify,
    leg_from_values,
    leg_values,
    mass_moment_errors,
)
from exo_core.calibration.protocol import MAX_DURATION_S, Collected, plan, postures
from exo_core.model.environments import PRESETS
from exo_core.model.passive import RIENER_EDRICH
from exo_core.model.population import MASS_FRACTION_CV, simulated_subject
from exo_core.rig.controller import FrictionEstimate
from exo_core.rig.rig import Rig, RigConfig
from exo_core.rig.safety import SafetyLimits, SafetyState
from exo_core.study import headless


def test_riener_and_edrichs_mean_relaxed_leg_is_their_published_curves():
    # Straight leg: both curves at 0 degrees; hip 30 and knee 60 degrees of flexion.
    assert RIENER_EDRICH.torques(0.0, 0.0) == pytest.approx(
        (
            math.exp(1.4655) - math.exp(1.3403) + 8.072,
            -(math.exp(1.800) - math.exp(-3.971) - 4.820 + math.exp(2.220)),
        )
    )
    hip, knee = RIENER_EDRICH.torques(math.radians(30), math.radians(-60))
    assert hip == pytest.approx(
        math.exp(1.4655 - 0.0034 * 60 - 0.0750 * 30)
        - math.exp(1.3403 - 0.0226 * 60 + 0.0305 * 30)
        + 8.072
    )
    assert -knee == pytest.approx(
        math.exp(1.800 - 0.0352 * 60 + 0.0217 * 30)
        - math.exp(-3.971 + 0.0495 * 60 - 0.0128 * 30)
        - 4.820
        + math.exp(2.220 - 0.150 * 60)
    )


def test_simulated_subjects_differ_as_people_do_and_each_seed_is_one_person():
    assert simulated_subject(7) == simulated_subject(7)
    people = [simulated_subject(seed, 70.0, 1.75) for seed in range(300)]
    thigh = np.array([p.leg.thigh_mass_kg for p in people])
    assert np.std(thigh) / np.mean(thigh) == pytest.approx(MASS_FRACTION_CV, rel=0.2)
    ratio = np.array([p.anthropometric_estimate().x1 / p.leg.x1 for p in people])
    assert 0.05 < np.std(ratio) < 0.2  # the table is off by several percent, person to person
    assert len({p.leg.passive for p in people}) == len(people)
    # What the clinic knows stays what was given; the frame is set to the true lengths.
    assert all(p.body_mass_kg == 70.0 and p.height_m == 1.75 for p in people)
    estimate = people[0].anthropometric_estimate()
    assert estimate.thigh_length_m == people[0].leg.thigh_length_m


def test_the_controller_starts_from_the_anthropometric_estimate():
    person = simulated_subject(4)
    rig = Rig(RigConfig(leg=person.leg))
    table = person.anthropometric_estimate()
    for name in ("x1", "y1", "x2", "y2", "r1", "r2", "thigh_length_m", "shank_length_m"):
        assert getattr(rig.estimated_leg, name) == pytest.approx(getattr(table, name), rel=1e-12)
    assert rig.estimated_leg.x1 != person.leg.x1
    assert not hasattr(RigConfig(), "parameter_mismatch")


def _synthetic_holds(truth: dict, noise_nm: float, rng) -> Collected:
    rows = []
    for theta1, theta2 in postures():
        hip, knee = hold_model(type("P", (), truth), theta1, theta2)
        tau = np.array([hip, knee]) + noise_nm * rng.standard_normal(2)
        q = (theta1 + tau[0] / 3000.0, theta2 + tau[1] / 2000.0)  # through the cuffs
        rows.append((*q, *tau, 0.0, 0.0, 0.08, 0.08, theta1, theta2))
    swing = np.zeros((0, 10))
    return Collected(np.array(rows), swing, 58.0)


def test_the_fit_recovers_a_leg_from_its_holds_and_refuses_holds_that_moved():
    person = simulated_subject(11)
    truth = {"x1": person.leg.x1, "y1": person.leg.y1, "x2": person.leg.x2, "y2": person.leg.y2}
    truth |= person.leg.passive.record_values()
    rng = np.random.default_rng(0)
    collected = _synthetic_holds(truth, 0.003, rng)
    collected.swing = np.array(
        [
            (0.3, -0.7, w, -w, 0.0, 0.0, 1.5 * math.tanh(w / 0.05) + 0.3 * w, 0.0, 0.0, 0.0)
            for w in np.linspace(-0.6, 0.6, 400)
        ]
    )
    links = RigConfig().exo.links(person.leg.thigh_length_m, person.leg.shank_length_m)
    links = dataclasses.replace(links, x1=0.0, y1=0.0, x2=0.0, y2=0.0, j1=0.0, j2=0.0)
    found = identify(collected, person.anthropometric_estimate(), (3000.0, 2000.0), links)
    for name in ("x1", "x2"):
        assert found.parameters[name].value == pytest.approx(truth[name], rel=2e-3)
        assert 0 < found.parameters[name].ci95 < 0.01 * truth[name]
    assert found.coulomb_nm[0].value == pytest.approx(1.5, rel=1e-6)
    assert found.viscous_nm_s_rad[0].value == pytest.approx(0.3, rel=1e-6)
    assert max(found.residual_nm) < 0.01
    assert set(found.parameters) == set(FIELDS)
    assert (found.holds, found.left_out) == (16, 0)

    # A posture the leg sagged from (held under the render limit) is left out of the fit.
    sagged = _synthetic_holds(truth, 0.003, rng)
    sagged.swing = collected.swing
    sagged.holds[15, 2] += 1.5  # still settling, off the model
    sagged.holds[15, 8] += math.radians(12.0)  # 12 degrees short of its target
    kept = identify(sagged, person.anthropometric_estimate(), (3000.0, 2000.0), links)
    assert (kept.holds, kept.left_out) == (15, 1)
    assert kept.parameters["x1"].value == pytest.approx(truth["x1"], rel=2e-3)

    moved = _synthetic_holds(truth, 0.003, rng)
    moved.holds[3, 6] = 2 * HOLD_SD_MAX_NM
    moved.swing = collected.swing
    with pytest.raises(CalibrationRefused, match="did not relax") as refusal:
        identify(moved, person.anthropometric_estimate(), (3000.0, 2000.0), links)
    assert "Ask the subject" in refusal.value.advice


def test_a_stored_estimate_reads_back_as_the_same_leg():
    person = simulated_subject(2)
    values = {"x1": 3.0, "y1": 0.01, "x2": 1.0, "y2": -0.01} | person.leg.passive.record_values()
    leg = estimate_from(person.anthropometric_estimate(), values)
    assert leg_from_values(leg_values(leg)) == leg
    assert (leg.x1, leg.x2) == (3.0, 1.0)


def test_the_routine_takes_at_most_a_minute_inside_the_range_of_motion():
    limits = SafetyLimits()
    segments = plan((0.1, -0.1))
    assert segments[-1].end_s <= MAX_DURATION_S
    assert segments[-1].to == (0.1, -0.1)  # it ends where it began
    for hip, knee in postures():
        assert limits.hip_angle_min_rad + 0.3 < hip < limits.hip_angle_max_rad - 0.1
        assert limits.knee_angle_min_rad + 0.3 < knee < limits.knee_angle_max_rad - 0.1


@pytest.fixture(scope="module")
def relaxed():
    """Simulated subject 4 calibrated (the table is 9 % off its x1), the rig's every
    command and event kept."""
    person = simulated_subject(4)
    rig = Rig(RigConfig(leg=person.leg))
    for _ in range(500):
        rig.tick()
    run = CalibrationRun(rig)
    run.start()
    commands, progress = [], []
    while run.phase is Phase.RUNNING:
        rig.tick()
        run.step()
        commands.append((rig.last_command.tau1, rig.last_command.tau2))
        progress.append(run.progress)
    return person, rig, run, np.array(commands), progress


def test_a_relaxed_subject_calibrates(relaxed):
    person, rig, run, _, progress = relaxed
    assert run.phase is Phase.DONE and run.duration_s <= MAX_DURATION_S
    assert progress[0] < 0.01 and progress[-1] == 1.0 and np.all(np.diff(progress) >= 0)
    found = identify_run(run)
    errors = mass_moment_errors(found, person.leg)
    assert abs(errors["x1"]) < 0.02 and abs(errors["x2"]) < 0.02
    assert max(found.residual_nm) < 0.05
    assert found.friction.coulomb_nm == pytest.approx((1.5, 1.0), rel=0.05)  # the frame's
    table = {row["parameter"]: row for row in found.table()}
    assert table["x1"]["anthropometric"] == person.anthropometric_estimate().x1
    # The subject has its leg back, standing; the drives ramp out.
    assert not rig.holding_postures and not rig.robot.subject.relaxed
    assert rig.safety_state[0] is SafetyState.IDLE


def test_the_torque_never_passes_a_limit_during_the_routine(relaxed):
    _, rig, _, commands, _ = relaxed
    limits = rig.config.limits
    assert np.abs(commands[:, 0]).max() < limits.hip_torque_max_nm
    assert np.abs(commands[:, 1]).max() < limits.knee_torque_max_nm
    steps = np.abs(np.diff(commands, axis=0)).max(axis=0) / rig.dt_s
    assert np.all(steps < limits.hip_torque_rate_max_nm_s)
    assert [e for e in rig.safety.events if e.kind != "transition"] == []


def test_a_subject_who_keeps_pushing_is_refused_with_the_reason():
    rig = Rig(RigConfig(leg=simulated_subject(5).leg))
    with pytest.raises(CalibrationRefused) as refusal:
        calibrate(rig, push_nm=(3.0, 2.0))
    assert "the subject did not relax" in refusal.value.reason
    assert "hang loose" in refusal.value.advice


def test_an_estop_mid_calibration_stops_it_at_once_and_leaves_nothing():
    rig = Rig(RigConfig(leg=simulated_subject(6).leg))
    for _ in range(500):
        rig.tick()
    run = CalibrationRun(rig)
    run.start()
    for _ in range(6000):
        rig.tick()
        run.step()
    assert run.phase is Phase.RUNNING and run.progress > 0.05
    rig.estop("test")
    rig.tick()
    run.step()
    assert run.phase is Phase.ABORTED and run.why.startswith("e-stop")
    with pytest.raises(RuntimeError, match="has not finished"):
        run.collected()
    assert not rig.holding_postures and not rig.robot.subject.relaxed
    for _ in range(300):
        rig.tick()
    assert rig.last_command.tau1 == 0.0 and rig.last_command.tau2 == 0.0


def test_posture_control_is_refused_while_walking():
    rig = Rig(RigConfig())
    rig.start_walking()
    with pytest.raises(Exception, match="standing still"):
        rig.hold_postures()


def test_the_calibrated_estimate_is_what_the_subject_feels_in_the_moon(relaxed):
    person, _, run, _, _ = relaxed
    found = identify_run(run)
    moon = PRESETS["moon"]
    felt = {}
    for name, estimate, friction in (
        ("anthropometric", person.anthropometric_estimate(), None),
        ("calibrated", found.leg, found.friction),
    ):
        config = RigConfig(seed=2, leg=person.leg, estimate=estimate)
        if friction is not None:
            config = dataclasses.replace(config, controller=friction.applied_to(config.controller))
        report = headless.evaluate(moon, *headless.run(moon, 8, config))
        felt[name] = max(report["felt_error_nrms"].values())
    assert felt["calibrated"] < felt["anthropometric"]
    assert felt["calibrated"] < 0.08


def test_a_friction_estimate_goes_into_the_controller():
    params = FrictionEstimate((1.2, 0.8), (0.25, 0.15)).applied_to(RigConfig().controller)
    assert (params.coulomb_hip_nm, params.viscous_knee_nm_s_rad) == (1.2, 0.15)
