"""Notebook 02: the fine-tuned backbone, head removed -> one vector per clip, into the feature cache.
The preprocessing comes from the checkpoint (a params file that disagrees stops with both values)."""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import modalities, paths, tracking
from ..grammar import Grammar
from ..ingest import table as tables
from .data import clip_table


@dataclass
class ExtractResult:
    cache: Path
    reused: bool
    mode: str                 # the inference mode used (fp32, bf16, sdpa, bf16+sdpa, ...)
    clips: int
    dim: int
    s_per_clip_total: float   # decode + preprocess + forward, per clip (NaN when reused)
    s_per_clip_model: float
    mode_timings: dict = field(default_factory=dict)  # extract_mode auto: every candidate's s/clip and cosine


def run(p: dict, progress: bool = True, rank: int = 0, world: int = 1) -> ExtractResult:
    """Features of every clip into the feature cache (reused when checkpoint, preprocessing and clip
    table are unchanged). With world > 1, this rank extracts its shard; rank 0 merges all shards."""
    import torch

    from .. import features
    from .. import finetune
    ckpt = paths.checkpoint(p["name"])
    ck = finetune.load_checkpoint(ckpt)
    pre = features.preprocess_of(ck, p, ckpt)
    model = finetune.model_from_checkpoint(ck).to(finetune.device())
    t = clip_table(p, progress)
    out = features.cache_path(ckpt, pre, t, p["extract_mode"])
    if out.exists():
        print(f"features reused: {out}")
        info = json.loads(str(np.load(out)["info"]))
        return _result(out, True, info)
    rows = features.shard_of(t, rank, world)
    mode = p["extract_mode"]
    choice = None
    if mode == "auto":
        sample = torch.stack([pre(c) for c in _first_clips(t, p["extract_batch"])])
        choice = features.choose_mode(model, sample)
        mode = choice["mode"]
        print("inference modes (s per clip, min cosine to fp32): " + ", ".join(
            f"{m} {v['s_per_clip']:.4f} / {v['min_cosine']:.5f}" for m, v in choice["timings"].items()) + f" -> {mode}")
    feats, timing = features.extract(model, t, pre, p["extract_batch"], mode, rows, progress, logits=True)
    logits = timing.pop("logits")
    info = {**timing, "shard_clips": timing["clips"], "mode": mode, "clips": len(t), "dim": int(feats.shape[1]),
            "world": world, "mode_timings": choice["timings"] if choice else {}}
    if world == 1:
        features.save_features(out, t.clips.clip_id, feats, info, logits)
    else:
        features.save_features(paths.feature_shard(out, rank, world), t.clips.clip_id.iloc[rows], feats, info, logits)
        if torch.distributed.is_initialized():
            torch.distributed.barrier()
        if rank == 0:
            features.merge_shards(out, t, world, info)
    tracking.log_metrics({"s_per_clip_total": timing["s_per_clip_total"], "s_per_clip_model": timing["s_per_clip_model"],
                          "clips_per_s": timing["clips_per_s"]})
    tracking.log_params({"inference_mode": mode, "feature_dim": int(feats.shape[1]), "clips": len(t)})
    return _result(out, False, info)


def _result(out: Path, reused: bool, info: dict) -> ExtractResult:
    return ExtractResult(cache=out, reused=reused, mode=info["mode"], clips=int(info["clips"]), dim=int(info["dim"]),
                         s_per_clip_total=float(info["s_per_clip_total"]), s_per_clip_model=float(info["s_per_clip_model"]),
                         mode_timings=info.get("mode_timings", {}))


def _first_clips(t: tables.ClipTable, n: int):
    from ..ingest.clips import load_clip_frames
    first = t.clips.video.iloc[0]
    idx = np.flatnonzero(t.clips.video.to_numpy() == first)[:n]
    return list(load_clip_frames(Path(first), [t.blocks["frames"][i] for i in idx]))


