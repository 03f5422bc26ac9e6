"""Tests for the blinded-trial schedule and scoring (exo_core.study.blind)."""

import itertools
import json
import math
import string
from collections import Counter

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from exo_core.errors import ParameterError
from exo_core.study.blind import DEFAULT_WORLDS, MAX_REPEATS, BlindScore, make_schedule, score

slugs = st.text(alphabet=string.ascii_lowercase + "_", min_size=1, max_size=12)
world_lists = st.lists(slugs, min_size=2, max_size=10, unique=True)
seeds = st.integers(min_value=0, max_value=2**63)


def blocks(schedule, n):
    return [schedule[i : i + n] for i in range(0, len(schedule), n)]


# --- make_schedule -------------------------------------------------------------------


@given(worlds=world_lists, repeats=st.integers(1, 6), seed=seeds)
def test_schedule_is_permuted_blocks_without_repeats_in_a_row(worlds, repeats, seed):
    schedule = make_schedule(worlds, repeats, seed)

    assert len(schedule) == len(worlds) * repeats
    for block in blocks(schedule, len(worlds)):
        assert sorted(block) == sorted(worlds)
    assert all(a != b for a, b in itertools.pairwise(schedule))
    assert schedule == make_schedule(worlds, repeats, seed)


def test_default_worlds_are_the_eight_presets_in_order():
    assert DEFAULT_WORLDS == (
        "water",
        "olive_oil",
        "honey",
        "peanut_butter",
        "earth",
        "moon",
        "mars",
        "jupiter",
    )


@pytest.mark.timeout(10)
@pytest.mark.parametrize("seed", range(50))
def test_two_worlds_alternate_for_the_longest_schedule(seed):
    schedule = make_schedule(["moon", "mars"], MAX_REPEATS, seed)

    assert len(schedule) == 2 * MAX_REPEATS
    assert all(a != b for a, b in itertools.pairwise(schedule))


@pytest.mark.parametrize("n", range(2, 11))
@pytest.mark.parametrize("repeats", range(1, 7))
def test_different_seeds_give_different_schedules(n, repeats):
    worlds = [f"w{i}" for i in range(n)]
    # Schedules that satisfy the rules: any first block, then (n-1)! * (n-1) per block.
    possible = math.factorial(n) * ((n - 1) * math.factorial(n - 1)) ** (repeats - 1)
    distinct = {tuple(make_schedule(worlds, repeats, seed)) for seed in range(50)}
    # 50 uniform draws cover about min(possible, 50) schedules; half is a loose floor
    # that a seed being ignored (1 distinct schedule) would still fail.
    assert len(distinct) >= min(possible, 50) / 2


def test_later_blocks_are_uniform_over_the_allowed_permutations():
    worlds = ["a", "b", "c"]
    counts = Counter()
    for seed in range(6000):
        schedule = make_schedule(worlds, 2, seed)
        # Relabel the second block by the world that closed the first, so all seeds
        # pool into the same 4 allowed outcomes: the closer is at position 1 or 2.
        closer = schedule[2]
        second = schedule[3:]
        others = sorted(set(worlds) - {closer})
        counts[(second.index(closer), second[0] == others[0])] += 1

    assert set(counts) == {(1, True), (1, False), (2, True), (2, False)}
    assert stats.chisquare(list(counts.values())).pvalue > 1e-3


def test_first_block_is_uniform():
    counts = Counter(tuple(make_schedule(["a", "b", "c"], 1, seed)) for seed in range(6000))

    assert len(counts) == 6
    assert stats.chisquare(list(counts.values())).pvalue > 1e-3


@pytest.mark.parametrize(
    ("worlds", "repeats", "seed", "field"),
    [
        (["water"], 1, 0, "worlds"),
        ([], 1, 0, "worlds"),
        (["water", "honey", "water"], 1, 0, "worlds"),
        ("water", 1, 0, "worlds"),
        (["water", 3], 1, 0, "worlds"),
        (["water", ""], 1, 0, "worlds"),
        (None, 1, 0, "worlds"),
        (DEFAULT_WORLDS, 0, 0, "repeats"),
        (DEFAULT_WORLDS, MAX_REPEATS + 1, 0, "repeats"),
        (DEFAULT_WORLDS, 2.0, 0, "repeats"),
        (DEFAULT_WORLDS, True, 0, "repeats"),
        (DEFAULT_WORLDS, 1, -1, "seed"),
        (DEFAULT_WORLDS, 1, 1.5, "seed"),
        (DEFAULT_WORLDS, 1, "7", "seed"),
        (DEFAULT_WORLDS, 1, False, "seed"),
    ],
)
def test_make_schedule_rejects_bad_input(worlds, repeats, seed, field):
    with pytest.raises(ParameterError, match=f"^{field}: ") as raised:
        make_schedule(worlds, repeats, seed)
    assert raised.value.field == field


