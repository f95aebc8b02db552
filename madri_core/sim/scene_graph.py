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


# classes a generator confuses with each other (Action Genome names): what a detector takes a cup, a box,
# the lamp or the table for when it is wrong
SIMILAR = {CUP: ("dish", "food", "phone/camera"), BOX: ("bag", "groceries", "book"), LAMP: ("television", "shelf"),
           TABLE: ("shelf", "chair"), FLOOR: ("blanket",), PERSON: ()}


class _Markov:
    """A two-state chain (ok / fault) per key with stationary fault rate `rate` and mean fault run `run`
    frames; a new key starts from the stationary law."""

    def __init__(self, rate: float, run: float):
        self.rate, self.up = rate, 1.0 / run  # P(fault -> ok) per frame
        self.down = min(1.0, rate * self.up / (1 - rate)) if rate < 1 else 1.0  # P(ok -> fault)
        self.state: dict = {}

    def faulty(self, key, rng) -> bool:
        if self.rate <= 0:
            return False
        if key not in self.state:
            self.state[key] = rng.random() < self.rate
        else:
            p = (1 - self.up) if self.state[key] else self.down
            self.state[key] = rng.random() < p
        return self.state[key]


class GeneratorNoise:
    """What a scene-graph generator makes of one episode's true triplets, frame after frame. Its errors
    persist (runs of frames, like a tracker's): a true relation is missed (`sg_miss_*`), an object's track
    drops out and all its relations with it (`sg_drop_*`), an object is given a similar class
    (`sg_confuse_*`), two objects' tracks exchange identities (`sg_swap_*`: the person holds "the box" and
    looks at "the cup"); false relations of the person live for runs of frames (`sg_false_*`), scored around
    `sg_false_score`, which overlaps the true relations' 0.8. Rates are stationary per-frame rates, runs
    mean lengths in frames; all from a `config.SceneConfig`. Because errors persist, they survive the
    per-clip maximum the detectors see (independent per-frame errors mostly would not)."""

    def __init__(self, cfg, rng: np.random.Generator):
        self.cfg, self.rng = cfg, rng
        self.miss = _Markov(cfg.sg_miss_rate, cfg.sg_miss_run)
        self.drop = _Markov(cfg.sg_drop_rate, cfg.sg_drop_run)
        self.confuse = _Markov(cfg.sg_confuse_rate, cfg.sg_confuse_run)
        self.swap = _Markov(cfg.sg_swap_rate, cfg.sg_swap_run)
        self.as_class: dict = {}
        self.false: list = []  # [subject, predicate, object, base score]
        self.started = False

    def _new_false(self):
        rng = self.rng
        o = AG_OBJECTS[int(rng.integers(1, len(AG_OBJECTS)))]
        p = AG_PREDICATES[int(rng.integers(0, len(AG_PREDICATES)))]
        return [PERSON, p, o, float(rng.normal(self.cfg.sg_false_score, self.cfg.sg_score_jitter))]

    def swaps(self, triplets: list) -> dict:
        """This frame's identity switches: object -> the object whose identity its track carries (pairs, both
        ways). Each pair of objects related in the frame (the person's other objects; not the floor) is a key
        of the swap chain; an object takes part in one swap at a time."""
        if self.cfg.sg_swap_rate <= 0:
            return {}
        objects = sorted({o for _, _, o, _ in triplets if o in SIMILAR and o != FLOOR})
        out = {}
        for i, a in enumerate(objects):
            for b in objects[i + 1:]:
                if a not in out and b not in out and self.swap.faulty(("swap", a, b), self.rng):
                    out[a], out[b] = b, a
        return out

    def __call__(self, triplets: list) -> list:
        rng, cfg = self.rng, self.cfg
        out = []
        swapped = self.swaps(triplets)
        for s, p, o, _ in triplets:
            if self.drop.faulty(("track", o), rng) or self.miss.faulty((s, p, o), rng):
                continue
            if swapped:  # the participant stays the subject; a swapped object moves with its track
                s, o = (s if s == PERSON else swapped.get(s, s)), swapped.get(o, o)
            name = o
            if SIMILAR.get(o) and self.confuse.faulty(("class", o), rng):
                name = self.as_class.setdefault(o, SIMILAR[o][int(rng.integers(0, len(SIMILAR[o])))])
            else:
                self.as_class.pop(o, None)
            out.append((s, p, name, float(np.clip(rng.normal(0.8, cfg.sg_score_jitter), 0.05, 1.0))))
        # false relations: births keep on average sg_false_rate alive; each dies with 1/run per frame
        if not self.started:
            self.false = [self._new_false() for _ in range(rng.poisson(cfg.sg_false_rate))]
            self.started = True
        else:
            self.false = [f for f in self.false if rng.random() >= 1.0 / cfg.sg_false_run]
            self.false += [self._new_false() for _ in range(rng.poisson(cfg.sg_false_rate / cfg.sg_false_run))]
        for s, p, o, base in self.false:
            out.append((s, p, o, float(np.clip(base + rng.normal(0, cfg.sg_score_jitter / 2), 0.05, 1.0))))
        return [(s, p, o, round(sc, 4)) for s, p, o, sc in out]


def clip_distance(t: np.ndarray, clean: np.ndarray, noisy: np.ndarray, clip_frames: int = 32) -> dict:
    """How far the noisy clip matrices lie from the clean ones after the per-clip maximum (consecutive
    clips of `clip_frames`): the share of the clean matrix's relations missing from the noisy one, the
    number of noisy relations absent from the clean one per clip, and the mean absolute difference per cell."""
    n = len(t) // clip_frames
    if n == 0:
        return {"clips": 0, "missed_share": float("nan"), "false_per_clip": float("nan"), "mean_abs_diff": float("nan")}
    c = clean[: n * clip_frames].reshape(n, clip_frames, -1).max(1)
    z = noisy[: n * clip_frames].reshape(n, clip_frames, -1).max(1)
    present = c > 0
    return {"clips": int(n), "missed_share": round(float((present & (z <= 0)).sum() / max(present.sum(), 1)), 5),
            "false_per_clip": round(float(((z > 0) & ~present).sum() / n), 4),
            "mean_abs_diff": round(float(np.abs(c - z).mean()), 6)}
