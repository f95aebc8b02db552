"""The PyBullet scene of the handover task: table, Franka Panda, cup, box, clutter, people, camera.

Pure scene code: bodies, their poses and the renderer. The episode script lives in `episode.py`.
Coordinates: metres, z up, the robot's base on the table's near edge at (0, 0, TABLE_TOP).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pybullet as pb
import pybullet_data

TABLE_TOP = 0.625  # table/table.urdf: top surface height
ARM_JOINTS = tuple(range(7))
FINGER_JOINTS = (9, 10)
GRASP_LINK = 11  # panda_grasptarget: the point between the fingertips
MAX_TORQUE = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)  # Panda's joint torque limits, Nm
MAX_JOINT_SPEED = (2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61)  # Panda's joint velocity limits, rad/s
FINGER_FORCE = 20.0
FINGER_SPEED = 0.05  # m/s per finger
HOME = (0.0, -0.45, 0.0, -2.1, 0.0, 1.65, -0.785)
JOINT_LOWER = (-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973)
JOINT_UPPER = (2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973)
GRASP_YAW = math.pi / 2  # fingers close across the cup's body, away from its handle
CUP_SCALE = 0.65  # objects/mug.urdf scaled to a 6 cm cup the Panda's 8 cm stroke can hold
CUP_MASS = 0.3
CUP_HEIGHT = 0.106 * CUP_SCALE


def _rgba(rgb, a=1.0):
    return [float(rgb[0]), float(rgb[1]), float(rgb[2]), a]


class Person:
    """A person built from primitives: legs, torso, head, a hanging left arm and a right arm whose
    hand is placed by the script. Visual only — the hand acts on the cup through a constraint."""

    def __init__(self, client: int, shirt, skin, height: float):
        self.c = client
        self.height = height
        s = height / 1.75
        self.s = s
        vis = lambda shape, **kw: pb.createVisualShape(shape, physicsClientId=client, **kw)  # noqa: E731
        body = lambda v: pb.createMultiBody(0, -1, v, [0, 0, -10], physicsClientId=client)  # noqa: E731
        self.legs = body(vis(pb.GEOM_BOX, halfExtents=[0.09 * s, 0.15 * s, 0.42 * s], rgbaColor=_rgba((0.15, 0.17, 0.25))))
        self.torso = body(vis(pb.GEOM_BOX, halfExtents=[0.11 * s, 0.2 * s, 0.29 * s], rgbaColor=_rgba(shirt)))
        self.head = body(vis(pb.GEOM_SPHERE, radius=0.1 * s, rgbaColor=_rgba(skin)))
        self.left_arm = body(vis(pb.GEOM_CAPSULE, radius=0.04 * s, length=0.5 * s, rgbaColor=_rgba(shirt)))
        self.upper_arm = body(vis(pb.GEOM_CAPSULE, radius=0.045 * s, length=0.28 * s, rgbaColor=_rgba(shirt)))
        self.forearm = body(vis(pb.GEOM_CAPSULE, radius=0.04 * s, length=0.25 * s, rgbaColor=_rgba(skin)))
        self.hand = body(vis(pb.GEOM_SPHERE, radius=0.045 * s, rgbaColor=_rgba(skin)))
        self.upper_len, self.fore_len = 0.32 * s, 0.3 * s
        self.base = np.array([0.0, 0.0, -10.0])
        self.yaw = 0.0
        self.visible = True

    def frame(self):
        """Unit vectors (forward, left) of the person's body."""
        f = np.array([math.cos(self.yaw), math.sin(self.yaw), 0.0])
        return f, np.array([-f[1], f[0], 0.0])

    def shoulder(self) -> np.ndarray:
        f, left = self.frame()
        return self.base + np.array([0, 0, 1.42 * self.s]) - 0.22 * self.s * left

    def rest_hand(self) -> np.ndarray:
        f, left = self.frame()
        return self.shoulder() + 0.18 * f + np.array([0, 0, -0.42 * self.s])

    def place(self, base, yaw: float, hand) -> None:
        """Pose every part: feet at `base`, facing `yaw`, right hand at `hand`."""
        self.base, self.yaw = np.asarray(base, float), float(yaw)
        if not self.visible:
            self.base = np.array([0.0, 0.0, -10.0])
        f, left = self.frame()
        q = pb.getQuaternionFromEuler([0, 0, self.yaw])
        z = lambda h: self.base + np.array([0, 0, h * self.s])  # noqa: E731
        c = self.c
        pb.resetBasePositionAndOrientation(self.legs, z(0.42), q, physicsClientId=c)
        pb.resetBasePositionAndOrientation(self.torso, z(1.12), q, physicsClientId=c)
        pb.resetBasePositionAndOrientation(self.head, z(1.55), q, physicsClientId=c)
        pb.resetBasePositionAndOrientation(self.left_arm, z(1.15) + 0.25 * self.s * left, q, physicsClientId=c)
        sh = self.shoulder()
        hand = np.asarray(hand, float) if self.visible else sh + np.array([0, 0, -0.5])
        elbow = self._elbow(sh, hand)
        self._segment(self.upper_arm, sh, elbow)
        self._segment(self.forearm, elbow, hand)
        pb.resetBasePositionAndOrientation(self.hand, hand, q, physicsClientId=c)

    def place_at_rest(self, base, yaw: float) -> None:
        self.base, self.yaw = np.asarray(base, float), float(yaw)
        self.place(base, yaw, self.rest_hand())

    def _elbow(self, sh, hand):
        d = hand - sh
        dist = min(np.linalg.norm(d), self.upper_len + self.fore_len - 1e-3)
        u = d / max(np.linalg.norm(d), 1e-6)
        a = (self.upper_len**2 - self.fore_len**2 + dist**2) / (2 * dist)
        h = math.sqrt(max(self.upper_len**2 - a**2, 0.0))
        down = np.array([0, 0, -1.0]) - u * u[2]  # elbow bends down and outward
        _, left = self.frame()
        bend = down - 0.5 * left
        bend -= u * np.dot(bend, u)
        bend /= max(np.linalg.norm(bend), 1e-6)
        return sh + a * u + h * bend

    def _segment(self, body, a, b):
        mid, d = (a + b) / 2, b - a
        d = d / max(np.linalg.norm(d), 1e-6)
        axis = np.cross([0, 0, 1.0], d)
        ang = math.acos(float(np.clip(d[2], -1, 1)))
        q = pb.getQuaternionFromAxisAngle(axis if np.linalg.norm(axis) > 1e-6 else [1, 0, 0], ang)
        pb.resetBasePositionAndOrientation(body, mid, q, physicsClientId=self.c)


