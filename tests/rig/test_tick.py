"""One tick, one implementation: the rig is a row of state, the batch is the rig's tick
over rows, and the objects are views that are never stale."""

import dataclasses
import math

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from exo_core.model.body import PAPER_SUBJECT, LegModel
from exo_core.model.environments import PRESETS, Environment
from exo_core.rig.batch import BatchRig
from exo_core.rig.layout import K, S
from exo_core.rig.plant import NOISE_BLOCK, ExoParameters
from exo_core.rig.rig import Rig, RigConfig
from exo_core.rig.safety import SafetyState
from exo_core.rig.tick import tick_rows


def _scenario(rig: Rig):
    """Everything an operator and a broken sensor can do; yields after every tick."""

    def ticks(n: int):
        for _ in range(n):
            rig.tick()
            yield

    rig.set_world(PRESETS["honey"])
    rig.start_walking()
    yield from ticks(2500)
    rig.set_world(PRESETS["jupiter"])
    yield from ticks(800)
    rig.set_world(PRESETS["peanut_butter"])  # mid-blend: the blend starts from the mix
    yield from ticks(3000)
    rig.set_world(PRESETS["water"])
    rig.set_walking_speed(1.0)
    rig.set_body_weight_support(0.85)
    yield from ticks(2500)
    rig.stop_walking()
    yield from ticks(1500)
    rig.start_walking()
    yield from ticks(1500)
    rig.coast(60)  # a stall past the drives' timeout: control lost, a fault
    yield from ticks(1)
    yield from ticks(400)
    rig.reset()
    rig.start_walking()
    yield from ticks(2000)
    rig.inject_fault("loadcell_nan", "hip")
    yield from ticks(300)
    rig.clear_faults()
    rig.reset()
    rig.start_walking()
    yield from ticks(1000)
    rig.inject_fault("actuator_stuck", "knee")
    yield from ticks(300)
    rig.clear_faults()
    rig.reset()
    rig.start_walking()
    yield from ticks(1000)
    rig.coast(40)  # a stall within the drives' timeout: late, and no fault
    yield from ticks(300)
    rig.estop("test")
    yield from ticks(400)
    rig.reset()
    rig.start_walking()
    yield from ticks(1500)


def _without_noise_position(state: np.ndarray) -> np.ndarray:
    """The state less the read position in the noise block, which depends on the
    block's size (when normals are drawn, never which)."""
    return np.delete(state, S.NOISE_AT, axis=-1)


def _trace(rig: Rig) -> tuple[np.ndarray, list]:
    rows = [_without_noise_position(rig.state) for _ in _scenario(rig)]
    events = [
        (e.t_s, e.kind, e.from_state, e.to_state, e.joint, e.cause) for e in rig.safety.events
    ]
    return np.array(rows), events


def test_a_rig_in_a_row_of_a_larger_array_is_the_same_rig():
    config = RigConfig(seed=3)
    alone = _trace(Rig(config))
    size = Rig(config).state.size
    states, noise = np.zeros((3, size)), np.zeros((3, 512))
    in_row = _trace(Rig(config, states[1], noise[1]))
    assert alone[0].tobytes() == in_row[0].tobytes()  # to the bit
    assert alone[1] == in_row[1]
    assert not states[0].any() and not states[2].any()
    kinds = {kind for _, kind, *_ in alone[1]}
    assert {"transition", "fault", "limit"} <= kinds  # the scenario exercised them all
    assert len(alone[0]) * 3 > 2 * NOISE_BLOCK  # and crossed a noise refill


def test_a_batch_row_is_the_rig_with_its_leg_and_seed_to_the_bit():
    legs = [PAPER_SUBJECT, LegModel.from_anthropometry(80.0, 1.85)]
    worlds = [PRESETS["honey"], PRESETS["moon"]]
    config = RigConfig(seed=11, exo=ExoParameters(substeps=2))
    batch = BatchRig(legs, worlds, config, seed=11)
    rigs = []
    for i, (leg, world) in enumerate(zip(legs, worlds, strict=True)):
        rig = Rig(dataclasses.replace(config, leg=leg, seed=11 + i))
        rig.set_world(world)
        rig.start_walking()
        rigs.append(rig)
    for _ in range(4500):  # past the first stride learned
        batch.step()
        for rig in rigs:
            rig.tick()
    for i, rig in enumerate(rigs):
        assert (
            _without_noise_position(batch.state[i]).tobytes()
            == _without_noise_position(rig.state).tobytes()
        )
    assert batch.strides.min() >= 1


def test_tick_rows_is_the_tick_of_each_row():
    rigs = [Rig(RigConfig(seed=seed)) for seed in (1, 2)]
    states = np.stack([r.state for r in rigs])
    noise = np.stack([r.robot.noise for r in rigs])
    legs = np.stack([r.legs for r in rigs])
    for rig in rigs:
        rig.start_walking()
    states = np.stack([r.state for r in rigs])
    for _ in range(500):
        tick_rows(states, rigs[0].constants, legs, noise, 0, 2)
        for rig in rigs:
            rig.tick()
    assert states.tobytes() == np.stack([r.state for r in rigs]).tobytes()


