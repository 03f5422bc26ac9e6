"""The compiled tick is the Python tick: same numbers, same events, objects never stale."""

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from exo_core.environments import PRESETS, Environment
from exo_core.plant import NOISE_BLOCK, ExoParameters
from exo_core.rig import Rig, RigConfig
from exo_core.safety import SafetyState


def _scenario(rig: Rig):
    """Walk through everything an operator and a broken sensor can do; yield per tick."""

    def ticks(n: int, late: float = 0.0):
        for _ in range(n):
            rig.tick(tick_late_s=late)
            yield

    rig.set_world(PRESETS["honey"])
    rig.start_walking()
    yield from ticks(2500)
    rig.set_world(PRESETS["jupiter"])  # mid-stride, mid-blend from the start
    yield from ticks(2500)
    rig.set_world(PRESETS["peanut_butter"])  # limits act: the Python tick takes over
    yield from ticks(3000)
    rig.set_world(PRESETS["water"])
    rig.set_walking_speed(1.0)
    rig.set_body_weight_support(0.85)
    yield from ticks(2500)
    rig.stop_walking()
    yield from ticks(1500)
    rig.start_walking()
    yield from ticks(1500)
    yield from ticks(1, late=0.5)  # an overrun faults
    yield from ticks(400)
    rig.reset()
    rig.start_walking()
    yield from ticks(2000)
    rig.inject_fault("loadcell_nan", "hip")
    yield from ticks(300)
    rig.clear_faults()
    rig.reset()
    rig.start_walking()
    yield from ticks(2000)
    rig.estop("test")
    yield from ticks(400)
    rig.reset()
    rig.start_walking()
    yield from ticks(1500)


def _run(compiled: bool, config: RigConfig = RigConfig(seed=3)) -> tuple[np.ndarray, list, int]:
    rig = Rig(config, compiled=compiled)
    rows, in_kernel = [], 0
    for _ in _scenario(rig):
        s, truth, cmd = rig.snapshot, rig.truth, rig.last_command
        in_kernel += rig.ran_compiled
        rows.append(
            (
                s.t_s,
                *s.theta,
                *s.omega,
                *s.tau_int,
                *s.tau_ref,
                *s.tau_motor,
                *s.tau_muscle,
                *s.gravity,
                *s.buoyancy,
                *s.drag,
                *s.ankle_target_m,
                s.grf_n,
                s.blend,
                s.gait_phase,
                s.render_limited,
                truth.alpha1,
                truth.alpha2,
                cmd.tau1,
                cmd.tau2,
                rig.strides_completed,
            )
        )
    events = [
        (e.t_s, e.kind, e.from_state, e.to_state, e.joint, e.cause) for e in rig.safety.events
    ]
    return np.array(rows, dtype=float), events, in_kernel


DAMPING = RigConfig(seed=4, limits=dataclasses.replace(RigConfig().limits, stop_mode="damping"))


@pytest.fixture(scope="module", params=["zero", "damping"])
def both(request):
    config = RigConfig(seed=3) if request.param == "zero" else DAMPING
    return _run(compiled=False, config=config), _run(compiled=True, config=config)


def test_the_compiled_tick_gives_the_python_ticks_numbers_and_events(both):
    (python, python_events, none), (compiled, compiled_events, used) = both
    assert python.tobytes() == compiled.tobytes()  # the same numbers, to the bit (and sign)
    assert none == 0
    assert used > 0.9 * len(compiled)  # peanut butter's limits and the faults aside
    assert compiled_events == python_events
    kinds = {kind for _, kind, *_ in compiled_events}
    assert {"transition", "fault", "limit"} <= kinds  # the scenario exercised them all


def test_the_scenario_outlasts_a_block_of_noise(both):
    (python, _, _), _ = both
    assert len(python) * 3 > 2 * NOISE_BLOCK  # the refill was crossed more than once


def test_standing_idle_runs_compiled_and_never_moves_the_drives():
    rig = Rig(RigConfig())
    for _ in range(500):
        rig.tick()
        assert (rig.last_command.tau1, rig.last_command.tau2) == (0.0, 0.0)
    assert rig.ran_compiled
    assert rig.safety_state == (SafetyState.IDLE, None)
    assert rig.truth.tau_motor1 == rig.truth.tau_motor2 == 0.0


def test_steady_walking_runs_compiled():
    rig = Rig(RigConfig())
    rig.set_world(PRESETS["water"])
    rig.start_walking()
    compiled = 0
    for _ in range(5000):
        rig.tick()
        compiled += rig.ran_compiled
    assert compiled > 4900


