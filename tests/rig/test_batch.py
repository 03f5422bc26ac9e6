"""The batch rig is the scalar rig over arrays: same numbers, same limits."""

import numpy as np
import pytest

from exo_core.model.body import PAPER_SUBJECT, LegModel
from exo_core.model.environments import PRESETS
from exo_core.rig import layout
from exo_core.rig.batch import BatchRig
from exo_core.rig.plant import ExoParameters
from exo_core.rig.rig import Rig, RigConfig

# Noise off, and encoders fine enough that round-off never lands the two on either side
# of a count (a step there is a velocity spike, real but not arithmetic).
QUIET = RigConfig(
    exo=ExoParameters(loadcell_noise_nm=0.0, insole_noise_n=0.0, encoder_counts_per_rev=2**40)
)


@pytest.mark.parametrize("slug", ["honey", "moon"])
def test_one_element_follows_the_scalar_rig(slug):
    env = PRESETS[slug]
    rig = Rig(QUIET)
    rig.set_world(env)
    rig.start_walking()
    batch = BatchRig([PAPER_SUBJECT], [env], QUIET)
    for _ in range(4500):  # past the first learning (the second heel strike)
        rig.tick()
        batch.step()
        truth = rig.robot.truth
        assert batch.h[0, 0] == pytest.approx(truth.theta1, abs=1e-6)
        assert batch.h[0, 1] == pytest.approx(truth.theta2, abs=1e-6)
        assert batch.tau_muscle[0, 0] == pytest.approx(truth.tau_muscle1, abs=1e-4)
        assert batch.out[0, 1] == pytest.approx(rig.last_command.tau2, abs=1e-4)
    assert batch.strides[0] == rig.robot.subject.strides_completed >= 1


def test_elements_do_not_interact():
    legs = [PAPER_SUBJECT, LegModel.from_anthropometry(80.0, 1.85)]
    worlds = [PRESETS["water"], PRESETS["jupiter"]]
    both = BatchRig(legs, worlds, QUIET)
    alone = [BatchRig([leg], [env], QUIET) for leg, env in zip(legs, worlds, strict=True)]
    for _ in range(1500):
        both.step()
        for rig in alone:
            rig.step()
    for k, rig in enumerate(alone):
        assert np.allclose(both.h[k], rig.h[0], atol=1e-9)


def test_every_element_stays_within_the_safety_limits():
    limits = RigConfig().limits
    rig = BatchRig([PAPER_SUBJECT] * 3, [PRESETS[s] for s in ("peanut_butter", "jupiter", "honey")])
    prev = rig.out.copy()
    for _ in range(2500):
        rig.step()
        assert np.all(np.abs(rig.out[:, 0]) <= limits.hip_torque_max_nm + 1e-9)
        assert np.all(np.abs(rig.out[:, 1]) <= limits.knee_torque_max_nm + 1e-9)
        assert np.all(np.abs(rig.out - prev) <= limits.hip_torque_rate_max_nm_s * 1e-3 + 1e-9)
        prev = rig.out.copy()


def test_one_world_per_leg():
    with pytest.raises(ValueError, match="one world per leg"):
        BatchRig([PAPER_SUBJECT], [PRESETS["water"], PRESETS["honey"]])


def test_threads_split_the_rows_without_changing_a_number(monkeypatch):
    """Above THREADED_MIN_ELEMENTS the rows go to several threads; the noise is drawn
    before the split, so the result is the same on any number of cores."""
    from exo_core.rig import batch

    size = batch.THREADED_MIN_ELEMENTS
    legs = [PAPER_SUBJECT, LegModel.from_anthropometry(80.0, 1.85)] * (size // 2)
    worlds = [PRESETS[s] for s in ("water", "moon")] * (size // 2)
    split = BatchRig(legs, worlds, seed=5)
    monkeypatch.setattr(batch.os, "cpu_count", lambda: 1)
    whole = BatchRig(legs, worlds, seed=5)
    monkeypatch.setattr(batch.os, "cpu_count", lambda: 3)
    three = BatchRig(legs, worlds, seed=5)
    assert len(whole._rows) == 1 and len(three._rows) == 3
    for _ in range(300):
        for rig in (split, whole, three):
            rig.step()
    assert np.array_equal(split.h, whole.h) and np.array_equal(three.h, whole.h)
    assert np.array_equal(split.tau_muscle, whole.tau_muscle)


def test_a_non_finite_reading_stops_only_that_element_as_the_rigs_supervisor_does():
    rig = BatchRig([PAPER_SUBJECT] * 2, [PRESETS["honey"]] * 2, QUIET)
    for _ in range(1500):
        rig.step()
    while not np.all(np.abs(rig.out) > 1.0):  # a moment when a ramp shows
        rig.step()
    before = rig.out.copy()
    rig.tau_int[0, 1] = np.nan
    rig.step()
    ramp_ticks = round(QUIET.limits.ramp_time_s / QUIET.dt_s)
    assert rig.safety[0] == layout.FAULT and rig.safety[1] == layout.ACTIVE
    assert np.array_equal(rig.out[0], before[0] * ((ramp_ticks - 1) / ramp_ticks))
    assert np.all(np.isfinite(rig.out[1])) and np.all(rig.out[1] != 0.0)
