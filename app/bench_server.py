"""``exoworlds bench server``: the server under load, measured from outside.

Starts ``exoworlds serve`` as a subprocess (fresh data dir, free port, walking subject),
connects one telemetry WebSocket at 50 Hz, sends 100 ``GET /api/state`` a second on
absolute deadlines for ``--duration`` seconds, and reports the loop's timing from
``/api/health``, the REST latency percentiles, and the server's resident memory.
"""

import json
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
STARTUP_TIMEOUT_S = 30.0


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def rss_mb(pid: int) -> float:
    """Resident set size of process ``pid`` (MB), from /proc."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no VmRSS for process {pid}")


def start_server(data_dir: Path, port: int, token: str, log: Path) -> subprocess.Popen:
    """``exoworlds serve`` on ``port``; returns once ``/api/health`` answers."""
    command = [
        sys.executable,
        "-m",
        "app.cli",
        "serve",
        "--port",
        str(port),
        "--data-dir",
        str(data_dir),
        "--token",
        token,
        "--no-viewer",
    ]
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


def bench_server(duration_s: float) -> dict:
    token = secrets.token_urlsafe(24)
    port = free_port()
    with tempfile.TemporaryDirectory(prefix="exoworlds-bench-") as tmp:
        server = start_server(Path(tmp) / "data", port, token, Path(tmp) / "server.log")
        try:
            return _measure(server, port, token, duration_s)
        finally:
            server.send_signal(signal.SIGTERM)
            try:
                server.wait(10.0)
            except subprocess.TimeoutExpired:
                server.kill()
                server.wait()


def _measure(server: subprocess.Popen, port: int, token: str, duration_s: float) -> dict:
    base = f"http://127.0.0.1:{port}"
    headers = {"Authorization": f"Bearer {token}"}
    with httpx.Client(base_url=base, headers=headers, timeout=5.0) as client:
        walking = client.post("/api/session/start")
        if walking.status_code != 200:
            raise RuntimeError(f"the server refused to start walking: {walking.text}")
        rss_start = rss_mb(server.pid)
        before = client.get("/api/health").json()["loop"]
        stop, frames = threading.Event(), [0]
        ws_url = f"ws://127.0.0.1:{port}/api/telemetry?token={token}&rate_hz={TELEMETRY_HZ}"
        listener = threading.Thread(target=_telemetry, args=(ws_url, stop, frames), daemon=True)
        listener.start()
        latencies_ms: list[float] = []
        rss_samples = [rss_start]
        period = 1.0 / REQUESTS_PER_S
        started = time.perf_counter()
        deadline = started
        next_rss = started + 5.0
        while (now := time.perf_counter()) - started < duration_s:
            if now < deadline:
                time.sleep(deadline - now)
            sent = time.perf_counter()
            client.get("/api/state").raise_for_status()
            latencies_ms.append((time.perf_counter() - sent) * 1e3)
            deadline += period
            if sent >= next_rss:
                rss_samples.append(rss_mb(server.pid))
                next_rss += 5.0
        elapsed = time.perf_counter() - started
        after = client.get("/api/health").json()["loop"]
        stop.set()
        listener.join(5.0)
        rss_end = rss_mb(server.pid)
    latencies_ms.sort()
    quantiles = statistics.quantiles(latencies_ms, n=100)
    return {
        "duration_s": elapsed,
        "requests": len(latencies_ms),
        "request_rate_hz": len(latencies_ms) / elapsed,
        "telemetry_frames_hz": frames[0] / elapsed,
        "sim_lag_end_ms": after["sim_lag_ms"],
        "sim_lag_worst_ms": after["worst_sim_lag_ms"],
        "worst_tick_late_ms": after["worst_tick_late_ms"],
        "overruns": after["overruns"],
        "overruns_during_load": after["overruns"] - before["overruns"],
        "dropped_ticks": after["dropped_ticks"],
        "tick_rate_hz": (after["ticks"] - before["ticks"]) / elapsed,
        "tick_cost_us": after["tick_cost_us"],
        "latency_p50_ms": statistics.median(latencies_ms),
        "latency_p99_ms": quantiles[98],
        "latency_max_ms": latencies_ms[-1],
        "rss_start_mb": rss_start,
        "rss_end_mb": rss_end,
        "rss_samples_mb": rss_samples,
        "cpu_count": os.cpu_count(),
    }


def run(args) -> int:
    result = bench_server(args.duration)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        width = max(len(key) for key in result)
        for key, value in result.items():
            shown = f"{value:.4g}" if isinstance(value, float) else value
            if isinstance(value, list):
                shown = " ".join(f"{v:.1f}" for v in value)
            print(f"{key:<{width}}  {shown}")
    return 0
