"""The rig in its own process: what happens when either side dies, the e-stop under a
flood of commands, and what the rig reports of its scheduling."""

import os
import re
import resource
import signal
import threading
import time
from pathlib import Path

import pytest

from app.server.runtime import Runtime
from exo_core.rig.safety import SafetyTransitionError
from tests.server.conftest import ON_BOTH_STORES, make_subject, start_walking
from tests.support import gone as _gone
from tests.support import wait_for

CAP_IPC_LOCK, CAP_SYS_NICE = 14, 23  # bits of the capability sets (linux/capability.h)


def _permitted(capability: int, limit: int, needed: int | None) -> bool:
    """Whether this process may do what ``capability`` allows: it holds the capability,
    or its resource ``limit`` reaches ``needed`` (None: only no limit will do); the rig
    inherits both."""
    status = Path("/proc/self/status").read_text()
    effective = int(re.search(r"^CapEff:\s*([0-9a-f]+)", status, re.M).group(1), 16)
    soft = resource.getrlimit(limit)[0]
    unlimited = soft == resource.RLIM_INFINITY
    return bool(effective >> capability & 1) or unlimited or (needed is not None and soft >= needed)


def test_health_reports_the_rig_process_and_its_scheduling(client):
    health = client.get("/api/health").json()
    rig = health["rig"]
    assert health["status"] == "ok"
    assert rig["alive"] and rig["phase"] == "running" and rig["pid"] != os.getpid()
    assert rig["scheduler"] in ("SCHED_FIFO", "SCHED_OTHER")
    if _permitted(CAP_SYS_NICE, resource.RLIMIT_RTPRIO, 80):
        assert rig["scheduler"] == "SCHED_FIFO" and rig["priority"] == 80
    else:  # e.g. a container without --cap-add SYS_NICE: normal priority, and it says so
        assert rig["scheduler"] == "SCHED_OTHER"
    if _permitted(CAP_IPC_LOCK, resource.RLIMIT_MEMLOCK, None):  # the rig locks ~500 MB
        assert rig["memory_locked"] is True
    assert rig["host_timeout_ms"] == 100.0  # the product's default
    for key in ("p99_tick_late_ms", "p999_tick_late_ms"):
        assert health["loop"][key] >= 0.0


@pytest.fixture
def realtime_asked(settings):
    """The real-time settings a user gives: another priority, one CPU, no memory lock."""
    settings.rt_priority, settings.rt_cpus, settings.rt_lock_memory = 42, [0], False
    return settings


def test_the_rig_runs_with_the_real_time_settings_asked(realtime_asked, client):
    rig = client.get("/api/health").json()["rig"]
    assert rig["cpus"] == [0]
    assert rig["memory_locked"] is False  # not asked for, so not done
    with open(f"/proc/{rig['pid']}/status") as status:
        allowed = re.search(r"^Cpus_allowed_list:\s*(\S+)", status.read(), re.M).group(1)
    assert allowed == "0"  # the kernel's own word
    if _permitted(CAP_SYS_NICE, resource.RLIMIT_RTPRIO, 42):
        assert rig["scheduler"] == "SCHED_FIFO" and rig["priority"] == 42
        assert os.sched_getscheduler(rig["pid"]) == os.SCHED_FIFO
        assert os.sched_getparam(rig["pid"]).sched_priority == 42
    else:
        assert rig["scheduler"] == "SCHED_OTHER"


