"""The arm's kinematics in the physics world: where the grasp point is for a posture, the posture that puts it at a
point (PyBullet's inverse kinematics, solved as a Panda's controller would be commanded), the joint limits narrowed
by the scene's margin, and whether a handover point is within reach."""
from __future__ import annotations

import math

import numpy as np
import pybullet as pb

from .motion import GRASP_DEPTH
from .world import ARM_JOINTS, GRASP_LINK, GRASP_YAW, HOME, JOINT_LOWER, JOINT_UPPER

GRASP_ORN = pb.getQuaternionFromEuler([math.pi, 0, GRASP_YAW])  # fingers down, closing across the cup
JOINT_RANGES = [u - l for u, l in zip(JOINT_UPPER, JOINT_LOWER)]


class Kinematics:
    """The arm of `world`, its joint limits narrowed by `margin` rad."""

    def __init__(self, world, margin: float):
        self.world, self.c, self.margin = world, world.c, margin

    def grasp_point(self, q):
        """The grasp point with the arm at posture `q` (the arm is put back where it was)."""
        r = self.world.robot
        saved = [pb.getJointState(r, j, physicsClientId=self.c)[0] for j in ARM_JOINTS]
        for j, v in enumerate(q):
            pb.resetJointState(r, j, v, physicsClientId=self.c)
        pos = self.world.pose(r, GRASP_LINK)[0]
        for j, v in enumerate(saved):
            pb.resetJointState(r, j, v, physicsClientId=self.c)
        return pos

    def limits(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper): the joint limits narrowed by the margin."""
        return np.array(JOINT_LOWER) + self.margin, np.array(JOINT_UPPER) - self.margin

    def ik(self, pos, warm_start) -> tuple[np.ndarray, bool]:
        """(the joint target that puts the grasp point at `pos`, whether it had to be solved from home). Warm-started
        from `warm_start`, the last command (the plan's own continuation: the arm's posture lags the command, and near
        a stretched elbow a solution from it moves faster than the plan). A solution past the narrowed joint limits is
        solved again from the home posture, as `reachable` solves it (warm-started, the solver can take the branch
        with the elbow stretched against its limit and stop short of the cup), and then clipped to them: PyBullet's
        null-space limits are soft, a target out of reach comes back past them."""
        q = np.array(self.solve(pos, warm_start, 60))
        lo, hi = self.limits()
        from_home = not ((q >= lo).all() and (q <= hi).all())
        if from_home:
            q = np.array(self.solve(pos, HOME, 500))
        return np.clip(q, lo, hi), from_home

    def solve(self, pos, start, iterations: int):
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

    def reachable(self, point, tol: float = 0.005):
        """`point`, or the first point on the way from it towards the robot's base (in the horizontal plane) whose
        grasp and approach poses the arm reaches within `tol` from its home posture with every joint inside the
        narrowed limits."""
        r = self.world.robot
        lo, hi = self.limits()
        base = self.world.pose(r)[0]
        saved = [pb.getJointState(r, j, physicsClientId=self.c)[0] for j in ARM_JOINTS]
        try:
            for s in np.linspace(1.0, 0.5, 51):
                p = np.r_[base[:2] + s * (point[:2] - base[:2]), point[2]]
                ok = True
                for goal in (p + np.array([0, 0, GRASP_DEPTH]), p + np.array([0, 0, 0.1 + GRASP_DEPTH])):
                    for j, v in enumerate(HOME):
                        pb.resetJointState(r, j, v, physicsClientId=self.c)
                    q = pb.calculateInverseKinematics(r, GRASP_LINK, list(goal), GRASP_ORN, list(JOINT_LOWER),
                                                      list(JOINT_UPPER), JOINT_RANGES, list(HOME), maxNumIterations=500,
                                                      residualThreshold=1e-5, physicsClientId=self.c)
                    q = np.array(q[:7])  # from home, iterated to convergence (the arm's own IK is warm-started)
                    ok = ok and bool((q >= lo).all() and (q <= hi).all()) and \
                        float(np.linalg.norm(self.grasp_point(q) - goal)) < tol
                if ok:
                    return p
        finally:
            for j, v in enumerate(saved):
                pb.resetJointState(r, j, v, physicsClientId=self.c)
        raise ValueError(f"no handover point within the arm's reach between {np.round(point, 3).tolist()} and the "
                         f"robot with joint_limit_margin {self.margin} rad")
