"""The simulated participants, and which trials fail how, per profile."""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..vocab import AnomalyKind
from .config import SceneConfig
from .spec import EpisodeSpec, Participant

# Persistent behaviour: where each person stands, how high and far they hand over, how fast they
# walk and react, how much their hand shakes. Differences are of the size seen between people.
PARTICIPANTS = (
    Participant("P1", (0.48, -0.92), 1.78, (0.00, 0.00, 0.02), 0.9, 0.6, 1.1, 1.5, 8.0, (0.2, 0.3, 0.7), (0.85, 0.65, 0.5)),
    Participant("P2", (0.60, -0.88), 1.62, (0.07, 0.03, -0.05), 0.6, 1.1, 1.6, 3.5, 9.5, (0.7, 0.2, 0.2), (0.6, 0.42, 0.3)),
    Participant("P3", (0.38, -0.95), 1.85, (-0.06, -0.02, 0.07), 1.1, 0.4, 0.9, 1.0, 7.0, (0.2, 0.6, 0.3), (0.9, 0.75, 0.6)),
    Participant("P4", (0.52, -0.85), 1.70, (0.03, 0.05, 0.00), 0.8, 0.8, 1.3, 5.0, 10.0, (0.8, 0.7, 0.2), (0.45, 0.3, 0.2)),
    Participant("P5", (0.66, -0.93), 1.66, (0.10, -0.03, -0.02), 0.7, 1.4, 1.4, 2.5, 8.5, (0.5, 0.5, 0.5), (0.8, 0.6, 0.45)),
    Participant("P6", (0.42, -0.87), 1.92, (-0.04, 0.04, 0.09), 1.0, 0.5, 1.0, 2.0, 6.5, (0.15, 0.15, 0.15), (0.7, 0.5, 0.38)),
    # the study profile's four more
    Participant("P7", (0.55, -0.97), 1.58, (0.05, -0.04, -0.07), 0.65, 1.2, 1.5, 4.0, 9.0, (0.6, 0.3, 0.6), (0.9, 0.72, 0.58)),
    Participant("P8", (0.45, -0.90), 1.74, (-0.02, 0.02, 0.03), 0.95, 0.7, 1.2, 1.8, 7.5, (0.85, 0.85, 0.8), (0.5, 0.35, 0.25)),
    Participant("P9", (0.62, -0.84), 1.81, (0.08, 0.06, 0.05), 0.75, 0.9, 1.0, 3.0, 10.5, (0.1, 0.4, 0.45), (0.75, 0.55, 0.4)),
    Participant("P10", (0.40, -0.93), 1.68, (-0.05, -0.05, 0.0), 1.05, 0.5, 1.3, 2.2, 8.0, (0.55, 0.4, 0.2), (0.85, 0.68, 0.52)),
)

KINDS = [k.value for k in AnomalyKind]

