"""Scene-graph matrices per clip: objects x predicates, the highest confidence over the clip's frames.

Two layouts are read (the `format` field of the JSON file decides):

- `madri-scene-graph/1` (the simulator's sidecar): per frame, triplets [subject, predicate, object, score];
  only the person's relations count (OED's subject is always the person).
- `oed/1` (predictions of OED, the paper's generator): per frame, detections
  `{"class": name or index into the 37 Action Genome objects, "score": detection confidence,
    "attention": [3], "spatial": [6], "contacting": [17]}`, the three predicate groups in Action Genome's
  order (softmax for attention, sigmoid for the others). A relation's confidence is
  detection score x predicate score.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .. import resources
from ..vocab import AG_ATTENTION, AG_CONTACTING, AG_OBJECTS, AG_PREDICATES, AG_SPATIAL

from .contract import OED_FORMAT as OED
from .contract import SIDECAR_FORMAT as SIDECAR


JSON_PARSE_FACTOR = 12


class GraphError(ValueError):
    pass


def frame_matrices(path: Path, objects=AG_OBJECTS, predicates=AG_PREDICATES, fmt: str = "auto",
                   subject: str = "person") -> tuple[np.ndarray, np.ndarray]:
    """(t_s per frame, (frames, objects, predicates) confidences) of one scene-graph file."""
    path = Path(path)
    fix = "Split the recording, or set MADRI_MEMORY_LIMIT if the figure above is wrong."
    try:
        # parsed JSON takes ~10x its file's size (measured on sidecars; bench/bench_resources.py)
        resources.require_memory(JSON_PARSE_FACTOR * path.stat().st_size, path, "parsing the scene-graph file", fix)
        doc = json.loads(path.read_text())
        frames = doc["frames"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise GraphError(f"{path}: not a readable scene-graph file ({type(e).__name__}: {e})") from e
    if not isinstance(frames, list):
        raise GraphError(f"{path}: not a readable scene-graph file ('frames' is a {type(frames).__name__}, not a list)")
    resources.require_memory(len(frames) * len(objects) * len(predicates) * 4, path,
                             f"holding the {len(frames):,} frames' {len(objects)} x {len(predicates)} matrices", fix)
    found = doc.get("format")
    fmt = found if fmt == "auto" else fmt
    if found != fmt:
        raise GraphError(f"{path}: format {found!r}, expected {fmt!r}")
    oi = {o: i for i, o in enumerate(objects)}
    pi = {p: i for i, p in enumerate(predicates)}
    t = np.zeros(len(frames))
    m = np.zeros((len(frames), len(objects), len(predicates)), np.float32)
    try:
        for n, f in enumerate(frames):
            t[n] = float(f["t_s"])
            if fmt == SIDECAR:
                for s, p, o, score in f["triplets"]:
                    if s == subject and o in oi and p in pi:
                        m[n, oi[o], pi[p]] = max(m[n, oi[o], pi[p]], float(score))
            elif fmt == OED:
                for det in f["objects"]:
                    cls = det["class"]
                    name = AG_OBJECTS[cls] if isinstance(cls, int) else cls
                    if name not in oi:
                        continue
                    for group, names in (("attention", AG_ATTENTION), ("spatial", AG_SPATIAL),
                                         ("contacting", AG_CONTACTING)):
                        scores = det.get(group, [])
                        if len(scores) != len(names):
                            raise GraphError(f"{path}: frame {f.get('frame', n)}: {group} has {len(scores)} "
                                             f"scores, expected {len(names)}")
                        for pname, ps in zip(names, scores):
                            if pname in pi:
                                v = float(det["score"]) * float(ps)
                                m[n, oi[name], pi[pname]] = max(m[n, oi[name], pi[pname]], v)
            else:
                raise GraphError(f"{path}: unknown scene-graph format {fmt!r} (known: {SIDECAR}, {OED})")
    except (KeyError, TypeError, IndexError, ValueError) as e:
        if isinstance(e, GraphError):
            raise
        raise GraphError(f"{path}: malformed frame {n} ({type(e).__name__}: {e})") from e
    order = np.argsort(t, kind="stable")
    return t[order], m[order]


def graph_block(t: np.ndarray, m: np.ndarray, start_s: float, end_s: float) -> tuple[np.ndarray, bool]:
    """Flattened objects x predicates maximum over frames with start_s <= t_s < end_s; ok=False without frames."""
    lo, hi = np.searchsorted(t, start_s - 1e-6), np.searchsorted(t, end_s - 1e-6)
    if hi <= lo:
        return np.full(m.shape[1] * m.shape[2], np.nan, np.float32), False  # missing, never zero
    return m[lo:hi].max(axis=0).reshape(-1), True


def relation_mass(blocks: np.ndarray) -> np.ndarray:
    """(clips, 1): how much of the scene the generator relates in each clip, log(1 + the sum of the clip's relation
    confidences) of its flattened scene-graph block (`graph_block`); NaN where the block is missing. A person who
    leaves the view takes every relation they are the subject of with them, and a second person adds theirs: one
    number that moves far, where the 962 confidences it sums each move a little."""
    B = np.asarray(blocks, np.float64)
    ok = np.isfinite(B).all(1)
    return np.where(ok, np.log1p(np.where(ok[:, None], B, 0.0).sum(1)), np.nan)[:, None]
