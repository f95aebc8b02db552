"""The failures the simulator can inject, one class each. A failure hooks into the episode at fixed
points; a new kind is one new class here and a name in `vocab.AnomalyKind` (tests/test_simulator_failures.py
runs one written in the test). Onsets come from the plan or, for contacts and visibility, from the physics.

A kind is a family: severity and timing are drawn per episode from the episode's own random stream and
recorded in its info.json (`rec.info`).

Hooks (all optional; `ep` is an `EpisodeView`, what a failure may read and command of the running episode; `t`
seconds of sim time):
    plan(ep)                    after the task plan is built: choose times, place objects, set a planned onset
    person_base(ep, t, base, yaw) -> base, yaw      where the person stands and faces
    person_hand(ep, t, hand) -> hand                the person's hand before tremor
    person_takes_cup_back(ep) -> bool               whether the person reaches for the cup at the end
    grip(ep, move, grip) -> grip                    the fingers' target during a move
    motor_forces(ep, t, forces) -> forces           the arm's motor torque limits
    arm_target(ep, t, q) -> q                       the arm's joint targets (after inverse kinematics)
    step(ep, t)                 before each physics step
    after_step(ep, t)           after each physics step (contacts, safety stops)
    frame(ep, t)                before each video frame is rendered
    others_in_scene(ep) -> list of world.Person     people besides the participant (for the scene graph)
"""
from __future__ import annotations

import math

import numpy as np
import pybullet as pb

from ..vocab import AnomalyKind
from .motion import GRASP_DEPTH, OPEN, REFLEX_ERROR, minjerk
from .world import JOINT_LOWER, JOINT_UPPER, MAX_TORQUE, TABLE_TOP, Person

REGISTRY: dict[str, type["Failure"]] = {}


class EpisodeView:
    """What a failure sees of the running episode (`episode.Episode`): its random stream, specification, script
    and world to read; the onset, a safety stop, letting go of the cup and notes in info.json to command."""

    __slots__ = ("_ep",)  # nothing else can be set on it

    def __init__(self, episode):
        self._ep = episode

    # --- read: the episode's draws, specification and script
    rng = property(lambda self: self._ep.rng)
    spec = property(lambda self: self._ep.spec)
    dt = property(lambda self: self._ep.dt)
    t_end = property(lambda self: self._ep.t_end)  # the script's planned end, s

    def phase_t(self, name: str) -> tuple[float, float]:
        return self._ep.phase_t(name)

    def phase_move(self, name: str):
        return self._ep.phase_move(name)

    # --- read: the world and who is in it
    world = property(lambda self: self._ep.world)
    c = property(lambda self: self._ep.c)  # the physics client
    camera = property(lambda self: self._ep.camera)
    person = property(lambda self: self._ep.person)  # the participant's body
    stand = property(lambda self: self._ep.stand)  # where the participant stands
    move = property(lambda self: self._ep.idx)  # the robot's move now (an index into the script)
    q_target = property(lambda self: self._ep.q_target)  # the arm's joint targets
    braked = property(lambda self: self._ep.braked)  # the safety stop happened
    robot_holds_cup = property(lambda self: self._ep.cup_robot is not None)
    person_holds_cup = property(lambda self: self._ep.cup_hand is not None)
    grasp_done_t = property(lambda self: self._ep.grasp_done_t)  # the robot took the cup from the person
    failed_grasp_t = property(lambda self: self._ep.failed_grasp_t)  # the handover's grasp closed on nothing
    onset = property(lambda self: self._ep.rec.anomaly_onset_t)

    def noted(self, key: str) -> bool:
        return key in self._ep.rec.info

    # --- command
    def set_onset(self, t: float) -> None:
        """The failure's onset (the first one set counts)."""
        self._ep.set_onset(t)

    def brake(self, t: float) -> None:
        """The robot's safety stop."""
        self._ep.brake(t)

    def release_from_robot(self) -> None:
        """The gripper lets go of the cup."""
        self._ep.release_from_robot()

    def note(self, **values) -> None:
        """Record values in the episode's info.json."""
        self._ep.rec.info.update(values)


