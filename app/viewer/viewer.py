"""The live 3D viewer: the leg, the exoskeleton and the world, drawn by viser.

viser runs its own server (its own thread and event loop) on a port of
127.0.0.1 that only :mod:`app.viewer.gate` may use: browsers see the viewer at
``/viewer/`` of the API's own origin, behind its token. A second thread of ours redraws
the scene at 30 Hz from the runtime's latest snapshot, each frame inside
``server.atomic()`` so a client never shows a thigh of one tick with the shank of
another.

Blinding: every frame is built from :meth:`app.server.redaction.Redactor.snapshot`, the same
redacted view the REST API and the telemetry WebSocket send. The viewer never asks the
runtime which world is rendered: while a blinded trial is on the view has no world, so
the scene is neutral, its label reads "hidden" and only the total torque bars remain.

View-only: the GUI panel holds read-outs and plots, no inputs, and the gate passes no
message but the camera's from a browser. Every action on the robot goes through the
authenticated REST API.
"""

import contextlib
import io
import logging
import math
import threading
import time
from collections import deque
from typing import Any

import numpy as np
import viser
from fastapi import APIRouter, Request
from pydantic import BaseModel, Field

from app.server.api.schemas import errors
from app.server.runtime import Runtime
from app.viewer.gate import VIEWER_PATH, GateError, ViserLock, free_local_port
from app.viewer.looks import look_for
from app.viewer.scene import Scene
from exo_core.model.body import PAPER_SUBJECT_HEIGHT_M
from exo_core.model.environments import Environment
from exo_core.model.gait import normal_gait
from exo_core.rig.rig import RigConfig

log = logging.getLogger("exoworlds")

UPDATE_RATE_HZ = 30.0
# The plots send their whole window each time; 10 Hz looks continuous in a plot and
# costs a third of redrawing them every frame.
PLOT_EVERY_N_FRAMES = 3
PLOT_WINDOW_S = 6.0  # a little more than three strides at 2 km/h
RATE_WINDOW_S = 1.0


class ViewerError(RuntimeError):
    """The viewer is not running; the message says so."""


