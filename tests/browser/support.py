"""What the browser tests share: the server under test, waiting, screenshots, the
watch on each page's JavaScript errors, and the console's recurring gestures."""

import os
import re
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import quote

import httpx
import pytest
from playwright.sync_api import BrowserContext, Page, Playwright, expect

from tests.support import free_port, server_up, stop_process, wait_for

TOKEN = "browser-test-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
ROOT = Path(__file__).resolve().parents[2]
SCREENSHOTS = ROOT / "artifacts" / "screenshots"
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-quic",
]
VIEWPORT = {"width": 1366, "height": 768}
VIEWER_VIEWPORT = {"width": 1100, "height": 620}
# API answers the console turns into words (the tests check the words); Chromium still
# logs each as a failed resource load.
EXPECTED_API_STATUS = re.compile(r"status of (401|404|409|422|503) ")


# A protective stop for lost control (README, "Timing"), and the rig's measure of a stall.
LOST_CONTROL = (
    "no torque command for",
    "control lost",
    "host lost",
    "hip drive does not follow",
    "knee drive does not follow",
)
STALLS = ("host stall", "rig stall")


@dataclass(frozen=True)
class ControlRecord:
    """What :meth:`Server.control_record` reads: late ticks, the stops for lost control
    (robot time, cause) and the stalls the rig measured (by robot time)."""

    late_ticks: int
    stops: list[tuple[float, str]]
    stalls: dict[float, str]

    def since(self, before: "ControlRecord") -> tuple[list[str], list[str]]:
        """The stops since ``before``: those the machine caused (the rig measured a host
        stall at the stop's time: it was not scheduled, the product did right), with the
        figures, and the others."""
        host, ours = [], []
        for t_s, cause in self.stops[len(before.stops) :]:
            stall = self.stalls.get(t_s, "")
            if cause.startswith("no torque command for") and stall.startswith("host stall"):
                host.append(f"{cause} ({stall})")
            else:
                ours.append(f"{cause} ({stall or 'no stall measured'})")
        return host, ours


class Server:
    """``exoworlds serve`` on a free port of 127.0.0.1, with the viewer, in ``data_dir``;
    ``args``: more of its flags (``--rig-id NAME``, say); ``database_url``: its store
    (default: SQLite in the data dir)."""

    def __init__(self, data_dir: Path, args: tuple[str, ...] = (), database_url: str | None = None):
        self.port = free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.log = data_dir.parent / f"server-{self.port}.log"
        command = [
            sys.executable, "-m", "app.cli", "serve",
            "--port", str(self.port),
            "--data-dir", str(data_dir),
            "--token", TOKEN,
            *args,
        ]  # fmt: skip
        data_dir.parent.mkdir(parents=True, exist_ok=True)
        env = dict(os.environ)
        if database_url is not None:
            env["EXOWORLDS_DATABASE_URL"] = database_url
        with self.log.open("wb") as out:
            self.process = subprocess.Popen(
                command, stdout=out, stderr=subprocess.STDOUT, cwd=ROOT, env=env
            )
        self.api = httpx.Client(base_url=self.base, headers=AUTH, timeout=10.0)
        try:
            wait_for(self._up, timeout_s=60.0, what=f"the server on port {self.port}")
        except BaseException:  # a server too slow to start is not left running
            stop_process(self.process)
            raise

    def _up(self) -> bool:
        return server_up(self.process, self.base, self.log)

    def output(self) -> str:
        """What the server has logged so far."""
        return self.log.read_text()

    def get(self, path: str) -> Any:
        response = self.api.get(path)
        assert response.is_success, f"GET {path}: {response.status_code} {response.text}"
        return response.json()

    def safety_state(self) -> str:
        return self.get("/api/health")["safety"]["state"]

    def control_record(self) -> ControlRecord:
        """The loop's late ticks so far, and the safety log's stops for lost control and
        stall measurements (oldest first)."""
        late = self.get("/api/health")["timing"]["late_ticks"]
        events = self.get("/api/safety-events?limit=10000")[::-1]
        stops = [(e["t_s"], e["cause"]) for e in events if e["cause"].startswith(LOST_CONTROL)]
        stalls = {e["t_s"]: e["cause"] for e in events if e["cause"].startswith(STALLS)}
        return ControlRecord(late, stops, stalls)

    def make_idle(self) -> None:
        """Repair the simulated robot and leave any fault or e-stop (a reset is refused
        until the torque has ramped down, so it is retried until it is accepted)."""
        self.api.delete("/api/sim/faults")
        self.api.post("/api/session/stop")

        def idle() -> bool:
            if self.safety_state() in ("fault", "estop"):
                self.api.post("/api/estop/reset")
            return self.safety_state() == "idle"

        wait_for(idle, what="the rig to be idle")

    def put_on_rig(self, subject_id: int | None) -> None:
        """Put a subject on the rig (None: the paper's mean subject, as the server
        starts), standing: the server is shared by a module's tests."""
        self.make_idle()
        response = self.api.put("/api/rig/subject", json={"subject_id": subject_id})
        assert response.status_code == 200, response.text

    def start_walking(self) -> None:
        """Start walking over the API from whatever state the last test left."""
        self.make_idle()
        response = self.api.post("/api/session/start")
        assert response.status_code == 200, response.text

    def stop(self) -> None:
        self.api.close()
        stop_process(self.process)


