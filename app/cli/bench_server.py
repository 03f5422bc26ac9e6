"""``exoworlds bench server``: the server under a therapist's load, measured from outside.

Starts ``exoworlds serve`` as a subprocess (fresh data dir, a free port, the 3D viewer
on), starts walking in honey, opens ``--browsers`` headless Chromium tabs on the console
with its 3D view showing (as a therapist leaves it), connects a telemetry WebSocket at
50 Hz, sends 100 ``GET /api/state`` a second on absolute deadlines for ``--duration``
seconds, then presses the e-stop 20 times (reset and walk again between them). It
reports the rig's timing from ``/api/health``: its lateness histogram, and the timing
policy's counters (README, "Timing"), which the rig keeps for every event since it
started: protective stops (those on waking from a host stall apart, each with the
stall's figures from the safety log), degraded episodes and seconds degraded, late
ticks, the worst stall; and the e-stop's latency as the server measured it (request
received to the first tick that applied it), the machine's steal time, the telemetry
and viewer rates, the REST latency and the resident memory of each process.
"""

import json
import math
import os
import secrets
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
from websockets.sync.client import connect

REQUESTS_PER_S = 100
TELEMETRY_HZ = 50
STARTUP_TIMEOUT_S = 60.0
STARTUP_RESETS = 10
ESTOPS = 20
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--no-first-run"]


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def rss_mb(pid: int) -> float:
    """Resident set size of process ``pid`` (MB), from /proc; 0 if it has gone."""
    try:
        lines = Path(f"/proc/{pid}/status").read_text().splitlines()
    except FileNotFoundError:
        return 0.0
    for line in lines:
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return 0.0


def steal_s() -> float:
    """CPU time the hypervisor took from this virtual machine so far (s), from /proc/stat:
    a guest cannot meet a deadline while its virtual CPU is not running at all."""
    fields = Path("/proc/stat").read_text().splitlines()[0].split()
    return int(fields[8]) / os.sysconf("SC_CLK_TCK") if len(fields) > 8 else 0.0