@dataclass
class Camera:
    eye: np.ndarray
    target: np.ndarray
    fov: float
    width: int
    height: int
    light_direction: tuple
    light_color: tuple
    ambient: float
    diffuse: float

    @classmethod
    def drawn(cls, rng, scene, width: int, height: int) -> "Camera":
        """The episode's camera and light: the scene's, jittered per trial by `rng` (the scene's own light and
        material values win over the draws, which are made all the same, so a trial's other draws stay put)."""
        j = scene.camera_jitter
        eye = np.array(scene.camera_eye, float) + j * rng.normal(0, 0.03, 3)
        target = np.array(scene.camera_target, float) + j * rng.normal(0, 0.02, 3)
        fov = scene.fov + j * rng.uniform(-2, 2)
        light = (rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(1.5, 2.5))
        color = tuple(np.clip(1 - rng.uniform(0, 0.15, 3), 0, 1))
        ambient, diffuse = rng.uniform(0.5, 0.7), rng.uniform(0.4, 0.6)
        return cls(eye=eye, target=target, fov=fov, width=width, height=height,
                   light_direction=tuple(scene.light_direction or light), light_color=tuple(scene.light_color or color),
                   ambient=ambient if scene.ambient is None else scene.ambient,
                   diffuse=diffuse if scene.diffuse is None else scene.diffuse)

    def matrices(self, shake=np.zeros(3)):
        view = pb.computeViewMatrix(list(self.eye + shake), list(self.target), [0, 0, 1])
        proj = pb.computeProjectionMatrixFOV(self.fov, self.width / self.height, 0.1, 10.0)
        return view, proj

    def in_view(self, point, margin: float = 0.0) -> bool:
        """Whether a world point projects inside the image (shrunk by `margin`, in NDC units)."""
        view, proj = self.matrices()
        V = np.asarray(view).reshape(4, 4).T  # PyBullet's matrices are column-major
        P = np.asarray(proj).reshape(4, 4).T
        clip = P @ V @ np.r_[np.asarray(point, float), 1.0]
        if clip[3] <= 0:
            return False
        ndc = clip[:2] / clip[3]
        return bool(np.all(np.abs(ndc) <= 1.0 - margin))

    def distance(self, point) -> float:
        return float(np.linalg.norm(np.asarray(point, float) - self.eye))

    def render(self, client: int, shake: np.ndarray) -> np.ndarray:
        view, proj = self.matrices(shake)
        _, _, rgba, _, _ = pb.getCameraImage(
            self.width, self.height, view, proj, renderer=pb.ER_TINY_RENDERER, shadow=0,
            lightDirection=list(self.light_direction), lightColor=list(self.light_color),
            lightAmbientCoeff=self.ambient, lightDiffuseCoeff=self.diffuse, lightSpecularCoeff=0.1,
            physicsClientId=client,
        )
        return np.asarray(rgba, dtype=np.uint8).reshape(self.height, self.width, 4)[:, :, :3]