def test_the_views_show_the_latest_tick():
    rig = Rig(RigConfig())
    rig.start_walking()
    controller, robot = rig.controller, rig.robot  # kept across ticks: still current
    for _ in range(4500):
        rig.tick()
    snap = rig.snapshot
    assert (robot.truth.theta1, robot.truth.theta2) == snap.theta
    assert controller.tau_ref == snap.tau_ref
    assert robot.subject.strides_completed == rig.strides_completed >= 1
    assert robot.subject.phase == snap.gait_phase
    assert robot.read().t_s == rig.t_s == snap.t_s


def test_standing_idle_never_moves_the_drives():
    rig = Rig(RigConfig())
    for _ in range(500):
        rig.tick()
        assert (rig.last_command.tau1, rig.last_command.tau2) == (0.0, 0.0)
    assert rig.safety_state == (SafetyState.IDLE, None)
    assert rig.truth.tau_motor1 == rig.truth.tau_motor2 == 0.0


def test_short_stalls_never_add_up_to_a_drive_timeout():
    """Each tick sends the drives a fresh command, so the command's age starts again from
    zero after it; stalls shorter than the timeout never cut the torque however many
    there are (they once added up, and the 20th dropped tick of a session did)."""
    rig = Rig(RigConfig())
    rig.set_world(PRESETS["water"])
    rig.start_walking()
    timeout_ticks = round(rig.config.exo.command_timeout_s / rig.dt_s)
    for _ in range(3 * timeout_ticks):
        for _ in range(200):
            rig.tick()
        rig.coast(timeout_ticks // 2)
        assert not rig.drives_timed_out
    rig.coast(timeout_ticks + 1)  # one stall longer than the timeout does cut them
    assert rig.drives_timed_out


def test_a_broken_reading_mid_walk_faults_on_the_next_frame():
    rig = Rig(RigConfig())
    rig.start_walking()
    for _ in range(3000):
        rig.tick()
    rig.inject_fault("loadcell_nan", "knee")
    rig.tick()  # the frame read in this tick is still good
    assert rig.safety_state[0] is SafetyState.ACTIVE
    rig.tick()
    assert rig.safety_state[0] is SafetyState.FAULT
    assert "non-finite tau_int2" in rig.safety_state[1]


def test_a_sensor_frozen_for_one_frame_then_repaired_still_faults():
    """The stale frame counted before a repair belongs to the fault."""
    for joint in ("hip", "knee"):
        rig = Rig(RigConfig())
        rig.start_walking()
        for _ in range(3063):
            rig.tick()
        rig.inject_fault("encoder_frozen", joint)
        rig.tick()
        rig.tick()
        rig.clear_faults()
        rig.tick()
        assert rig.safety_state[0] is SafetyState.FAULT
        assert "frozen encoder_seq" in rig.safety_state[1]


def test_the_transparent_robot_and_the_papers_drag_tick_like_the_rest():
    ideal = RigConfig(exo=ExoParameters(transparent=True))
    paper_drag = RigConfig(
        controller=dataclasses.replace(RigConfig().controller, drag_model="paper")
    )
    for config, transparent, paper in ((ideal, 1.0, 0.0), (paper_drag, 0.0, 1.0)):
        rig = Rig(config)
        assert (rig.constants[K.TRANSPARENT], rig.constants[K.DRAG_MODEL]) == (transparent, paper)
        rig.set_world(PRESETS["honey"])
        rig.start_walking()
        for _ in range(2000):
            rig.tick()
        assert math.isfinite(rig.snapshot.tau_ref[0]) and rig.snapshot.drag != (0.0, 0.0)


worlds = st.builds(
    lambda g, rho, log_mu: Environment("custom", "Custom", g, rho, 10.0**log_mu),
    st.floats(0.0, 50.0),
    st.floats(0.0, 3000.0),
    st.floats(-6.0, 5.0),
)


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(first=worlds, second=worlds, switch_at=st.integers(1, 1500), seed=st.integers(0, 99))
def test_a_world_change_never_steps_the_command(first, second, switch_at, seed):
    """Whatever two worlds, the command moves at most the supervisor's rate per tick."""
    rig = Rig(RigConfig(seed=seed))
    rig.set_world(first)
    rig.start_walking()
    step = rig.constants[K.STEP1], rig.constants[K.STEP2]
    prev = rig.last_command
    for n in range(2000):
        if n == switch_at:
            rig.set_world(second)
        rig.tick()
        cmd = rig.last_command
        assert abs(cmd.tau1 - prev.tau1) <= step[0] + 1e-9
        assert abs(cmd.tau2 - prev.tau2) <= step[1] + 1e-9
        prev = cmd