def test_a_killed_rig_is_reported_at_once_refuses_motion_and_a_reset_starts_a_fresh_one(client):
    start_walking(client)
    client.put("/api/session/environment", json={"environment": "honey"})
    pid = client.get("/api/health").json()["rig"]["pid"]
    os.kill(pid, signal.SIGKILL)
    # The server waits on the process itself (its sentinel), not on a poll or a timeout.
    wait_for(lambda: not client.get("/api/health").json()["rig"]["alive"], what="reported")

    health = client.get("/api/health").json()
    assert health["status"] == "rig_stopped"
    assert health["rig"]["exit"] == "killed by SIGKILL"
    assert health["safety"]["state"] == "fault" and "rig process" in health["safety"]["cause"]
    state = client.get("/api/state").json()
    assert state["rig_alive"] is False and state["fresh"] is False
    for method, path, body in [
        ("POST", "/api/session/start", None),
        ("POST", "/api/session/stop", None),
        ("PUT", "/api/session/environment", {"environment": "water"}),
        ("PUT", "/api/session/settings", {"walking_speed_m_s": 0.8}),
        ("POST", "/api/sim/faults", {"type": "loadcell_nan", "joint": "hip"}),
        ("POST", "/api/estop", None),
    ]:
        response = client.request(method, path, json=body)
        assert response.status_code == 503, (path, response.text)
        assert "POST /api/estop/reset starts a fresh rig" in response.json()["detail"]
    assert client.get("/api/session").json()["walking"] is False

    reset = client.post("/api/estop/reset")
    assert reset.status_code == 200, reset.text
    health = client.get("/api/health").json()
    assert health["rig"]["alive"] and health["rig"]["pid"] != pid
    assert health["rig"]["restarts"] == 1 and health["safety"]["state"] == "idle"
    assert client.get("/api/session").json()["environment"]["slug"] == "earth"
    start_walking(client)
    assert client.get("/api/state").json()["fresh"] is True


@ON_BOTH_STORES
def test_a_rig_that_dies_during_a_trial_interrupts_it(client):
    """The fresh rig a reset starts renders Earth: the trial's presentation is lost, so
    it is interrupted (left out of scoring), not left to end as if presented in full."""
    subject = make_subject(client)
    start_walking(client)
    body = {"subject_id": subject, "trial_duration_s": 2.0, "reveal": "after_each"}
    sid = client.post("/api/blind-sessions", json=body).json()["id"]
    assert client.post(f"/api/blind-sessions/{sid}/next").status_code == 200
    os.kill(client.get("/api/health").json()["rig"]["pid"], signal.SIGKILL)
    trials = wait_for(
        lambda: (
            (t := client.get(f"/api/blind-sessions/{sid}").json()["trials"])[0]["status"]
            == "interrupted"
            and t
        ),
        what="trial 0 interrupted",
    )
    assert trials[1]["status"] == "pending"
    time.sleep(2.2)  # past the trial's time: nothing ends it as presented
    assert client.get(f"/api/blind-sessions/{sid}").json()["trials"][0]["status"] == "interrupted"
    # after_each: not blinded once the interrupted world is gone (on a loaded machine the
    # housekeeper may take a moment past its period to release it).
    wait_for(lambda: client.get("/api/session").json()["blind"] is None, what="no blind scope")
    assert client.post("/api/estop/reset").status_code == 200
    start_walking(client)
    assert client.post(f"/api/blind-sessions/{sid}/next").json()["n"] == 1


def test_an_estop_acts_within_two_ticks_while_a_thousand_commands_flood_the_channel(client):
    """16 threads keep the command channel full until the e-stop has been answered, so
    it is pressed behind whatever they queued; the calls that came after it are refused
    (the rig is in ESTOP), which shows the channel was still busy when it acted."""
    start_walking(client)
    runtime: Runtime = client.app.state.runtime
    done, refused = [0], [0]
    lock = threading.Lock()
    pressed = threading.Event()

    def flood() -> None:
        while not pressed.is_set():
            try:
                runtime.start_walking()  # each crosses the channel and waits for its reply
            except SafetyTransitionError:  # after the e-stop: start refused
                with lock:
                    refused[0] += 1
            with lock:
                done[0] += 1

    threads = [threading.Thread(target=flood) for _ in range(16)]
    for thread in threads:
        thread.start()
    wait_for(lambda: done[0] > 50, what="the flood to be under way")
    estop = client.post("/api/estop", json={"cause": "during a flood"}).json()
    pressed.set()
    for thread in threads:
        thread.join(30.0)
    assert refused[0] >= 1  # commands the flood had queued ran after the e-stop
    assert estop["applied"] is True
    assert 1 <= estop["applied_after_ticks"] <= 2
    assert estop["state"] == "estop"