class World:
    """Bodies of one episode in one DIRECT PyBullet client."""

    def __init__(self, box_pos, clutter_pos, timestep: float):
        c = self.c = pb.connect(pb.DIRECT)
        pb.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=c)
        pb.setGravity(0, 0, -9.81, physicsClientId=c)
        pb.setTimeStep(timestep, physicsClientId=c)
        self.plane = pb.loadURDF("plane.urdf", physicsClientId=c)
        self.table = pb.loadURDF("table/table.urdf", [0.5, 0, 0], useFixedBase=True, physicsClientId=c)
        self.robot = pb.loadURDF("franka_panda/panda.urdf", [0, 0, TABLE_TOP], useFixedBase=True, physicsClientId=c)
        for j, q in enumerate(HOME):
            pb.resetJointState(self.robot, j, q, physicsClientId=c)
        for j in FINGER_JOINTS:
            pb.resetJointState(self.robot, j, 0.04, physicsClientId=c)
            pb.changeDynamics(self.robot, j, lateralFriction=1.5, physicsClientId=c)
        self.cup = pb.loadURDF("objects/mug.urdf", [0.6, -0.4, TABLE_TOP + 0.3], globalScaling=CUP_SCALE, physicsClientId=c)
        pb.changeDynamics(self.cup, -1, mass=CUP_MASS, lateralFriction=1.0, physicsClientId=c)
        self.box_half = np.array([0.07, 0.07, 0.05])
        self.box = self._box(box_pos, self.box_half, (0.55, 0.35, 0.2), mass=0.0)
        # a lamp clamped to the table: clutter in normal runs, the obstacle in collision runs
        self.clutter_half = np.array([0.025, 0.025, 0.21])
        self.clutter = self._lamp(clutter_pos, self.clutter_half)

    def _box(self, pos, half, rgb, mass):
        c = self.c
        col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=list(half), physicsClientId=c)
        vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=list(half), rgbaColor=_rgba(rgb), physicsClientId=c)
        body = pb.createMultiBody(mass, col, vis, [pos[0], pos[1], TABLE_TOP + half[2]], physicsClientId=c)
        pb.changeDynamics(body, -1, lateralFriction=0.8, physicsClientId=c)
        return body

    def _lamp(self, pos, half):
        c = self.c
        r, h = float(half[0]), float(2 * half[2])
        col = pb.createCollisionShape(pb.GEOM_CYLINDER, radius=r, height=h, physicsClientId=c)
        vis = pb.createVisualShape(pb.GEOM_CYLINDER, radius=r, length=h, rgbaColor=_rgba((0.25, 0.25, 0.28)), physicsClientId=c)
        shade = pb.createVisualShape(pb.GEOM_CYLINDER, radius=0.07, length=0.08, rgbaColor=_rgba((0.95, 0.9, 0.6)),
                                     physicsClientId=c)
        body = pb.createMultiBody(0.0, col, vis, [pos[0], pos[1], TABLE_TOP + half[2]], linkMasses=[0.0],
                                  linkCollisionShapeIndices=[-1], linkVisualShapeIndices=[shade],
                                  linkPositions=[[0, 0, h / 2]], linkOrientations=[[0, 0, 0, 1]],
                                  linkInertialFramePositions=[[0, 0, 0]], linkInertialFrameOrientations=[[0, 0, 0, 1]],
                                  linkParentIndices=[0], linkJointTypes=[pb.JOINT_FIXED], linkJointAxis=[[0, 0, 1]],
                                  physicsClientId=c)
        pb.changeDynamics(body, -1, lateralFriction=0.6, physicsClientId=c)
        return body

    def add_clutter(self, n: int, rng: np.random.Generator, avoid=()) -> list:
        """n static cubes of random size and colour on the table's far side, clear of `avoid` (x, y) points."""
        bodies = []
        for _ in range(n):
            for _ in range(50):
                xy = np.array([rng.uniform(0.72, 1.05), rng.uniform(-0.45, 0.5)])
                if all(np.linalg.norm(xy - np.asarray(a)[:2]) > 0.12 for a in avoid):
                    break
            half = rng.uniform(0.02, 0.05, 3)
            bodies.append(self._box(xy, half, tuple(rng.uniform(0.1, 0.9, 3)), mass=0.0))
            avoid = [*avoid, xy]
        self.extra_clutter = bodies
        return bodies

    def ee_matrix(self) -> np.ndarray:
        """The grasp frame's pose as franka's O_T_EE: a 4x4 homogeneous matrix, column-major (16)."""
        pos, orn = self.pose(self.robot, GRASP_LINK)
        T = np.eye(4)
        T[:3, :3] = np.asarray(pb.getMatrixFromQuaternion(orn)).reshape(3, 3)
        T[:3, 3] = pos
        return T.reshape(-1, order="F")

    def external_load(self, held, q) -> tuple[np.ndarray, np.ndarray]:
        """What the world exerts on the arm, from one look at its contacts: each contact's normal force on a link,
        and the weight of a body it holds at that body's centre of mass (contacts with it left out: the grip's
        squeeze cancels). (wrench, joint torques): force (N) and moment (Nm, about the grasp point) in the base
        frame, what franka's O_F_ext_hat_K estimates; and the torques (Nm) those forces put on the 7 arm joints,
        J^T f through the Jacobian of the link and point each acts on (a force on a link moves only the joints
        before it), what `tau_ext_hat_filtered` estimates before the estimate's own error and filter
        (sim/franka.py). `q`: the positions of the movable joints, arm then fingers (the Jacobian's input)."""
        forces = [(cp[3], np.asarray(cp[5]), cp[9] * np.asarray(cp[7]))  # normal force on the arm's link cp[3]
                  for cp in pb.getContactPoints(bodyA=self.robot, physicsClientId=self.c)
                  if cp[2] != self.robot and cp[2] != held]
        if held is not None:
            mass = pb.getDynamicsInfo(held, -1, physicsClientId=self.c)[0]
            forces.append((GRASP_LINK, self.pose(held)[0], np.array([0.0, 0.0, -9.81 * mass])))
        ee = self.pose(self.robot, GRASP_LINK)[0]
        f, m, tau = np.zeros(3), np.zeros(3), np.zeros(len(ARM_JOINTS))
        q, zero = [float(v) for v in q], [0.0] * len(q)
        for link, point, force in forces:
            f += force
            m += np.cross(point - ee, force)
            if link < 0:  # the base: no joint before it
                continue
            com, orn = pb.getLinkState(self.robot, link, computeForwardKinematics=True, physicsClientId=self.c)[:2]
            R = np.asarray(pb.getMatrixFromQuaternion(orn)).reshape(3, 3)
            jv, _ = pb.calculateJacobian(self.robot, link, (R.T @ (point - np.asarray(com))).tolist(), q, zero, zero,
                                         physicsClientId=self.c)
            tau += np.asarray(jv)[:, :len(ARM_JOINTS)].T @ force
        return np.r_[f, m], tau

    def close(self):
        pb.disconnect(self.c)

    # --- state read-out -------------------------------------------------------------------
    def pose(self, body, link=-1):
        if link < 0:
            pos, orn = pb.getBasePositionAndOrientation(body, physicsClientId=self.c)
        else:
            pos, orn = pb.getLinkState(body, link, computeForwardKinematics=True, physicsClientId=self.c)[4:6]
        return np.array(pos), np.array(orn)

    def arm_state(self):
        """(positions, velocities, measured torques) of the 7 arm joints, and the 2 finger positions."""
        st = pb.getJointStates(self.robot, list(ARM_JOINTS), physicsClientId=self.c)
        fg = pb.getJointStates(self.robot, list(FINGER_JOINTS), physicsClientId=self.c)
        q = np.array([s[0] for s in st])
        dq = np.array([s[1] for s in st])
        tau = np.array([s[3] for s in st])  # the motor torque PyBullet applied this step
        return q, dq, tau, np.array([s[0] for s in fg]), np.array([s[1] for s in fg]), np.array([s[3] for s in fg])

    def settle_arm(self, q0, kp: float, kv: float, steps: int = 120):
        """The arm put at `q0` and held there by its position motors for `steps` physics steps, so that a recording
        does not begin with the motors catching the arm; returns `q0`."""
        for j, v in enumerate(q0):
            pb.resetJointState(self.robot, j, v, physicsClientId=self.c)
        pb.setJointMotorControlArray(self.robot, list(ARM_JOINTS), pb.POSITION_CONTROL, targetPositions=list(q0),
                                     positionGains=[kp] * 7, velocityGains=[kv] * 7, forces=list(MAX_TORQUE),
                                     physicsClientId=self.c)
        for _ in range(steps):
            pb.stepSimulation(physicsClientId=self.c)
        return q0

    def weld_cup_to_gripper(self):
        """The weld that holds the cup in the gripper where it is now, if both fingers touch it (else None)."""
        if not all(self.contacts(self.robot, self.cup, link_a=j) for j in FINGER_JOINTS):
            return None
        gp, go = self.pose(self.robot, GRASP_LINK)
        cp, co = self.pose(self.cup)
        inv_p, inv_o = pb.invertTransform(gp, go)
        rel_p, rel_o = pb.multiplyTransforms(inv_p, inv_o, cp, co)
        weld = pb.createConstraint(self.robot, GRASP_LINK, self.cup, -1, pb.JOINT_FIXED, [0, 0, 0], rel_p, [0, 0, 0],
                                   rel_o, physicsClientId=self.c)
        pb.changeConstraint(weld, maxForce=60, physicsClientId=self.c)
        return weld

    def hold_cup_in_hand(self, hand):
        """(constraint, offset from the hand, orientation): the cup kept where it is relative to a person's hand."""
        cup_pos, cup_orn = self.pose(self.cup)
        held = pb.createConstraint(self.cup, -1, -1, -1, pb.JOINT_FIXED, [0, 0, 0], [0, 0, 0], list(cup_pos),
                                   childFrameOrientation=list(cup_orn), physicsClientId=self.c)
        return held, cup_pos - hand, cup_orn

    def remove(self, constraint) -> None:
        pb.removeConstraint(constraint, physicsClientId=self.c)

    def contacts(self, a, b, link_a=None) -> bool:
        kw = {} if link_a is None else {"linkIndexA": link_a}
        return len(pb.getContactPoints(a, b, physicsClientId=self.c, **kw)) > 0