class Failure:
    kind: str = ""

    def __init_subclass__(cls, **kw):
        super().__init_subclass__(**kw)
        if cls.kind:
            REGISTRY[cls.kind] = cls

    def plan(self, ep) -> None:
        pass

    def person_base(self, ep, t, base, yaw):
        return base, yaw

    def person_hand(self, ep, t, hand):
        return hand

    def person_takes_cup_back(self, ep) -> bool:
        return True

    def grip(self, ep, move: int, grip: float) -> float:
        return grip

    def motor_forces(self, ep, t, forces: list) -> list:
        return forces

    def arm_target(self, ep, t, q: np.ndarray) -> np.ndarray:
        return q

    def step(self, ep, t) -> None:
        pass

    def after_step(self, ep, t) -> None:
        pass

    def frame(self, ep, t) -> None:
        pass

    def others_in_scene(self, ep) -> list:
        return []


def make(kind: str | None) -> Failure:
    """The failure of that kind (a normal episode: the no-op `Failure`)."""
    if kind is None:
        return Failure()
    if kind not in REGISTRY:
        raise ValueError(f"no simulated failure {kind!r}; known: {', '.join(sorted(REGISTRY))}")
    return REGISTRY[kind]()


class DropCup(Failure):
    """The weld to the gripper breaks and the fingers spring open while carrying the cup: on the way to the
    box (two thirds of the episodes) or back to the person, anywhere from early to late in the carry (before
    it would land on the box)."""

    kind = AnomalyKind.DROP_CUP.value

    def plan(self, ep):
        carry = "carry_to_box" if ep.rng.random() < 2 / 3 else "carry_back"
        u = ep.rng.uniform(0.05, 0.7 if carry == "carry_to_box" else 0.95)  # later on the way to the box it lands on it
        a, b = ep.phase_t(carry)
        self.drop_t = a + u * (b - a)
        self.dropped_in_move = None
        ep.note(drop_carry=carry, drop_fraction=round(float(u), 4))

    def step(self, ep, t):
        if ep.robot_holds_cup and t >= self.drop_t and not ep.noted("dropped_t"):
            ep.release_from_robot()  # the fingers spring open: a gripper fault
            self.dropped_in_move = ep.move
            ep.note(dropped_t=t)
            ep.set_onset(t)

    def grip(self, ep, move, grip):
        return OPEN if self.dropped_in_move == move else grip


class Collision(Failure):
    """The lamp stands on the arm's path from the handover point to the box; the onset is the first contact."""

    kind = AnomalyKind.COLLISION.value

    def plan(self, ep):
        """Stand the lamp mid-way on the cup's path, where the cup's bottom passes below the lamp's top, and
        off the path's centre line by up to 3 cm: squarely in the way (the arm pushes into it) or a glance."""
        w = ep.world
        a = ep.phase_move("lift_from_hand").target
        b = ep.phase_move("carry_to_box").target
        top = TABLE_TOP + 2 * w.clutter_half[2]
        us = np.linspace(0.35, 0.7, 36)
        pts = [a + minjerk(u) * (b - a) for u in us]
        low = [p for p in pts if p[2] - GRASP_DEPTH < top - 0.07]
        p = low[int(ep.rng.integers(0, max(1, min(len(low), 8))))] if low else pts[-1]
        d = (b - a)[:2] / max(np.linalg.norm((b - a)[:2]), 1e-6)
        offset = float(ep.rng.uniform(-0.03, 0.03))
        p = np.r_[p[:2] + offset * np.array([-d[1], d[0]]), p[2]]
        ep.note(collision_offset_m=round(offset, 4))
        pb.resetBasePositionAndOrientation(w.clutter, [p[0], p[1], TABLE_TOP + w.clutter_half[2]],
                                           pb.getQuaternionFromEuler([0, 0, ep.rng.uniform(-0.3, 0.3)]),
                                           physicsClientId=ep.c)

    def after_step(self, ep, t):
        w = ep.world
        if ep.onset is None and (w.contacts(w.robot, w.clutter) or w.contacts(w.cup, w.clutter)):
            ep.set_onset(t)


