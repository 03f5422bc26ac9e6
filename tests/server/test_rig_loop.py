"""The rig process's loop in this process, on a simulated clock: its timing policy with
the real rig, shared memory and outbox, stalls made exactly as long as asked (a sleep
that takes longer), so nothing here depends on how busy the machine is."""

import gc
import threading
from multiprocessing import Pipe

import pytest

from app.server.rig_process.child import Outbox, RigLoop
from app.server.rig_process.shared import SLOT, SharedRig
from app.server.rig_process.stalls import StallMeter
from exo_core.model.environments import PRESETS
from exo_core.rig.rig import Rig, RigConfig
from exo_core.rig.safety import SafetyState

MS = 1_000_000


class SimulatedTime:
    """The loop's clock and sleep: time moves 2 us a reading and as long as a sleep asks,
    plus a stall added to the sleep of a given tick; ``at`` runs an action at a tick."""

    def __init__(self):
        self.ns = 1_000 * MS
        self.cpu_ns = 0  # the rig's CPU time: a sleeping rig uses none
        self.sleeps = 0
        self.stalls: dict[int, int] = {}
        self.actions: dict[int, callable] = {}

    def clock(self) -> int:
        self.ns += 2_000
        self.cpu_ns += 2_000
        return self.ns

    def sleep(self, seconds: float) -> None:
        self.sleeps += 1
        self.ns += round(seconds * 1e9) + self.stalls.pop(self.sleeps, 0)
        action = self.actions.pop(self.sleeps, None)
        if action is not None:
            action()


class Harness:
    """A walking rig (honey) in a RigLoop on :class:`SimulatedTime`."""

    def __init__(self):
        self.time = SimulatedTime()
        self.rig = Rig(RigConfig())
        self.rig.set_world(PRESETS["honey"])
        self.rig.start_walking()
        self.shared = SharedRig.create()
        self.shared["host_timeout_ns"] = 10**15  # no server here, so no heartbeat to watch
        self.commands, self._command_end = Pipe(duplex=False)
        self._events_in, events_out = Pipe(duplex=False)
        self.stop = threading.Event()
        self.loop = RigLoop(
            self.rig,
            self.shared,
            self.commands,
            Outbox(events_out),
            self.stop,
            clock=self.time.clock,
            sleep=self.time.sleep,
            stalls=StallMeter(cpu_clock=lambda: self.time.cpu_ns, steal=lambda: 0),
        )
        self.events = []

    def at(self, tick: int, action) -> None:
        self.time.actions[tick] = action

    def run(self, ticks: int) -> None:
        """Run until tick ``ticks``, then stop as SIGTERM does; collect what it sent."""
        self.at(ticks, self.stop.set)
        try:
            self.loop.run()
        finally:
            gc.enable()  # the loop turned the collector off for the process
            gc.unfreeze()
        while self._events_in.poll():
            message = self._events_in.recv()
            if message[0] == "events":
                self.events += message[1]

    def causes(self, kind: str) -> list[str]:
        return [e.cause for e in self.events if e.kind == kind]

    def close(self) -> None:
        self.shared.unlink()
        self.shared.close()


@pytest.fixture
def harness():
    made = Harness()
    yield made
    made.close()


def test_a_12_ms_stall_is_a_warning_and_no_fault(harness):
    harness.time.stalls[2000] = 12 * MS
    states = []
    harness.at(2003, lambda: states.append(harness.rig.safety_state))
    harness.run(4000)
    assert states == [(SafetyState.ACTIVE, None)]
    assert harness.causes("fault") == []
    (degraded,) = harness.causes("timing")
    assert degraded.startswith("timing degraded: worst stall 12.0 ms")
    status = harness.shared
    assert status["degraded_since_ns"] > 0 and status["degraded_episodes"] == 1
    assert status["window_worst_stall_ns"] >= 12 * MS
    assert status["overruns"] == 1 and status["host_stalls"] == 0


