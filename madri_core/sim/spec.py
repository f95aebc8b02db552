"""What an episode is made of: the person who takes part, the episode's specification, the task's phases and
the robot's moves through them (episode.py runs them; plan.py writes the script)."""
from __future__ import annotations

from dataclasses import dataclass

from .config import SceneConfig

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
