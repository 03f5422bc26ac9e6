"""Tests for exo_core.model.opensim: reading .mot/.sto files and cutting them into gait cycles."""

import contextlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from exo_core.errors import GaitFileError, ParameterError
from exo_core.model.gait import FourierGait, normal_gait
from exo_core.model.opensim import Motion, gait_cycles, heel_strikes, load_motion, to_gait

REFERENCE = Path(__file__).parents[2].parent / "shared" / "reference" / "opensim"
NORMAL = REFERENCE / "normal.mot"
SUBJECT01 = REFERENCE / "subject01_walk1_ik.mot"
GRF = REFERENCE / "subject01_walk1_grf.mot"

OLD_HEADER = "trial\nversion=1\nnRows={rows}\nnColumns={columns}\ninDegrees=yes\n"
OLD_HEADER += "Units are S.I. units (second, meters, Newtons, ...)\nendheader\n"


def mot_text(columns, rows, header=OLD_HEADER) -> str:
    """An OpenSim file's text: header, tab-separated column names, one line per row."""
    lines = ["\t".join(columns)] + ["\t".join(f"{v:.10g}" for v in row) for row in rows]
    return header.format(rows=len(rows), columns=len(columns)) + "\n".join(lines) + "\n"


def good_rows(n=8):
    t = np.linspace(0.0, 0.7, n)
    return np.column_stack([t, 20 * np.cos(6 * t), -30 + 25 * np.sin(6 * t)])


GOOD_COLUMNS = ("time", "hip_flexion_r", "knee_angle_r")


def rms_deg(gait: FourierGait, motion: Motion, start_s: float) -> np.ndarray:
    """RMS difference (deg) between the gait, phase 0 at ``start_s``, and the trial."""
    theta, _, _ = gait.evaluate(motion.time_s - start_s)
    return np.sqrt(np.mean(np.degrees(theta - motion.theta) ** 2, axis=0))


@pytest.fixture(scope="module")
def grf_heel_strikes() -> dict[str, np.ndarray]:
    """Force-plate contact times of subject01 (vertical force rising through 20 N)."""
    lines = GRF.read_text().splitlines()
    header = [line.strip() for line in lines].index("endheader") + 1
    columns = lines[header].split()
    data = np.loadtxt(GRF, skiprows=header + 1)
    strikes = {}
    for side, column in (("right", "ground_force_vy"), ("left", "1_ground_force_vy")):
        loaded = data[:, columns.index(column)] > 20.0
        rising = np.flatnonzero(~loaded[:-1] & loaded[1:]) + 1
        strikes[side] = data[rising, 0]
    return strikes


# --- reading real files -------------------------------------------------------------


@pytest.mark.parametrize("side", ["right", "left"])
def test_normal_mot_loads(side):
    motion = load_motion(NORMAL, side)
    assert motion.time_s.shape == motion.hip_rad.shape == motion.knee_rad.shape == (51,)
    assert motion.time_s[0] == 0.0 and motion.time_s[-1] == 1.0
    assert len(motion.columns) == 18 and motion.columns[0] == "time"
    assert motion.side == side and motion.source == str(NORMAL)
    first = {"right": (24.61, -3.94), "left": (-16.56, -8.2)}[side]
    np.testing.assert_allclose(np.degrees([motion.hip_rad[0], motion.knee_rad[0]]), first)


@pytest.mark.parametrize("side", ["right", "left"])
def test_subject01_loads(side):
    motion = load_motion(SUBJECT01, side)
    assert motion.time_s.shape == (73,)
    assert motion.time_s[0] == pytest.approx(0.4) and motion.time_s[-1] == pytest.approx(1.6)
    assert len(motion.columns) == 24
    assert np.degrees(motion.knee_rad).min() < -65  # swing knee flexion
    assert not motion.time_s.flags.writeable


def test_text_and_path_give_the_same_motion():
    from_text = load_motion(SUBJECT01.read_text(), "left")
    from_path = load_motion(str(SUBJECT01), "left")
    np.testing.assert_array_equal(from_text.theta, from_path.theta)
    assert from_text.source == "<text>"


