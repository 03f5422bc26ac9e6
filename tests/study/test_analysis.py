"""Table II reproduced: the paper's numbers, and the ratios that hold whatever the body."""

import json

import numpy as np
import pytest

from exo_core.model.body import BODY_PRESETS, PAPER_FIT, PAPER_SUBJECT
from exo_core.model.environments import FLUIDS, HUMAN_DENSITY_KG_M3, PLANETS, PRESETS
from exo_core.model.gait import normal_gait
from exo_core.model.opensim import load_motion, to_gait
from exo_core.study import analysis, paper
from exo_core.study.paper_fit import FITTED_FIELDS, fit_paper_leg
from tests.conftest import SHARED

GAIT = normal_gait(paper.WALKING_SPEED_M_S)


def _paper_table2():
    rows = json.loads((SHARED / "reference/paper_tables.json").read_text())["table2_rms_nm"]
    return {(r["joint"], r["environment"]): r for r in rows}


def _by_cell(rows):
    return {(r["joint"], r["environment"]): r for r in rows}


def test_embedded_paper_table_matches_reference_data():
    reference = _paper_table2()
    assert set(reference) == set(paper.TABLE2)
    for key, row in reference.items():
        for component in analysis.COMPONENTS:
            assert paper.TABLE2[key][component] == row[component], (key, component)


def test_paper_fit_with_paper_drag_reproduces_table2():
    computed = _by_cell(analysis.table2(PAPER_FIT, GAIT, "paper"))
    for key, published in _paper_table2().items():
        for component in ("gravity", "buoyancy", "drag"):
            value = published[component]
            if value is None:
                continue
            got = computed[key][component]
            assert abs(got - value) <= max(0.03 * value, 0.02), (key, component, got, value)


def test_paper_subject_gravity_and_buoyancy_within_20_percent():
    computed = _by_cell(analysis.table2(PAPER_SUBJECT, GAIT, "passive"))
    for key, published in _paper_table2().items():
        for component in ("gravity", "buoyancy"):
            value = published[component]
            if value is None or value < 0.05:  # 0.01 Nm cells are rounding, not data
                continue
            assert computed[key][component] == pytest.approx(value, rel=0.20), (key, component)


@pytest.mark.parametrize("leg", [PAPER_SUBJECT, PAPER_FIT], ids=["subject", "fit"])
@pytest.mark.parametrize("drag_model", ["paper", "passive"])
def test_ratios_hold_whatever_the_body(leg, drag_model):
    cells = _by_cell(analysis.table2(leg, GAIT, drag_model))
    for joint in analysis.JOINTS:
        earth = cells[(joint, "earth")]
        for slug in FLUIDS + PLANETS:
            env, row = PRESETS[slug], cells[(joint, slug)]
            assert row["buoyancy"] / row["gravity"] == pytest.approx(
                env.rho_kg_m3 / HUMAN_DENSITY_KG_M3, rel=0.005
            )
            assert row["gravity"] / earth["gravity"] == pytest.approx(env.g_m_s2 / 9.81, rel=0.005)
        water = cells[(joint, "water")]
        for slug in FLUIDS:
            expected = PRESETS[slug].drag_factor / PRESETS["water"].drag_factor
            assert cells[(joint, slug)]["drag"] / water["drag"] == pytest.approx(
                expected, rel=0.005
            )


def test_stored_paper_fit_is_what_the_fit_finds():
    result = fit_paper_leg(GAIT)
    for name in FITTED_FIELDS:
        assert getattr(PAPER_FIT, name) == pytest.approx(getattr(result.leg, name), rel=1e-6)
    # The residual left is the paper's rounding to two decimals.
    assert result.max_abs_residual_pct < 0.5
    assert set(BODY_PRESETS) == {"paper_subject", "paper_fit"}


def test_cycle_torques_total_is_the_sum():
    (cycle,) = analysis.cycle_torques(PAPER_SUBJECT, GAIT, [PRESETS["honey"]], n_samples=200)
    assert cycle.gravity.shape == (200, 2)
    assert np.allclose(cycle.total, cycle.gravity + cycle.buoyancy + cycle.drag)
    # Drag is largest in swing (60-100 % of the cycle), as the paper notes for Fig. 4.
    swing = cycle.t_s >= 0.6 * GAIT.stride_time_s
    assert np.abs(cycle.drag[swing]).max() > np.abs(cycle.drag[~swing]).max()


@pytest.mark.parametrize("name", ["normal.mot", "subject01_walk1_ik.mot"])
def test_reference_motions_give_a_table2(opensim_dir, name):
    gait = to_gait(load_motion(opensim_dir / name))
    rows = analysis.table2(PAPER_SUBJECT, gait, "paper")
    assert len(rows) == 16
    hip_earth = _by_cell(rows)[("hip", "earth")]
    assert 5.0 < hip_earth["gravity"] < 25.0
