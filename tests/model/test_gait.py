"""Tests for exo_core.model.gait: the Fourier reference gait and the built-in normal gait."""

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from exo_core.errors import ParameterError
from exo_core.model.gait import (
    WALK_RATIO_M_S_PER_STEP,
    FourierGait,
    normal_gait,
    stride_time_for_speed,
)
from exo_core.model.kinematics import ankle_positions

REFERENCE = Path(__file__).parents[2].parent / "shared" / "reference" / "opensim"
TWO_KMH = 2.0 / 3.6

times = st.floats(min_value=-50.0, max_value=50.0, allow_nan=False)
speeds = st.floats(min_value=0.3, max_value=1.5, allow_nan=False)


def read_mot_columns(path: Path, *names: str) -> tuple[np.ndarray, ...]:
    """The named columns of an OpenSim .mot, read with numpy alone (not exo_core.model.opensim)."""
    lines = path.read_text().splitlines()
    header = [line.strip().lower() for line in lines].index("endheader") + 1
    columns = lines[header].split()
    data = np.loadtxt(path, skiprows=header + 1)
    return tuple(data[:, columns.index(name)] for name in names)


@pytest.fixture(scope="module")
def normal_mot() -> tuple[np.ndarray, np.ndarray]:
    t, hip, knee = read_mot_columns(
        REFERENCE / "normal.mot", "time", "hip_flexion_r", "knee_angle_r"
    )
    return t, np.radians(np.column_stack([hip, knee]))


@pytest.fixture(scope="module")
def gait() -> FourierGait:
    return normal_gait()


def test_normal_gait_reproduces_opensim_normal_mot(normal_mot):
    t, theta = normal_mot
    # normal.mot spans one stride in 1 s; compare at its own phases.
    fitted, _, _ = normal_gait().with_stride_time(1.0).evaluate(t)
    error_deg = np.degrees(fitted - theta)
    rms = np.sqrt(np.mean(error_deg**2, axis=0))
    assert np.all(rms < 1.0), rms
    assert np.abs(error_deg).max() < 0.5


@given(t=times)
def test_sample_is_periodic(gait, t):
    assert gait.sample(t) == pytest.approx(gait.sample(t + gait.stride_time_s), abs=1e-9)


@given(t=times)
def test_analytic_derivatives_match_central_differences(gait, t):
    h = 1e-5
    before, after = np.array(gait.sample(t - h)), np.array(gait.sample(t + h))
    now = np.array(gait.sample(t))
    # Angles -> velocities and velocities -> accelerations.
    np.testing.assert_allclose((after[:2] - before[:2]) / (2 * h), now[2:4], atol=1e-5)
    np.testing.assert_allclose((after[2:4] - before[2:4]) / (2 * h), now[4:], atol=1e-4)


@given(t=st.lists(times, min_size=1, max_size=20))
def test_evaluate_equals_sample(gait, t):
    theta, omega, alpha = gait.evaluate(np.array(t))
    assert theta.shape == omega.shape == alpha.shape == (len(t), 2)
    scalar = np.array([gait.sample(x) for x in t])
    np.testing.assert_allclose(scalar[:, :2], theta, atol=1e-12)
    np.testing.assert_allclose(scalar[:, 2:4], omega, atol=1e-11)
    np.testing.assert_allclose(scalar[:, 4:], alpha, atol=1e-10)


def test_evaluate_rejects_bad_times(gait):
    with pytest.raises(ParameterError, match="t_s"):
        gait.evaluate(np.zeros((2, 2)))
    with pytest.raises(ParameterError, match="t_s"):
        gait.evaluate(np.array([0.0, np.nan]))
    with pytest.raises(ParameterError, match="t_s"):
        gait.sample(math.inf)
    with pytest.raises(ParameterError, match="t_s"):
        gait.sample("0.1")


def test_cycle_covers_one_stride(gait):
    t, theta, omega, alpha = gait.cycle(400)
    assert t.shape == (400,) and theta.shape == omega.shape == alpha.shape == (400, 2)
    assert t[0] == 0.0 and t[-1] < gait.stride_time_s
    np.testing.assert_allclose(np.diff(t), gait.stride_time_s / 400)
    np.testing.assert_allclose(theta, gait.evaluate(t)[0])
    with pytest.raises(ParameterError, match="n_samples"):
        gait.cycle(0)


@given(stride=st.floats(min_value=0.5, max_value=3.0), phase=st.floats(0.0, 1.0))
def test_with_stride_time_keeps_the_angle_profile(gait, stride, phase):
    other = gait.with_stride_time(stride)
    assert other.stride_time_s == stride and other.source == gait.source
    mine = np.array(gait.sample(phase * gait.stride_time_s))
    theirs = np.array(other.sample(phase * stride))
    ratio = gait.stride_time_s / stride
    np.testing.assert_allclose(theirs[:2], mine[:2], atol=1e-12)
    np.testing.assert_allclose(theirs[2:4], mine[2:4] * ratio, atol=1e-10)
    np.testing.assert_allclose(theirs[4:], mine[4:] * ratio**2, atol=1e-9)