def launch(driver: Playwright, profile: Path) -> BrowserContext:
    """Debian's Chromium, headless, with a fresh profile, at the lowest CPU priority.

    A clinic's console runs on another computer; here the browser and its software
    WebGL share two cores with the rig, and where the rig may not take real-time
    priority (no CAP_SYS_NICE) niceness 19 is what keeps the browser from starving it.
    """
    launcher = profile.parent / f"{profile.name}-chromium"
    launcher.write_text(f'#!/bin/sh\nexec nice -n 19 {CHROMIUM} "$@"\n')
    launcher.chmod(0o700)
    return driver.chromium.launch_persistent_context(
        str(profile),
        executable_path=str(launcher),
        args=CHROMIUM_ARGS,
        headless=True,
        viewport=VIEWPORT,
    )


class WatchedPage:
    """A page and the JavaScript errors it (or any frame in it) reported."""

    def __init__(self, page: Page):
        self.page = page
        self.errors: list[str] = []
        page.on("pageerror", lambda error: self.errors.append(f"uncaught: {error}"))
        page.on("console", self._console)

    def _console(self, message) -> None:
        if message.type != "error":
            return
        url = message.location.get("url", "")
        if "/api/" in url and EXPECTED_API_STATUS.search(message.text):
            return
        self.errors.append(f"console error at {url}: {message.text}")


def screenshot(page: Page, name: str) -> Path:
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    path = SCREENSHOTS / f"{name}.png"
    page.screenshot(path=str(path))
    return path


# -- the console's recurring gestures ------------------------------------------------


def open_console(page: Page, server: Server) -> Page:
    """Open the console with the URL that ``serve`` prints; wait until it is live."""
    page.goto(f"{server.base}/?token={TOKEN}")
    expect(page.locator("#main")).to_be_visible()
    expect(page.locator("#st-rate")).to_have_text(re.compile(r"^\d+ Hz$"))
    return page


def safety_chip(page: Page):
    """The status bar's state chip (app/static/state.js words it)."""
    return page.locator("#st-safety")


IDLE, WALKING, FAULT, ESTOP = "Idle (drives off)", "Walking", "Fault", "E-stop"


def reset_until_idle(page: Page, timeout_s: float = 15.0) -> None:
    """Press Reset until the rig is idle: the server refuses while the torque still
    ramps down after a stop, and the console then shows its reason."""
    deadline = time.monotonic() + timeout_s
    while True:
        page.click("#reset")
        try:
            expect(safety_chip(page)).to_have_text(IDLE, timeout=1500)
            return
        except AssertionError:
            if time.monotonic() > deadline:
                raise


def start_walking(page: Page, server: Server) -> None:
    """Start walking from the console; the chip must turn active."""
    page.click("#walk-start")
    expect(safety_chip(page)).to_have_text(WALKING)


def viewer_nodes(server: Server) -> dict[str, dict]:
    """The viewer's scene as viser holds it (read back from its handles by the server)."""
    return {node["name"]: node for node in server.get("/api/viewer")["nodes"]}


