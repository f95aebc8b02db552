"""Participant cross-validation folds: every participant is a test participant in exactly one fold, and
inside a fold no participant has two roles. The rule (fixed before the study's first test number):

- the participants are split into `n_folds` test groups of near-equal size; with `first` given (the
  single-split run's train / val / test), its test participants are group 0 and the others are shuffled
  with `seed` and split into the remaining groups; without it, all are shuffled and split;
- fold f tests group f; its validation participants are `n_val` drawn with `seed` from the next fold's
  test group (so validation rotates with the folds); every other participant trains;
- fold 0 with `first` given is `first` itself (the default sweep is fold 0 and shares its cache).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Fold:
    index: int
    train: tuple[str, ...]
    val: tuple[str, ...]
    test: tuple[str, ...]

    def params(self) -> dict:
        return {"train_participants": list(self.train), "val_participants": list(self.val),
                "test_participants": list(self.test)}


def make_folds(participants, n_folds: int, n_val: int = 1, seed: int = 0, first: dict | None = None) -> list[Fold]:
    """The folds over `participants` (see the module's rule). `first`: {train_participants,
    val_participants, test_participants} of fold 0."""
    people = list(dict.fromkeys(participants))
    if len(people) != len(list(participants)):
        raise ValueError(f"a participant is listed twice: {list(participants)}")
    if n_folds < 2:
        raise ValueError(f"cross-validation needs at least 2 folds, got {n_folds}")
    if n_val < 1:
        raise ValueError(f"every fold needs at least one validation participant, got n_val={n_val}")
    rng = np.random.default_rng(seed)
    if first is not None:
        test0 = list(first["test_participants"])
        unknown = [q for k in ("train_participants", "val_participants", "test_participants") for q in first[k]
                   if q not in people]
        if unknown:
            raise ValueError(f"fold 0 names {unknown[0]!r}, who is not among the participants {people}")
        rest = [q for q in people if q not in test0]
        groups = [test0] + [list(g) for g in np.array_split(np.array(rest, dtype=object)[rng.permutation(len(rest))],
                                                              n_folds - 1)]
    else:
        groups = [list(g) for g in np.array_split(np.array(people, dtype=object)[rng.permutation(len(people))], n_folds)]
    sizes = [len(g) for g in groups]
    if min(sizes) < 1:
        raise ValueError(f"{len(people)} participants cannot fill {n_folds} test groups ({sizes})")
    folds = []
    for f, test in enumerate(groups):
        if f == 0 and first is not None:
            val, train = list(first["val_participants"]), list(first["train_participants"])
        else:
            pool = groups[(f + 1) % n_folds]
            if len(pool) < n_val:
                raise ValueError(f"fold {f}: the next test group {pool} has fewer than n_val={n_val} participants")
            val = [pool[i] for i in sorted(rng.choice(len(pool), n_val, replace=False))]
            train = [q for q in people if q not in test and q not in val]
        if not train:
            raise ValueError(f"fold {f}: no training participant is left ({len(people)} participants, "
                             f"{len(test)} test, {len(val)} val)")
        fold = Fold(f, tuple(train), tuple(val), tuple(test))
        roles = fold.train + fold.val + fold.test
        if len(set(roles)) != len(roles) or set(roles) != set(people):
            raise ValueError(f"fold {f}: every participant must have exactly one role: {fold}")
        folds.append(fold)
    return folds
