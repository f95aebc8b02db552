"""Scene-graph sidecars: per-frame (subject, predicate, object, score) triplets."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..vocab import AG_OBJECTS, AG_PREDICATES

FORMAT = "madri-scene-graph/1"


def read_sidecar(path: Path) -> list[dict]:
    """Frames of a scene-graph sidecar: [{"frame", "t_s", "triplets": [[s, p, o, score], ...]}]."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: not a readable scene-graph file ({e})") from e
    if doc.get("format") != FORMAT:
        raise ValueError(f"{path}: format {doc.get('format')!r}, expected {FORMAT!r}")
    return doc["frames"]


def clip_matrix(frames: list[dict], start: int, stop: int, subject: str = "person",
                objects=AG_OBJECTS, predicates=AG_PREDICATES) -> np.ndarray:
    """objects x predicates: the highest score of each relation of `subject` over frames [start, stop)."""
    oi = {o: i for i, o in enumerate(objects)}
    pi = {p: i for i, p in enumerate(predicates)}
    m = np.zeros((len(objects), len(predicates)), dtype=np.float32)
    for f in frames[start:stop]:
        for s, p, o, score in f["triplets"]:
            if s == subject and o in oi and p in pi:
                m[oi[o], pi[p]] = max(m[oi[o], pi[p]], score)
    return m