def listening_ports(pid: int) -> set[int]:
    """The TCP ports process ``pid`` listens on (its sockets' inodes in /proc/net/tcp)."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        target = os.readlink(fd) if fd.is_symlink() else ""
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    ports = set()
    for line in Path(f"/proc/{pid}/net/tcp").read_text().splitlines()[1:]:
        fields = line.split()
        if fields[3] == "0A" and fields[9] in inodes:  # 0A: LISTEN
            ports.add(int(fields[1].split(":")[1], 16))
    return ports


def viewer_url(server: Server, token: str = TOKEN) -> str:
    """The viewer's page as the console opens it: the token, and where its socket is."""
    socket = f"ws://127.0.0.1:{server.port}/viewer/ws?token={token}"
    return f"{server.base}/viewer/?token={token}&websocket={quote(socket, safe='')}"


def open_viewer(page: Page, server: Server) -> Page:
    """The viewer in a tab of its own, connected, with viser's software-WebGL notice closed.

    In the console the viewer is an iframe of the same site, so Chromium runs both in
    one renderer process; on SwiftShader viser's rendering then slows the console's
    clicks to seconds. A tab of its own gets its own process (a GPU makes this moot).
    """
    # Smaller than the console: software WebGL's cost grows with the pixels drawn.
    page.set_viewport_size(VIEWER_VIEWPORT)
    page.goto(viewer_url(server))
    dismiss_software_webgl_notice(page)
    return page


def dismiss_software_webgl_notice(page: Page) -> None:
    """viser warns once that WebGL runs in software (SwiftShader here; a clinic's PC
    has a GPU and never sees it); close it so screenshots show the scene."""
    scope = page.frame_locator("#viewer") if page.locator("#viewer").count() else page
    expect(scope.get_by_text("Connected", exact=True)).to_be_visible(timeout=60000)
    notice = scope.locator(".mantine-Notification-root", has_text="Software WebGL")
    if notice.count():
        # A dispatched click: a real one waits for the button to hold still over two
        # animation frames, which software WebGL delivers a few times a second.
        notice.locator("button").dispatch_event("click")
        expect(notice).to_have_count(0)


class ViserProbe:
    """A viser client in Python: it receives what a browser receives and stamps, per
    scene node, each pose update with the server's send time (each frame carries it).
    Counting by the server's clock, a probe that reads late, starved of CPU by the
    browsers, still counts what was sent. Wire format: two 8-byte lengths, then
    zstd-compressed msgpack."""

    def __init__(self, url: str, origin: str | None = None):
        import msgspec
        import viser
        import zstandard
        from websockets.sync.client import connect

        self._decode = msgspec.msgpack.decode
        self._zstd = zstandard.ZstdDecompressor()
        self._socket = connect(
            url,
            subprotocols=[f"viser-v{viser.__version__}"],
            max_size=None,
            origin=origin,
        )
        self.updates: dict[str, list[float]] = {}
        self.kinds: dict[str, int] = {}  # every message type received, counted

    def receive_for(self, seconds: float) -> None:
        """Read frames until one was sent ``seconds`` after the first one read."""
        first = None
        deadline = time.monotonic() + 3 * seconds + 10
        while time.monotonic() < deadline:
            raw = self._socket.recv(timeout=max(0.1, deadline - time.monotonic()))
            size, packed = int.from_bytes(raw[:8], "little"), int.from_bytes(raw[8:16], "little")
            body = self._decode(self._zstd.decompress(raw[16 : 16 + packed], max_output_size=size))
            sent = body["timestampSec"]
            first = sent if first is None else first
            if sent - first > seconds:
                return
            for message in body["messages"]:
                self.kinds[message["type"]] = self.kinds.get(message["type"], 0) + 1
                self.take(message, sent)
        pytest.fail(f"the viewer sent less than {seconds:g} s of frames in {3 * seconds + 10:g} s")

    def take(self, message: dict, sent: float) -> None:
        """Keep what a message says (here: when each pose update was sent)."""
        if message["type"] in ("SetOrientationMessage", "SetPositionMessage"):
            self.updates.setdefault(message["name"], []).append(sent)

    def rate_hz(self, name: str) -> float:
        """Updates of ``name`` per second of the server's clock."""
        stamps = self.updates.get(name, [])
        if len(stamps) < 2:
            return 0.0
        return (len(stamps) - 1) / (stamps[-1] - stamps[0])

    def messages_of(self, kind: str) -> int:
        return self.kinds.get(kind, 0)

    def send(self, message: dict) -> None:
        """Send a message as viser's client would (a msgpack map with its ``type``)."""
        import msgspec

        self._socket.send(msgspec.msgpack.encode(message))

    def close(self) -> None:
        self._socket.close()
