"""The episode's script: the robot's moves through the task's phases (spec.PHASES), each drawn from the episode's
random stream in a fixed order, and the person's part: walking in, handing the cup over, taking it back."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .motion import CLOSED, GRASP_DEPTH, OPEN, minjerk
from .spec import PHASES, Move

HAND_TO_CUP = np.array([0.0, 0.0, 0.045])  # the cup stands on the person's palm


@dataclass
class Script:
    t_arrive: float  # the person stands at the table
    t_extend: tuple  # (start, end) of the person's reach with the cup
    moves: list  # the robot's moves, one per phase


def script(rng, participant, pace: float, box_top, stand, entry, take_point, give_point, home) -> Script:
    """The script of one episode: the person walks from `entry` to `stand` and hands the cup over at `take_point`; the
    robot takes it, places it on the box (top at `box_top`), picks it up again and hands it back at `give_point`, at its
    trial's `pace`."""
    walk = np.linalg.norm(stand[:2] - entry[:2]) / participant.approach_speed
    t_start = walk + participant.reaction_s + rng.uniform(-0.2, 0.2)
    t_extend = (t_start, t_start + participant.extend_s * rng.uniform(0.9, 1.1))
    up = np.array([0, 0, 0.1])
    above_box = box_top + np.array([0, 0, 0.15 + GRASP_DEPTH])
    on_box = box_top + np.array([0, 0, GRASP_DEPTH + 0.004])
    d = lambda s: s * pace * rng.uniform(0.95, 1.05)  # noqa: E731
    moves = [
        Move("Idle", t_start, home, OPEN),
        Move("Move No Cup", d(1.8), take_point + up + np.array([0, 0, GRASP_DEPTH]), OPEN),
        Move("Human Handover", d(0.9), "cup", OPEN),
        Move("Human Handover", d(0.9), "hold", CLOSED, "grasp"),
        Move("Human Handover", d(0.6), take_point + up + np.array([0, 0, GRASP_DEPTH]), CLOSED),
        Move("Move with Cup", d(2.0), above_box, CLOSED),
        Move("Place", d(0.8), on_box, CLOSED),
        Move("Place", d(0.8), "hold", OPEN, "release"),
        Move("Place", d(0.6), above_box, OPEN),
        Move("Idle", d(rng.uniform(0.6, 1.4)), "hold", OPEN),
        Move("Robot Picking Object", d(0.8), "cup_on_box", OPEN),
        Move("Robot Picking Object", d(0.9), "hold", CLOSED, "grasp"),
        Move("Robot Picking Object", d(0.7), above_box, CLOSED),
        Move("Move with Cup", d(2.0), give_point + np.array([0, 0, GRASP_DEPTH]), CLOSED),
        Move("Robot Handover", d(0.9), "hold", CLOSED),  # the person reaches the cup
        Move("Robot Handover", d(0.8), "hold", OPEN, "release"),
        Move("Robot Handover", d(0.6), give_point + up + np.array([0, 0, GRASP_DEPTH]), OPEN),
        Move("Move No Cup", d(1.8), home, OPEN),
        Move("Idle", d(1.0), "hold", OPEN),
    ]
    assert len(moves) == len(PHASES)
    return Script(walk, t_extend, moves)


def abort_after_failed_grasp(moves: list, index: int, take_point, home) -> list:
    """The moves after a handover's grasp closed on nothing at move `index`: the robot lifts, goes home and waits."""
    lift = take_point + np.array([0, 0, 0.1 + GRASP_DEPTH])
    return moves[: index + 1] + [Move("Human Handover", 0.6, lift, OPEN), Move("Move No Cup", 1.8, home, OPEN),
                                 Move("Idle", 2.0, "hold", OPEN)]


@dataclass
class PersonScript:
    """The participant's part: they walk in from `entry` to `stand` (arriving at `t_arrive`), reach out with the cup
    on their palm to `take_point` over `t_extend`, lower their hand once the robot holds the cup (or its grasp closed
    on nothing), reach out again to take it back at `give_point` while the robot offers it, and lower it with the
    cup; their hand trembles throughout. A failure may change where they stand, where their hand goes and whether
    they take the cup back (`failures.Failure`'s person hooks)."""

    participant: object
    entry: np.ndarray
    stand: np.ndarray
    take_point: np.ndarray
    give_point: np.ndarray
    t_arrive: float
    t_extend: tuple
    tremor_phase: np.ndarray
    yaw: float = math.pi / 2  # facing +y, towards the robot's side of the table

    def pose(self, t, body, failure, view, grasp_done_t, failed_grasp_t, taken_back_t, reach_back):
        """(base, yaw, hand) at `t`; `body` (world.Person) is placed at the base first, since its resting hand hangs
        from its shoulder; `reach_back`: (start, end) of the reach for the cup the robot offers, None without an
        offer."""
        base = self.entry + min(t / self.t_arrive, 1.0) * (self.stand - self.entry)
        base, yaw = failure.person_base(view, t, base, self.yaw)
        body.base, body.yaw = base, yaw
        rest = body.rest_hand()
        (e0, e1) = self.t_extend
        hand_take = self.take_point - HAND_TO_CUP
        hand = rest
        if t >= e0:
            hand = rest + minjerk((t - e0) / (e1 - e0)) * (hand_take - rest)
        g = grasp_done_t if grasp_done_t is not None else failed_grasp_t
        if g is not None:  # after letting go of the cup: back to rest over 1 s
            hand = hand_take + minjerk((t - g - 0.15) / 1.0) * (rest - hand_take)
        hand_give = self.give_point - HAND_TO_CUP
        if reach_back is not None and t >= reach_back[0] and grasp_done_t is not None \
                and failure.person_takes_cup_back(view):  # reaching out again to take the cup back
            start, end = reach_back
            hand = rest + minjerk((t - start) / (end - start)) * (hand_give - rest)
            if taken_back_t is not None:
                hand = hand_give + minjerk((t - taken_back_t - 0.5) / 1.2) * (rest - hand_give)
        hand = failure.person_hand(view, t, hand)
        amp = self.participant.tremor_mm / 1000.0
        w = 2 * math.pi * self.participant.tremor_hz * t
        hand = hand + amp * np.array([math.sin(w + self.tremor_phase[0]), math.sin(w + self.tremor_phase[1]),
                                      0.6 * math.sin(w + self.tremor_phase[2])])
        return base, yaw, hand


def move_times(moves: list) -> tuple[list, float]:
    """((start, end) of each move, the end of the last), the moves following each other."""
    t, out = 0.0, []
    for m in moves:
        out.append((t, t + m.duration))
        t += m.duration
    return out, t


def cup_on_box(world, placed):
    """Where the robot reaches to pick the cup up again: where it placed it (`placed`), corrected by what it sees
    within 5 cm of there (a cup that fell elsewhere is not looked for)."""
    cup = world.pose(world.cup)[0] + np.array([0, 0, GRASP_DEPTH])
    if np.linalg.norm(cup[:2] - placed[:2]) < 0.05:
        return np.array([cup[0], cup[1], placed[2]])
    return np.asarray(placed, float)