def test_a_stall_past_the_drive_timeout_is_a_fault_with_the_torque_off_at_once(harness):
    harness.time.stalls[2000] = 62 * MS
    seen = {}

    def first_tick_after():
        row = harness.shared.latest()
        seen["tick"] = row
        seen["state"] = harness.rig.safety_state

    harness.at(2001, first_tick_after)
    harness.run(2600)
    state, cause = seen["state"]
    assert state is SafetyState.FAULT
    assert cause == "no torque command for 63 ms: drives disabled by their timeout (50 ms)"
    row = seen["tick"]  # the first tick the loop ran on waking
    assert row[SLOT["drives_on"]] == 0.0 and row[SLOT["drives_timed_out"]] == 1.0
    assert row[SLOT["tau_motor_hip"]] == row[SLOT["tau_motor_knee"]] == 0.0
    stalls = [c for c in harness.causes("timing") if c.startswith(("host stall", "rig stall"))]
    assert len(stalls) == 1 and stalls[0].startswith("host stall: no tick for 63 ms")
    assert "on a CPU for 0.0 ms of it (0.0 %)" in stalls[0]
    assert harness.shared["host_stalls"] == 1


def test_a_stall_in_which_the_rig_was_busy_is_the_rigs(harness):
    def busy():
        harness.time.cpu_ns += 60 * MS  # the rig itself computing through the stall

    harness.time.stalls[2000] = 62 * MS
    harness.at(2000, busy)
    harness.run(2300)
    stalls = [c for c in harness.causes("timing") if c.startswith(("host stall", "rig stall"))]
    assert len(stalls) == 1 and stalls[0].startswith("rig stall: no tick for 63 ms")
    assert stalls[0].endswith("the rig itself was busy")
    assert harness.shared["rig_stalls"] == 1 and harness.shared["host_stalls"] == 0


def test_an_estop_acts_within_two_ticks_during_a_degraded_episode(harness):
    harness.time.stalls[2000] = 12 * MS
    requested = {}

    def press():
        requested["degraded"] = harness.shared["degraded_since_ns"] > 0
        harness.shared.request_estop("operator", harness.time.ns)

    harness.at(2500, press)
    harness.run(3000)
    assert requested == {"degraded": True}
    shared = harness.shared
    assert shared["estop_applied"] == 1
    assert 1 <= shared["estop_applied_ticks"] - shared["estop_request_ticks"] <= 2
    assert harness.rig.safety_state[0] is SafetyState.ESTOP


def test_a_loop_below_half_its_rate_for_a_second_is_a_protective_stop(harness):
    for tick in range(1000, 2200):
        harness.time.stalls[tick] = 1_200_000  # every tick 1.2 ms late: far from any timeout
    states = []
    harness.at(1400, lambda: states.append(harness.rig.safety_state[0]))
    harness.at(2250, lambda: states.append(harness.rig.safety_state[0]))
    harness.run(2300)
    assert states == [SafetyState.ACTIVE, SafetyState.FAULT]
    faults = harness.causes("fault")
    assert len(faults) == 1 and faults[0].startswith("control lost: the loop ran 500 ticks")
    assert harness.causes("timing")[0].startswith("timing degraded")  # 100 % late


def test_the_operators_loop_stall_is_logged_as_injected_not_measured(harness):
    harness.at(2000, lambda: harness.loop._inject_fault("loop_stall", "hip", 70.0))
    harness.run(2400)
    # Only the loss of control: drives that cut their torque are not drives that fail to
    # follow their command.
    assert harness.causes("fault") == [
        "injected by the operator: loop_stall (70)",
        "no torque command for 70 ms: drives disabled by their timeout (50 ms)",
    ]
    assert not [c for c in harness.causes("timing") if c.startswith(("host", "rig"))]
    assert harness.shared["host_stalls"] == harness.shared["rig_stalls"] == 0