class Viewer:
    """The viser scene of the running rig; :meth:`start` and :meth:`stop` it with the app.

    Parameters
    ----------
    runtime : app.server.runtime.Runtime
        Source of the snapshots (read, never written) and of its redactor.
    rate_hz : float
        Redraw rate.
    """

    def __init__(
        self,
        runtime: Runtime,
        *,
        rate_hz: float = UPDATE_RATE_HZ,
    ):
        self._runtime = runtime
        self._period = 1.0 / rate_hz
        self._server: viser.ViserServer | None = None
        self._lock: ViserLock | None = None
        self._scene: Scene | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._frames = 0
        self._rate_hz = 0.0
        self._slug: str | None = None
        self._world: Environment | None = None
        # The gait the rig's subject follows: its target angles over phase (the plots'
        # "target") and, through the leg's kinematics, the ankle's path over a stride.
        self._gait = normal_gait(RigConfig().walking_speed_m_s, PAPER_SUBJECT_HEIGHT_M)
        self._unit_gait = self._gait.with_stride_time(1.0)
        self._history: deque[tuple[float, ...]] = deque(maxlen=round(PLOT_WINDOW_S * rate_hz))

    # -- lifecycle --------------------------------------------------------------------

    def start(self) -> None:
        """Bind viser where only the gate reaches it, build the scene, start redrawing."""
        # viser prints its own address, which is the gate's alone: not for the operator.
        with contextlib.redirect_stdout(io.StringIO()):
            server = viser.ViserServer(host="127.0.0.1", port=free_local_port(), verbose=False)
        try:
            self._lock = ViserLock(server)
        except GateError:
            server.stop()
            raise
        server.gui.configure_theme(show_share_button=False, show_logo=False, control_width="small")
        leg = RigConfig().leg
        _, theta, _, _ = self._gait.cycle(120)
        self._scene = Scene(server, leg, theta)
        self._server = server
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="exoworlds-viewer", daemon=True)
        self._thread.start()
        log.info("3D viewer at /viewer/ (viser on 127.0.0.1:%d, gate only)", server.get_port())

    @property
    def internal_url(self) -> str:
        """Where the gate connects to viser, with the key viser's port demands."""
        if self._server is None or self._lock is None:
            raise ViewerError("the viewer is not running")
        return self._lock.url(self._server.get_port())

    def stop(self) -> None:
        """Stop redrawing and close viser's server."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        if self._server is not None:
            self._server.stop()
            self._server = None

    # -- what the API reports -----------------------------------------------------------

    def state(self) -> dict[str, Any]:
        """What viser holds now (read back from its handles) and how fast it is redrawn."""
        server, scene = self._server, self._scene
        if server is None or scene is None:
            raise ViewerError("the viewer is not running")
        return {
            "enabled": True,
            "url": VIEWER_PATH,
            "clients": len(server.get_clients()),
            "rate_hz": self._rate_hz,
            "frames": self._frames,
            "world_label": scene.world_label,
            "nodes": scene.nodes(),
        }

    # -- the redraw thread -------------------------------------------------------------

    def _run(self) -> None:
        period, clock = self._period, time.perf_counter
        start = clock()
        window = (start, 0)
        n = 0
        while not self._stop.is_set():
            try:
                self._frame(n)
            except Exception:  # a bad frame must not end the viewer for the session
                log.exception("viewer frame %d failed; continuing with the next", n)
            n += 1
            self._frames = n
            now = clock()
            if now - window[0] >= RATE_WINDOW_S:
                self._rate_hz = (n - window[1]) / (now - window[0])
                window = (now, n)
            # Absolute deadlines, as the control loop: a slow frame does not shift the
            # later ones; a frame more than one period late is skipped, not replayed.
            deadline = start + n * period
            if now - deadline > period:
                skipped = int((now - deadline) / period)
                start += skipped * period
                deadline += skipped * period
            self._stop.wait(max(0.0, deadline - now))

    def _frame(self, n: int) -> None:
        runtime, scene, server = self._runtime, self._scene, self._server
        assert scene is not None and server is not None
        view = runtime.view()
        look = look_for(
            self._resolve(view["environment"]),
            blinded=view["blinded"],
            intensity=1.0 if view["intensity"] is None else view["intensity"],
        )
        hip, knee = view["theta"]
        # The target angles too are withheld from an operator-blind session's plots.
        target = (
            (math.nan, math.nan)
            if view["operator_blind"]
            else self._unit_gait.sample(view["gait_phase"])
        )
        row = (view["t_s"], hip, target[0], knee, target[1], *view["tau_int"], *view["tau_ref"])
        # A faulty sensor's reading arrives as None (not finite); the plot shows a gap.
        self._history.append(tuple(math.nan if v is None else v for v in row))
        with server.atomic():
            scene.show_world(look)
            scene.update(view)
            if n % PLOT_EVERY_N_FRAMES == 0:
                scene.plot(np.array(self._history, dtype=float))

    def _resolve(self, slug: str | None) -> Environment | None:
        """The world a (redacted) view names; looked up only when it changes."""
        if slug is None:
            return None
        if slug != self._slug:
            self._world = self._runtime.resolve_world(slug)
            self._slug = slug
        return self._world


# -- the route the console asks for the viewer's port (and tests for its scene) -----

router = APIRouter(tags=["viewer"])


class ViewerNodeOut(BaseModel):
    name: str = Field(description="scene node, e.g. /leg/thigh")
    visible: bool
    position: list[float] = Field(description="relative to the parent node, m")
    color: list[int] | None = Field(description="RGB 0-255, where the node has one")
    text: str | None = Field(description="the text of a label")


class ViewerOut(BaseModel):
    enabled: bool = Field(description="false when the server runs with --no-viewer")
    url: str | None = Field(description="the viewer's page on this server (add ?token=)")
    clients: int = Field(description="browsers connected to the viewer now")
    rate_hz: float = Field(description="scene redraws per second, over the last second")
    frames: int
    world_label: str | None = Field(description='the world shown, or "hidden"')
    nodes: list[ViewerNodeOut]


@router.get("/api/viewer", response_model=ViewerOut, responses=errors())
def viewer_state(request: Request) -> ViewerOut:
    """Where the 3D viewer is served and what its scene holds (as redacted as its frames)."""
    viewer: Viewer | None = getattr(request.app.state, "viewer", None)
    if viewer is None:
        return ViewerOut(
            enabled=False, url=None, clients=0, rate_hz=0.0, frames=0, world_label=None, nodes=[]
        )
    return ViewerOut(**viewer.state())
