"""The simulated blind test and EMG check, end to end on a small cohort."""

import numpy as np
import pytest

from exo_core.errors import ParameterError
from exo_core.model.environments import PRESET_ORDER
from exo_core.study.campaign import draw_subjects, run_campaign


@pytest.fixture(scope="module")
def result():
    return run_campaign(subjects=2, repeats=1, seed=3, strides=5)


def test_campaign_scores_every_trial(result):
    data = result.to_dict()
    assert set(data["success_rate"]) == set(PRESET_ORDER)
    assert data["confusion"]["labels"] == list(PRESET_ORDER)
    matrix = np.array(data["confusion"]["matrix"])
    assert matrix.shape == (8, 8)
    assert matrix.sum() == data["n_trials"] == 2 * 8
    assert np.all(matrix.sum(axis=1) == 2)  # each world presented once per subject
    assert data["accuracy"] == np.trace(matrix) / matrix.sum()  # the diagonal's share


def test_emg_follows_the_estimated_force(result):
    r = result.to_dict()["emg_r"]
    assert set(r) == set(PRESET_ORDER)
    assert r["earth"]["ham"] >= 0.9  # the paper reports 0.91
    for slug in PRESET_ORDER:  # the muscles follow Eq. 2's forces in every world
        assert r[slug]["ham"] >= 0.9 and r[slug]["rf"] >= 0.9, (slug, r[slug])


def test_same_seed_same_campaign(result):
    again = run_campaign(subjects=2, repeats=1, seed=3, strides=5)
    assert again.to_dict() == result.to_dict()


def test_cohort_matches_the_paper():
    legs = draw_subjects(200, np.random.default_rng(0))
    masses = np.array([leg.body_mass_kg for leg in legs])
    assert masses.mean() == pytest.approx(70.2, abs=1.0)
    assert masses.std() == pytest.approx(5.6, abs=0.8)
    with pytest.raises(ParameterError, match="subjects"):
        draw_subjects(0, np.random.default_rng(0))
