"""Headless closed-loop runs and the measures of how well a world is rendered and felt.

For each world, a fresh rig walks ``strides`` strides; the first ``WARMUP_STRIDES`` are
left out (the subject is still adapting) and over the rest it reports:

- rendering error: RMS(tau_int - tau_ref) / RMS(tau_ref) per joint (the torque loop);
- felt-world error: the subject's muscle torque against what its muscles would supply
  for its own motion in that world (the inverse dynamics of Eq. 2 less its own passive
  joint moments, which it has in any world), as normalised RMS and Pearson r per joint
  (what the subject feels, whatever the controller believed);
- ankle tracking error against the target the subject follows (cm, RMS and peak);
- the peak motor command over the gait cycle (of the steady strides' mean profile),
  beside the one :mod:`exo_core.rig.feasibility` predicted, and the safety events of the
  whole run.

The world is the one rendered, at its intensity: fidelity is measured against the world
as declared at that intensity.
"""

from dataclasses import dataclass

import numpy as np

from exo_core.model import dynamics
from exo_core.model.environments import World
from exo_core.rig.feasibility import Feasibility
from exo_core.rig.rig import Rig, RigConfig

WARMUP_STRIDES = 5
PROFILE_BINS = 100  # gait-phase bins of the mean profile the measured peak is read from
JOINTS = ("hip", "knee")


@dataclass(frozen=True)
class Trace:
    """Per-tick records of one run, arrays of shape (n,) or (n, 2), SI units."""

    t_s: np.ndarray
    stride: np.ndarray
    phase: np.ndarray
    theta: np.ndarray
    omega: np.ndarray
    alpha: np.ndarray
    tau_muscle: np.ndarray
    tau_int: np.ndarray
    tau_ref: np.ndarray
    tau_motor: np.ndarray
    command: np.ndarray
    ankle_target_m: np.ndarray
    ankle_actual_m: np.ndarray


def run(
    env: World, strides: int, config: RigConfig = RigConfig(), familiar: bool = False
) -> tuple[Trace, Rig]:
    """Walk ``strides`` strides in ``env`` from a standing start; returns the trace.

    ``familiar``: the subject knows the world from the start (its internal model is the
    world's, as after familiarisation) instead of learning it from Earth's.
    """
    rig = Rig(config)
    rig.set_world(env)
    if familiar:
        rig.robot.subject.expect_world(env)
    rig.start_walking()
    rows = []
    while rig.strides_completed < strides:
        rig.tick()
        snap, truth, command = rig.snapshot, rig.truth, rig.last_command
        rows.append(
            (
                snap.t_s,
                rig.strides_completed,
                snap.gait_phase,
                truth.theta1,
                truth.theta2,
                truth.omega1,
                truth.omega2,
                truth.alpha1,
                truth.alpha2,
                truth.tau_muscle1,
                truth.tau_muscle2,
                *snap.tau_int,
                *snap.tau_ref,
                *snap.tau_motor,
                command.tau1,
                command.tau2,
                *snap.ankle_target_m,
                *snap.ankle_actual_m,
            )
        )
    a = np.array(rows)
    trace = Trace(
        t_s=a[:, 0],
        stride=a[:, 1].astype(int),
        phase=a[:, 2],
        theta=a[:, 3:5],
        omega=a[:, 5:7],
        alpha=a[:, 7:9],
        tau_muscle=a[:, 9:11],
        tau_int=a[:, 11:13],
        tau_ref=a[:, 13:15],
        tau_motor=a[:, 15:17],
        command=a[:, 17:19],
        ankle_target_m=a[:, 19:21],
        ankle_actual_m=a[:, 21:23],
    )
    return trace, rig


def _rms(x: np.ndarray) -> np.ndarray:
    return np.sqrt(np.mean(np.square(x), axis=0))


def _pair(values) -> dict[str, float]:
    return {joint: float(v) for joint, v in zip(JOINTS, values, strict=True)}


def profile_peak(phase: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Peak |mean over strides| of ``values`` (n, 2) binned by gait ``phase``: the peak
    over the gait cycle, without the tick-to-tick sensor noise on top of it."""
    bins = np.minimum((phase * PROFILE_BINS).astype(int), PROFILE_BINS - 1)
    counts = np.bincount(bins, minlength=PROFILE_BINS)
    visited = counts > 0
    peaks = []
    for j in range(values.shape[1]):
        sums = np.bincount(bins, weights=values[:, j], minlength=PROFILE_BINS)
        peaks.append(np.abs(sums[visited] / counts[visited]).max())
    return np.array(peaks)


def evaluate(env: World, trace: Trace, rig: Rig, feasibility: Feasibility | None = None) -> dict:
    """The report of one run (the keys of ``exoworlds simulate --json``); with the
    world's ``feasibility``, its a_max and predicted peak beside the measured one."""
    steady = trace.stride >= WARMUP_STRIDES
    leg, theta = rig.config.leg, trace.theta[steady]
    felt = dynamics.inverse_dynamics(leg, theta, trace.omega[steady], trace.alpha[steady], env)
    felt -= np.stack(leg.passive.torques(theta[:, 0], theta[:, 1]), axis=-1)
    muscle = trace.tau_muscle[steady]
    ankle_error_cm = 100.0 * np.hypot(
        *(trace.ankle_actual_m[steady] - trace.ankle_target_m[steady]).T
    )
    r = [np.corrcoef(muscle[:, j], felt[:, j])[0, 1] for j in range(2)]
    events = rig.safety.events
    measured = profile_peak(trace.phase[steady], trace.command[steady])
    predicted = None if feasibility is None else _pair(feasibility.motor_peak(env.intensity))
    return {
        "environment": env.slug,
        "intensity": env.intensity,
        "a_max": None if feasibility is None else feasibility.a_max,
        "predicted_peak_motor_nm": predicted,
        "measured_peak_motor_nm": _pair(measured),
        "rendering_error": _pair(
            _rms(trace.tau_int[steady] - trace.tau_ref[steady]) / _rms(trace.tau_ref[steady])
        ),
        "felt_error_nrms": _pair(_rms(muscle - felt) / _rms(felt)),
        "felt_r": _pair(r),
        "ankle_error_cm_rms": float(np.sqrt(np.mean(ankle_error_cm**2))),
        "ankle_error_cm_peak": float(ankle_error_cm.max()),
        "peak_motor_torque_nm": _pair(np.abs(trace.tau_motor).max(axis=0)),
        "safety_events": [
            {"t_s": e.t_s, "kind": e.kind, "joint": e.joint, "cause": e.cause}
            for e in events
            if e.kind != "transition"
        ],
        "strides": int(trace.stride.max()),
        "render_limited": bool(rig.controller.limited_ever),
    }
