"""The fold maker: every participant is a test participant exactly once; inside a fold nobody has two
roles; validation comes from the next fold's test group; fold 0 is the given split. Property-tested over
participant counts, fold counts and seeds."""
import itertools

import pytest

from madri_core.folds import make_folds


def people(n):
    return [f"P{i}" for i in range(1, n + 1)]


def check(folds, ps, n_folds, n_val, given_first=False):
    assert len(folds) == n_folds
    tested = [q for f in folds for q in f.test]
    assert sorted(tested) == sorted(ps)  # every participant tested exactly once
    for f in folds:
        roles = f.train + f.val + f.test
        assert len(roles) == len(set(roles)) and set(roles) == set(ps)  # one role each, nobody left out
        assert f.train and len(f.val) == n_val and f.test
    for f in folds[1:] if given_first else folds:
        nxt = folds[(f.index + 1) % n_folds]
        assert set(f.val) <= set(nxt.test)  # validation rotates with the folds


@pytest.mark.parametrize("n,n_folds,n_val", [(n, k, v) for n in range(3, 13) for k in range(2, 6) for v in (1, 2)
                                             if n // k >= v and n - (-(-n // k)) - v >= 1])
def test_every_participant_is_tested_once_and_has_one_role_per_fold(n, n_folds, n_val):
    for seed in range(6):
        check(make_folds(people(n), n_folds, n_val, seed), people(n), n_folds, n_val)


@pytest.mark.parametrize("n", [6, 7, 9, 12])
def test_fold_zero_is_the_given_split_and_the_rest_follow_the_rule(n):
    ps = people(n)
    for seed, k in itertools.product(range(5), (2, 3)):
        test0 = ps[1:1 + n // k]
        val0 = [q for q in ps if q not in test0][:1]
        first = {"test_participants": test0, "val_participants": val0,
                 "train_participants": [q for q in ps if q not in test0 and q not in val0]}
        folds = make_folds(ps, k, 1, seed, first=first)
        assert list(folds[0].test) == test0 and list(folds[0].val) == val0
        check(folds, ps, k, 1, given_first=True)
    same = make_folds(ps, 2, 1, 3, first=first)
    assert same == make_folds(ps, 2, 1, 3, first=first)  # the same seed, the same folds


def test_the_default_datasets_folds():
    first = {"train_participants": ["P1", "P3"], "val_participants": ["P6"], "test_participants": ["P2", "P4", "P5"]}
    f0, f1 = make_folds(people(6), 2, 1, 0, first=first)
    assert set(f1.test) == {"P1", "P3", "P6"} and set(f1.val) < {"P2", "P4", "P5"}


@pytest.mark.parametrize("args,msg", [((people(3), 1), "at least 2 folds"), ((people(2), 3), "cannot fill"),
                                      ((["P1", "P1", "P2"], 2), "twice"), ((people(3), 3, 2), "fewer than n_val"),
                                      ((people(3), 2, 1), "no training participant")])
def test_impossible_folds_are_refused_with_the_reason(args, msg):
    with pytest.raises(ValueError, match=msg):
        make_folds(*args)


def test_a_first_split_that_names_a_stranger_is_refused():
    with pytest.raises(ValueError, match="P9"):
        make_folds(people(4), 2, 1, 0, first={"train_participants": ["P9"], "val_participants": ["P1"],
                                              "test_participants": ["P2"]})