def test_radian_sto_with_extra_columns_equals_its_degree_twin(tmp_path):
    t = np.linspace(0.0, 1.2, 61)
    hip_deg, knee_deg = 22 * np.cos(2 * np.pi * t / 1.2), -35 + 30 * np.sin(2 * np.pi * t / 1.2)
    extra = np.column_stack([np.sin(t), 3 * t, np.cos(t)])
    sto_header = "inDegrees=no\nDataType=double\nversion=1\nOpenSimVersion=4.4-2022\nendheader\n"
    sto_columns = ("time", "pelvis_tilt", "knee_angle_r", "hip_flexion_r", "ankle_angle_r", "x")
    sto_rows = np.column_stack(
        [t, extra[:, 0], np.radians(knee_deg), np.radians(hip_deg), extra[:, 1:]]
    )
    (tmp_path / "trial.sto").write_text(mot_text(sto_columns, sto_rows, sto_header))
    (tmp_path / "trial.mot").write_text(
        mot_text(GOOD_COLUMNS, np.column_stack([t, hip_deg, knee_deg]))
    )
    radians = load_motion(tmp_path / "trial.sto")
    degrees = load_motion(tmp_path / "trial.mot")
    np.testing.assert_allclose(radians.time_s, degrees.time_s)
    np.testing.assert_allclose(radians.theta, degrees.theta, atol=1e-9)
    assert radians.columns == sto_columns


def test_space_separated_file_without_counts_defaults_to_degrees():
    rows = good_rows()
    text = "endheader\n" + "time  hip_flexion_r knee_angle_r\n"
    text += "\n".join("   ".join(f"{v:.10g}" for v in row) for row in rows) + "\n\n"
    motion = load_motion(text)
    np.testing.assert_allclose(motion.hip_rad, np.radians(rows[:, 1]))


# --- gait cycles and to_gait on real files ------------------------------------------


def test_normal_mot_is_one_normalised_cycle():
    motion = load_motion(NORMAL)
    assert gait_cycles(motion) == [(0.0, 1.0)]
    gait = to_gait(motion)
    assert gait.stride_time_s == 1.0
    assert np.all(rms_deg(gait, motion, 0.0) < 1.0)


def test_normal_mot_left_leg_closes_within_a_frame():
    motion = load_motion(NORMAL, "left")
    [(start, end)] = gait_cycles(motion)
    assert end - start == pytest.approx(1.0, abs=0.03)
    assert np.all(rms_deg(to_gait(motion), motion, start) < 1.0)


@pytest.mark.parametrize("side", ["right", "left"])
def test_subject01_holds_one_stride_matching_the_force_plates(side, grf_heel_strikes):
    motion = load_motion(SUBJECT01, side)
    cycles = gait_cycles(motion)
    assert len(cycles) == 1  # 1.2 s of data, a stride of about 1.23 s
    (start, end) = cycles[0]
    plates = grf_heel_strikes[side]
    plate_stride = plates[1] - plates[0]
    assert end - start == pytest.approx(plate_stride, abs=0.03)
    # The kinematic heel strike runs a little early against force-plate contact.
    nearest = plates[np.argmin(np.abs(plates - start))]
    assert -0.05 < start - nearest <= 0.0
    gait = to_gait(motion)
    assert 1.0 <= gait.stride_time_s <= 1.3
    assert np.all(rms_deg(gait, motion, start) < 1.0)
    assert side in gait.source and "subject01_walk1_ik.mot" in gait.source


def test_explicit_cycles_match_detected_ones():
    motion = load_motion(SUBJECT01)
    detected = to_gait(motion)
    explicit = to_gait(motion, cycles=gait_cycles(motion))
    assert explicit == detected


def synthetic_trial(strides: float, stride_s: float = 1.1, rate_hz: float = 100.0) -> Motion:
    """normal_gait over several strides with a slightly varying cadence and some noise."""
    rng = np.random.default_rng(3)
    t = np.arange(0.0, strides * stride_s, 1.0 / rate_hz)
    warped = t + 0.005 * np.sin(2 * np.pi * t / (3.3 * stride_s))
    theta, _, _ = normal_gait().with_stride_time(stride_s).evaluate(warped)
    theta = np.degrees(theta) + rng.normal(0.0, 0.2, theta.shape)
    return load_motion(mot_text(GOOD_COLUMNS, np.column_stack([t, theta])))


