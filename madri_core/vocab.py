"""Names shared by every layer: action classes, anomaly kinds, Action Genome's vocabulary."""
from enum import Enum

# The paper's 7 action classes, in the paper's order (the authors' code sorted them alphabetically).
ACTIONS = (
    "Idle",
    "Move No Cup",
    "Human Handover",
    "Move with Cup",
    "Place",
    "Robot Picking Object",
    "Robot Handover",
)


class AnomalyKind(str, Enum):
    """The failure kinds of the paper's evaluation set."""

    DROP_CUP = "drop_cup"  # the robot loses the cup while carrying it
    COLLISION = "collision"  # the arm hits a surrounding object
    EXTRA_PERSON = "extra_person"  # a second person walks into the scene
    JOINT_FAULT = "joint_fault"  # a joint loses torque; the robot brakes and its data stop, the video goes on
    FAILED_GRASP = "failed_grasp"  # the person places the cup badly; the fingers close on nothing
    PERSON_DISAPPEARS = "person_disappears"  # the person walks out of view before taking the cup back
    FAILED_HANDOVER = "failed_handover"  # the robot lets go of the cup before the person holds it; it falls


ANOMALY_KINDS = tuple(k.value for k in AnomalyKind)

# Action Genome (used by OED): 37 object classes and 26 predicates.
AG_OBJECTS = (
    "__background__", "person", "bag", "bed", "blanket", "book", "box", "broom", "chair",
    "closet/cabinet", "clothes", "cup/glass/bottle", "dish", "door", "doorknob", "doorway", "floor",
    "food", "groceries", "laptop", "light", "medicine", "mirror", "paper/notebook", "phone/camera",
    "picture", "pillow", "refrigerator", "sandwich", "shelf", "shoe", "sofa/couch", "table",
    "television", "towel", "vacuum", "window",
)
AG_ATTENTION = ("looking_at", "not_looking_at", "unsure")
AG_SPATIAL = ("above", "beneath", "in_front_of", "behind", "on_the_side_of", "in")
AG_CONTACTING = (
    "carrying", "covered_by", "drinking_from", "eating", "have_it_on_the_back", "holding",
    "leaning_on", "lying_on", "not_contacting", "other_relationship", "sitting_on", "standing_on",
    "touching", "twisting", "wearing", "wiping", "writing_on",
)
AG_PREDICATES = AG_ATTENTION + AG_SPATIAL + AG_CONTACTING

# Subjects the simulator writes besides the person (Action Genome has no robot class).
ROBOT = "robot"

assert len(AG_OBJECTS) == 37 and len(AG_PREDICATES) == 26