def feature_table(p: dict, progress: bool = False, stride: int | None = None) -> tables.ClipTable:
    """The clip table with the `vision` and `sequence` blocks from the feature cache, and the `phase` and `context` blocks
    from the classifier's logits decoded online by the run's task grammar (`phase_blocks`; where the run has
    a grammar). `stride`: the clips cut at another stride (frames; default the run's `clip_stride`), decoded
    as the monitor decodes them at that stride (one filter per clip phase)."""
    from .. import features
    from .. import finetune
    ckpt = paths.checkpoint(p["name"])
    pre = features.preprocess_of(finetune.load_checkpoint(ckpt), p, ckpt)
    interleave = 1 if stride is None else max(1, int(p["clip_stride"]) // int(stride))
    if stride is not None:
        p = {**p, "clip_stride": int(stride)}
    t = clip_table(p, progress)
    path = features.cache_path(ckpt, pre, t, p["extract_mode"])
    if not path.exists():
        raise FileNotFoundError(f"{path}: no features for this checkpoint and clip table; run notebook 02 first")
    t.blocks["vision"] = features.load_features(path, t)
    t.blocks[modalities.SEQUENCE] = sequence_block(t.clips, t.blocks["vision"], interleave)
    gpath = paths.grammar_file(p["name"])
    if gpath.exists():  # (notebook 01 writes it beside the checkpoint; without it the table has no phase blocks)
        logits = features.load_features(path, t, "logits")
        t.blocks.update(phase_blocks(t.clips, logits, Grammar.load(gpath), interleave))
    return t


def phase_blocks(clips, logits: np.ndarray, grammar: Grammar, interleave: int = 1) -> dict[str, np.ndarray]:
    """Where in the task each clip is, decoded online from the classifier's logits of its recording's clips up
    to it (as the monitor decodes them, `Grammar.track`; never the label): `phase`, the script position (the
    grammar's state: the second "Move with Cup" of a handover is not the first); `context`, the seconds the
    recording has been in that position at the clip's end (a handover that never completes shows as a position
    that lasts) and the clip's surprise under the script (an action the script does not expect next). With
    `interleave` > 1 (clips cut at a stride finer than the grammar's), clip n belongs to filter n mod interleave,
    and each filter keeps its own run: its clips follow each other at the trained stride, so the seconds take
    the values they take in training."""
    phase = np.zeros(len(clips), np.float32)
    surprise = np.zeros(len(clips), np.float32)
    order = clips["clip"].to_numpy()
    for idx in clips.groupby("episode", sort=False).indices.values():
        idx = idx[np.argsort(order[idx], kind="stable")]
        tr = grammar.track(logits[idx], interleave)
        phase[idx], surprise[idx] = tr["state"], tr["surprise"]
    return {"phase": phase[:, None], "context": np.column_stack([seconds_in_phase(clips, phase, interleave), surprise])}


def seconds_in_phase(clips, phase: np.ndarray, interleave: int = 1) -> np.ndarray:
    """Per clip: its end minus the start of the run of consecutive clips (its recording, clip order; with
    `interleave`, of its filter's clips: every interleave-th) decoded as the same phase: what the monitor counts
    clip by clip (`live.monitor.Monitor._decide`)."""
    out = np.zeros(len(clips), np.float32)
    order, start, end = clips["clip"].to_numpy(), clips.start_s.to_numpy(float), clips.end_s.to_numpy(float)
    phase = np.asarray(phase)
    step = max(1, int(interleave))
    for idx in clips.groupby("episode", sort=False).indices.values():
        idx = idx[np.argsort(order[idx], kind="stable")]
        for f in range(step):
            chain = idx[f::step]
            run_start = start[chain[0]] if len(chain) else 0.0
            for k, i in enumerate(chain):
                if k and phase[i] != phase[chain[k - 1]]:
                    run_start = start[i]
                out[i] = end[i] - run_start
    return out


def sequence_block(clips, vision: np.ndarray, interleave: int = 1) -> np.ndarray:
    """The `sequence` block: per clip, [the previous clip's vision features | its own], the previous clip being
    the one before it in its recording (clip order; with `interleave`, in its filter's chain: every
    interleave-th, so the two are one trained stride apart, as the monitor pairs them). NaN in the first half
    for a recording's first clip (of each chain): nothing came before it."""
    vision = np.asarray(vision, np.float32)
    prev = np.full_like(vision, np.nan)
    order = clips["clip"].to_numpy()
    step = max(1, int(interleave))
    for idx in clips.groupby("episode", sort=False).indices.values():
        idx = idx[np.argsort(order[idx], kind="stable")]
        for f in range(step):
            chain = idx[f::step]
            prev[chain[1:]] = vision[chain[:-1]]
    return np.hstack([prev, vision])
