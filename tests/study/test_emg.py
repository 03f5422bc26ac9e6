import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import signal
from scipy.optimize import brentq

from exo_core.errors import ParameterError
from exo_core.model.body import PAPER_SUBJECT
from exo_core.model.environments import PRESETS
from exo_core.model.gait import normal_gait
from exo_core.study import emg
from exo_core.study.emg import (
    BANDPASS_HZ,
    FS_HZ,
    FULL_SCALE_RMS_V,
    LOWPASS_HZ,
    EmgFileError,
    LiveEnvelope,
    bandpass_sos,
    compare_with_forces,
    cycle_profile,
    envelope,
    lowpass_sos,
    normalize_cycles,
    pearson_r,
    read_emg_csv,
    repeat_cycle,
    synthesize_emg,
)
from exo_core.study.muscles import HAMSTRINGS, RECTUS_FEMORIS, muscle_forces_for_world

HALF_POWER = 1.0 / math.sqrt(2.0)  # -3.01 dB


def _gain(sos, f_hz, fs_hz, zero_phase):
    """Effective gain at f: |H| for one pass, |H|^2 forward and backward."""
    _, h = signal.sosfreqz(sos, worN=[f_hz], fs=fs_hz)
    magnitude = abs(h[0])
    return magnitude * magnitude if zero_phase else magnitude


def _minus_3db(sos, fs_hz, zero_phase, low, high):
    return brentq(lambda f: _gain(sos, f, fs_hz, zero_phase) - HALF_POWER, low, high, xtol=1e-9)


@pytest.mark.parametrize("zero_phase", [True, False])
@pytest.mark.parametrize("fs_hz", [FS_HZ, 1200.0, 5000.0])
def test_filter_minus_3db_points_are_at_30_450_and_4_hz(zero_phase, fs_hz):
    band = bandpass_sos(fs_hz, zero_phase)
    low = lowpass_sos(fs_hz, zero_phase)
    measured = (
        _minus_3db(band, fs_hz, zero_phase, 1.0, 150.0),
        _minus_3db(band, fs_hz, zero_phase, 150.0, fs_hz / 2 - 1e-6),
        _minus_3db(low, fs_hz, zero_phase, 0.01, 40.0),
    )
    for value, target in zip(measured, (*BANDPASS_HZ, LOWPASS_HZ), strict=True):
        assert abs(value / target - 1.0) < 0.05  # the requirement
        assert value == pytest.approx(target, rel=1e-6)  # what the exact design gives
    # Orders as the paper states them: a 4th-order band-pass, a 2nd-order low-pass.
    assert 2 * len(band) == 4 and 2 * len(low) == 2


def test_uncorrected_two_pass_filters_would_miss_the_requirement():
    # Why the zero-phase design is corrected: run twice, the one-pass designs are 6 dB
    # down at their cut-offs and their -3 dB points move by more than 5 %.
    low = _minus_3db(lowpass_sos(FS_HZ, zero_phase=False), FS_HZ, True, 0.01, 40.0)
    assert low / LOWPASS_HZ - 1.0 < -0.15
    band = bandpass_sos(FS_HZ, zero_phase=False)
    assert _minus_3db(band, FS_HZ, True, 1.0, 150.0) / 30.0 - 1.0 > 0.05