PROFILES = {
    # 6 participants x 12 trials = 72 episodes, 21 with one failure (3 of each of the 7 kinds)
    "default": {"participants": 6, "trials": 12, "failures": 21, "width": 192, "height": 144},
    # for statistics: 10 participants x 12 trials = 120 episodes, 42 failures (6 of each kind, 4-5 per participant)
    "study": {"participants": 10, "trials": 12, "failures": 42, "width": 192, "height": 144},
    # for tests: 3 participants (train / val / test of the smoke sweep) x 4 trials; trial 1 of each is normal,
    # one episode of each failure kind; small frames
    "smoke": {"participants": 3, "trials": 4, "failures": 7, "width": 96, "height": 72},
    # a confirmation set for live monitoring: new recordings of the default's test participants P4, P5, P6
    # (3 x 40 = 120 episodes, 14 failures: 2 of each kind; about 35 minutes of normal video), drawn
    # from a random stream of its own, so that no episode repeats one of the default dataset's (same seed)
    "holdout": {"first": 3, "participants": 3, "trials": 40, "failures": 14, "width": 192, "height": 144,
                "stream": 1},
    # a confirmation set that can measure a detection rate: new recordings of P4, P5, P6 (3 x 48 = 144 episodes,
    # 42 failures: 6 of each kind; about 34 minutes of normal video), from a random stream of its own
    "confirm": {"first": 3, "participants": 3, "trials": 48, "failures": 42, "width": 192, "height": 144,
                "stream": 2},
    # the same with more normal minutes, so that the exact 95 % bound on a rate of 0.1 false alarms a minute can
    # hold with false alarms in it (up to 2 in about 80 minutes): P4, P5, P6 anew (3 x 80 = 240 episodes, 42
    # failures: 6 of each kind), from a random stream of its own
    "confirm_long": {"first": 3, "participants": 3, "trials": 80, "failures": 42, "width": 192, "height": 144,
                     "stream": 4},
    # a development set of people the default split never uses, neither to train nor to test: P7, P8, P9, P10
    # (4 x 30 = 120 episodes, 28 failures: 4 of each kind; about 30 minutes of normal video), from a random stream
    # of its own. Detectors are developed and compared on it, never on the test participants P4, P5, P6: two of
    # its people calibrate, the other two are monitored (false alarms of people the calibration never saw)
    "dev_people": {"first": 6, "participants": 4, "trials": 30, "failures": 28, "width": 192, "height": 144,
                   "stream": 5},
    # normal recordings only, for a bundle's calibration (`export --calibration-data`): new recordings of the
    # default's training and validation participants P1, P2, P3 (3 x 40 = 120 episodes, about 38 minutes), from a
    # random stream of its own
    "calibration": {"participants": 3, "trials": 40, "failures": 0, "width": 192, "height": 144, "stream": 3},
    # normal recordings only, of people the detectors never saw: P7, P8, P9, P10 (4 x 30 = 120 episodes, about 36
    # minutes), from a random stream of its own: a calibration whose p-values are those of a new person
    "calibration_unseen": {"first": 6, "participants": 4, "trials": 30, "failures": 0, "width": 192, "height": 144,
                           "stream": 6},
}


def plan_episodes(profile: str, seed: int, width: int | None = None, height: int | None = None,
                  scene: SceneConfig | None = None) -> list[EpisodeSpec]:
    """Every episode of a profile. Failures are spread over participants and kinds, the same for the
    same seed; each episode gets its own seed derived from the dataset seed."""
    if profile not in PROFILES:
        raise ValueError(f"unknown profile {profile!r}; choose one of {sorted(PROFILES)}")
    cfg = PROFILES[profile]
    root = np.random.SeedSequence([seed, cfg["stream"]] if "stream" in cfg else seed)
    rng = np.random.default_rng(root)
    n_p, n_t, first = cfg["participants"], cfg["trials"], cfg.get("first", 0)
    slots = [(p, t) for p in range(n_p) for t in range(1, n_t)]  # trial 0 of each participant stays normal
    # round-robin over participants so that every held-out participant has failures
    order = sorted(slots, key=lambda s: (rng.random(), s))
    chosen, used = [], {p: 0 for p in range(n_p)}
    while len(chosen) < cfg["failures"]:
        p_min = min(used.values())
        for s in order:
            if s not in chosen and used[s[0]] == p_min:
                chosen.append(s)
                used[s[0]] += 1
                break
    kinds = [KINDS[i % len(KINDS)] for i in range(cfg["failures"])]
    rng.shuffle(kinds)
    failure = dict(zip(chosen, kinds))
    seeds = root.spawn(n_p * n_t)
    specs = []
    for p in range(n_p):
        for t in range(n_t):
            part = PARTICIPANTS[first + p]
            specs.append(EpisodeSpec(
                episode=f"{part.pid.lower()}_t{t + 1:02d}", participant=part, trial=t + 1,
                seed=int(seeds[p * n_t + t].generate_state(1)[0]), anomaly=failure.get((p, t)),
                width=width or cfg["width"], height=height or cfg["height"], scene=scene or SceneConfig()))
    return specs


def with_anomaly(spec: EpisodeSpec, kind: str | None) -> EpisodeSpec:
    return replace(spec, anomaly=kind)
