"""One handover episode: the robot's and the person's scripts (the task's named phases, sim/plan.py), the failure
hooked into them (sim/failures.py, one class per kind, seeing the episode through `failures.EpisodeView`), the
control loop (move on through the script, command the arm, step the world) and the recorder that samples video
frames (15 FPS), joint states (30 Hz) and a snapshot of the scene for the scene graph (sim/recording.py).

The person hands the cup to the robot; the robot places it on the box, picks it up again and hands it
back. Every quantity that ends in a file comes from the physics: torques are the motor torques
PyBullet applies, finger positions are joint positions, contacts decide whether a grasp holds.
"""
from __future__ import annotations

import math

import numpy as np
import pybullet as pb

from . import failures
from .franka import ROBOT_MODE_MOVE, ROBOT_MODE_REFLEX
from .kinematics import Kinematics
from .motion import GRASP_DEPTH, minjerk
from .plan import HAND_TO_CUP, PersonScript, abort_after_failed_grasp, cup_on_box, move_times, script
from .recording import Recording, final_state
from .scene_graph import Scene, relations
from .spec import PHASE, EpisodeSpec, Move
from .world import (ARM_JOINTS, FINGER_FORCE, FINGER_SPEED, FINGER_JOINTS, GRASP_LINK, HOME, MAX_JOINT_SPEED,
                    MAX_TORQUE, TABLE_TOP, Camera, Person, World)

PHYSICS_HZ = 240
IK_EVERY = 4  # steps between IK solutions (60 Hz)

KP = 0.03  # position gain of the joint motors: soft enough for Panda-like torques
KV = 1.0
HAND_FORCE = 5.0  # N: a person holds the cup compliantly
SENSOR_TAIL_S = 0.1  # after a safety stop the arm's topics go on this long (robot_mode REFLEX), then stop;
# the video goes on for the scene's `fault_video_tail_s`