class ExtraPerson(Failure):
    """A second person walks into view behind the robot; the onset is when their head enters the image."""

    kind = AnomalyKind.EXTRA_PERSON.value

    def plan(self, ep):
        rng, P = ep.rng, ep.spec.participant
        self.person = Person(ep.c, (0.75, 0.2, 0.2) if P.shirt[0] < 0.5 else (0.2, 0.6, 0.3), (0.8, 0.62, 0.5),
                             rng.uniform(1.6, 1.85))
        self.t = rng.uniform(0.2, 0.65) * ep.t_end
        self.walk_s = rng.uniform(2.0, 4.5)  # how fast they walk in
        ep.note(intruder_walk_s=round(float(self.walk_s), 3))
        # walks in behind the robot, from outside the camera's view
        self.to = np.array([rng.uniform(-0.45, -0.2), rng.uniform(-0.55, -0.15), 0.0])
        side = np.cross(ep.camera.target - ep.camera.eye, [0, 0, 1.0])
        side = np.r_[side[:2] / np.linalg.norm(side[:2]), 0.0]
        self.start = self.to + side * 0.5
        while ep.camera.in_view(self.start + np.array([0, 0, 1.0]), margin=-0.3):
            self.start = self.start + side * 0.25

    def frame(self, ep, t):
        u = min(max((t - self.t) / self.walk_s, 0.0), 1.0)
        base = self.start + u * (self.to - self.start)
        self.person.place_at_rest(base, 0.0 if u >= 1 else math.atan2(*(self.to - self.start)[1::-1]))
        if ep.onset is None and ep.camera.in_view(self.person.base + np.array([0, 0, 1.2]), margin=-0.08):
            ep.set_onset(t)

    def others_in_scene(self, ep):
        return [self.person]


LIMIT_REFLEX_S = 0.15  # a joint held at its limit with its motor saturated this long trips the safety stop
LIMIT_TRACKING_RAD = 0.3  # ... or falling this far behind the wrong command on the way to the limit


class JointFault(Failure):
    """The paper's two torque cases, on one of the loaded joints (2, 4 or 6):
    `torque_loss`: the joint loses 80-98 % of its motor torque and the arm sags;
    `joint_limit` (a share `SceneConfig.joint_limit_share` of the faults): a wrong command drives the joint
    towards its nearer limit, reached 1.5-3 s later, and on past it; the joint stops at the limit with its
    motor pushing at its torque limit until the stop (`LIMIT_REFLEX_S`).
    The tracking error (for `joint_limit`: the saturation at the limit) trips the safety stop, the brakes hold,
    the arm's topics stop and the video goes on (`SceneConfig.fault_video_tail_s`), as in the paper's recordings."""

    kind = AnomalyKind.JOINT_FAULT.value

    def plan(self, ep):
        self.joint = int(ep.rng.choice([1, 3, 5]))
        self.t = ep.rng.uniform(0.25, 0.8) * ep.t_end
        self.keep = float(ep.rng.uniform(0.02, 0.2))
        self.variant = "torque_loss"
        share = ep.spec.scene.joint_limit_share
        if share > 0 and ep.rng.random() < share:  # drawn after the others: share 0 leaves the episode as it was
            self.variant, self.keep = "joint_limit", 1.0
            self.travel_s = float(ep.rng.uniform(1.5, 3.0))  # from the wrong command to the limit
        self.q0, self.saturated_s = None, 0.0
        ep.set_onset(self.t)
        ep.note(fault_joint=self.joint + 1, fault_keep=round(self.keep, 4))
        if self.variant == "joint_limit":
            ep.note(fault_variant=self.variant)

    def motor_forces(self, ep, t, forces):
        if t >= self.t:
            forces[self.joint] *= self.keep
        return forces

    def arm_target(self, ep, t, q):
        if self.variant != "joint_limit" or t < self.t:
            return q
        j = self.joint
        if self.q0 is None:  # towards the nearer limit, and on past it by up to 0.5 rad
            lo, hi = JOINT_LOWER[j], JOINT_UPPER[j]
            self.sign = 1.0 if hi - q[j] < q[j] - lo else -1.0
            self.limit = hi if self.sign > 0 else lo
            self.q0 = float(q[j])
            self.speed = max(abs(self.limit - self.q0), 0.1) / self.travel_s
            ep.note(fault_limit_rad=self.limit, fault_speed_rad_s=round(self.speed, 4))
        q = np.array(q, float)
        goal = self.q0 + self.sign * self.speed * (t - self.t)
        beyond = self.limit + self.sign * 0.5
        q[j] = min(goal, beyond) if self.sign > 0 else max(goal, beyond)
        return q

    def after_step(self, ep, t):
        if ep.braked or t < self.t:
            return
        q, _, tau = ep.world.arm_state()[:3]
        j = self.joint
        if self.variant == "joint_limit":
            # the stop comes from the joint held at its limit with its motor saturated for LIMIT_REFLEX_S (or,
            # should it fall behind its command by LIMIT_TRACKING_RAD on the way, from that)
            if self.q0 is not None and self.sign * (q[j] - self.limit) > -0.01 and abs(tau[j]) >= 0.99 * MAX_TORQUE[j]:
                self.saturated_s += ep.dt
            else:
                self.saturated_s = 0.0
            why = ("torque_saturated_at_limit" if self.saturated_s >= LIMIT_REFLEX_S else
                   "tracking" if abs(q[j] - ep.q_target[j]) > LIMIT_TRACKING_RAD else None)
        else:
            why = "tracking" if abs(q[j] - ep.q_target[j]) > REFLEX_ERROR else None
        if why:
            ep.brake(t)
            ep.note(reflex_t=t)
            if self.variant == "joint_limit":
                ep.note(fault_reflex=why)