def test_a_killed_server_leaves_a_rig_that_ramps_to_zero_and_exits(serve):
    server = serve()
    assert server.client.post("/api/session/start").status_code == 200
    server.client.put("/api/session/environment", json={"environment": "jupiter"})
    wait_for(lambda: max(map(abs, server.client.get("/api/state").json()["tau_motor"])) > 2.0)
    pid = server.client.get("/api/health").json()["rig"]["pid"]
    server.kill()
    wait_for(lambda: _gone(pid), timeout_s=3.0, what=f"rig process {pid} to exit")
    # The rig's own last word (its stderr is the server's log): the torque it reached.
    line = wait_for(
        lambda: re.search(r"exoworlds rig: host lost: .*", server.output()), what="its report"
    ).group(0)
    torques = [float(t) for t in re.search(r"torque (\S+) / (\S+) Nm", line).groups()]
    ramp_ms = float(re.search(r"after \d+ ms \((\d+) ms of robot time\)", line).group(1))
    assert all(abs(t) < 1e-3 for t in torques), line
    # The supervisor's 0.2 s ramp and the actuators' lag, in the robot's time (a busy
    # machine may take longer on the wall clock, the robot coasting meanwhile).
    assert ramp_ms <= 300.0, line
    assert "drives off" in line


def test_sigterm_stops_the_server_and_its_rig(serve):
    server = serve()
    pid = server.client.get("/api/health").json()["rig"]["pid"]
    # uvicorn shuts down cleanly, then re-raises the signal: the exit status is -15.
    assert server.stop() in (0, -signal.SIGTERM)
    assert "Application shutdown complete" in server.output()
    wait_for(lambda: _gone(pid), timeout_s=3.0, what=f"rig process {pid} to exit")
    assert "exoworlds rig: the server is stopping" in server.output()


def test_the_rig_stops_itself_when_the_heartbeat_stops(serve):
    """A server that hangs (SIGSTOP) is as lost as a dead one: after its host timeout
    without a heartbeat the rig ramps down and exits; the server, resumed, says so."""
    server = serve()
    assert server.client.post("/api/session/start").status_code == 200
    pid = server.client.get("/api/health").json()["rig"]["pid"]
    server.process.send_signal(signal.SIGSTOP)
    wait_for(lambda: _gone(pid), timeout_s=3.0, what=f"rig process {pid} to exit")
    server.process.send_signal(signal.SIGCONT)
    health = wait_for(
        lambda: (h := server.client.get("/api/health").json())["status"] == "rig_stopped" and h
    )
    assert health["rig"]["exit"] == "stopped: host lost"
    assert re.search(r"host lost: no heartbeat from the server for \d+ ms", server.output())


def test_a_rig_stopped_for_seconds_drops_the_ticks_and_does_not_replay_them(client):
    """The catch-up logic of the docs: once the loop wakes 1.5 s late, the missed ticks
    are dropped and counted, the robot coasts through the first second of them (beyond
    that the clock is rebased), the drives have timed out (control lost: a fault), the
    stall is measured as the host's (a stopped process is on no CPU), and the loop is on
    time again."""
    start_walking(client)
    pid = client.get("/api/health").json()["rig"]["pid"]
    before = client.get("/api/health").json()["loop"]
    os.kill(pid, signal.SIGSTOP)
    time.sleep(1.5)
    os.kill(pid, signal.SIGCONT)
    wait_for(lambda: client.get("/api/state").json()["safety_state"] == "fault")
    # On time again: the clock was rebased, so the lag is back under a few ticks.
    health = wait_for(
        lambda: (h := client.get("/api/health").json())["loop"]["sim_lag_ms"] < 5.0 and h,
        what="the loop on time again",
    )
    loop = health["loop"]
    assert health["rig"]["alive"]  # 1.5 s without ticks is no reason to exit
    assert loop["dropped_ticks"] - before["dropped_ticks"] >= 1400
    assert loop["worst_tick_late_ms"] >= 1400
    assert loop["sim_lag_ms"] < 5.0 and loop["running"]
    assert loop["rate_hz"] > 0
    events = client.get("/api/safety-events").json()[::-1]  # oldest first
    faults = [e for e in events if e["kind"] == "fault"]
    assert re.fullmatch(
        r"no torque command for 1\d{3} ms: drives disabled by their timeout \(50 ms\)",
        faults[0]["cause"],
    )
    stalls = [e["cause"] for e in events if e["cause"].startswith(("host stall", "rig stall"))]
    assert len(stalls) == 1 and stalls[0].startswith("host stall: no tick for 1"), stalls
    assert client.get("/api/health").json()["timing"]["host_stalls"] == 1