def test_multi_stride_trial_is_cut_at_heel_strikes():
    motion = synthetic_trial(5.2)  # heel strikes near 0.97, 2.07, ... 4.37 strides
    cycles = gait_cycles(motion)
    assert len(cycles) == 4
    np.testing.assert_allclose([b - a for a, b in cycles], 1.1, atol=0.03)
    np.testing.assert_allclose(np.diff(heel_strikes(motion)), 1.1, atol=0.03)
    assert len(gait_cycles(motion, n_cycles=2)) == 2
    gait = to_gait(motion, cycles=4)
    assert gait.stride_time_s == pytest.approx(1.1, abs=0.01)
    for start, end in cycles:  # each stride in its own normalised time
        inside = (motion.time_s >= start) & (motion.time_s < end)
        phase = (motion.time_s[inside] - start) / (end - start)
        theta, _, _ = gait.evaluate(phase * gait.stride_time_s)
        error = np.degrees(theta - motion.theta[inside])
        assert np.all(np.sqrt(np.mean(error**2, axis=0)) < 1.0)
    with pytest.raises(GaitFileError, match=r"asked for 5 gait cycles.*holds 4"):
        gait_cycles(motion, n_cycles=5)


def test_less_than_one_cycle_is_reported_with_the_duration():
    lines = [line for line in SUBJECT01.read_text().splitlines() if not line.startswith("nRows")]
    first_row = lines.index("endheader") + 2
    motion = load_motion("\n".join(lines[: first_row + 30]))  # 30 rows at 60 Hz
    with pytest.raises(GaitFileError, match=r"less than one gait cycle.*lasts 0\.483 s"):
        to_gait(motion)


def test_heel_strikes_too_far_apart_are_not_a_stride():
    # Two strides of walking with a 7 s standstill between them.
    motion = synthetic_trial(2.2)
    t, theta = motion.time_s, np.degrees(motion.theta)
    pause = t > 1.5
    still = np.arange(1.55, 8.5, 0.05)
    times = np.concatenate([t[~pause], still, t[pause] + 7.0])
    angles = np.vstack([theta[~pause], np.repeat(theta[~pause][-1:], still.size, 0), theta[pause]])
    paused = load_motion(mot_text(GOOD_COLUMNS, np.column_stack([times, angles])))
    assert heel_strikes(paused).size == 2
    with pytest.raises(GaitFileError, match="2 heel strikes but no steady stride"):
        gait_cycles(paused)


def test_to_gait_rejects_bad_arguments():
    motion = load_motion(NORMAL)
    with pytest.raises(ParameterError, match="samples"):
        to_gait(motion, samples=10)
    with pytest.raises(ParameterError, match="harmonics"):
        to_gait(motion, harmonics="8")
    for cycles in ([], 0, "ab", [(0.0,)]):
        with pytest.raises(ParameterError, match="cycles"):
            to_gait(motion, cycles=cycles)
    with pytest.raises(ParameterError, match="n_cycles"):
        gait_cycles(motion, n_cycles=0)
    with pytest.raises(GaitFileError, match="starts outside the trial"):
        to_gait(motion, cycles=[(5.0, 6.0)])
    with pytest.raises(GaitFileError, match="covers only"):
        to_gait(motion, cycles=[(0.5, 2.5)])


# --- bad files ----------------------------------------------------------------------


def replace_line(text: str, line_number: int, new: str) -> str:
    lines = text.splitlines()
    lines[line_number - 1] = new
    return "\n".join(lines) + "\n"


GOOD = mot_text(GOOD_COLUMNS, good_rows())
FIRST_ROW = OLD_HEADER.count("\n") + 2  # line number of the first data row


