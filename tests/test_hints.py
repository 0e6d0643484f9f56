"""'Did you mean': which valid name a mistyped one is taken for."""

from asabench.hints import did_you_mean, near

TASKS = ["CartpoleBalance", "CartpoleBalanceSparse", "CartpoleSwingup", "PendulumSwingup", "FingerSpin"]
METHODS = ["ppo", "na", "nr", "atla", "nhybrid", "asa"]


def test_the_same_name_in_other_case_comes_first():
    assert near("cartpolebalance", TASKS) == ["CartpoleBalance"]  # not the longer CartpoleBalanceSparse
    assert near("PendulumSwingUp", TASKS) == ["PendulumSwingup"]


def test_a_valid_name_the_input_begins_with_beats_a_closer_spelling():
    assert near("asappo", METHODS) == ["asa"]  # difflib alone says ppo
    assert near("CartpoleBalanceSparsee", TASKS) == ["CartpoleBalanceSparse"]  # the longest it begins with


def test_a_truncated_name_gets_the_shortest_completion():
    assert near("Cartpole", TASKS, n=2) == ["CartpoleBalance", "CartpoleSwingup"]
    assert near("Fing", TASKS) == ["FingerSpin"]


def test_one_letter_or_nothing_is_not_taken_for_a_prefix():
    assert near("c", TASKS) == []  # every Cartpole task begins with it
    assert near("", TASKS) == []
    assert did_you_mean("zzzz", METHODS) == ""
    assert did_you_mean("atlas", METHODS) == " (did you mean atla?)"
