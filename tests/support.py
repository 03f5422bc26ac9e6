"""What the tests share: polling, free ports, the watchdog, running the command line."""

import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import pytest

ROOT = Path(__file__).resolve().parents[1]


def wait_for(predicate: Callable[[], Any], timeout_s: float = 10.0, what: str = "") -> Any:
    """Poll ``predicate`` until it returns something truthy; fail after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        result = predicate()
        if result:
            return result
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout_s:g} s waiting for {what or predicate}")
        time.sleep(0.02)


def exoworlds(*args: str) -> subprocess.CompletedProcess:
    """``exoworlds ARGS`` as a user runs it: a real subprocess, its output as text."""
    return subprocess.run(
        [sys.executable, "-m", "app.cli", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def stop_process(process: subprocess.Popen) -> int:
    """SIGTERM, the clean stop (SIGKILL after 15 s); returns the exit code."""
    if process.poll() is None:
        process.send_signal(signal.SIGTERM)
        try:
            process.wait(15.0)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(10.0)
    return process.returncode


def server_up(process: subprocess.Popen, base: str, log: Path) -> bool:
    """Whether a server subprocess answers ``/api/health``; fails with its log if it died."""
    if process.poll() is not None:
        pytest.fail(f"server exited with {process.returncode}:\n{log.read_text()}")
    try:
        return httpx.get(f"{base}/api/health", timeout=1.0).is_success
    except httpx.TransportError:
        return False


def gone(pid: int) -> bool:
    """Whether process ``pid`` has exited (a zombie nobody reaped yet counts as exited)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except (FileNotFoundError, ProcessLookupError):  # gone before, or while, it was read
        return True
    return "State:\tZ" in status


def rig_pid(base: str, token: str) -> int:
    """The pid of a running server's rig process (from its health)."""
    auth = {"Authorization": f"Bearer {token}"}
    return httpx.get(f"{base}/api/health", headers=auth, timeout=5.0).json()["rig"]["pid"]


def descendants(pid: int) -> list[int]:
    """Every live process below ``pid`` (children, theirs, ...), from /proc."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except (FileNotFoundError, ProcessLookupError):
            continue
        parent = int(stat.rsplit(")", 1)[1].split()[1])
        children.setdefault(parent, []).append(int(entry.name))
    found, stack = [], [pid]
    while stack:
        for child in children.get(stack.pop(), []):
            found.append(child)
            stack.append(child)
    return [child for child in found if not gone(child)]
