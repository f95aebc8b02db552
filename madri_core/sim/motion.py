"""The robot's motion primitives and constants, shared by the episode script (episode.py) and the failures that
change it (failures.py)."""
from __future__ import annotations

from .world import CUP_HEIGHT

OPEN, CLOSED = 0.04, 0.0  # the gripper's finger positions, m
GRASP_DEPTH = 0.6 * CUP_HEIGHT  # grasp point above the cup's base
REFLEX_ERROR = 0.03  # rad of tracking error on a joint that triggers the robot's safety stop


def minjerk(u: float) -> float:
    """The minimum-jerk profile from 0 to 1 over u in [0, 1] (clipped outside)."""
    u = min(max(u, 0.0), 1.0)
    return u**3 * (10 - 15 * u + 6 * u * u)
