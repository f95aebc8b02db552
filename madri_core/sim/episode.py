"""One handover episode: the robot's and the person's scripts (the task's named phases), the failure
hooked into them (sim/failures.py, one class per kind), and the recorder that samples video frames
(15 FPS), joint states (30 Hz) and a snapshot of the scene for the scene graph.

The person hands the cup to the robot; the robot places it on the box, picks it up again and hands it
back. Every quantity that ends in a file comes from the physics: torques are the motor torques
PyBullet applies, finger positions are joint positions, contacts decide whether a grasp holds.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pybullet as pb

from . import failures
from .config import SceneConfig
from .franka import ROBOT_MODE_MOVE, ROBOT_MODE_REFLEX
from .motion import CLOSED, GRASP_DEPTH, OPEN, minjerk
from .scene_graph import Scene, relations
from .world import (ARM_JOINTS, FINGER_FORCE, FINGER_SPEED, FINGER_JOINTS, GRASP_LINK, GRASP_YAW, HOME,
                    JOINT_LOWER, JOINT_UPPER, MAX_JOINT_SPEED, MAX_TORQUE, TABLE_TOP, Camera, Person, World)

PHYSICS_HZ = 240
IK_EVERY = 4  # steps between IK solutions (60 Hz)
HAND_TO_CUP = np.array([0.0, 0.0, 0.045])  # the cup stands on the person's palm

KP = 0.03  # position gain of the joint motors: soft enough for Panda-like torques
KV = 1.0
HAND_FORCE = 5.0  # N: a person holds the cup compliantly
SENSOR_TAIL_S = 0.1  # after a safety stop the arm's topics go on this long (robot_mode REFLEX), then stop;
# the video goes on for the scene's `fault_video_tail_s`
GRASP_ORN = pb.getQuaternionFromEuler([math.pi, 0, GRASP_YAW])  # fingers down, closing across the cup
JOINT_RANGES = [u - l for u, l in zip(JOINT_UPPER, JOINT_LOWER)]

# The task's phases, in order: one robot move each (their labels are the paper's actions).
PHASES = ("wait_for_person", "approach_handover", "reach_cup", "take_cup", "lift_from_hand", "carry_to_box",
          "lower_to_box", "release_on_box", "retreat_from_box", "wait_on_box", "reach_box_cup", "pick_from_box",
          "lift_from_box", "carry_back", "offer", "release_to_person", "retreat_from_person", "return_home", "rest")
PHASE = {name: i for i, name in enumerate(PHASES)}


@dataclass(frozen=True)
class Participant:
    """Persistent behaviour of one simulated person."""

    pid: str
    stand: tuple  # (x, y) where they stand, m
    height: float  # body height, m
    handover: tuple  # (dx, dy, dz) offset of their handover point from the nominal one, m
    approach_speed: float  # m/s while walking in
    reaction_s: float  # delay between arriving and extending the arm
    extend_s: float  # time to extend the arm
    tremor_mm: float  # hand tremor amplitude
    tremor_hz: float
    shirt: tuple
    skin: tuple


@dataclass(frozen=True)
class EpisodeSpec:
    episode: str
    participant: Participant
    trial: int
    seed: int
    anomaly: str | None = None
    width: int = 192
    height: int = 144
    fps: int = 15
    sensor_hz: int = 30
    video_offset_s: float = 1 / 15  # sim time of the first frame; the bag starts with it
    scene: SceneConfig = SceneConfig()


@dataclass
class Move:
    label: str
    duration: float
    target: object  # np.ndarray, or a name resolved when the move starts ("cup")
    grip: float
    event: str | None = None  # what happens at the end: "grasp", "release"


@dataclass
class Recording:
    """Everything the writers need; times in seconds from the start of the bag."""

    sensor_t: list = field(default_factory=list)
    q: list = field(default_factory=list)
    dq: list = field(default_factory=list)
    tau: list = field(default_factory=list)
    q_d: list = field(default_factory=list)  # the controller's targets
    dq_d: list = field(default_factory=list)
    wrench: list = field(default_factory=list)  # external force and moment on the hand (base frame)
    ee_pose: list = field(default_factory=list)  # 4x4 end-effector pose, column-major (franka's O_T_EE)
    robot_mode: list = field(default_factory=list)
    finger_q: list = field(default_factory=list)
    finger_dq: list = field(default_factory=list)
    finger_tau: list = field(default_factory=list)
    frame_t: list = field(default_factory=list)
    actions: list = field(default_factory=list)
    anomalous: list = field(default_factory=list)
    graphs: list = field(default_factory=list)
    poses: list = field(default_factory=list)  # per frame: cup xyz, grasp point xyz, person xyz
    anomaly_onset_t: float | None = None
    truncated: bool = False
    info: dict = field(default_factory=dict)


class Episode:
    def __init__(self, spec: EpisodeSpec):
        self.spec = spec
        self.rng = np.random.default_rng(spec.seed)
        rng, P, S = self.rng, spec.participant, spec.scene
        self.dt = 1.0 / PHYSICS_HZ
        box = np.array(S.box_xy, float) + rng.uniform(-0.03, 0.03, 2)
        clutter = np.array([rng.uniform(0.78, 0.95), rng.uniform(0.05, 0.4)])
        if S.lamp_xy is not None:
            clutter = np.array(S.lamp_xy, float)
        self.world = World(box, clutter, self.dt)
        self.c = self.world.c
        if S.clutter:  # extra objects on the table's far side, from their own stream (the trial's draws stay the same)
            self.world.add_clutter(S.clutter, np.random.default_rng([spec.seed, 7]), avoid=[box, clutter])
        # the person and where the cup changes hands
        self.stand = np.array([P.stand[0], P.stand[1], 0.0]) + np.r_[rng.normal(0, 0.03, 2), 0]
        self.entry = self.stand + np.array([rng.uniform(0.4, 0.7), -1.1, 0.0])
        nominal = np.array([0.5, -0.42, TABLE_TOP + 0.3])
        self.hp = nominal + np.array(P.handover) + rng.normal(0, 0.015, 3)
        self.hp2 = self.hp + rng.normal(0, 0.02, 3)
        self.person = Person(self.c, S.shirt or P.shirt, S.skin or P.skin, P.height * S.person_height_scale)
        self.person_yaw = math.pi / 2  # facing +y, towards the robot's side of the table
        self.tremor_phase = rng.uniform(0, 2 * math.pi, 3)
        # the camera: fixed per episode, jittered per trial, a little shake per frame
        j = S.camera_jitter
        eye = np.array(S.camera_eye, float) + j * rng.normal(0, 0.03, 3)
        target = np.array(S.camera_target, float) + j * rng.normal(0, 0.02, 3)
        fov = S.fov + j * rng.uniform(-2, 2)
        light = (rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(1.5, 2.5))
        color = tuple(np.clip(1 - rng.uniform(0, 0.15, 3), 0, 1))
        ambient, diffuse = rng.uniform(0.5, 0.7), rng.uniform(0.4, 0.6)
        self.camera = Camera(
            eye=eye, target=target, fov=fov, width=spec.width, height=spec.height,
            light_direction=tuple(S.light_direction or light), light_color=tuple(S.light_color or color),
            ambient=ambient if S.ambient is None else S.ambient, diffuse=diffuse if S.diffuse is None else S.diffuse)
        self.pace = rng.uniform(0.92, 1.08) / S.robot_speed  # the robot's duration scaling this trial
        self.cup_hand = None  # constraint that keeps the cup on the person's palm
        self.cup_robot = None  # weld between the gripper and the cup after a successful grasp
        self.q_plan = None  # the last commanded arm posture: the IK's warm start
        self.rec = Recording()
        # where the cup changes hands must lie within the arm's reach inside its narrowed joint limits
        far = (self.hp, self.hp2)
        self.hp, self.hp2 = self._reachable(self.hp), self._reachable(self.hp2)
        self.rec.info["handover_moved_in_m"] = [round(float(np.linalg.norm(a - b)), 4)
                                               for a, b in zip(far, (self.hp, self.hp2))]
        self._build_plan()
        self.failure = failures.make(spec.anomaly)
        self.failure.plan(self)  # the failure, if any: its times, objects and planned onset

    # --- plans ------------------------------------------------------------------------------
    def _build_plan(self):
        rng, P, w = self.rng, self.spec.participant, self.world
        pace = self.pace
        walk = np.linalg.norm(self.stand[:2] - self.entry[:2]) / P.approach_speed
        self.t_arrive = walk
        t_start = walk + P.reaction_s + rng.uniform(-0.2, 0.2)
        self.t_extend = (t_start, t_start + P.extend_s * rng.uniform(0.9, 1.1))
        box_top = w.pose(w.box)[0] + np.array([0, 0, w.box_half[2]])
        self.home = self._fk_grasp_point(HOME)
        up = np.array([0, 0, 0.1])
        above_box = box_top + np.array([0, 0, 0.15 + GRASP_DEPTH])
        on_box = box_top + np.array([0, 0, GRASP_DEPTH + 0.004])
        d = lambda s: s * pace * rng.uniform(0.95, 1.05)  # noqa: E731
        self.moves = [
            Move("Idle", t_start, self.home, OPEN),
            Move("Move No Cup", d(1.8), self.hp + up + np.array([0, 0, GRASP_DEPTH]), OPEN),
            Move("Human Handover", d(0.9), "cup", OPEN),
            Move("Human Handover", d(0.9), "hold", CLOSED, "grasp"),
            Move("Human Handover", d(0.6), self.hp + up + np.array([0, 0, GRASP_DEPTH]), CLOSED),
            Move("Move with Cup", d(2.0), above_box, CLOSED),
            Move("Place", d(0.8), on_box, CLOSED),
            Move("Place", d(0.8), "hold", OPEN, "release"),
            Move("Place", d(0.6), above_box, OPEN),
            Move("Idle", d(rng.uniform(0.6, 1.4)), "hold", OPEN),
            Move("Robot Picking Object", d(0.8), "cup_on_box", OPEN),
            Move("Robot Picking Object", d(0.9), "hold", CLOSED, "grasp"),
            Move("Robot Picking Object", d(0.7), above_box, CLOSED),
            Move("Move with Cup", d(2.0), self.hp2 + np.array([0, 0, GRASP_DEPTH]), CLOSED),
            Move("Robot Handover", d(0.9), "hold", CLOSED),  # the person reaches the cup
            Move("Robot Handover", d(0.8), "hold", OPEN, "release"),
            Move("Robot Handover", d(0.6), self.hp2 + up + np.array([0, 0, GRASP_DEPTH]), OPEN),
            Move("Move No Cup", d(1.8), self.home, OPEN),
            Move("Idle", d(1.0), "hold", OPEN),
        ]
        assert len(self.moves) == len(PHASES)
        self.script_len = len(self.moves)  # moves that are the task's phases (an abort appends others)
        self._time_moves()

    def phase_move(self, name: str) -> Move:
        return self.moves[PHASE[name]]

    def phase_t(self, name: str) -> tuple[float, float]:
        """(start, end) of a phase in sim time."""
        return self.move_t[PHASE[name]]

    def has_phase(self, name: str) -> bool:
        return PHASE[name] < self.script_len

    def _time_moves(self):
        t, self.move_t = 0.0, []
        for m in self.moves:
            self.move_t.append((t, t + m.duration))
            t += m.duration
        self.t_end = t

    def _cup_on_box(self):
        """Where the robot reaches to pick the cup up again: where it placed it, corrected by what it
        sees within 5 cm of there (a cup that fell elsewhere is not looked for)."""
        w = self.world
        placed = self.phase_move("lower_to_box").target
        cup = w.pose(w.cup)[0] + np.array([0, 0, GRASP_DEPTH])
        if np.linalg.norm(cup[:2] - placed[:2]) < 0.05:
            return np.array([cup[0], cup[1], placed[2]])
        return np.asarray(placed, float)

    def set_onset(self, t: float):
        if self.rec.anomaly_onset_t is None:
            self.rec.anomaly_onset_t = float(t)

    # --- kinematics ---------------------------------------------------------------------------
    def _fk_grasp_point(self, q):
        r = self.world.robot
        saved = [pb.getJointState(r, j, physicsClientId=self.c)[0] for j in ARM_JOINTS]
        for j, v in enumerate(q):
            pb.resetJointState(r, j, v, physicsClientId=self.c)
        pos = self.world.pose(r, GRASP_LINK)[0]
        for j, v in enumerate(saved):
            pb.resetJointState(r, j, v, physicsClientId=self.c)
        return pos

    def _ik(self, pos):
        """The joint target that puts the grasp point at `pos`, warm-started from the last command (the plan's own
        continuation: the arm's posture lags the command, and near a stretched elbow a solution from it moves faster
        than the plan). A solution past the narrowed joint limits is solved again from the home posture, as
        `_reachable` solves it (warm-started, the solver can take the branch with the elbow stretched against its
        limit and stop short of the cup), and then clipped to them: PyBullet's null-space limits are soft, a target
        out of reach comes back past them."""
        q = np.array(self._solve_ik(pos, self.q_plan, 60))
        lo, hi = self._margin_limits()
        if not ((q >= lo).all() and (q <= hi).all()):
            q = np.array(self._solve_ik(pos, HOME, 500))
            self.rec.info["ik_from_home"] = self.rec.info.get("ik_from_home", 0) + 1
        return np.clip(q, lo, hi)

    def _solve_ik(self, pos, start, iterations: int):
        """PyBullet's inverse kinematics for the grasp point at `pos`, iterated from the arm's present posture (`start`
        None) or from the arm posture `start`: the arm is set there for the solve and put back, velocities included
        (PyBullet's `currentPositions` seeds only the first iteration: it does not converge)."""
        r, c = self.world.robot, self.c
        saved = None
        if start is not None:
            saved = [pb.getJointState(r, j, physicsClientId=c)[:2] for j in ARM_JOINTS]
            for j, v in zip(ARM_JOINTS, start):
                pb.resetJointState(r, j, float(v), physicsClientId=c)
        try:
            q = pb.calculateInverseKinematics(r, GRASP_LINK, list(pos), GRASP_ORN, list(JOINT_LOWER), list(JOINT_UPPER),
                                              JOINT_RANGES, list(HOME), maxNumIterations=iterations,
                                              residualThreshold=1e-5, physicsClientId=c)
        finally:
            for j, (v, dv) in zip(ARM_JOINTS, saved or ()):
                pb.resetJointState(r, j, v, dv, physicsClientId=c)
        return q[:7]

    def _margin_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper): the joint limits narrowed by the scene's `joint_limit_margin`."""
        m = self.spec.scene.joint_limit_margin
        return np.array(JOINT_LOWER) + m, np.array(JOINT_UPPER) - m

    def _reachable(self, hp, tol: float = 0.005):
        """`hp`, or the first point on the way from it towards the robot's base (in the horizontal plane) whose
        grasp and approach poses the arm reaches within `tol` from its home posture with every joint inside its
        limits by the scene's `joint_limit_margin`."""
        r, m = self.world.robot, self.spec.scene.joint_limit_margin
        lo, hi = self._margin_limits()
        base = self.world.pose(r)[0]
        saved = [pb.getJointState(r, j, physicsClientId=self.c)[0] for j in ARM_JOINTS]
        try:
            for s in np.linspace(1.0, 0.5, 51):
                p = np.r_[base[:2] + s * (hp[:2] - base[:2]), hp[2]]
                ok = True
                for goal in (p + np.array([0, 0, GRASP_DEPTH]), p + np.array([0, 0, 0.1 + GRASP_DEPTH])):
                    for j, v in enumerate(HOME):
                        pb.resetJointState(r, j, v, physicsClientId=self.c)
                    q = pb.calculateInverseKinematics(r, GRASP_LINK, list(goal), GRASP_ORN, list(JOINT_LOWER),
                                                      list(JOINT_UPPER), JOINT_RANGES, list(HOME), maxNumIterations=500,
                                                      residualThreshold=1e-5, physicsClientId=self.c)
                    q = np.array(q[:7])  # from home, iterated to convergence (the arm's own IK is warm-started)
                    ok = ok and bool((q >= lo).all() and (q <= hi).all()) and \
                        float(np.linalg.norm(self._fk_grasp_point(q) - goal)) < tol
                if ok:
                    return p
        finally:
            for j, v in enumerate(saved):
                pb.resetJointState(r, j, v, physicsClientId=self.c)
        raise ValueError(f"no handover point within the arm's reach between {np.round(hp, 3).tolist()} and the robot "
                         f"with joint_limit_margin {m} rad")

    # --- the person ---------------------------------------------------------------------------
    def _person_pose(self, t):
        """Base position, yaw and hand position (tremor included) of the person at time t."""
        P = self.spec.participant
        base = self.entry + min(t / self.t_arrive, 1.0) * (self.stand - self.entry)
        base, yaw = self.failure.person_base(self, t, base, self.person_yaw)
        self.person.base, self.person.yaw = base, yaw
        rest = self.person.rest_hand()
        (e0, e1) = self.t_extend
        hand_hp = self.hp - HAND_TO_CUP
        hand = rest
        if t >= e0:
            hand = rest + minjerk((t - e0) / (e1 - e0)) * (hand_hp - rest)
        g = self.grasp_done_t if self.grasp_done_t is not None else self.failed_grasp_t
        if g is not None:  # after letting go of the cup: back to rest over 1 s
            hand = hand_hp + minjerk((t - g - 0.15) / 1.0) * (rest - hand_hp)
        # reaching out again to take the cup back
        r0 = self.phase_t("carry_back")[0] + 0.6 if self.has_phase("offer") else math.inf
        r1 = self.phase_t("offer")[0] + 0.5 if self.has_phase("offer") else math.inf
        hand_hp2 = self.hp2 - HAND_TO_CUP
        if t >= r0 and self.grasp_done_t is not None and self.failure.person_takes_cup_back(self):
            hand = rest + minjerk((t - r0) / (r1 - r0)) * (hand_hp2 - rest)
            if self.taken_back_t is not None:
                hand = hand_hp2 + minjerk((t - self.taken_back_t - 0.5) / 1.2) * (rest - hand_hp2)
        hand = self.failure.person_hand(self, t, hand)
        amp = P.tremor_mm / 1000.0
        w = 2 * math.pi * P.tremor_hz * t
        hand = hand + amp * np.array([math.sin(w + self.tremor_phase[0]), math.sin(w + self.tremor_phase[1]),
                                      0.6 * math.sin(w + self.tremor_phase[2])])
        return base, yaw, hand

    def _attach_cup_to_hand(self, hand):
        w = self.world
        cup_pos, cup_orn = w.pose(w.cup)
        self.hand_offset = cup_pos - hand
        self.cup_hand = pb.createConstraint(w.cup, -1, -1, -1, pb.JOINT_FIXED, [0, 0, 0], [0, 0, 0],
                                            list(cup_pos), childFrameOrientation=list(cup_orn),
                                            physicsClientId=self.c)
        self.cup_hand_orn = cup_orn

    def _release_from_hand(self):
        if self.cup_hand is not None:
            pb.removeConstraint(self.cup_hand, physicsClientId=self.c)
            self.cup_hand = None

    # --- the robot ----------------------------------------------------------------------------
    def _grasp(self) -> bool:
        w = self.world
        ok = all(w.contacts(w.robot, w.cup, link_a=j) for j in FINGER_JOINTS)
        if ok:
            gp, go = w.pose(w.robot, GRASP_LINK)
            cp, co = w.pose(w.cup)
            inv_p, inv_o = pb.invertTransform(gp, go)
            rel_p, rel_o = pb.multiplyTransforms(inv_p, inv_o, cp, co)
            self.cup_robot = pb.createConstraint(w.robot, GRASP_LINK, w.cup, -1, pb.JOINT_FIXED, [0, 0, 0],
                                                 rel_p, [0, 0, 0], rel_o, physicsClientId=self.c)
            pb.changeConstraint(self.cup_robot, maxForce=60, physicsClientId=self.c)
        return ok

    def release_from_robot(self):
        if self.cup_robot is not None:
            pb.removeConstraint(self.cup_robot, physicsClientId=self.c)
            self.cup_robot = None

    def _abort_after_failed_grasp(self, index):
        """The robot sees its fingers closed on nothing: it lifts, goes home and waits."""
        m = self.moves
        keep = m[: index + 1]
        self.script_len = index + 1
        lift = self.hp + np.array([0, 0, 0.1 + GRASP_DEPTH])
        self.moves = keep + [Move("Human Handover", 0.6, lift, OPEN), Move("Move No Cup", 1.8, self.home, OPEN),
                             Move("Idle", 2.0, "hold", OPEN)]
        self._time_moves()

    # --- the loop -----------------------------------------------------------------------------
    def run(self, frame_sink) -> Recording:
        spec, w, c, rec = self.spec, self.world, self.c, self.rec
        self.grasp_done_t = None
        self.failed_grasp_t = None
        self.taken_back_t = None
        self._release_later = None
        self.idx = 0
        sensor_every = PHYSICS_HZ // spec.sensor_hz
        frame_every = PHYSICS_HZ // spec.fps
        offset = int(round(spec.video_offset_s * PHYSICS_HZ))
        base, yaw, hand = self._person_pose(0.0)
        self.person.place(base, yaw, hand)
        pb.resetBasePositionAndOrientation(w.cup, list(hand + HAND_TO_CUP), [0, 0, 0, 1], physicsClientId=c)
        self._attach_cup_to_hand(hand)
        idx, move_start_pos, resolved = 0, self.home.copy(), None
        self.q_target = q_target = self.q_home = self._settle()
        # the arm goes home in joint space, as a Panda's joint motion generator does: the inverse kinematics,
        # warm-started from a far reach, can follow a branch with the elbow stretched against its limit and stop
        # short of home
        move_start_q = None
        self.braked = False
        self.brake_end = None
        self.sensors_end = None
        self.dq_target = np.zeros(7)
        # the planned motion before a failure changes it, and the most it moves per IK update under the speed limits
        limited = 0
        step = spec.scene.joint_speed_limit * np.array(MAX_JOINT_SPEED) * IK_EVERY * self.dt
        self.q_plan = q_target.copy()
        k = 0
        while True:
            t = k * self.dt
            if t >= (self.brake_end if self.brake_end is not None else self.t_end):
                break
            # which move, and its target
            while idx < len(self.moves) and t >= self.move_t[idx][1]:
                self._end_move(idx, t)
                idx += 1
                resolved = None
            if idx >= len(self.moves):
                break
            m = self.moves[idx]
            a, b = self.move_t[idx]
            if resolved is None:
                move_start_pos = w.pose(w.robot, GRASP_LINK)[0] if t > 0 else self.home.copy()
                move_start_q = None
                if isinstance(m.target, str):
                    if m.target == "cup":
                        resolved = w.pose(w.cup)[0] + np.array([0, 0, GRASP_DEPTH])
                    elif m.target == "cup_on_box":
                        resolved = self._cup_on_box()
                    else:
                        resolved = self.prev_target
                else:
                    resolved = np.asarray(m.target, float)
                self.prev_target = resolved
            if not self.braked and k % IK_EVERY == 0:
                frac = minjerk((t - a) / max(b - a, 1e-6))
                if m.target is self.home:  # home in joint space, from where the move began
                    if move_start_q is None:
                        move_start_q = q_target.copy()
                    q_goal = move_start_q + frac * (self.q_home - move_start_q)
                else:
                    q_goal = self._ik(move_start_pos + frac * (resolved - move_start_pos))
                # the Panda's joint speed limits hold the command, as libfranka's limitRate does
                d = q_goal - self.q_plan
                limited += bool(np.any(np.abs(d) > step))
                self.q_plan = q_goal = self.q_plan + np.clip(d, -step, step)
                q_new = self.failure.arm_target(self, t, q_goal)
                dq_target = (q_new - q_target) / (IK_EVERY * self.dt) if k > 0 else np.zeros(7)
                self.q_target = q_target = q_new
                self.dq_target = dq_target
                forces = self.failure.motor_forces(self, t, list(MAX_TORQUE))
                pb.setJointMotorControlArray(w.robot, list(ARM_JOINTS), pb.POSITION_CONTROL,
                                             targetPositions=list(q_target), targetVelocities=list(dq_target),
                                             positionGains=[KP] * 7, velocityGains=[KV] * 7, forces=forces,
                                             physicsClientId=c)
                grip = self.failure.grip(self, idx, m.grip)
                for j in FINGER_JOINTS:  # the Franka Hand closes at up to 0.1 m/s
                    pb.setJointMotorControl2(w.robot, j, pb.POSITION_CONTROL, targetPosition=grip,
                                             force=FINGER_FORCE, maxVelocity=FINGER_SPEED, physicsClientId=c)
            # the person and the cup in their hand
            base, yaw, hand = self._person_pose(t)
            self.person.hand_pos = hand
            if self.cup_hand is not None:
                pb.changeConstraint(self.cup_hand, list(hand + self.hand_offset), self.cup_hand_orn, maxForce=HAND_FORCE,
                                    physicsClientId=c)
            self.idx = idx
            self._events(t)
            pb.stepSimulation(physicsClientId=c)
            k += 1
            t = k * self.dt
            self.failure.after_step(self, t)
            if k >= offset and k % sensor_every == 0 and (self.sensors_end is None or t <= self.sensors_end):
                self._sample_sensors(t)
            if k >= offset and (k - offset) % frame_every == 0:
                self._sample_frame(t, frame_sink, self._label(idx))
        rec.info.update(self._final_state())
        rec.info["speed_limited_updates"] = limited
        w.close()
        return rec

    def _settle(self, steps: int = 120):
        """Bring the arm to rest at the IK solution of its home pose before the recording starts,
        so the recording does not begin with the motors catching the arm."""
        w = self.world
        q0 = self._ik(self.home)
        for j, v in enumerate(q0):
            pb.resetJointState(w.robot, j, v, physicsClientId=self.c)
        pb.setJointMotorControlArray(w.robot, list(ARM_JOINTS), pb.POSITION_CONTROL, targetPositions=list(q0),
                                     positionGains=[KP] * 7, velocityGains=[KV] * 7, forces=list(MAX_TORQUE),
                                     physicsClientId=self.c)
        for _ in range(steps):
            pb.stepSimulation(physicsClientId=self.c)
        return q0

    def brake(self, t: float) -> None:
        """The safety stop: every joint's brake holds where it is; the arm's topics report the reflex for
        SENSOR_TAIL_S, then stop (the robot shut down); the video goes on for the scene's `fault_video_tail_s`."""
        pb.setJointMotorControlArray(self.world.robot, list(ARM_JOINTS), pb.VELOCITY_CONTROL,
                                     targetVelocities=[0.0] * 7, forces=[200.0] * 7, physicsClientId=self.c)
        self.braked_label = self._label(self.idx)
        self.braked = True
        self.brake_end = t + max(self.spec.scene.fault_video_tail_s, SENSOR_TAIL_S)
        self.sensors_end = t + SENSOR_TAIL_S
        self.rec.truncated = True

    def _label(self, idx):
        if self.braked:  # stopped mid-action: the frames keep the action the robot was in
            return self.braked_label
        m = self.moves[min(idx, len(self.moves) - 1)]
        if m.label in ("Move No Cup", "Move with Cup"):  # what the robot carries, not what it planned
            return "Move with Cup" if self.cup_robot is not None else "Move No Cup"
        return m.label

    def _end_move(self, idx, t):
        if self.braked:  # the arm stands still: its script's grasps and releases do not happen
            return
        m = self.moves[idx]
        if m.event == "grasp":
            ok = self._grasp()
            if ok and self.grasp_done_t is None:
                self.grasp_done_t = t
                self._release_from_hand()
            if not ok and idx <= PHASE["take_cup"]:  # the handover's grasp closed on nothing
                self.failed_grasp_t = t
                self._abort_after_failed_grasp(idx)
                self._release_later = t + 0.25
            self.rec.info.setdefault("grasps", []).append({"t": round(t, 4), "ok": bool(ok)})
        elif m.event == "release":
            if self.cup_robot is not None and (idx < PHASE["offer"] or self.cup_hand is not None):
                self.release_from_robot()

    def _events(self, t):
        w = self.world
        self.failure.step(self, t)
        if self._release_later is not None and t >= self._release_later:
            self._release_from_hand()
            self._release_later = None
        # the person takes the cup back when their hand reaches it
        if self.grasp_done_t is not None and self.cup_hand is None and self.taken_back_t is None \
                and self.failure.person_takes_cup_back(self) and t >= self.phase_t("offer")[0] + 0.5 \
                and self.cup_robot is not None:
            hand = self.person.hand_pos
            if np.linalg.norm(w.pose(w.cup)[0] - hand) < 0.12:
                self._attach_cup_to_hand(hand)
                self.taken_back_t = t
                self.rec.info["taken_back_t"] = t

    def _sample_sensors(self, t):
        w = self.world
        q, dq, tau, fq, fdq, ftau = w.arm_state()
        r = self.rec
        r.sensor_t.append(t)
        r.q.append(q)
        r.dq.append(dq)
        r.tau.append(tau)
        r.q_d.append(np.array(self.q_target, float))
        r.dq_d.append(np.zeros(7) if self.braked else np.asarray(self.dq_target, float))
        held = w.cup if self.cup_robot is not None else None
        r.wrench.append(w.external_wrench(held))
        r.ee_pose.append(w.ee_matrix())
        r.robot_mode.append(ROBOT_MODE_REFLEX if self.braked else ROBOT_MODE_MOVE)
        r.finger_q.append(fq)
        r.finger_dq.append(fdq)
        r.finger_tau.append(ftau)

    def _sample_frame(self, t, sink, action):
        w, r = self.world, self.rec
        base, yaw, hand = self._person_pose(t)
        self.person.place(base, yaw, hand)
        self.person.hand_pos = hand
        self.failure.frame(self, t)
        shake = self.rng.normal(0, 0.003, 3)
        sink(self.camera.render(self.c, shake))
        r.frame_t.append(t)
        r.actions.append(action)
        r.anomalous.append(r.anomaly_onset_t is not None and t >= r.anomaly_onset_t)
        r.graphs.append(relations(self.scene()))
        r.poses.append(np.r_[w.pose(w.cup)[0], w.pose(w.robot, GRASP_LINK)[0], base])

    def scene(self) -> Scene:
        """What the scene graph may see now: bodies, the camera, people, who holds the cup."""
        return Scene(world=self.world, camera=self.camera, person=self.person,
                     others=self.failure.others_in_scene(self), person_holds_cup=self.cup_hand is not None,
                     robot_holds_cup=self.cup_robot is not None)

    def _final_state(self):
        w = self.world
        q, dq, tau, fq, *_ = w.arm_state()
        return {"cup_final": w.pose(w.cup)[0].round(4).tolist(),
                "grasp_point_final": w.pose(w.robot, GRASP_LINK)[0].round(4).tolist(),
                "fingers_final": fq.round(5).tolist(),
                "camera": {"eye": np.round(self.camera.eye, 5).tolist(), "target": np.round(self.camera.target, 5).tolist(),
                           "fov": round(float(self.camera.fov), 4)},
                "planned_end_s": round(self.t_end, 4),
                # how far each joint went past its limit over the recording (rad; 0: inside it throughout)
                "joint_limit_excursion_rad": joint_limit_excursion(self.rec.q).round(4).tolist(),
                # each joint's fastest sampled speed as a share of the Panda's limit (above 1: a real Panda stops)
                "joint_speed_ratio": joint_speed_ratio(self.rec.sensor_t, self.rec.q).round(3).tolist()}


def joint_limit_excursion(q) -> np.ndarray:
    """Per joint, the largest distance by which the samples `q` (n, 7) pass the Panda's joint limits (0 if never)."""
    q = np.asarray(q, float).reshape(-1, 7)
    if not len(q):
        return np.zeros(7)
    return np.maximum(np.maximum(q - np.array(JOINT_UPPER), np.array(JOINT_LOWER) - q).max(0), 0.0)


def joint_speed_ratio(t, q) -> np.ndarray:
    """Per joint, the fastest speed between consecutive samples `q` (n, 7) at times `t`, as a share of the Panda's
    joint velocity limit (0 with fewer than two samples)."""
    t, q = np.asarray(t, float), np.asarray(q, float).reshape(-1, 7)
    if len(q) < 2:
        return np.zeros(7)
    return (np.abs(np.diff(q, axis=0)) / np.diff(t)[:, None]).max(0) / np.array(MAX_JOINT_SPEED)


def simulate(spec: EpisodeSpec, frame_sink) -> Recording:
    """Run one episode; `frame_sink(rgb)` receives each video frame as it is rendered."""
    return Episode(spec).run(frame_sink)
