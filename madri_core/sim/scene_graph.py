"""Scene graphs from the simulator's state, and the noise model of an imperfect generator.

Triplets are (subject, predicate, object, score) in Action Genome's vocabulary: the person is the
subject of attention, spatial and contacting relations, as in Action Genome; the robot and the cup
are subjects of the relations a robot-aware generator would add. Only what the camera sees is
related: a person out of view has no relations.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..vocab import AG_OBJECTS, AG_PREDICATES, ROBOT

CUP, TABLE, BOX, LAMP, PERSON, FLOOR = "cup/glass/bottle", "table", "box", "light", "person", "floor"
LOOK_COS = np.cos(np.radians(55))  # half-angle of the person's attention cone


def _spatial(camera, subject_pos, object_pos) -> str:
    """Spatial predicate of subject relative to object, as seen from the camera."""
    dz = subject_pos[2] - object_pos[2]
    if dz > 0.25 and np.linalg.norm(subject_pos[:2] - object_pos[:2]) < 0.25:
        return "above"
    if dz < -0.25 and np.linalg.norm(subject_pos[:2] - object_pos[:2]) < 0.25:
        return "beneath"
    d = camera.distance(subject_pos) - camera.distance(object_pos)
    if d < -0.2:
        return "in_front_of"
    if d > 0.2:
        return "behind"
    return "on_the_side_of"


@dataclass
class Scene:
    """A snapshot of what a scene-graph generator could see: the bodies (world.World), the camera, the
    participant, anyone else in the scene, and who holds the cup."""

    world: object
    camera: object
    person: object
    others: list = field(default_factory=list)
    person_holds_cup: bool = False
    robot_holds_cup: bool = False


def relations(scene: Scene) -> list:
    """Clean triplets of a scene snapshot, score 1.0."""
    w, cam = scene.world, scene.camera
    cup = w.pose(w.cup)[0]
    objects = {TABLE: np.array([0.5, 0.0, 0.625]), BOX: w.pose(w.box)[0], LAMP: w.pose(w.clutter)[0], CUP: cup}
    visible = {name: pos for name, pos in objects.items() if name == TABLE or cam.in_view(pos)}
    out = []
    person = scene.person
    head = person.base + np.array([0, 0, 1.55 * person.s])
    chest = person.base + np.array([0, 0, 1.15 * person.s])
    if cam.in_view(head, margin=-0.05) or cam.in_view(chest):
        fwd, _ = person.frame()
        hand = getattr(person, "hand_pos", person.rest_hand())
        for other in scene.others:
            if cam.in_view(other.base + np.array([0, 0, 1.2])):
                visible[PERSON] = other.base + np.array([0, 0, 1.0])
        for name, pos in visible.items():
            v = pos - head
            look = np.dot(v / max(np.linalg.norm(v), 1e-6), fwd) > LOOK_COS
            out.append((PERSON, "looking_at" if look else "not_looking_at", name))
            out.append((PERSON, _spatial(cam, chest, pos), name))
            if name == CUP:
                if scene.person_holds_cup:
                    contact = "holding"
                elif np.linalg.norm(hand - cup) < 0.09:
                    contact = "touching"
                else:
                    contact = "not_contacting"
            else:
                contact = "not_contacting"
            out.append((PERSON, contact, name))
        out.append((PERSON, "standing_on", FLOOR))
    # the robot (no Action Genome class): its contacts and where it is
    for name, body in ((CUP, w.cup), (BOX, w.box), (LAMP, w.clutter)):
        if name not in visible:
            continue
        if name == CUP and scene.robot_holds_cup:
            out.append((ROBOT, "holding", name))
        elif w.contacts(w.robot, body):
            out.append((ROBOT, "touching", name))
        elif name == CUP:
            out.append((ROBOT, "not_contacting", name))
    if CUP in visible:  # where the cup stands
        for name in (BOX, TABLE):
            if name in visible and w.contacts(w.cup, w.box if name == BOX else w.table):
                out.append((CUP, "above", name))
        if w.contacts(w.cup, w.plane):
            out.append((CUP, "above", FLOOR))
    return [(s, p, o, 1.0) for s, p, o in out]


def add_noise(triplets: list, rng: np.random.Generator, miss_rate: float, false_rate: float,
              score_jitter: float) -> list:
    """What a scene-graph generator would output: each true relation missed with `miss_rate`, the rest
    scored around 0.8 with `score_jitter`; Poisson(`false_rate`) false relations of the person with
    random objects and predicates, scored low."""
    out = []
    for s, p, o, _ in triplets:
        if rng.random() < miss_rate:
            continue
        out.append((s, p, o, float(np.clip(rng.normal(0.8, score_jitter), 0.05, 1.0))))
    for _ in range(rng.poisson(false_rate)):
        o = AG_OBJECTS[int(rng.integers(1, len(AG_OBJECTS)))]
        p = AG_PREDICATES[int(rng.integers(0, len(AG_PREDICATES)))]
        out.append((PERSON, p, o, float(rng.uniform(0.05, 0.5))))
    return [(s, p, o, round(sc, 4)) for s, p, o, sc in out]
