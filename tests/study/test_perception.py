import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import norm

from exo_core.errors import ParameterError
from exo_core.model import dynamics
from exo_core.model.body import PAPER_SUBJECT
from exo_core.model.environments import PRESETS
from exo_core.model.gait import normal_gait
from exo_core.study.blind import DEFAULT_WORLDS
from exo_core.study.emg import cycle_profile
from exo_core.study.perception import (
    DEFAULT_FLOOR_NM,
    DEFAULT_WEBER_FRACTION,
    Perceiver,
    noise_sd,
)


def _felt_profiles():
    """Each preset's muscle torque of Eq. 2 over the built-in gait, (101, 2) Nm."""
    gait = normal_gait()
    t, theta, omega, alpha = gait.cycle(1000)
    phase = 100.0 * t / gait.stride_time_s
    return {
        slug: cycle_profile(
            phase, dynamics.inverse_dynamics(PAPER_SUBJECT, theta, omega, alpha, PRESETS[slug])
        )
        for slug in DEFAULT_WORLDS
    }


PROFILES = _felt_profiles()


def test_defaults_are_the_cited_discrimination_data():
    assert DEFAULT_WEBER_FRACTION == 0.07  # Jones 1989; Pang, Tan & Durlach 1991
    assert DEFAULT_FLOOR_NM == 0.8  # Kim & Asbeck 2021, dynamic elbow torque JND


def test_perceptual_noise_follows_webers_law_with_a_floor():
    profile = np.zeros((1, 101, 2))
    profile[0, :, 0] = 40.0  # Weber regime: SD 0.07 * 40 = 2.8 Nm
    profile[0, :, 1] = -3.0  # floor regime: 0.07 * 3 = 0.21 < 0.8 Nm
    perceiver = Perceiver({"a": profile[0], "b": -profile[0]}, rng=1)
    batch = np.repeat(profile, 4000, axis=0)
    error = perceiver.perceive(batch) - batch
    assert np.mean(error) == pytest.approx(0.0, abs=0.01)
    assert np.std(error[..., 0]) == pytest.approx(2.8, rel=0.01)
    assert np.std(error[..., 1]) == pytest.approx(0.8, rel=0.01)
    assert np.allclose(noise_sd([40.0, -3.0, 0.0], 0.07, 0.8), [2.8, 0.8, 0.8], rtol=1e-15)


def test_misjudgement_rate_matches_signal_detection_theory():
    # With no Weber term the noise is the floor everywhere, and the likelihood rule is
    # the ideal observer for two known signals: it errs with probability
    # Phi(-|difference| / (2 sigma)).
    floor = 2.0
    base = np.full((101, 2), 5.0)
    other = base + 0.3
    perceiver = Perceiver({"base": base, "other": other}, weber_fraction=0.0, floor_nm=floor, rng=3)
    n = 20_000
    truth = np.arange(n) % 2
    judged = perceiver.judge(np.stack([base, other])[truth])
    error_rate = np.mean(judged != truth)
    expected = norm.cdf(-np.linalg.norm(other - base) / (2.0 * floor))
    assert 0.1 < expected < 0.3
    assert error_rate == pytest.approx(expected, abs=4.0 * math.sqrt(expected / n))


def test_a_louder_world_does_not_explain_a_quiet_one_better():
    # Under Weber noise a template three times as strong has three times the SD; its
    # squared error alone would then fit the quiet profile best. The normalisation of
    # the Gaussian (its log sigma) is what keeps the quiet world the likely one.
    quiet = np.full((101, 2), 10.0)
    perceiver = Perceiver({"quiet": quiet, "loud": 3.0 * quiet}, 1.0, 1e-6, rng=8)
    judged = perceiver.judge_labels(np.repeat(quiet[None], 200, axis=0))
    assert judged.count("quiet") == 200


@settings(max_examples=25, deadline=None)
@given(st.floats(0.01, 100.0), st.integers(0, 2**32 - 1), st.floats(0.02, 0.4))
def test_judgements_are_unchanged_when_every_torque_is_scaled(scale, seed, weber):
    # Weber's law: scaling the worlds, the felt profile and the floor together scales
    # the noise with them, so the same draws give the same judgements.
    labels = ["water", "olive_oil", "moon", "mars"]
    templates = {s: PROFILES[s] for s in labels}
    batch = np.stack([PROFILES[s] for s in labels * 25])
    plain = Perceiver(templates, weber, 0.8, rng=seed).judge(batch)
    scaled = Perceiver(
        {s: scale * p for s, p in templates.items()}, weber, 0.8 * scale, rng=seed
    ).judge(scale * batch)
    assert np.array_equal(plain, scaled)


def test_without_noise_every_world_is_named_correctly():
    perceiver = Perceiver(PROFILES, weber_fraction=0.0, floor_nm=1e-9, rng=0)
    batch = np.stack([PROFILES[s] for s in DEFAULT_WORLDS])
    assert perceiver.labels == DEFAULT_WORLDS
    assert perceiver.judge_labels(batch) == list(DEFAULT_WORLDS)
    assert perceiver.templates.shape == (8, 101, 2)


