"""The virtual subject as a blind-test guesser, for automation and demonstrations.

A session created with ``"guesser": "virtual"`` is answered by the simulated subject
itself: before its first trial the subject is familiarised with each of the session's
worlds (one unblinded walk in each, on the batch rig, as in ``exoworlds campaign``);
during a trial the live rig's joint angles, velocities and muscle torque are averaged
over the gait cycle; when the presentation ends, the heaviness and viscosity they add up
to (:func:`exo_core.study.perception.felt_loads`) are perceived and
:class:`exo_core.study.perception.Perceiver` names the world it felt.
"""

import contextlib
import multiprocessing
import os
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor

import numpy as np

from app.server.lifeline import end_with_parent
from exo_core.model.environments import PRESETS, Environment
from exo_core.model.gait import normal_gait
from exo_core.rig.batch import BatchRig
from exo_core.rig.rig import RigConfig
from exo_core.rig.subject import PHASE_BINS
from exo_core.study.perception import Perceiver, felt_loads


class VirtualGuesser:
    """Familiarise once per session, accumulate during each trial, then judge."""

    def __init__(self, config: RigConfig, seed: int):
        self.config = config
        self.seed = seed
        self._session: int | None = None
        self._perceiver: Perceiver | None = None
        self._familiar = config  # the rig as it was familiarized on: its leg and speed
        self._sum = np.zeros((3, PHASE_BINS, 2))  # muscle torque, angle, velocity
        self._count = np.zeros(PHASE_BINS)
        self.collecting = False
        self._launcher: ThreadPoolExecutor | None = None
        self._pool: ProcessPoolExecutor | None = None

    def start(self) -> None:
        """Ready to start the worker process when the first session needs it.

        Familiarization is seconds of numpy: in this process it would hold the GIL away
        from the requests and the heartbeat the rig watches. So it runs in a worker
        process, started only when a session with the virtual subject is made (a server
        that never runs one spends neither the worker's start nor its 200 MB). The worker
        ends when the server dies (:mod:`app.server.lifeline`), which the kernel tells it
        when the *thread* that started it ends: so it is started from the launcher's
        thread, which lives as long as the server, never from a request's.
        """
        self._launcher = ThreadPoolExecutor(1, thread_name_prefix="exoworlds-guesser-launcher")

    def prepare(self) -> None:
        """Start the worker, if it is not running, without waiting for it (a session
        with the virtual subject was made: its first trial will need it)."""
        if self._launcher is None:
            raise RuntimeError("the virtual guesser was not started")
        self._launcher.submit(self._open_pool)

    def _open_pool(self) -> ProcessPoolExecutor:
        """The worker's pool, started by its first task (on the launcher's thread)."""
        if self._pool is None:
            context = multiprocessing.get_context("spawn")
            self._pool = ProcessPoolExecutor(
                max_workers=1,
                mp_context=context,
                initializer=_worker_start,
                initargs=(os.getpid(),),
            )
            # Compiling (or loading) the batch rig's kernel takes seconds: done now, not
            # in the first trial's request. Not waited for.
            self._pool.submit(_warm_up, self.config)
        return self._pool

    def stop(self) -> None:
        """End the worker at once: what it computes (the warm-up, a familiarisation) is of
        no use to a stopping server, and waiting for it would hold the stop for seconds."""
        if self._launcher is not None:
            self._launcher.shutdown(wait=True, cancel_futures=True)  # one opening is open
            self._launcher = None
        if self._pool is not None:
            # What Python 3.14's kill_workers() does: the pool's own record of its process.
            workers = list((self._pool._processes or {}).values())  # None once shut down
            self._pool.shutdown(wait=False, cancel_futures=True)
            for worker in workers:
                with contextlib.suppress(ProcessLookupError):
                    worker.kill()
            self._pool = None

    def familiarize(
        self, session_id: int, worlds: Sequence[Environment], config: RigConfig | None = None
    ) -> None:
        """One unblinded walk in each world, on ``config`` (the rig as it is: the subject
        on it and the controller's estimate; default the one it was made with);
        remembered, noisily, as templates."""
        if self._session == session_id:
            return
        if self._launcher is None:
            raise RuntimeError("the virtual guesser was not started")
        pool = self._launcher.submit(self._open_pool).result()
        config = config or self.config
        loads = pool.submit(_familiar_loads, config, list(worlds), self.seed).result()
        labels = [env.slug for env in worlds]
        self._perceiver = Perceiver(labels, loads[None], rng=self.seed + session_id)
        self._familiar = config
        self._session = session_id

    def start_trial(self) -> None:
        self._sum[:] = 0.0
        self._count[:] = 0.0
        self.collecting = True

    def offer(
        self, gait_phase: np.ndarray, tau_muscle: np.ndarray, theta: np.ndarray, omega: np.ndarray
    ) -> None:
        """Ticks of the running trial (phase in [0, 1); muscle torque, joint angles and
        velocities, each (n, 2)): bin them by gait phase."""
        bins = np.minimum((gait_phase * PHASE_BINS).astype(int), PHASE_BINS - 1)
        for k, values in enumerate((tau_muscle, theta, omega)):
            np.add.at(self._sum[k], bins, values)
        np.add.at(self._count, bins, 1.0)

    def judge(self) -> str | None:
        """The world the subject names; None if it did not walk a whole stride."""
        self.collecting = False
        if self._perceiver is None or np.any(self._count == 0):
            return None
        tau, theta, omega = self._sum / self._count[None, :, None]
        # The binned cycle is periodic: its acceleration is the velocity's phase derivative.
        leg = self._familiar.leg
        step_s = normal_gait(self._familiar.walking_speed_m_s, leg.stature_m).stride_time_s
        step_s /= PHASE_BINS
        alpha = (np.roll(omega, -1, axis=0) - np.roll(omega, 1, axis=0)) / (2.0 * step_s)
        loads = felt_loads([leg], theta[None], omega[None], alpha[None], tau[None])
        return self._perceiver.judge_labels(loads, [0])[0]


def _worker_start(server_pid: int) -> None:
    """The worker's first act: end with the server, and run at the lowest priority, so it
    never takes a core from the control loop."""
    end_with_parent(server_pid)
    os.nice(19)


def _warm_up(config: RigConfig) -> None:
    BatchRig([config.leg], [PRESETS["earth"]], config).step()


def _familiar_loads(config: RigConfig, worlds: list[Environment], seed: int) -> np.ndarray:
    """The heaviness and viscosity of one walk per world, (worlds, 2) Nm."""
    # Here, in the worker: the campaign's EMG model imports scipy.signal, 1.7 s of every
    # server's start were it imported with this module.
    from exo_core.study.campaign import loads_of, walk

    legs = [config.leg] * len(worlds)
    return loads_of(walk(legs, worlds, config, seed), legs)
