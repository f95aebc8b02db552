"""The task's script as a hidden Markov model over an episode's clips, to decode the classifier's scores.

A handover task is a script: idle, reach, take the cup, carry it, place it, pick it up again, hand it
back, return. Placing and picking up, or handing over one way and the other, look alike within one
2-second clip; where in the script the clip sits tells them apart. The hidden states are
(action, occurrence) -- the second stretch of "Move with Cup" in an episode is a state of its own --
and the transitions are counted over the training participants' normal episodes (their clip labels
only, nothing the network saw), with `smoothing` pseudo-counts on every transition so that a failure
that breaks the script stays possible. The emissions are the classifier's softmax per clip (it trains
with class weights, so its outputs are close to likelihoods over balanced classes: the hybrid
network/HMM usage).

Two decodings, both by hmmlearn: `online` gives clip t the state posterior given clips 0..t only (what
a robot can use live: the posterior of an HMM at the last clip of a prefix is the filtered one);
`offline` is the Viterbi path of the whole episode. The features for anomaly detection are untouched:
this only changes which action a clip is called.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from hmmlearn.base import BaseHMM
from scipy.special import log_softmax

from . import paths

DECODINGS = ("online", "offline")


class _GivenEmissions(BaseHMM):
    """An HMM whose observations are already per-state log-likelihoods (rows: clips, columns: states)."""

    def _compute_log_likelihood(self, X):
        return X

    def _get_n_fit_scalars_per_param(self):
        return {}

    def _init(self, X, lengths=None):
        pass

    def _generate_sample_from_state(self, state, random_state=None):
        raise NotImplementedError("a grammar decodes; it does not sample")


def occurrences(actions) -> list[tuple[int, int]]:
    """Clip labels of one episode, in order -> (action, how many stretches of it began so far)."""
    seen, prev, out = {}, None, []
    for a in actions:
        a = int(a)
        if a != prev:
            seen[a] = seen.get(a, 0) + 1
        out.append((a, seen[a]))
        prev = a
    return out


@dataclass
class Grammar:
    states: list  # (action index, occurrence) per state
    startprob: np.ndarray
    transmat: np.ndarray
    n_actions: int

    @classmethod
    def fit(cls, sequences, n_actions: int, smoothing: float = 0.1) -> "Grammar":
        """`sequences`: the clip labels (action indices) of each normal training episode, in order."""
        seqs = [occurrences(s) for s in sequences if len(s)]
        if not seqs:
            raise ValueError("the task grammar needs at least one normal training episode with labelled clips")
        if smoothing <= 0:
            raise ValueError(f"grammar smoothing must be > 0 (got {smoothing}): a failure may break the script")
        states = sorted({s for q in seqs for s in q})
        if max(a for a, _ in states) >= n_actions:
            raise ValueError(f"a clip label is >= n_actions ({n_actions})")
        ix = {s: i for i, s in enumerate(states)}
        start = np.full(len(states), smoothing)
        trans = np.full((len(states), len(states)), smoothing)
        for q in seqs:
            start[ix[q[0]]] += 1
            for a, b in zip(q, q[1:]):
                trans[ix[a], ix[b]] += 1
        return cls(states, start / start.sum(), trans / trans.sum(1, keepdims=True), n_actions)

    @property
    def actions(self) -> np.ndarray:
        return np.array([a for a, _ in self.states])

    def _hmm(self) -> _GivenEmissions:
        m = _GivenEmissions(n_components=len(self.states), init_params="", params="")
        m.startprob_, m.transmat_ = self.startprob, self.transmat
        return m

    def _emissions(self, logits: np.ndarray) -> np.ndarray:
        logits = np.asarray(logits, np.float64)
        if logits.ndim != 2 or logits.shape[1] != self.n_actions:
            raise ValueError(f"logits must be (clips, {self.n_actions}), got {logits.shape}")
        return log_softmax(logits, 1)[:, self.actions]

    def online(self, logits: np.ndarray) -> np.ndarray:
        """(clips, actions) posterior of each clip given it and the clips before it."""
        e = self._emissions(logits)
        n = len(e)
        if n == 0:
            return np.zeros((0, self.n_actions))
        prefixes = np.concatenate([e[:t + 1] for t in range(n)])
        post = self._hmm().predict_proba(prefixes, lengths=list(range(1, n + 1)))
        last = np.cumsum(np.arange(1, n + 1)) - 1  # the last clip of each prefix
        out = np.zeros((n, self.n_actions))
        np.add.at(out.T, self.actions, post[last].T)
        return out

    def filter_step(self, belief: np.ndarray | None, logits_row: np.ndarray) -> np.ndarray:
        """One step of the forward filter: the state posterior given this clip and the clips before it
        (`belief`: the previous step's posterior, None at an episode's start). `online` is this, clip by clip."""
        return self.step(belief, logits_row)[0]

    def step(self, belief: np.ndarray | None, logits_row: np.ndarray) -> tuple[np.ndarray, float]:
        """(the filter's state posterior, the clip's surprise): the surprise is -log of the probability the
        script's prediction from the clips before (the prior over states) gives the classifier's output,
        sum over states of prior x softmax(action of the state): near 0 where the clip does what the script
        expects next, large where the classifier sees an action the script does not expect here."""
        e = self._emissions(np.atleast_2d(logits_row))[0]
        prior = self.startprob if belief is None else belief @ self.transmat
        a = np.log(np.maximum(prior, 1e-300)) + e
        top = a.max()
        w = np.exp(a - top)
        return w / w.sum(), float(-(top + np.log(w.sum())))

    def track(self, logits: np.ndarray, interleave: int = 1) -> dict[str, np.ndarray]:
        """One recording's clips in order, decoded online as the monitor decodes them (`interleave` forward
        filters, clip n feeding filter n mod interleave, each over the non-overlapping clip sequence the
        grammar knows): per clip its `action`, its `state` (the script position: argmax of the posterior)
        and its `surprise` (`step`)."""
        beliefs: dict = {}
        out = {"action": [], "state": [], "surprise": []}
        for n, row in enumerate(np.asarray(logits)):
            f = n % max(1, interleave)
            beliefs[f], surprise = self.step(beliefs.get(f), row)
            out["action"].append(int(self.action_posterior(beliefs[f]).argmax()))
            out["state"].append(int(beliefs[f].argmax()))
            out["surprise"].append(surprise)
        return {"action": np.asarray(out["action"], int), "state": np.asarray(out["state"], int),
                "surprise": np.asarray(out["surprise"], np.float64)}

    def action_posterior(self, belief: np.ndarray) -> np.ndarray:
        """(actions,) probabilities from a state posterior."""
        out = np.zeros(self.n_actions)
        np.add.at(out, self.actions, belief)
        return out

    def offline(self, logits: np.ndarray) -> np.ndarray:
        """Action per clip on the most likely state path of the whole episode (Viterbi)."""
        e = self._emissions(logits)
        if len(e) == 0:
            return np.zeros(0, int)
        _, path = self._hmm().decode(e, algorithm="viterbi")
        return self.actions[path]

    def decode(self, clips: pd.DataFrame, logits: np.ndarray, how: str) -> np.ndarray:
        """Action per clip of a clip table (`episode`, `clip` columns), each episode decoded on its own."""
        if how not in DECODINGS:
            raise ValueError(f"unknown decoding {how!r}; choose one of {DECODINGS}")
        if len(clips) != len(logits):
            raise ValueError(f"{len(clips)} clips but {len(logits)} rows of logits")
        pred = np.zeros(len(clips), int)
        order = clips["clip"].to_numpy()
        for _, idx in clips.groupby("episode", sort=False).indices.items():
            idx = idx[np.argsort(order[idx], kind="stable")]
            pred[idx] = self.online(logits[idx]).argmax(1) if how == "online" else self.offline(logits[idx])
        return pred

    def to_dict(self) -> dict:
        return {"states": [list(s) for s in self.states], "startprob": self.startprob.tolist(),
                "transmat": self.transmat.tolist(), "n_actions": self.n_actions}

    @classmethod
    def from_dict(cls, d: dict) -> "Grammar":
        return cls([tuple(s) for s in d["states"]], np.asarray(d["startprob"]), np.asarray(d["transmat"]), d["n_actions"])

    def save(self, path: Path) -> None:
        with paths.atomic_write(Path(path)) as tmp:
            tmp.write_text(json.dumps(self.to_dict()))

    @classmethod
    def load(cls, path: Path) -> "Grammar":
        try:
            return cls.from_dict(json.loads(Path(path).read_text()))
        except (OSError, ValueError, KeyError) as e:
            raise ValueError(f"{path}: not a task grammar file ({e})") from e


def sequences(clips: pd.DataFrame) -> list[list[int]]:
    """The clip labels of each normal episode of a clip table, in order (the grammar's training data)."""
    normal = clips[clips.anomaly_type.fillna("") == ""]
    return [g.sort_values("clip").action_idx.tolist() for _, g in normal.groupby("episode", sort=False)]
