"""``exoworlds bench``: benchmarks that print figures beside a reference timed in the same run.

Timings are the median of repeated batches (``time.perf_counter_ns``), so a busy machine
moves both the figure and its reference together and the ratio stays meaningful.
"""

import json
import statistics
import time
from collections.abc import Callable

import numpy as np

from exo_core.model import dynamics
from exo_core.model.body import PAPER_SUBJECT
from exo_core.model.environments import PRESETS
from exo_core.model.gait import normal_gait
from exo_core.study import analysis


def median_cost_s(fn: Callable[[], object], calls_per_batch: int, batches: int = 15) -> float:
    """Median over ``batches`` of the mean cost of one call, in seconds."""
    costs = []
    for _ in range(batches):
        start = time.perf_counter_ns()
        for _ in range(calls_per_batch):
            fn()
        costs.append((time.perf_counter_ns() - start) / calls_per_batch * 1e-9)
    return statistics.median(costs)


def bench_core() -> dict:
    """Cost of one scalar M+V+G+B+D evaluation and of Table II over 1000 samples."""
    leg = PAPER_SUBJECT
    env = PRESETS["honey"]
    t1, t2, w1, w2 = 0.3, -0.6, 1.2, -2.5

    def scalar_eval():
        return (
            dynamics.mass_matrix_scalar(leg, t2),
            dynamics.coriolis_scalar(leg, t2, w1, w2),
            dynamics.environment_loads_scalar(leg, t1, t2, w1, w2, env),
        )

    matrix = np.array([[1.2, 0.3], [0.3, 0.4]])
    rhs = np.array([1.0, 2.0])
    gait = normal_gait()

    scalar_s = median_cost_s(scalar_eval, 20_000)
    reference_s = median_cost_s(lambda: np.linalg.solve(matrix, rhs), 20_000)
    table_s = median_cost_s(lambda: analysis.table2(PAPER_SUBJECT, gait, n_samples=1000), 5)
    return {
        "scalar_eval_us": scalar_s * 1e6,
        "scalar_target_us": 5.0,
        "numpy_solve_2x2_us": reference_s * 1e6,
        "scalar_vs_numpy_solve_ratio": scalar_s / reference_s,
        "table2_eight_worlds_1000_samples_ms": table_s * 1e3,
        "table2_target_ms": 20.0,
    }


def _per_call_ns(fn: Callable[[], object], calls: int, pause_s: float = 0.0) -> np.ndarray:
    """Cost of each of ``calls`` calls, in nanoseconds; ``pause_s`` of sleep before each
    (as in a 1 kHz loop, where every call starts on caches the sleep let go cold)."""
    costs = np.empty(calls)
    clock, sleep = time.perf_counter_ns, time.sleep
    for i in range(calls):
        if pause_s:
            sleep(pause_s)
        start = clock()
        fn()
        costs[i] = clock() - start
    return costs


