"""Chromium driven over the DevTools protocol itself, for what Playwright cannot show: a
tab out of view.

Playwright turns on focus emulation for every page it drives, and Chromium keeps such a
page shown whatever is in front of it (``document.visibilityState`` stays "visible",
animation frames keep coming). Here tabs are opened and attached without it, so a tab
brought behind another really is hidden, as in an operator's browser. The browser is
support.py's: Debian's Chromium, headless, with ``CHROMIUM_ARGS``, at niceness 19.
"""

import contextlib
import itertools
import json
import queue
import shutil
import subprocess
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from tests.browser.support import CHROMIUM, CHROMIUM_ARGS, EXPECTED_API_STATUS, VIEWPORT


class CdpError(RuntimeError):
    """A DevTools command failed or got no answer."""


class Chromium:
    """One headless Chromium with a fresh profile in ``profile``; close it with
    :meth:`close` (or use it as a context manager)."""

    def __init__(self, profile: Path):
        shutil.rmtree(profile, ignore_errors=True)
        profile.mkdir(parents=True)
        width, height = VIEWPORT["width"], VIEWPORT["height"]
        self.process = subprocess.Popen(
            [
                "nice", "-n", "19", CHROMIUM, *CHROMIUM_ARGS,
                f"--user-data-dir={profile}", "--remote-debugging-port=0",
                f"--window-size={width},{height}", "about:blank",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )  # fmt: skip
        try:
            port, path = self._endpoint(profile / "DevToolsActivePort")
            self._socket = connect(f"ws://127.0.0.1:{port}{path}", max_size=None)
        except BaseException:
            self._kill()
            raise
        self._ids = itertools.count(1)
        self._answers: dict[int, queue.Queue] = {}
        self._tabs: dict[str, Tab] = {}
        self._reader = threading.Thread(target=self._read, name="cdp-reader", daemon=True)
        self._reader.start()

    def _endpoint(self, port_file: Path) -> tuple[str, str]:
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise CdpError(f"Chromium exited at start ({self.process.returncode})")
            lines = port_file.read_text().splitlines() if port_file.exists() else []
            if len(lines) >= 2:
                return lines[0], lines[1]
            time.sleep(0.1)
        raise CdpError("Chromium did not open its DevTools port within 30 s")

    def _read(self) -> None:
        try:
            for raw in self._socket:
                message = json.loads(raw)
                if "id" in message:
                    answer = self._answers.pop(message["id"], None)
                    if answer is not None:
                        answer.put(message)
                elif (tab := self._tabs.get(message.get("sessionId", ""))) is not None:
                    params = message.get("params", {})
                    if message["method"] == "Target.attachedToTarget":
                        # A worker of the tab's (viser opens its socket in one): watched
                        # as the tab, then let run. Not from this thread, which reads
                        # the answers.
                        child = params["sessionId"]
                        self._tabs[child] = tab
                        threading.Thread(target=self._watch, args=(child,), daemon=True).start()
                    tab._event(message["method"], params)
        except ConnectionClosed:
            pass

    def _watch(self, session: str) -> None:
        with contextlib.suppress(CdpError, ConnectionClosed):
            self.send("Network.enable", session=session)
            self.send("Runtime.enable", session=session)
        with contextlib.suppress(CdpError, ConnectionClosed):
            self.send("Runtime.runIfWaitingForDebugger", session=session)

    def send(self, method: str, params: dict | None = None, session: str | None = None) -> Any:
        """One command; its result, or :class:`CdpError` with the browser's message."""
        n = next(self._ids)
        answer: queue.Queue = queue.Queue()
        self._answers[n] = answer
        message = {"id": n, "method": method, "params": params or {}}
        if session is not None:
            message["sessionId"] = session
        self._socket.send(json.dumps(message))
        try:
            reply = answer.get(timeout=60.0)
        except queue.Empty:
            raise CdpError(f"{method}: no answer within 60 s") from None
        if "error" in reply:
            raise CdpError(f"{method}: {reply['error'].get('message')}")
        return reply["result"]

    def new_tab(self, url: str) -> "Tab":
        """A tab in front of the others (in the same window), its network and errors
        watched from before it loads ``url``."""
        target = self.send("Target.createTarget", {"url": "about:blank"})["targetId"]
        session = self.send("Target.attachToTarget", {"targetId": target, "flatten": True})
        tab = Tab(self, session["sessionId"])
        self._tabs[tab.session] = tab
        for domain in ("Page", "Runtime", "Network", "Log"):
            tab.send(f"{domain}.enable")
        tab.send(
            "Target.setAutoAttach",
            {"autoAttach": True, "waitForDebuggerOnStart": True, "flatten": True},
        )
        tab.send("Page.navigate", {"url": url})
        return tab

    def close(self) -> None:
        with contextlib.suppress(CdpError, ConnectionClosed):
            self.send("Browser.close")
        try:
            self.process.wait(10.0)
        except subprocess.TimeoutExpired:
            self._kill()

    def _kill(self) -> None:
        self.process.kill()
        self.process.wait()

    def __enter__(self) -> "Chromium":
        return self

    def __exit__(self, *_exc) -> None:
        self.close()


class Tab:
    """One tab: its script evaluation, what it sent and received (HTTP requests by path,
    WebSocket frames received by path, the sockets open), and its JavaScript errors."""

    def __init__(self, browser: Chromium, session: str):
        self.browser = browser
        self.session = session
        self._lock = threading.Lock()
        self._sockets: dict[str, str] = {}  # request id -> path, while open
        self.requests: Counter[str] = Counter()
        self.frames: Counter[str] = Counter()
        self.errors: list[str] = []

    def send(self, method: str, params: dict | None = None) -> Any:
        return self.browser.send(method, params, self.session)

    def evaluate(self, expression: str) -> Any:
        """The value of ``expression`` in the tab (a promise is awaited)."""
        result = self.send(
            "Runtime.evaluate",
            {"expression": expression, "returnByValue": True, "awaitPromise": True},
        )
        if "exceptionDetails" in result:
            raise CdpError(f"{expression!r}: {result['exceptionDetails'].get('text')}")
        return result["result"].get("value")

    def bring_to_front(self) -> None:
        self.send("Page.bringToFront")

    def visibility(self) -> str:
        return self.evaluate("document.visibilityState")

    def open_sockets(self, path: str) -> int:
        with self._lock:
            return sum(1 for p in self._sockets.values() if p == path)

    def counts(self) -> tuple[dict[str, int], dict[str, int]]:
        """(HTTP requests, WebSocket frames received), by path, so far."""
        with self._lock:
            return dict(self.requests), dict(self.frames)

    def _event(self, method: str, params: dict) -> None:
        with self._lock:
            if method == "Network.requestWillBeSent":
                self.requests[_path(params["request"]["url"])] += 1
            elif method == "Network.webSocketCreated":
                self._sockets[params["requestId"]] = _path(params["url"])
            elif method == "Network.webSocketClosed":
                self._sockets.pop(params["requestId"], None)
            elif method == "Network.webSocketFrameReceived":
                path = self._sockets.get(params["requestId"])
                if path is not None:
                    self.frames[path] += 1
            elif method == "Runtime.exceptionThrown":
                details = params["exceptionDetails"]
                text = details.get("exception", {}).get("description") or details.get("text")
                self.errors.append(f"uncaught: {text}")
            elif method == "Log.entryAdded" and params["entry"]["level"] == "error":
                entry = params["entry"]
                url = entry.get("url", "")
                if not ("/api/" in url and EXPECTED_API_STATUS.search(entry["text"])):
                    self.errors.append(f"console error at {url}: {entry['text']}")
            elif method == "Runtime.consoleAPICalled" and params["type"] == "error":
                args = " ".join(
                    str(a.get("value", a.get("description", ""))) for a in params["args"]
                )
                self.errors.append(f"console.error: {args}")


def _path(url: str) -> str:
    """A URL's path, without its query (which carries the token); of a URL that names no
    server (data:, blob:), its scheme."""
    if "://" not in url:
        return url.split(":", 1)[0] + ":"
    rest = url.split("://", 1)[-1]
    path = "/" + rest.split("/", 1)[1] if "/" in rest else "/"
    return path.split("?", 1)[0].split("#", 1)[0]