def test_fit_recovers_known_coefficients():
    truth = FourierGait(1.3, (0.1, 0.3, -0.05, 0.02, 0.01), (-0.4, 0.05, 0.3, -0.1, 0.02))
    phase = np.random.default_rng(7).uniform(0.0, 1.0, 40)
    theta, _, _ = truth.evaluate(phase * truth.stride_time_s)
    fitted = FourierGait.fit(phase, theta, 1.3, harmonics=2, source="synthetic")
    np.testing.assert_allclose(fitted.hip_coeffs, truth.hip_coeffs, atol=1e-12)
    np.testing.assert_allclose(fitted.knee_coeffs, truth.knee_coeffs, atol=1e-12)
    assert fitted.harmonics == 2 and fitted.source == "synthetic"


def test_fit_rejects_bad_input():
    phase = np.linspace(0.0, 1.0, 10, endpoint=False)
    theta = np.zeros((10, 2))
    with pytest.raises(ParameterError, match=r"phase.*17 distinct phases"):
        FourierGait.fit(phase, theta, 1.0, harmonics=8)
    with pytest.raises(ParameterError, match="theta"):
        FourierGait.fit(phase, np.zeros((9, 2)), 1.0, harmonics=2)
    with pytest.raises(ParameterError, match="theta"):
        FourierGait.fit(phase, np.full((10, 2), np.nan), 1.0, harmonics=2)
    with pytest.raises(ParameterError, match="harmonics"):
        FourierGait.fit(phase, theta, 1.0, harmonics=-1)


@pytest.mark.parametrize("stride", [0.0, -1.0, math.nan, math.inf, "1.0", True])
def test_stride_time_must_be_positive_and_finite(stride):
    with pytest.raises(ParameterError, match="stride_time_s"):
        FourierGait(stride, (0.0,), (0.0,))


def test_coefficients_are_validated():
    with pytest.raises(ParameterError, match="hip_coeffs"):
        FourierGait(1.0, (0.0, 1.0), (0.0, 1.0))
    with pytest.raises(ParameterError, match="knee_coeffs"):
        FourierGait(1.0, (0.0, 1.0, 0.0), (0.0,))
    with pytest.raises(ParameterError, match="knee_coeffs"):
        FourierGait(1.0, (0.0,), (math.nan,))
    with pytest.raises(ParameterError, match="hip_coeffs"):
        FourierGait(1.0, ("a",), (0.0,))


def test_gait_is_frozen_and_hashable():
    a = FourierGait(1.0, np.array([0.1, 0.2, 0.3]), [0.0, 0.1, 0.0])
    b = FourierGait(1.0, (0.1, 0.2, 0.3), (0.0, 0.1, 0.0))
    assert isinstance(a.hip_coeffs, tuple) and a == b and hash(a) == hash(b)
    with pytest.raises(dataclasses.FrozenInstanceError):
        a.stride_time_s = 2.0


def test_stride_time_follows_the_walk_ratio():
    for v in (0.3, TWO_KMH, 1.0, 1.5):
        assert stride_time_for_speed(v) == pytest.approx(2 * math.sqrt(0.00638 * 60 / v))
    assert math.isclose(WALK_RATIO_M_S_PER_STEP, 0.3828)


def test_stride_time_is_plausible_at_the_ends_of_the_range():
    # Asked for about 1.5-1.6 s at 2 km/h; the cited walk ratio gives 1.66 s there.
    assert 1.5 <= stride_time_for_speed(TWO_KMH) <= 1.7
    assert 0.95 <= stride_time_for_speed(1.5) <= 1.1
    assert normal_gait().stride_time_s == stride_time_for_speed(TWO_KMH)


@given(a=speeds, b=speeds)
def test_stride_time_decreases_with_speed(a, b):
    slow, fast = sorted((a, b))  # every example checks, whichever comes first
    assert stride_time_for_speed(slow) >= stride_time_for_speed(fast)
    # Strictly so beyond rounding: speeds a few ulps apart may round to one time.
    if fast - slow > 1e-9:
        assert stride_time_for_speed(slow) > stride_time_for_speed(fast)


@pytest.mark.parametrize("speed", [0.29, 1.51, 0.0, -1.0, math.nan, "1.0", None])
def test_out_of_range_speed_names_the_field_and_range(speed):
    for call in (stride_time_for_speed, normal_gait):
        with pytest.raises(ParameterError) as info:
            call(speed)
        assert info.value.field == "speed_m_s"
        assert "speed_m_s" in str(info.value) and "0.3" in str(info.value)
        assert "1.5" in str(info.value)


@pytest.mark.parametrize("height", [1.0, 174.6, math.nan])
def test_height_is_checked(height):
    with pytest.raises(ParameterError, match="height_m"):
        normal_gait(1.0, height)


@settings(max_examples=25)
@given(speed=speeds)
def test_ankle_stays_below_the_hip_with_a_plausible_excursion(speed):
    _, theta, _, _ = normal_gait(speed).cycle(500)
    ankle = ankle_positions(0.43, 0.43, theta)
    assert ankle[:, 1].max() < -0.6  # the leg never folds up to the hip
    assert ankle[:, 1].min() >= -0.86  # and never exceeds its length
    excursion = np.ptp(ankle[:, 0])
    assert 0.5 < excursion < 0.9
    # Furthest forward near heel strike (late swing), furthest back near toe-off.
    phase = np.arange(500) / 500
    assert phase[np.argmax(ankle[:, 0])] > 0.85
    assert 0.4 < phase[np.argmin(ankle[:, 0])] < 0.7