def test_make_schedule_error_names_the_duplicate():
    with pytest.raises(ParameterError, match="repeated: \\['water'\\]"):
        make_schedule(["water", "honey", "water"], 1, 0)


# --- score ---------------------------------------------------------------------------


def test_perfect_guesser():
    schedule = make_schedule(DEFAULT_WORLDS, 2, seed=3)
    result = score([(world, world) for world in schedule], DEFAULT_WORLDS)

    assert result.n_trials == 16
    assert result.accuracy == 1.0
    assert result.kappa == 1.0
    assert result.confusion == tuple(tuple(2 if i == j else 0 for j in range(8)) for i in range(8))
    assert result.success_rate == dict.fromkeys(DEFAULT_WORLDS, 1.0)
    # (1/8)**16 = 2**-48 is exact in binary floating point.
    assert result.p_value == (1 / 8) ** 16


def test_perfect_guesser_p_value_with_three_custom_worlds():
    worlds = ["sand", "snow", "mud"]
    schedule = make_schedule(worlds, 5, seed=11)
    result = score([(world, world) for world in schedule], worlds)

    assert result.chance == pytest.approx(1 / 3)
    assert result.p_value == pytest.approx((1 / 3) ** 15, rel=1e-12)


def test_always_water_has_kappa_zero_on_a_balanced_schedule():
    schedule = make_schedule(DEFAULT_WORLDS, 3, seed=5)
    result = score([(world, "water") for world in schedule], DEFAULT_WORLDS)

    assert result.accuracy == 1 / 8
    assert result.kappa == 0.0
    assert result.success_rate["water"] == 1.0
    assert all(result.success_rate[world] == 0.0 for world in DEFAULT_WORLDS[1:])
    assert all(row == (3, 0, 0, 0, 0, 0, 0, 0) for row in result.confusion)


def test_hand_worked_example():
    labels = ["water", "honey", "moon"]
    # Confusion (rows true, columns guessed):
    #            water honey moon   row
    #   water      3     1     0     4
    #   honey      1     2     0     3
    #   moon       0     1     2     3
    #   column     4     4     2    10
    trials = (
        [("water", "water")] * 3
        + [("water", "honey")]
        + [("honey", "water")]
        + [("honey", "honey")] * 2
        + [("moon", "honey")]
        + [("moon", "moon")] * 2
    )
    result = score(trials, labels)

    assert result.confusion == ((3, 1, 0), (1, 2, 0), (0, 1, 2))
    assert result.success_rate == {"water": 3 / 4, "honey": 2 / 3, "moon": 2 / 3}
    assert result.accuracy == 0.7
    # p_o = 7/10; p_e = (4*4 + 3*4 + 3*2) / 100 = 34/100;
    # kappa = (0.70 - 0.34) / (1 - 0.34) = 36/66 = 6/11.
    assert result.kappa == pytest.approx(6 / 11, rel=1e-15)
    # P(X >= 7), X ~ Bin(10, 1/3) = sum_{i=7..10} C(10,i) 2^(10-i) / 3^10
    #   = (120*8 + 45*4 + 10*2 + 1) / 59049 = 1161/59049 = 43/2187.
    assert result.p_value == pytest.approx(43 / 2187, rel=1e-15)


def test_unanswered_trials_are_counted_and_excluded():
    labels = ["water", "honey"]
    trials = [("water", "water"), ("honey", None), ("honey", "water"), ("water", None)]
    result = score(trials, labels)

    assert result.n_trials == 2
    assert result.n_unanswered == 2
    assert result.confusion == ((1, 0), (1, 0))
    assert result.accuracy == 0.5


def test_world_never_presented_has_no_success_rate():
    result = score([("water", "water"), ("honey", "water")], DEFAULT_WORLDS)

    assert result.success_rate["water"] == 1.0
    assert result.success_rate["honey"] == 0.0
    assert result.success_rate["jupiter"] is None
    assert result.to_dict()["success_rate"]["jupiter"] is None


def test_no_answered_trials():
    result = score([("water", None), ("moon", None)], DEFAULT_WORLDS)

    assert result.n_trials == 0
    assert result.n_unanswered == 2
    assert result.accuracy is None
    assert result.kappa is None
    assert result.p_value == 1.0
    assert set(result.success_rate.values()) == {None}


def test_kappa_undefined_when_one_world_is_presented_and_always_named():
    result = score([("moon", "moon")] * 4, DEFAULT_WORLDS)

    assert result.accuracy == 1.0
    assert result.kappa is None


def test_sessions_score_as_their_concatenated_trials():
    first = [("water", "water"), ("honey", "moon")]
    second = [("moon", "moon"), ("water", None), ("honey", "honey")]
    pooled = score(first + second, DEFAULT_WORLDS)

    assert pooled == score(itertools.chain(first, second), DEFAULT_WORLDS)
    assert pooled.n_trials == 4
    assert pooled.n_unanswered == 1
    assert pooled.success_rate["honey"] == 0.5