class FailedGrasp(Failure):
    """The person lowers the cup as the robot closes: the fingers close on nothing and the cup falls."""

    kind = AnomalyKind.FAILED_GRASP.value

    def plan(self, ep):
        a, b = ep.phase_t("reach_cup")
        scale = ep.rng.uniform(0.8, 1.5)  # how far the cup drifts away from the closing fingers
        self.drift = (a, a + 0.7 * (b - a), scale * np.array([0.0, -0.03, -0.09]) + ep.rng.normal(0, 0.01, 3))
        ep.set_onset(a)
        ep.note(grasp_drift_scale=round(float(scale), 4))

    def person_hand(self, ep, t, hand):
        a, b, off = self.drift
        if t >= a and ep.grasp_done_t is None and ep.failed_grasp_t is None:
            hand = hand + minjerk((t - a) / (b - a)) * off
        return hand


class PersonDisappears(Failure):
    """The person walks out of view before taking the cup back; the robot waits holding it."""

    kind = AnomalyKind.PERSON_DISAPPEARS.value

    def plan(self, ep):
        a, _ = ep.phase_t("carry_to_box")
        _, b = ep.phase_t("wait_on_box")
        self.leave_t = ep.rng.uniform(a + 1.0, b)
        ep.set_onset(self.leave_t)

    def person_base(self, ep, t, base, yaw):
        if t > self.leave_t:
            u = (t - self.leave_t) * ep.spec.participant.approach_speed / 3.0
            base = ep.stand + min(u, 1.0) * np.array([0.9, -3.0, 0.0])
            yaw = -math.pi / 2 if u > 0.05 else yaw
        return base, yaw

    def person_hand(self, ep, t, hand):
        return ep.person.rest_hand() if t > self.leave_t else hand

    def person_takes_cup_back(self, ep):
        return False


class FailedHandover(Failure):
    """The robot-to-human handover fails and the cup falls: the robot lets go before the person holds it
    (`early_release`), or the person never reaches for it and the robot opens its fingers anyway
    (`not_taken`). The onset is the moment the robot lets go of a cup nobody holds."""

    kind = AnomalyKind.FAILED_HANDOVER.value

    def plan(self, ep):
        self.variant = "early_release" if ep.rng.random() < 0.5 else "not_taken"
        a = ep.phase_t("offer")[0]
        if self.variant == "early_release":  # the person's hand arrives at a + 0.5 s
            self.release_t = a + ep.rng.uniform(-0.3, 0.35)
        else:
            self.release_t = ep.phase_t("release_to_person")[0] + ep.rng.uniform(0.0, 0.3)
        self.released_in_move = None
        ep.note(handover_failure=self.variant)

    def person_takes_cup_back(self, ep):
        return self.variant != "not_taken"

    def step(self, ep, t):
        if t >= self.release_t and ep.robot_holds_cup and not ep.person_holds_cup and not ep.noted("released_t"):
            ep.release_from_robot()
            self.released_in_move = ep.move
            ep.note(released_t=t)
            ep.set_onset(t)

    def grip(self, ep, move, grip):
        return OPEN if self.released_in_move is not None and move >= self.released_in_move else grip