class Episode:
    def __init__(self, spec: EpisodeSpec):
        self.spec = spec
        self.rng = np.random.default_rng(spec.seed)
        rng, participant, scene = self.rng, spec.participant, spec.scene
        self.dt = 1.0 / PHYSICS_HZ
        box = np.array(scene.box_xy, float) + rng.uniform(-0.03, 0.03, 2)
        clutter = np.array([rng.uniform(0.78, 0.95), rng.uniform(0.05, 0.4)])
        if scene.lamp_xy is not None:
            clutter = np.array(scene.lamp_xy, float)
        self.world = World(box, clutter, self.dt)
        self.c = self.world.c
        if scene.clutter:  # extra objects on the table's far side, from their own stream (the trial's draws stay the same)
            self.world.add_clutter(scene.clutter, np.random.default_rng([spec.seed, 7]), avoid=[box, clutter])
        # the person and where the cup changes hands
        self.stand = np.array([participant.stand[0], participant.stand[1], 0.0]) + np.r_[rng.normal(0, 0.03, 2), 0]
        self.entry = self.stand + np.array([rng.uniform(0.4, 0.7), -1.1, 0.0])
        nominal = np.array([0.5, -0.42, TABLE_TOP + 0.3])
        self.take_point = nominal + np.array(participant.handover) + rng.normal(0, 0.015, 3)
        self.give_point = self.take_point + rng.normal(0, 0.02, 3)
        self.person = Person(self.c, scene.shirt or participant.shirt, scene.skin or participant.skin,
                             participant.height * scene.person_height_scale)
        tremor_phase = rng.uniform(0, 2 * math.pi, 3)
        self.camera = Camera.drawn(rng, scene, spec.width, spec.height)  # fixed per episode, a little shake per frame
        self.pace = rng.uniform(0.92, 1.08) / scene.robot_speed  # the robot's duration scaling this trial
        self.cup_hand = None  # constraint that keeps the cup on the person's palm
        self.cup_robot = None  # weld between the gripper and the cup after a successful grasp
        self.q_plan = None  # the last commanded arm posture: the IK's warm start
        self.rec = Recording()
        self.arm = Kinematics(self.world, scene.joint_limit_margin)
        # where the cup changes hands must lie within the arm's reach inside its narrowed joint limits
        far = (self.take_point, self.give_point)
        self.take_point, self.give_point = self.arm.reachable(self.take_point), self.arm.reachable(self.give_point)
        self.rec.info["handover_moved_in_m"] = [round(float(np.linalg.norm(a - b)), 4)
                                               for a, b in zip(far, (self.take_point, self.give_point))]
        w = self.world
        self.home = self.arm.grasp_point(HOME)
        plan = script(rng, participant, self.pace, w.pose(w.box)[0] + np.array([0, 0, w.box_half[2]]), self.stand,
                      self.entry, self.take_point, self.give_point, self.home)
        self.moves = plan.moves
        self.person_script = PersonScript(participant, self.entry, self.stand, self.take_point, self.give_point,
                                          plan.t_arrive, plan.t_extend, tremor_phase)
        self.script_len = len(self.moves)  # moves that are the task's phases (an abort appends others)
        self.move_t, self.t_end = move_times(self.moves)
        self.failure, self.view = failures.make(spec.anomaly), failures.EpisodeView(self)
        self.failure.plan(self.view)  # the failure, if any: its times, objects and planned onset

    # --- plans ------------------------------------------------------------------------------
    def phase_move(self, name: str) -> Move:
        return self.moves[PHASE[name]]

    def phase_t(self, name: str) -> tuple[float, float]:
        """(start, end) of a phase in sim time."""
        return self.move_t[PHASE[name]]

    def has_phase(self, name: str) -> bool:
        return PHASE[name] < self.script_len

    def set_onset(self, t: float):
        if self.rec.anomaly_onset_t is None:
            self.rec.anomaly_onset_t = float(t)

    def _ik(self, pos):
        """The arm's joint target for the grasp point at `pos` (`Kinematics.ik`, warm-started from the last command)."""
        q, from_home = self.arm.ik(pos, self.q_plan)
        if from_home:
            self.rec.info["ik_from_home"] = self.rec.info.get("ik_from_home", 0) + 1
        return q

    # --- the person ---------------------------------------------------------------------------
    def _person_pose(self, t):
        """Base position, yaw and hand position (tremor included) of the person at time t (`plan.PersonScript`)."""
        reach = (self.phase_t("carry_back")[0] + 0.6, self.phase_t("offer")[0] + 0.5) if self.has_phase("offer") else None
        return self.person_script.pose(t, self.person, self.failure, self.view, self.grasp_done_t, self.failed_grasp_t,
                                       self.taken_back_t, reach)

    def _attach_cup_to_hand(self, hand):
        self.cup_hand, self.hand_offset, self.cup_hand_orn = self.world.hold_cup_in_hand(hand)

    def _release_from_hand(self):
        if self.cup_hand is not None:
            self.world.remove(self.cup_hand)
            self.cup_hand = None

    # --- the robot ----------------------------------------------------------------------------
    def _grasp(self) -> bool:
        """Whether the fingers closed on the cup; if so, it is welded to the gripper."""
        weld = self.world.weld_cup_to_gripper()
        if weld is not None:
            self.cup_robot = weld
        return weld is not None

    def release_from_robot(self):
        if self.cup_robot is not None:
            self.world.remove(self.cup_robot)
            self.cup_robot = None

    # --- the loop -----------------------------------------------------------------------------
    def run(self, frame_sink) -> Recording:
        """The episode from the person's walk in to the robot's rest (or the end of the safety stop's video tail): each
        physics step moves on through the script, commands the arm (every IK_EVERY steps), moves the person, steps
        the world and records what the sensors and the camera see; `frame_sink(rgb)` receives each video frame."""
        self._start()
        k = 0
        while k * self.dt < (self.brake_end if self.brake_end is not None else self.t_end) and self._advance(k * self.dt):
            if not self.braked and k % IK_EVERY == 0:
                self._command(k)
            self._step(k)
            k += 1
            self._record(k, frame_sink)
        self.rec.info.update(final_state(self.world, self.camera, self.rec, self.t_end))
        self.rec.info["speed_limited_updates"] = self.limited
        self.world.close()
        return self.rec

    def _start(self):
        """The person at the entry with the cup on their palm, the arm settled at home, the controller at rest."""
        w, c = self.world, self.c
        self.grasp_done_t = None
        self.failed_grasp_t = None
        self.taken_back_t = None
        self._release_later = None
        self.idx = 0
        base, yaw, hand = self._person_pose(0.0)
        self.person.place(base, yaw, hand)
        pb.resetBasePositionAndOrientation(w.cup, list(hand + HAND_TO_CUP), [0, 0, 0, 1], physicsClientId=c)
        self._attach_cup_to_hand(hand)
        self.cursor, self.move_start_pos, self.resolved = 0, self.home.copy(), None  # the script's move, its target
        self.q_target = self.q_home = self.world.settle_arm(self._ik(self.home), KP, KV)
        # the arm goes home in joint space, as a Panda's joint motion generator does: the inverse kinematics,
        # warm-started from a far reach, can follow a branch with the elbow stretched against its limit and stop
        # short of home
        self.move_start_q = None
        self.braked = False
        self.brake_end = None
        self.sensors_end = None
        self.dq_target = np.zeros(7)
        # the planned motion before a failure changes it, and the most it moves per IK update under the speed limits
        self.limited = 0
        self.speed_step = self.spec.scene.joint_speed_limit * np.array(MAX_JOINT_SPEED) * IK_EVERY * self.dt
        # the recorder's clocks, in physics steps: the video's first frame, the sensors' and the camera's periods
        self.first_step = int(round(self.spec.video_offset_s * PHYSICS_HZ))
        self.sensor_every, self.frame_every = PHYSICS_HZ // self.spec.sensor_hz, PHYSICS_HZ // self.spec.fps
        self.q_plan = self.q_target.copy()

    def _advance(self, t) -> bool:
        """The script's move at `t` (ending those past it: grasps, releases) and its target, resolved when the move
        starts; False past the last move."""
        w = self.world
        while self.cursor < len(self.moves) and t >= self.move_t[self.cursor][1]:
            self._end_move(self.cursor, t)
            self.cursor += 1
            self.resolved = None
        if self.cursor >= len(self.moves):
            return False
        m = self.moves[self.cursor]
        if self.resolved is None:
            self.move_start_pos = w.pose(w.robot, GRASP_LINK)[0] if t > 0 else self.home.copy()
            self.move_start_q = None
            if isinstance(m.target, str):
                if m.target == "cup":
                    self.resolved = w.pose(w.cup)[0] + np.array([0, 0, GRASP_DEPTH])
                elif m.target == "cup_on_box":
                    self.resolved = cup_on_box(w, self.phase_move("lower_to_box").target)
                else:
                    self.resolved = self.prev_target
            else:
                self.resolved = np.asarray(m.target, float)
            self.prev_target = self.resolved
        return True

    def _command(self, k):
        """The arm's joint targets along the move (home in joint space, from where the move began), held to the
        Panda's joint speed limits as libfranka's limitRate holds them, changed by the failure; the fingers' target."""
        w, t, m = self.world, k * self.dt, self.moves[self.cursor]
        a, b = self.move_t[self.cursor]
        frac = minjerk((t - a) / max(b - a, 1e-6))
        if m.target is self.home:
            if self.move_start_q is None:
                self.move_start_q = self.q_target.copy()
            q_goal = self.move_start_q + frac * (self.q_home - self.move_start_q)
        else:
            q_goal = self._ik(self.move_start_pos + frac * (self.resolved - self.move_start_pos))
        d = q_goal - self.q_plan
        self.limited += bool(np.any(np.abs(d) > self.speed_step))
        self.q_plan = q_goal = self.q_plan + np.clip(d, -self.speed_step, self.speed_step)
        q_new = self.failure.arm_target(self.view, t, q_goal)
        self.dq_target = (q_new - self.q_target) / (IK_EVERY * self.dt) if k > 0 else np.zeros(7)
        self.q_target = q_new
        forces = self.failure.motor_forces(self.view, t, list(MAX_TORQUE))
        pb.setJointMotorControlArray(w.robot, list(ARM_JOINTS), pb.POSITION_CONTROL,
                                     targetPositions=list(self.q_target), targetVelocities=list(self.dq_target),
                                     positionGains=[KP] * 7, velocityGains=[KV] * 7, forces=forces, physicsClientId=self.c)
        grip = self.failure.grip(self.view, self.cursor, m.grip)
        for j in FINGER_JOINTS:  # the Franka Hand closes at up to 0.1 m/s
            pb.setJointMotorControl2(w.robot, j, pb.POSITION_CONTROL, targetPosition=grip,
                                     force=FINGER_FORCE, maxVelocity=FINGER_SPEED, physicsClientId=self.c)

    def _step(self, k):
        """The person and the cup in their hand, the script's events, one physics step, and what the failure makes
        of it (contacts, safety stops)."""
        base, yaw, hand = self._person_pose(k * self.dt)
        self.person.hand_pos = hand
        if self.cup_hand is not None:
            pb.changeConstraint(self.cup_hand, list(hand + self.hand_offset), self.cup_hand_orn, maxForce=HAND_FORCE,
                                physicsClientId=self.c)
        self.idx = self.cursor
        self._events(k * self.dt)
        pb.stepSimulation(physicsClientId=self.c)
        self.failure.after_step(self.view, (k + 1) * self.dt)

    def _record(self, k, frame_sink):
        """After physics step k: the joint states at the sensors' rate (until the safety stop's tail ends them) and a
        video frame at the camera's, both from the video's first frame on."""
        t, first = k * self.dt, self.first_step
        if k >= first and k % self.sensor_every == 0 and (self.sensors_end is None or t <= self.sensors_end):
            self._sample_sensors(t)
        if k >= first and (k - first) % self.frame_every == 0:
            self._sample_frame(t, frame_sink, self._label(self.cursor))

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
                aborted = abort_after_failed_grasp(self.moves, idx, self.take_point, self.home)
                self.moves, self.script_len = aborted, idx + 1
                self.move_t, self.t_end = move_times(self.moves)
                self._release_later = t + 0.25
            self.rec.info.setdefault("grasps", []).append({"t": round(t, 4), "ok": bool(ok)})
        elif m.event == "release":
            if self.cup_robot is not None and (idx < PHASE["offer"] or self.cup_hand is not None):
                self.release_from_robot()

    def _events(self, t):
        w = self.world
        self.failure.step(self.view, t)
        if self._release_later is not None and t >= self._release_later:
            self._release_from_hand()
            self._release_later = None
        # the person takes the cup back when their hand reaches it
        if self.grasp_done_t is not None and self.cup_hand is None and self.taken_back_t is None \
                and self.failure.person_takes_cup_back(self.view) and t >= self.phase_t("offer")[0] + 0.5 \
                and self.cup_robot is not None:
            hand = self.person.hand_pos
            if np.linalg.norm(w.pose(w.cup)[0] - hand) < 0.12:
                self._attach_cup_to_hand(hand)
                self.taken_back_t = t
                self.rec.info["taken_back_t"] = t

    def _sample_sensors(self, t):
        self.rec.add_joint_state(t, self.world, self.q_target, np.zeros(7) if self.braked else self.dq_target,
                                 self.world.cup if self.cup_robot is not None else None,
                                 ROBOT_MODE_REFLEX if self.braked else ROBOT_MODE_MOVE)

    def _sample_frame(self, t, sink, action):
        w, r = self.world, self.rec
        base, yaw, hand = self._person_pose(t)
        self.person.place(base, yaw, hand)
        self.person.hand_pos = hand
        self.failure.frame(self.view, t)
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
                     others=self.failure.others_in_scene(self.view), person_holds_cup=self.cup_hand is not None,
                     robot_holds_cup=self.cup_robot is not None)


def simulate(spec: EpisodeSpec, frame_sink) -> Recording:
    """Run one episode; `frame_sink(rgb)` receives each video frame as it is rendered."""
    return Episode(spec).run(frame_sink)
