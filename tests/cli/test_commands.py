"""The commands no other test runs, as a user runs them: ``exoworlds simulate``,
``exoworlds calibrate`` (one subject, and a population through
``exo_core.study.calibration_study``) and ``exoworlds bench core``."""

import json

import pytest

from tests.support import exoworlds


def test_simulate_renders_honey_as_the_readme_says():
    out = exoworlds("simulate", "--env", "honey", "--strides", "8", "--json")
    assert out.returncode == 0, out.stderr
    (honey,) = json.loads(out.stdout)
    assert honey["environment"] == "honey" and honey["strides"] == 8
    # The README's closed-loop table: honey at 99.2 % (its a_max), rendered within 2 %.
    assert honey["intensity"] == honey["a_max"]
    assert abs(honey["a_max"] - 0.992) < 5e-4
    assert max(honey["rendering_error"].values()) < 0.02
    assert min(honey["felt_r"].values()) > 0.99
    measured, predicted = honey["measured_peak_motor_nm"], honey["predicted_peak_motor_nm"]
    assert all(measured[j] <= predicted[j] for j in ("hip", "knee"))  # a_max keeps 10 %
    assert honey["safety_events"] == [] and honey["render_limited"] is False


def test_simulate_refuses_too_few_strides_with_the_reason():
    out = exoworlds("simulate", "--env", "honey", "--strides", "3")
    assert out.returncode == 2
    assert out.stderr.strip().endswith("--strides: must exceed the 5 warm-up strides")


def test_calibrate_one_subject_identifies_its_leg_better_than_anthropometry():
    out = exoworlds("calibrate", "--subject-seed", "1", "--json")
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    rows = {row["parameter"]: row for row in result["table"]}
    for name in ("x1", "x2"):  # the mass moments that weigh the leg
        row = rows[name]
        assert abs(row["identified"] - row["truth"]) < abs(row["anthropometric"] - row["truth"])
        assert abs(row["identified"] - row["truth"]) <= 3 * row["ci95"], row
    for name in ("coulomb_hip", "coulomb_knee"):  # the frame's friction, not in anthropometry
        assert abs(rows[name]["identified"] - rows[name]["truth"]) < 0.05
    assert result["left_out"] == 0 and max(result["residual_nm"].values()) < 0.01


def test_calibrate_a_population_beats_the_anthropometric_estimate():
    out = exoworlds(
        "calibrate", "--population", "0-1", "--strides", "8", "--workers", "1", "--json"
    )
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert result["subjects"] == 2 and result["refused"] == []
    for name in ("x1", "x2"):
        calibrated = result["mass_moment_error"][name]["worst"]
        assert calibrated < result["anthropometric_mass_moment_error"][name]["median"]
    water = result["worlds"]["water"]["anthropometric"]
    assert water["safety_events"] == 0 and water["felt_r_lowest"] > 0.95


def test_bench_core_reports_its_figures_beside_their_targets():
    out = exoworlds("bench", "core", "--json")
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert result["scalar_target_us"] == 5.0 and result["table2_target_ms"] == 20.0
    assert result["scalar_vs_numpy_solve_ratio"] == pytest.approx(
        result["scalar_eval_us"] / result["numpy_solve_2x2_us"]
    )
    assert all(result[key] > 0 for key in ("scalar_eval_us", "table2_eight_worlds_1000_samples_ms"))