def _descendants(pid: int) -> list[int]:
    """Every process below ``pid``, from /proc."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            children.setdefault(int(stat.rsplit(")", 1)[1].split()[1]), []).append(int(entry.name))
    found, stack = [], [pid]
    while stack:
        for child in children.get(stack.pop(), []):
            found.append(child)
            stack.append(child)
    return found


def start_server(data_dir: Path, port: int, token: str, log: Path, rt_cpus: str | None):
    """``exoworlds serve`` on ``port``; returns once ``/api/health`` answers."""
    command = [
        sys.executable, "-m", "app.cli", "serve",
        "--port", str(port),
        "--data-dir", str(data_dir),
        f"--token={token}",  # one word: a generated token may begin with "-"
    ]  # fmt: skip
    if rt_cpus is not None:
        command += ["--rt-cpus", rt_cpus]
    with log.open("wb") as out:
        server = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    while time.monotonic() < deadline:
        if server.poll() is not None:
            raise RuntimeError(f"server exited with {server.returncode}:\n{log.read_text()}")
        try:
            if httpx.get(f"http://127.0.0.1:{port}/api/health", timeout=1.0).is_success:
                return server
        except httpx.TransportError:
            pass
        time.sleep(0.1)
    server.kill()
    raise RuntimeError(f"server did not answer within {STARTUP_TIMEOUT_S:g} s")


def _telemetry(url: str, stop: threading.Event, frames: list[int]) -> None:
    with connect(url) as ws:
        while not stop.is_set():
            ws.recv(timeout=2.0)
            frames[0] += 1


class Browsers:
    """``n`` tabs of one headless Chromium on the console, each with its 3D view on."""

    def __init__(self, n: int, console_url: str, profile: Path, cpus: set[int] | None):
        self._driver = self._context = None
        self.pids: list[int] = []
        if n == 0:
            return
        try:
            from playwright.sync_api import sync_playwright
        except ImportError as error:
            raise RuntimeError(
                "--browsers needs Playwright (pip install -e '.[test]') and Chromium"
            ) from error
        if not Path(CHROMIUM).exists():
            raise RuntimeError(
                f"--browsers needs Chromium at {CHROMIUM} (apt-get install chromium)"
            )
        self._driver = sync_playwright().start()
        if cpus is not None:  # Chromium inherits the driver's affinity
            for pid in _descendants(os.getpid()):
                os.sched_setaffinity(pid, cpus)
        self._context = self._driver.chromium.launch_persistent_context(
            str(profile), executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True,
            viewport={"width": 1366, "height": 768},
        )  # fmt: skip
        for _ in range(n):
            page = self._context.new_page()
            page.add_init_script("localStorage.setItem('exoworlds.viewer', 'on')")
            page.goto(console_url)
            page.wait_for_selector("#viewer:not([hidden])", timeout=30_000)
        self.pids = _descendants(os.getpid())

    def rss_mb(self) -> float:
        return sum(rss_mb(pid) for pid in self.pids)

    def close(self) -> None:
        if self._context is not None:
            self._context.close()
            self._driver.stop()


def _cpu_set(text: str | None) -> set[int] | None:
    return None if text is None else {int(part) for part in text.split(",")}


def bench_server(
    duration_s: float, browsers: int, rt_cpus: str | None = None, browser_cpus: str | None = None
) -> dict:
    token = secrets.token_urlsafe(24)
    port = free_port()
    with tempfile.TemporaryDirectory(prefix="exoworlds-bench-") as tmp:
        tmp = Path(tmp)
        log = tmp / "server.log"
        server = start_server(tmp / "data", port, token, log, rt_cpus)
        try:
            cpus = _cpu_set(browser_cpus)
            result = _measure(server, port, token, duration_s, browsers, cpus, tmp)
            result["rt_cpus"], result["browser_cpus"] = rt_cpus, browser_cpus
            if result["protective_stops"] or not result["rig_alive_at_end"]:
                result["server_log_tail"] = (tmp / "server.log").read_text().splitlines()[-30:]
            return result
        finally:
            server.send_signal(signal.SIGTERM)
            try:
                server.wait(15.0)
            except subprocess.TimeoutExpired:
                server.kill()
                server.wait()


def _measure(server, port, token, duration_s, n_browsers, browser_cpus, tmp: Path) -> dict:
    base = f"http://127.0.0.1:{port}"
    headers = {"Authorization": f"Bearer {token}"}
    with httpx.Client(base_url=base, headers=headers, timeout=5.0) as client:
        walking = client.post("/api/session/start")
        for _ in range(STARTUP_RESETS):
            if walking.status_code == 200:
                break
            # The rig faulted before the run began (a stall of a busy machine while it
            # started): that is not the run's; reset, as a therapist would, and walk.
            time.sleep(0.3)
            client.post("/api/estop/reset")
            walking = client.post("/api/session/start")
        if walking.status_code != 200:
            raise RuntimeError(f"the server refused to start walking: {walking.text}")
        client.put("/api/session/environment", json={"environment": "honey"}).raise_for_status()
        rig_pid = client.get("/api/health").json().get("rig", {}).get("pid")
        console = f"{base}/?token={token}"
        browsers = Browsers(n_browsers, console, tmp / "chromium", browser_cpus)
        try:
            before = client.get("/api/health").json()
            lateness_before = client.get("/api/health/lateness").json()["ticks"]
            before_robot_t = client.get("/api/state").json()["t_s"]
            stolen_before = steal_s()
            stop, frames = threading.Event(), [0]
            ws_url = f"ws://127.0.0.1:{port}/api/telemetry?token={token}&rate_hz={TELEMETRY_HZ}"
            listener = threading.Thread(target=_telemetry, args=(ws_url, stop, frames))
            listener.start()
            latencies_ms: list[float] = []
            viewer_hz: list[float] = []
            period = 1.0 / REQUESTS_PER_S
            started = time.perf_counter()
            deadline, next_sample = started, started + 5.0
            while (now := time.perf_counter()) - started < duration_s:
                if now < deadline:
                    time.sleep(deadline - now)
                sent = time.perf_counter()
                client.get("/api/state").raise_for_status()
                latencies_ms.append((time.perf_counter() - sent) * 1e3)
                deadline += period
                if sent >= next_sample:
                    viewer_hz.append(client.get("/api/viewer").json()["rate_hz"])
                    next_sample += 5.0
            elapsed = time.perf_counter() - started
            # And once at the end, so that a run shorter than a sample's period has one.
            viewer_hz.append(client.get("/api/viewer").json()["rate_hz"])
            stop.set()
            listener.join(5.0)
            after = client.get("/api/health").json()
            lateness = client.get("/api/health/lateness").json()
            stolen = steal_s() - stolen_before
            events = client.get("/api/safety-events", params={"limit": 10_000}).json()
            rss = {
                "server": rss_mb(server.pid),
                "rig": rss_mb(rig_pid) if rig_pid else None,
                "browsers": browsers.rss_mb(),
            }
        finally:
            browsers.close()
        estops = _estops(client)
    start_t = before_robot_t
    faults = [e for e in events if e["kind"] == "fault" and e["t_s"] >= start_t]
    host_stalls = [
        e["cause"] for e in events if e["cause"].startswith("host stall") and e["t_s"] >= start_t
    ]
    loop, timing, timing_before = after["loop"], after["timing"], before["timing"]

    def counted(key: str) -> int:
        return timing[key] - timing_before[key]

    stops = counted("protective_stops")
    host_stops = counted("host_stall_stops")
    latencies_ms.sort()
    return {
        "duration_s": round(elapsed, 1),
        "browsers": n_browsers,
        "scheduler": after.get("rig", {}).get("scheduler"),
        "rig_alive_at_end": after.get("rig", {}).get("alive", True),
        "rig_exit": after.get("rig", {}).get("exit"),
        "vm_steal_s": round(stolen, 2),
        "protective_stops": stops,
        "protective_stops_host_stall": host_stops,
        "protective_stops_other": stops - host_stops,
        "host_stalls": host_stalls,
        "fault_causes": sorted({e["cause"] for e in faults})[:5],
        "degraded_episodes": counted("episodes"),
        "degraded_s": round(timing["degraded_s"] - timing_before["degraded_s"], 1),
        "late_ticks": counted("late_ticks"),
        "worst_stall_ms": _quantile_ms(lateness, lateness_before, 1.0),
        "dropped_ticks": loop["dropped_ticks"] - before["loop"]["dropped_ticks"],
        "tick_rate_hz": (loop["ticks"] - before["loop"]["ticks"]) / elapsed,
        "worst_tick_late_ms": loop["worst_tick_late_ms"],
        "worst_heartbeat_age_ms": loop.get("worst_heartbeat_age_ms"),
        "p99_tick_late_ms": _quantile_ms(lateness, lateness_before, 0.99),
        "p999_tick_late_ms": _quantile_ms(lateness, lateness_before, 0.999),
        "estop_latency_ms": estops["latency_ms"],
        "estop_latency_ticks": estops["ticks"],
        "telemetry_hz": frames[0] / elapsed,
        "viewer_hz": statistics.mean(viewer_hz),
        "viewer_hz_min": min(viewer_hz),
        "requests": len(latencies_ms),
        "rest_p50_ms": statistics.median(latencies_ms),
        "rest_p99_ms": statistics.quantiles(latencies_ms, n=100)[98],
        "rest_max_ms": latencies_ms[-1],
        "rss_mb": rss,
        "cpu_count": os.cpu_count(),
    }


def _quantile_ms(after: dict, before: list[int], q: float) -> float | None:
    """The ``q`` quantile of the run's tick lateness (ms, a bin's upper edge; None for the
    open last bin): the histogram after the run less the one before it."""
    counts = [a - b for a, b in zip(after["ticks"], before, strict=True)]
    total = sum(counts)
    if total == 0:
        return 0.0
    rank, seen = max(1, math.ceil(q * total)), 0
    for edge_us, count in zip(after["upper_edge_us"], counts, strict=True):
        seen += count
        if seen >= rank:
            return None if edge_us is None else edge_us / 1e3
    return None


def _estops(client: httpx.Client) -> dict:
    """Press the e-stop ESTOPS times while walking; the worst latency the server saw
    (None where the server does not report it)."""
    latencies, ticks = [], []
    for _ in range(ESTOPS):
        reply = client.post("/api/estop", json={"cause": "bench"}).json()
        if reply.get("latency_ms") is not None:
            latencies.append(reply["latency_ms"])
            ticks.append(reply["applied_after_ticks"])
        deadline = time.monotonic() + 5.0
        while client.post("/api/estop/reset").status_code != 200:  # 409 while it ramps
            if time.monotonic() > deadline:
                raise RuntimeError("the rig did not accept a reset within 5 s of an e-stop")
            time.sleep(0.05)
        client.post("/api/session/start").raise_for_status()
        time.sleep(0.1)
    return {
        "latency_ms": max(latencies) if latencies else None,
        "ticks": max(ticks) if ticks else None,
    }


def run(args) -> int:
    result = bench_server(args.duration, args.browsers, args.rt_cpus, args.browser_cpus)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        width = max(len(key) for key in result)
        for key, value in result.items():
            shown = f"{value:.4g}" if isinstance(value, float) else value
            print(f"{key:<{width}}  {shown}")
    return 0