def _sine_gain(sos, f_hz, zero_phase, seconds):
    t = np.arange(int(seconds * FS_HZ)) / FS_HZ
    x = np.sin(2.0 * np.pi * f_hz * t)
    y = signal.sosfiltfilt(sos, x) if zero_phase else signal.sosfilt(sos, x)
    middle = y[t.size // 3 : 2 * t.size // 3]  # away from start-up and end transients
    return math.sqrt(2.0 * np.mean(middle * middle))


def test_filters_measured_with_sines_are_3_db_down_at_the_stated_points():
    for zero_phase in (True, False):
        band = bandpass_sos(FS_HZ, zero_phase)
        low = lowpass_sos(FS_HZ, zero_phase)
        for f in BANDPASS_HZ:
            assert _sine_gain(band, f, zero_phase, 10.0) == pytest.approx(HALF_POWER, rel=2e-3)
        assert _sine_gain(low, LOWPASS_HZ, zero_phase, 60.0) == pytest.approx(HALF_POWER, rel=2e-3)
        assert _sine_gain(band, 100.0, zero_phase, 10.0) == pytest.approx(1.0, rel=2e-3)


def test_envelope_of_noise_modulated_by_a_known_activation_tracks_it():
    rng = np.random.default_rng(42)
    t = np.arange(int(20.0 * FS_HZ)) / FS_HZ
    activation = np.column_stack(
        [0.5 + 0.4 * np.sin(2.0 * np.pi * 1.0 * t), 0.05 + 0.9 * np.sin(np.pi * 0.6 * t) ** 8]
    )
    raw = synthesize_emg(activation, rng)
    env = envelope(raw)
    assert env.shape == raw.shape
    for j in range(2):
        assert pearson_r(env[:, j], activation[:, j]) >= 0.95
    # Scale: a rectified Gaussian averages sqrt(2/pi) of its RMS; the band-pass keeps the
    # share of the synthetic spectrum between 30 and 450 Hz.
    shaping = signal.butter(1, emg.EMG_BAND_HZ, btype="bandpass", output="sos", fs=FS_HZ)
    _, h_shape = signal.sosfreqz(shaping, worN=2**16, fs=FS_HZ)
    _, h_band = signal.sosfreqz(bandpass_sos(FS_HZ), worN=2**16, fs=FS_HZ)
    kept = math.sqrt(np.sum(np.abs(h_shape * h_band**2) ** 2) / np.sum(np.abs(h_shape) ** 2))
    expected = FULL_SCALE_RMS_V * math.sqrt(2.0 / math.pi) * kept
    assert np.mean(env[:, 0]) / np.mean(activation[:, 0]) == pytest.approx(expected, rel=0.03)


def test_synthetic_emg_scales_with_activation_and_is_reproducible():
    a = np.r_[np.ones(40_000), np.zeros(40_000)]
    x = synthesize_emg(a, np.random.default_rng(1))
    assert np.array_equal(x, synthesize_emg(a, np.random.default_rng(1)))
    assert not np.array_equal(x, synthesize_emg(a, np.random.default_rng(2)))
    full = math.sqrt(FULL_SCALE_RMS_V**2 + emg.SENSOR_NOISE_RMS_V**2)
    assert np.std(x[1000:39_000]) == pytest.approx(full, rel=0.03)
    assert np.std(x[41_000:]) == pytest.approx(emg.SENSOR_NOISE_RMS_V, rel=0.03)
    # The energy sits in the surface-EMG band: most of it between 30 and 450 Hz.
    f, p = signal.welch(x[:40_000], fs=FS_HZ, nperseg=4096)
    assert p[(f >= 30) & (f <= 450)].sum() / p.sum() > 0.85
    with pytest.raises(ParameterError, match="activation"):
        synthesize_emg(np.array([0.5, 1.5]), np.random.default_rng(0))
    with pytest.raises(ParameterError, match="rng"):
        synthesize_emg(np.ones(10), 3)


@settings(max_examples=25, deadline=None)
@given(st.lists(st.integers(1, 3000), min_size=1, max_size=8), st.integers(0, 2**32 - 1))
def test_live_envelope_gives_the_same_samples_for_any_blocking(blocks, seed):
    x = np.random.default_rng(seed).normal(0.0, 1e-3, (sum(blocks), 2))
    live = LiveEnvelope(n_channels=2)
    pieces, start = [], 0
    for size in blocks:
        pieces.append(live.process(x[start : start + size]))
        start += size
    once = LiveEnvelope(n_channels=2).process(x)
    assert np.allclose(np.concatenate(pieces), once, rtol=0.0, atol=1e-15)
    # And it is the causal chain: one-pass filters at the stated cut-offs.
    band = signal.sosfilt(bandpass_sos(FS_HZ, zero_phase=False), x, axis=0)
    expected = signal.sosfilt(lowpass_sos(FS_HZ, zero_phase=False), np.abs(band), axis=0)
    assert np.allclose(once, expected, rtol=0.0, atol=1e-15)


def test_live_envelope_lags_while_the_offline_one_does_not():
    rng = np.random.default_rng(9)
    f = 0.8
    t = np.arange(int(40.0 * FS_HZ)) / FS_HZ
    activation = 0.5 + 0.45 * np.sin(2.0 * np.pi * f * t)
    raw = synthesize_emg(np.repeat(activation[:, None], 4, axis=1), rng)  # 4 recordings
    middle = slice(int(2.5 * FS_HZ), int(37.5 * FS_HZ))  # 28 whole cycles, no end effects

    def lag_s(series):
        # Phase of the 0.8 Hz component against the activation's sine, as a delay,
        # averaged over the recordings.
        x = series[middle] - series[middle].mean(axis=0)
        sin, cos = np.sin(2 * np.pi * f * t[middle]), np.cos(2 * np.pi * f * t[middle])
        return float(np.mean(np.arctan2(-(cos @ x), sin @ x))) / (2.0 * np.pi * f)

    assert abs(lag_s(envelope(raw))) < 2e-3
    # One pass of the 4 Hz second-order low-pass: phase atan(sqrt(2) x / (1 - x^2)) at
    # x = 0.8 / 4 Hz, 57 ms at 0.8 Hz.
    x = f / LOWPASS_HZ
    expected = math.atan2(math.sqrt(2.0) * x, 1.0 - x * x) / (2.0 * np.pi * f)
    live = LiveEnvelope(n_channels=4)
    assert lag_s(live.process(raw)) == pytest.approx(expected, abs=4e-3)
    live.reset()
    assert np.array_equal(live.process(raw[:100]), LiveEnvelope(n_channels=4).process(raw[:100]))
    with pytest.raises(ParameterError, match="channels"):
        live.process(np.zeros((10, 3)))


@settings(max_examples=30, deadline=None)
@given(
    st.lists(st.floats(0.8, 1.6), min_size=1, max_size=6),
    st.lists(st.floats(0.5, 2.0), min_size=6, max_size=6),
)
def test_cycle_normalization_recovers_the_stride_profile(durations, gains):
    gains = np.array(gains[: len(durations)])
    strikes = np.concatenate([[0.3], 0.3 + np.cumsum(durations)])
    t = np.arange(0.0, strikes[-1] + 0.3, 1.0 / FS_HZ)
    stride = np.clip(np.searchsorted(strikes, t, side="right") - 1, 0, len(durations) - 1)
    phase = (t - strikes[stride]) / np.diff(strikes)[stride]

    def shape(p):
        return np.sin(2.0 * np.pi * p) + 0.3 * np.cos(4.0 * np.pi * p) - 0.3

    x = np.column_stack([gains[stride] * shape(phase), -shape(phase)])
    cycle = normalize_cycles(t, x, strikes)
    assert cycle.percent.shape == (101,) and cycle.strides.shape == (len(durations), 101, 2)
    assert cycle.percent[0] == 0.0 and cycle.percent[-1] == 100.0
    p = cycle.percent / 100.0
    assert np.allclose(cycle.mean[:, 0], gains.mean() * shape(p), atol=2e-3)
    assert np.allclose(cycle.mean[:, 1], -shape(p), atol=2e-3)
    if len(durations) > 1:
        assert np.allclose(cycle.sd[:, 0], gains.std(ddof=1) * np.abs(shape(p)), atol=2e-3)
        assert np.allclose(cycle.sd[:, 1], 0.0, atol=2e-3)
    else:
        assert np.all(np.isnan(cycle.sd))


def test_cycle_helpers_validate_and_wrap():
    phase = np.arange(100.0)
    values = np.sin(2.0 * np.pi * phase / 100.0)
    profile = cycle_profile(phase, values)
    assert profile.shape == (101,) and profile[0] == profile[-1] == 0.0
    assert profile[25] == pytest.approx(1.0)
    t, sig, strikes = repeat_cycle(values, 1.5, 3)
    assert strikes.tolist() == [0.0, 1.5, 3.0, 4.5] and t[-1] >= 4.5
    assert np.allclose(normalize_cycles(t, sig, strikes).mean, profile, atol=1e-3)
    with pytest.raises(ParameterError, match="heel_strikes_s"):
        normalize_cycles(t, sig, [0.0])
    with pytest.raises(ParameterError, match="within the record"):
        normalize_cycles(t, sig, [0.0, 10.0])
    with pytest.raises(ParameterError, match="x"):
        normalize_cycles(t, sig[:-1], strikes)
    assert pearson_r([1.0, 2.0, 4.0], [2.0, 4.0, 8.0]) == pytest.approx(1.0)
    assert pearson_r([1.0, 3.0, 2.0], [0.5, -1.0, 0.0]) == pytest.approx(
        np.corrcoef([1.0, 3.0, 2.0], [0.5, -1.0, 0.0])[0, 1]
    )
    assert math.isnan(pearson_r([1.0, 1.0, 1.0], [1.0, 2.0, 3.0]))
    with pytest.raises(ParameterError, match="fs_hz"):
        envelope(np.zeros(100), fs_hz=800.0)
    with pytest.raises(ParameterError, match="samples"):
        envelope(np.zeros(5))


GAIT = normal_gait()


def _world(slug, basis):
    return muscle_forces_for_world(PAPER_SUBJECT, GAIT, PRESETS[slug], basis, n_samples=1000)


def _virtual_emg(world, seed, strides=10):
    """HAM and RF EMG of a subject whose muscles follow ``world``'s activations."""
    activation = world.solution.activations[:, [HAMSTRINGS, RECTUS_FEMORIS]]
    t, a, strikes = repeat_cycle(activation, GAIT.stride_time_s, strides)
    return t, synthesize_emg(a, np.random.default_rng(seed)), strikes


def _forces(world):
    return {
        "ham": cycle_profile(world.phase_pct, world.hamstrings_n),
        "rf": cycle_profile(world.phase_pct, world.rectus_femoris_n),
    }


@pytest.mark.parametrize("basis", ["environment", "muscle"])
def test_earth_ham_envelope_follows_the_estimated_ham_force(basis):
    world = _world("earth", basis)
    t, raw, strikes = _virtual_emg(world, seed=2026)
    result = compare_with_forces(t, raw, strikes, _forces(world), ("ham", "rf"))
    assert result.cycle.mean.shape == (101, 2) and result.cycle.strides.shape == (10, 101, 2)
    assert result.r["ham"] >= 0.9  # the paper: 0.91
    assert result.r["rf"] >= 0.9


def test_earth_ham_force_depends_on_the_torque_it_is_estimated_from():
    # The paper estimates HAM from the environment torque alone; a subject walking the
    # same kinematics also drives the leg's inertia. At Earth the two HAM profiles barely
    # correlate, so an EMG that follows the whole effort would not give the paper's 0.91.
    world_env, world_all = _world("earth", "environment"), _world("earth", "muscle")
    t, raw, strikes = _virtual_emg(world_all, seed=7)
    result = compare_with_forces(t, raw, strikes, _forces(world_env), ("ham", "rf"))
    assert result.r["ham"] < 0.5
    assert pearson_r(world_env.hamstrings_n, world_all.hamstrings_n) < 0.5


def _csv(t, samples, names=("ham", "rf")):
    lines = ["# synthetic HAM and RF", "time_s," + ",".join(names)]
    lines += [
        ",".join(repr(float(v)) for v in (ti, *row)) for ti, row in zip(t, samples, strict=True)
    ]
    return "\n".join(lines) + "\n"


def test_real_emg_from_csv_runs_through_the_same_analysis(tmp_path):
    world = _world("earth", "environment")
    t, raw, strikes = _virtual_emg(world, seed=5, strides=4)
    text = _csv(t, raw)
    recording = read_emg_csv(text)
    assert recording.channels == ("ham", "rf") and recording.source == "<text>"
    assert recording.fs_hz == pytest.approx(FS_HZ, rel=1e-9)
    assert np.array_equal(recording.samples, raw)
    direct = compare_with_forces(t, raw, strikes, _forces(world), ("ham", "rf"))
    path = tmp_path / "walk.csv"
    path.write_text(text, encoding="utf-8-sig")
    from_file = read_emg_csv(path).compare_with_forces(strikes, {"ham": _forces(world)["ham"]})
    assert from_file.r.keys() == {"ham"}
    assert from_file.r["ham"] == pytest.approx(direct.r["ham"], rel=1e-9)
    assert np.allclose(from_file.cycle.mean, direct.cycle.mean, rtol=1e-9, atol=0.0)


GOOD = "time_s,ham,rf\n" + "".join(f"{i / 1000:.3f},{i % 7}.0,{i % 5}.0\n" for i in range(20))


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "no header row"),
        ("t,ham\n0,1\n0.001,2\n0.002,3\n", "first column must be 'time'"),
        ("time,ham,ham\n0,1,1\n0.001,1,1\n0.002,1,1\n", "ham repeated"),
        ("time,ham\n0,1\n", "need at least 2"),
        ("time,ham\n0,1\n0.001,2\n0.002,x\n", "line 4, column 'ham': 'x' is not a finite number"),
        ("time,ham\n0,1\n0.001,2\n0.002,nan\n", "line 4, column 'ham'"),
        ("time,ham,rf\n0,1,2\n0.001,2\n0.002,3,4\n", "line 3: 2 fields but 3 columns"),
        ("time,ham\n0,1\n0.001,2\n0.001,3\n", "line 4, column 'time': time 0.001 s does not"),
        (
            "time,ham\n0,1\n0.001,2\n0.002,3\n0.0035,4\n0.0045,5\n",
            "line 5, column 'time': time step",
        ),
        ("time,ham\n0,1\n0.002,2\n0.004,3\n", "sampled at 500 Hz"),
    ],
)
def test_csv_errors_name_the_line_and_column(text, message):
    with pytest.raises(EmgFileError, match=message):
        read_emg_csv(text if "\n" in text else text + "\n")


def test_csv_reader_reports_unreadable_files(tmp_path):
    assert read_emg_csv(GOOD).samples.shape == (20, 2)
    with pytest.raises(EmgFileError, match="cannot read EMG file"):
        read_emg_csv(tmp_path / "missing.csv")
    binary = tmp_path / "binary.csv"
    binary.write_bytes(b"time,ham\n\xff\xfe\n")
    with pytest.raises(EmgFileError, match="not a text file"):
        read_emg_csv(binary)
    with pytest.raises(EmgFileError, match="file path or the file's text"):
        read_emg_csv(42)