def _mujoco_leg(env, leg, dt_s: float):
    """The same two-link leg in MuJoCo: masses, lengths, radii, time step and fluid."""
    import mujoco  # a benchmark extra, not a runtime dependency

    l1, l2 = leg.thigh_length_m, leg.shank_length_m
    xml = f"""
    <mujoco>
      <option timestep="{dt_s}" density="{env.rho_kg_m3}" viscosity="{env.mu_pa_s}"
              gravity="0 0 {-env.g_m_s2}" integrator="Euler"/>
      <worldbody>
        <body name="thigh" pos="0 0 1.2">
          <joint name="hip" type="hinge" axis="0 1 0"/>
          <geom type="cylinder" fromto="0 0 0 0 0 {-l1}" size="{leg.r1}"
                mass="{leg.thigh_mass_kg}"/>
          <body name="shank" pos="0 0 {-l1}">
            <joint name="knee" type="hinge" axis="0 1 0"/>
            <geom type="cylinder" fromto="0 0 0 0 0 {-l2}" size="{leg.r2}"
                  mass="{leg.lower_leg_mass_kg}"/>
          </body>
        </body>
      </worldbody>
      <actuator><motor joint="hip"/><motor joint="knee"/></actuator>
    </mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    data.qpos[:] = (0.4, -0.3)
    data.qvel[:] = (1.0, -2.0)
    return mujoco, model, data


def bench_tick() -> dict:
    """Median and p99 of one full rig tick, beside MuJoCo's mj_step of the same leg.

    The rig walks in water. Back to back (the figures the targets are about), then paced
    by a 0.9 ms sleep as in the 1 kHz loop, for both; beside them, the snapshot the
    server publishes after every tick.
    """
    from exo_core.rig.rig import Rig, RigConfig

    rig = Rig(RigConfig())
    rig.set_world(PRESETS["water"])
    rig.start_walking()
    for _ in range(2000):  # past the engage ramp and the world blend
        rig.tick()
    mujoco, model, data = _mujoco_leg(PRESETS["water"], rig.config.leg, rig.dt_s)
    for _ in range(1000):
        mujoco.mj_step(model, data)

    tick = rig.tick
    tick_ns = _per_call_ns(tick, 20_000)
    step_ns = _per_call_ns(lambda: mujoco.mj_step(model, data), 20_000)
    paced_tick_ns = _per_call_ns(tick, 2_000, pause_s=0.0009)
    paced_step_ns = _per_call_ns(lambda: mujoco.mj_step(model, data), 2_000, pause_s=0.0009)

    def publish() -> None:
        rig.tick()
        rig.snapshot  # noqa: B018 -- built on first read

    publish_ns = _per_call_ns(publish, 5_000)
    tick_median = float(np.median(tick_ns)) / 1e3
    step_median = float(np.median(step_ns)) / 1e3
    return {
        "tick_median_us": tick_median,
        "tick_p99_us": float(np.percentile(tick_ns, 99)) / 1e3,
        "mujoco_step_median_us": step_median,
        "ratio": tick_median / step_median,
        "paced_tick_median_us": float(np.median(paced_tick_ns)) / 1e3,
        "paced_tick_p99_us": float(np.percentile(paced_tick_ns, 99)) / 1e3,
        "paced_mujoco_step_median_us": float(np.median(paced_step_ns)) / 1e3,
        "snapshot_median_us": float(np.median(publish_ns)) / 1e3 - tick_median,
    }


def bench_campaign() -> dict:
    """Closed-loop subject-steps per second of the batch rig, beside MuJoCo's rollout.

    Batch sizes 256 to 16384 are tried and the fastest is reported; MuJoCo's ``rollout``
    steps as many copies of the same two-link leg, on every core, as the batch rig uses.
    """
    import os

    from mujoco import rollout

    from exo_core.model.body import PAPER_SUBJECT
    from exo_core.model.environments import PRESET_ORDER
    from exo_core.rig.batch import BatchRig

    best = (0.0, 0)
    for size in (256, 1024, 4096, 16384):
        worlds = [PRESETS[PRESET_ORDER[i % len(PRESET_ORDER)]] for i in range(size)]
        rig = BatchRig([PAPER_SUBJECT] * size, worlds)
        for _ in range(50):
            rig.step()
        steps = 200
        start = time.perf_counter()
        for _ in range(steps):
            rig.step()
        rate = size * steps / (time.perf_counter() - start)
        best = max(best, (rate, size))
    rate, size = best

    mujoco, model, data = _mujoco_leg(PRESETS["water"], PAPER_SUBJECT, 0.001)
    full = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state = np.zeros((size, mujoco.mj_stateSize(model, full)))
    mujoco.mj_getState(model, data, state[0], full)
    state[:] = state[0]
    steps = max(100, 4_096_000 // size)  # about 8 s of MuJoCo at any size
    controls = np.zeros((size, steps, model.nu))
    workers = [mujoco.MjData(model) for _ in range(os.cpu_count() or 1)]
    rollout.rollout([model] * size, workers, state, controls[:, :10], nstep=10)  # warm-up
    start = time.perf_counter()
    rollout.rollout([model] * size, workers, state, controls, nstep=steps)
    mujoco_rate = size * steps / (time.perf_counter() - start)
    return {
        "batch_size": size,
        "batch_steps_per_s": rate,
        "mujoco_steps_per_s": mujoco_rate,
        "ratio": rate / mujoco_rate,
    }


BENCHES = {"core": bench_core, "tick": bench_tick, "campaign": bench_campaign}


def run(args) -> int:
    result = BENCHES[args.which]()
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        width = max(len(k) for k in result)
        for key, value in result.items():
            print(
                f"{key:<{width}}  {value:.4g}"
                if isinstance(value, float)
                else f"{key:<{width}}  {value}"
            )
    return 0