def test_to_dict_is_json_ready():
    labels = ["water", "honey", "moon"]
    result = score([("water", "water"), ("honey", "moon"), ("moon", None)], labels)
    data = json.loads(json.dumps(result.to_dict()))

    assert data == {
        "labels": labels,
        "n_trials": 2,
        "n_unanswered": 1,
        "confusion": {"labels": labels, "matrix": [[1, 0, 0], [0, 0, 1], [0, 0, 0]]},
        "success_rate": {"water": 1.0, "honey": 0.0, "moon": None},
        "accuracy": 0.5,
        "chance": 1 / 3,
        "p_value": result.p_value,
        "kappa": result.kappa,
    }


def test_score_is_read_only():
    result = score([("water", "water")], DEFAULT_WORLDS)

    with pytest.raises(AttributeError):
        result.accuracy = 0.0
    with pytest.raises(TypeError):
        result.success_rate["water"] = 0.0


@st.composite
def trial_sets(draw):
    labels = draw(world_lists)
    guesses = st.one_of(st.none(), st.sampled_from(labels))
    trials = draw(st.lists(st.tuples(st.sampled_from(labels), guesses), max_size=60))
    return labels, trials


@settings(max_examples=200)
@given(trial_sets())
def test_score_properties(case):
    labels, trials = case
    result = score(trials, labels)
    answered = [(t, g) for t, g in trials if g is not None]
    n_correct = sum(t == g for t, g in answered)

    assert isinstance(result, BlindScore)
    assert result.n_trials == len(answered)
    assert result.n_unanswered == len(trials) - len(answered)
    assert sum(map(sum, result.confusion)) == len(answered)
    for label, row in zip(labels, result.confusion, strict=True):
        assert sum(row) == sum(t == label for t, _ in answered)
    assert result.chance == 1 / len(labels)
    if answered:
        assert result.accuracy == n_correct / len(answered)
        expected_p = stats.binomtest(n_correct, len(answered), 1 / len(labels), "greater")
        assert result.p_value == pytest.approx(expected_p.pvalue, rel=1e-9, abs=1e-300)
    if result.kappa is not None:
        assert -1.0 <= result.kappa <= 1.0
    json.dumps(result.to_dict())


@pytest.mark.parametrize(
    ("trials", "labels", "field", "fragment"),
    [
        ([("water", "mud")], DEFAULT_WORLDS, "trials", "guess 'mud'"),
        ([("water", "water"), ("mud", "water")], DEFAULT_WORLDS, "trials", "trial 1"),
        ([("mud", None)], DEFAULT_WORLDS, "trials", "true world 'mud'"),
        ([("water", 3)], DEFAULT_WORLDS, "trials", "guess 3"),
        ([(None, "water")], DEFAULT_WORLDS, "trials", "true world None"),
        ([("water",)], DEFAULT_WORLDS, "trials", "pair"),
        (["ab"], ["a", "b"], "trials", "pair"),
        ([("water", "water", "water")], DEFAULT_WORLDS, "trials", "pair"),
        ([], ["water"], "labels", "needs 2 to 64"),
        ([], ["water", "water"], "labels", "repeated"),
        ([], "water", "labels", "single string"),
    ],
)
def test_score_rejects_bad_input(trials, labels, field, fragment):
    with pytest.raises(ParameterError, match=f"^{field}: ") as raised:
        score(trials, labels)
    assert raised.value.field == field
    assert fragment in str(raised.value)


def test_guess_error_lists_the_allowed_worlds():
    with pytest.raises(ParameterError) as raised:
        score([("water", "mud")], ["water", "honey"])
    assert "one of ['water', 'honey'] or None" in str(raised.value)


def test_pooled_sessions_offering_different_numbers_of_worlds_keep_each_trial_s_odds():
    # An 8-world trial and three 2-world trials, all named right.
    trials = [("water", "water"), ("moon", "moon"), ("moon", "moon"), ("honey", "honey")]
    choices = [8, 2, 2, 2]
    pooled = score(trials, DEFAULT_WORLDS, choices)
    assert pooled.chance == (1 / 8 + 3 / 2) / 4
    # P(all four right) = 1/8 * (1/2)^3, not (1/8)^4 as one chance level would say.
    assert pooled.p_value == pytest.approx(1 / 8 / 8, rel=1e-12)
    assert score(trials, DEFAULT_WORLDS).p_value == pytest.approx(8.0**-4, rel=1e-12)
    # One number of choices throughout: the exact binomial, as without choices.
    same = score(trials, DEFAULT_WORLDS, [8] * 4)
    assert (same.p_value, same.chance) == (score(trials, DEFAULT_WORLDS).p_value, 1 / 8)
    with pytest.raises(ParameterError, match="one count per trial"):
        score(trials, DEFAULT_WORLDS, [8])