def test_short_stalls_between_compiled_ticks_never_add_up_to_a_drive_timeout():
    """Each compiled tick sends the drives a fresh command, so the command's age starts
    again from zero after it; stalls shorter than the timeout never cut the torque however
    many there are (they once added up, and the 20th dropped tick of a session did)."""
    rig = Rig(RigConfig())
    rig.set_world(PRESETS["water"])
    rig.start_walking()
    timeout_ticks = round(rig.config.exo.command_timeout_s / rig.dt_s)
    for _ in range(3 * timeout_ticks):
        for _ in range(200):
            rig.tick()
        assert rig.ran_compiled
        rig.coast(timeout_ticks // 2)
        assert not rig.drives_timed_out
    rig.coast(timeout_ticks + 1)  # one stall longer than the timeout does cut them
    assert rig.drives_timed_out


def test_reading_the_objects_brings_them_up_to_date():
    rig = Rig(RigConfig())
    rig.start_walking()
    for _ in range(4500):  # past the first stride learned
        rig.tick()
    assert rig.ran_compiled
    snap = rig.snapshot
    truth = rig.robot.truth  # leaves the kernel: the objects take its state
    assert (truth.theta1, truth.theta2) == snap.theta
    assert rig.controller.tau_ref == snap.tau_ref
    assert rig.robot.subject.strides_completed == rig.strides_completed >= 1
    assert rig.t_s == snap.t_s
    rig.tick()
    assert rig.ran_compiled  # and the kernel takes them back for the next tick


def test_a_broken_reading_mid_walk_is_the_python_supervisors_fault():
    rig = Rig(RigConfig())
    rig.start_walking()
    for _ in range(3000):
        rig.tick()
    assert rig.ran_compiled
    rig.inject_fault("loadcell_nan", "knee")
    rig.tick()  # the frame read in this tick is still good
    rig.tick()
    assert rig.safety_state[0] is SafetyState.FAULT
    assert "non-finite tau_int2" in rig.safety_state[1]
    assert not rig.ran_compiled


@pytest.mark.parametrize("joint", ["hip", "knee"])
def test_a_sensor_frozen_for_one_frame_then_repaired_still_faults(joint):
    """The stale frame counted before a repair belongs to the fault: the kernel must not
    take over with it pending (Python counts its second stale frame and faults)."""
    states = []
    for compiled in (False, True):
        rig = Rig(RigConfig(), compiled=compiled)
        rig.start_walking()
        for _ in range(3063):
            rig.tick()
        rig.inject_fault("encoder_frozen", joint)
        rig.tick()
        rig.tick()
        rig.clear_faults()
        rig.tick()
        states.append(rig.safety_state)
    assert states[0] == states[1]
    assert states[1][0] is SafetyState.FAULT
    assert "frozen encoder_seq" in states[1][1]


def test_configurations_the_kernel_does_not_cover_stay_in_python():
    ideal = RigConfig(exo=ExoParameters(transparent=True))
    paper_drag = RigConfig(
        controller=dataclasses.replace(RigConfig().controller, drag_model="paper")
    )
    for config in (ideal, paper_drag):
        rig = Rig(config)
        rig.start_walking()
        for _ in range(2000):
            rig.tick()
        assert not rig.ran_compiled
        assert math.isfinite(rig.snapshot.tau_ref[0])


worlds = st.builds(
    lambda g, rho, log_mu: Environment("custom", "Custom", g, rho, 10.0**log_mu),
    st.floats(0.0, 50.0),
    st.floats(0.0, 3000.0),
    st.floats(-6.0, 5.0),
)


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(first=worlds, second=worlds, switch_at=st.integers(1, 2500), seed=st.integers(0, 99))
def test_for_any_custom_worlds_both_ticks_agree(first, second, switch_at, seed):
    traces = []
    for compiled in (False, True):
        rig = Rig(RigConfig(seed=seed), compiled=compiled)
        rig.set_world(first)
        rig.start_walking()
        rows = []
        for n in range(3000):
            if n == switch_at:
                rig.set_world(second)
            rig.tick()
            cmd, truth = rig.last_command, rig.truth
            rows.append((cmd.tau1, cmd.tau2, truth.theta1, truth.theta2, truth.tau_muscle1))
        events = [(e.t_s, e.kind, e.cause) for e in rig.safety.events]
        traces.append((np.array(rows), events))
    (python, python_events), (compiled, compiled_events) = traces
    assert python.tobytes() == compiled.tobytes()
    assert compiled_events == python_events