def test_good_text_loads():
    assert load_motion(GOOD).time_s.size == 8


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        (GOOD.replace("knee_angle_r", "knee_angle_l"), r"knee_angle_r.*has columns time, hip"),
        (replace_line(GOOD, FIRST_ROW + 2, "0.2\tabc\t-20"), rf"line {FIRST_ROW + 2}.*hip_flex"),
        (replace_line(GOOD, FIRST_ROW + 3, "0.3\t10"), rf"line {FIRST_ROW + 3}: 2 fields"),
        (replace_line(GOOD, FIRST_ROW + 4, "0.1\t10\t-20"), rf"line {FIRST_ROW + 4}: time 0.1 "),
        (replace_line(GOOD, FIRST_ROW + 1, "0.1\t10\tnan"), rf"line {FIRST_ROW + 1}.*knee_angle"),
        (replace_line(GOOD, FIRST_ROW, "0\tinf\t1"), rf"line {FIRST_ROW}.*not a finite"),
        (mot_text(GOOD_COLUMNS, []).replace("nRows=0\n", ""), r"no data rows.*line 7"),
        (GOOD.replace("endheader\n", ""), "endheader"),
        (GOOD.replace("inDegrees=yes", "inDegrees=maybe"), r"line 5: inDegrees"),
        (GOOD.replace("nRows=8", "nRows=9"), r"line 3: nRows=9.*8 data rows"),
        (GOOD.replace("nColumns=3", "nColumns=x"), r"line 4: nColumns must be a whole number"),
        (GOOD.replace("nColumns=3", "nColumns=4"), r"line 4: nColumns=4.*line 8 names 3"),
        (GOOD.replace("time\thip", "time\ttime\thip").replace("nColumns=3", "nColumns=4"), "twice"),
        (GOOD.replace("endheader\n", "endheader\n\n\n").split("time")[0], "no column names"),
        (
            GOOD.replace("inDegrees=yes", "inDegrees=no"),
            rf"line {FIRST_ROW}.*beyond \+/-180.*inDegrees=no",
        ),
    ],
    ids=[
        "missing column",
        "non-numeric cell",
        "short row",
        "time goes back",
        "nan",
        "inf",
        "empty data",
        "no endheader",
        "bad inDegrees",
        "nRows mismatch",
        "bad nColumns",
        "nColumns mismatch",
        "duplicate column",
        "no column names",
        "degrees labelled radians",
    ],
)
def test_bad_files_name_the_line_or_column(text, expected):
    with pytest.raises(GaitFileError, match=expected):
        load_motion(text)


def test_only_one_row_is_rejected():
    with pytest.raises(GaitFileError, match=rf"only one data row \(line {FIRST_ROW}\)"):
        load_motion(mot_text(GOOD_COLUMNS, good_rows()[:1]))


def test_missing_or_unreadable_files(tmp_path):
    with pytest.raises(GaitFileError, match=r"no_such\.mot"):
        load_motion(tmp_path / "no_such.mot")
    with pytest.raises(GaitFileError, match="cannot read"):
        load_motion(tmp_path)
    binary = tmp_path / "binary.mot"
    binary.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(GaitFileError, match="not a text file"):
        load_motion(binary)
    with pytest.raises(GaitFileError, match="expected a file path"):
        load_motion(42)


def test_side_must_be_right_or_left():
    with pytest.raises(ParameterError) as info:
        load_motion(GOOD, "up")
    assert info.value.field == "side" and "'right' or 'left'" in str(info.value)


def test_left_leg_columns_are_required_for_left():
    with pytest.raises(GaitFileError, match=r"hip_flexion_l.*left leg"):
        load_motion(GOOD, "left")


# --- garbage never escapes as anything but GaitFileError ----------------------------

NORMAL_TEXT = NORMAL.read_text()


def load_and_fit(text: str) -> None:
    try:
        motion = load_motion(text)
    except GaitFileError:
        return
    assert isinstance(motion, Motion)
    with contextlib.suppress(GaitFileError):
        to_gait(motion)


@settings(max_examples=300, deadline=None)
@given(st.text())
def test_random_text_raises_only_gait_file_errors(text):
    load_and_fit("\n" + text)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    start=st.integers(0, len(NORMAL_TEXT)),
    length=st.integers(0, 200),
    insert=st.text(alphabet=st.sampled_from("0123456789.-+eE\t \nnaif=x"), max_size=30),
)
def test_mangled_real_file_raises_only_gait_file_errors(start, length, insert):
    load_and_fit(NORMAL_TEXT[:start] + insert + NORMAL_TEXT[start + length :])


@settings(max_examples=100, deadline=None)
@given(st.binary(max_size=300))
def test_random_bytes_raise_only_gait_file_errors(tmp_path_factory, data):
    path = tmp_path_factory.mktemp("garbage") / "garbage.mot"
    path.write_bytes(data)
    with contextlib.suppress(GaitFileError):
        load_motion(path)