def test_judgements_are_seeded_and_vectorized_over_trials():
    batch = np.stack([PROFILES[s] for s in DEFAULT_WORLDS * 50])
    first = Perceiver.familiarize(PROFILES, 0.3, rng=42).judge(batch)
    again = Perceiver.familiarize(PROFILES, 0.3, rng=np.random.default_rng(42)).judge(batch)
    other = Perceiver.familiarize(PROFILES, 0.3, rng=43).judge(batch)
    assert first.shape == (400,) and first.dtype.kind == "i"
    assert np.array_equal(first, again)
    assert not np.array_equal(first, other)
    # Trial by trial equals one batch: the batch axis changes nothing but speed.
    assert 0.02 < np.mean(first != np.tile(np.arange(8), 50)) < 0.5  # noisy enough to err
    one = Perceiver.familiarize(PROFILES, 0.3, rng=42)
    single = [int(one.judge(batch[i : i + 1])[0]) for i in range(batch.shape[0])]
    assert single == first.tolist()


def test_familiarization_remembers_one_noisy_exposure():
    perceiver = Perceiver.familiarize(PROFILES, rng=5)
    remembered = perceiver.templates
    truth = np.stack([PROFILES[s] for s in DEFAULT_WORLDS])
    z = (remembered - truth) / noise_sd(truth, DEFAULT_WEBER_FRACTION, DEFAULT_FLOOR_NM)
    assert np.std(z) == pytest.approx(1.0, rel=0.05)
    assert abs(np.mean(z)) < 0.05
    assert np.array_equal(remembered, Perceiver.familiarize(PROFILES, rng=5).templates)


def test_with_the_cited_noise_the_virtual_subject_names_every_preset():
    # An ideal observer with 7 % Weber noise, independent at 202 points per stride, tells
    # all eight worlds apart (with exact templates it does so even at 100 %: the 202
    # points pin the profile's scale); the paper's subjects confused water with olive
    # oil and the Moon with Mars. Noisier memories (0.3) bring water/olive oil first.
    batch = np.stack([PROFILES[s] for s in DEFAULT_WORLDS * 25])
    truth = np.tile(np.arange(8), 25)
    subjects = [Perceiver.familiarize(PROFILES, rng=seed) for seed in range(8)]
    assert all(np.array_equal(p.judge(batch), truth) for p in subjects)
    coarse = np.concatenate(
        [Perceiver.familiarize(PROFILES, 0.3, rng=seed).judge(batch) for seed in range(8)]
    )
    confusion = np.zeros((8, 8), int)
    np.add.at(confusion, (np.tile(truth, 8), coarse), 1)
    np.fill_diagonal(confusion, 0)
    worst = np.unravel_index(np.argmax(confusion + confusion.T), confusion.shape)
    assert {DEFAULT_WORLDS[i] for i in worst} == {"water", "olive_oil"}


def test_per_trial_templates_give_each_trial_its_own_subject():
    light = {s: 0.5 * p for s, p in PROFILES.items()}
    per_trial = {s: np.stack([PROFILES[s], light[s]]) for s in DEFAULT_WORLDS}
    perceiver = Perceiver(per_trial, weber_fraction=0.0, floor_nm=1e-9, rng=0)
    felt = np.stack([PROFILES["earth"], light["earth"]])
    assert perceiver.judge_labels(felt) == ["earth", "earth"]
    with pytest.raises(ParameterError, match="templates hold 2"):
        perceiver.judge(felt[:1])


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"templates": {"a": np.zeros((101, 2))}}, "templates"),
        ({"templates": {"a": np.zeros((101, 2)), "b": np.zeros((100, 2))}}, "templates"),
        ({"templates": {"a": np.zeros((101, 2)), "b": np.full((101, 2), np.nan)}}, "templates"),
        ({"weber_fraction": 1.5}, "weber_fraction"),
        ({"floor_nm": 0.0}, "floor_nm"),
        ({"rng": None}, "rng"),
        ({"rng": -1}, "rng"),
    ],
)
def test_rejects_bad_parameters(kwargs, field):
    arguments = {"templates": {"a": np.zeros((101, 2)), "b": np.ones((101, 2))}, "rng": 0}
    arguments.update(kwargs)
    with pytest.raises(ParameterError) as error:
        Perceiver(**arguments)
    assert error.value.field == field


def test_rejects_profiles_of_the_wrong_shape():
    perceiver = Perceiver({"a": np.zeros((101, 2)), "b": np.ones((101, 2))}, rng=0)
    with pytest.raises(ParameterError, match=r"\(batch, 101, 2\)"):
        perceiver.judge(np.zeros((101, 2)))
    with pytest.raises(ParameterError, match="finite"):
        perceiver.perceive(np.full((1, 101, 2), np.inf))
