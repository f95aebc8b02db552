"""Feature extraction: the fine-tuned backbone with its head removed -> one vector per clip.

Fast inference on the device at hand: `inference_mode`, batches, and (`extract_mode: auto`) whichever of
fp32, bf16 autocast, fused SDPA window attention, bf16+SDPA and OpenVINO (on the CPU, when installed) is
fastest while matching fp32 (min cosine >= 0.999); torch.compile only when asked for. The preprocessing is the checkpoint's (`preprocess_of`).
Shardable by recording under torchrun: each rank takes a disjoint set of recordings; merging the shards
equals one process."""
from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from . import paths
from .choices import MODES  # the inference modes (one home, light to import: params checks them)
from .ingest.clips import load_clip_frames, prefetch
from .ingest.preprocess import Preprocess
from .ingest.table import ClipTable
from .models.swin import features as swin_features

# Decoding and preprocessing run in a background thread, ahead of the backbone (`clips.prefetch`): the same
# features, bit for bit (tested); bench/bench_ingest.py measures both ways in one run.
PREFETCH = True



class FeatureNet(torch.nn.Module):
    def __init__(self, backbone, logits: bool = False):
        super().__init__()
        self.backbone, self.logits = backbone, logits

    def forward(self, x):  # B C T H W -> B D (and B classes)
        if self.logits:
            from .models.swin import features_and_logits
            return features_and_logits(self.backbone, x)
        return swin_features(self.backbone, x)


def openvino_available() -> bool:
    try:
        import openvino  # noqa: F401
    except ImportError:
        return False
    return True


def _openvino_runner(model: torch.nn.Module, logits: bool):
    """The backbone converted to OpenVINO (its PyTorch frontend; fp32 on the CPU, batch size left dynamic, as
    many threads as torch has), compiled once per clip shape. Deterministic, independent of the batch's size
    to 1e-6 (bit for bit on the AVX2 machine) and within 1e-6 of eager fp32 (test_features.py)."""
    import os
    os.environ.setdefault("OPENVINO_TELEMETRY_OPTOUT", "1")  # convert_model would otherwise report its use
    try:
        import openvino as ov
    except ImportError as e:
        raise ValueError("extract_mode 'openvino' needs the openvino package (`pip install openvino`; "
                         "environment.txt pins it)") from e
    if next(model.parameters()).device.type != "cpu":
        import copy
        model = copy.deepcopy(model).cpu()
    net = FeatureNet(model, logits).eval()  # eval() reaches the backbone too
    compiled = {}

    def run(x: torch.Tensor):
        key = tuple(x.shape[1:])
        if key not in compiled:
            import warnings
            with torch.no_grad(), warnings.catch_warnings():
                # the trace fixes the window sizes and paddings of this clip shape, which is the one it is kept for
                warnings.simplefilter("ignore", torch.jit.TracerWarning)
                m = ov.convert_model(net, example_input=x[:1].cpu(), input=[ov.PartialShape([-1, *key])])
            compiled[key] = ov.compile_model(m, "CPU", {"INFERENCE_PRECISION_HINT": "f32",
                                                        "INFERENCE_NUM_THREADS": torch.get_num_threads()})
        out = compiled[key](x.cpu().numpy())
        if logits:
            return torch.from_numpy(out[0].copy()), torch.from_numpy(out[1].copy())
        return torch.from_numpy(out[0].copy())
    return run


def runner(model: torch.nn.Module, mode: str, logits: bool = False):
    """A callable x -> float32 features for the given inference mode: `bf16` autocast, `sdpa` (window
    attention through the fused SDPA kernel, models/fast_attention.py), `compile`, joined by +. With
    `logits`: x -> (features, classifier logits) from one pass (eager; what the live monitor computes)."""
    unknown = set(mode.split("+")) - {"fp32", "bf16", "sdpa", "compile", "openvino"}
    if unknown or ("openvino" in mode and mode != "openvino"):
        raise ValueError(f"unknown inference mode {mode!r}; choose from {', '.join(MODES)}")
    if mode == "openvino":
        return _openvino_runner(model, logits)
    if "sdpa" in mode:
        import copy

        from .models.fast_attention import use_sdpa
        model = use_sdpa(copy.deepcopy(model))
    from .models.swin import features_and_logits
    net = FeatureNet(model).eval()
    fn = torch.compile(net) if "compile" in mode and not logits else net
    bf16 = mode.startswith("bf16")

    @torch.inference_mode()
    def run(x: torch.Tensor):
        with torch.autocast("cpu" if x.device.type == "cpu" else x.device.type, dtype=torch.bfloat16, enabled=bf16):
            if logits:
                f, z = features_and_logits(model.eval(), x.to(dev))
                return f.float().cpu(), z.float().cpu()
            return fn(x.to(dev)).float().cpu()
    dev = next(model.parameters()).device
    return run


def choose_mode(model, sample: torch.Tensor, candidates=None, repeats: int = 2) -> dict:
    """Time each mode on `sample` (a batch); keep the fastest whose features match fp32 (min cosine >= 0.999).
    The candidates: fp32, bf16, sdpa, bf16+sdpa, and openvino when it is installed (on the CPU)."""
    if candidates is None:
        cpu = next(model.parameters()).device.type == "cpu"
        candidates = ("fp32", "bf16", "sdpa", "bf16+sdpa") + (("openvino",) if cpu and openvino_available() else ())
    ref, out = None, {}
    for mode in candidates:
        run = runner(model, mode)
        y = run(sample)  # warm-up (and compilation)
        t0 = time.perf_counter()
        for _ in range(repeats):
            y = run(sample)
        dt = (time.perf_counter() - t0) / repeats / len(sample)
        if ref is None:
            ref = y
        cos = torch.nn.functional.cosine_similarity(y, ref, dim=1).min().item()
        out[mode] = {"s_per_clip": dt, "min_cosine": cos}
    ok = {m: v for m, v in out.items() if v["min_cosine"] >= 0.999}
    best = min(ok, key=lambda m: ok[m]["s_per_clip"])
    return {"mode": best, "timings": out}


def shard_of(table: ClipTable, rank: int, world: int) -> np.ndarray:
    """Row indices of this rank's recordings (recordings sorted by name, dealt round-robin)."""
    episodes = sorted(table.clips.episode.unique())
    mine = set(episodes[rank::world])
    return np.flatnonzero(table.clips.episode.isin(mine).to_numpy())


def extract(model, table: ClipTable, pre: Preprocess, batch: int = 4, mode: str = "fp32",
            rows: np.ndarray | None = None, progress: bool = True, logits: bool = False) -> tuple[np.ndarray, dict]:
    """(features of `rows` (default: every clip), timing) — decoding streams one recording at a time.
    With `logits`, timing["logits"] holds the classifier's logits of the same clips (one pass for both)."""
    rows = np.arange(len(table)) if rows is None else np.asarray(rows)
    run = runner(model, mode, logits=logits)
    dim = model.num_features
    feats = np.zeros((len(rows), dim), np.float32)
    zs = np.zeros((len(rows), model.head.out_features), np.float32) if logits else None
    pos = {int(r): i for i, r in enumerate(rows)}
    sub = table.clips.iloc[rows]
    t_model, t0 = 0.0, time.perf_counter()
    bar = tqdm(total=len(rows), desc=f"extract ({mode})", unit="clip", disable=not progress)
    keep = pre.keep(table.blocks["frames"].shape[1])  # RGB only for the frames the backbone sees
    pending, where = [], []

    def flush():
        nonlocal t_model, pending, where
        t1 = time.perf_counter()
        out = run(torch.stack(pending))
        if logits:
            feats[where], zs[where] = out[0].numpy(), out[1].numpy()
        else:
            feats[where] = out.numpy()
        t_model += time.perf_counter() - t1
        bar.update(len(pending))
        pending, where = [], []

    def decoded():  # (row, preprocessed clip, last of its recording), produced ahead in a background thread
        for video, idx in sub.groupby("video", sort=False).indices.items():
            idx = rows[idx]
            for k, (i, clip) in enumerate(zip(idx, load_clip_frames(Path(video), [table.blocks["frames"][i][keep]
                                                                                  for i in idx]))):
                yield i, pre(clip), k == len(idx) - 1

    for i, x, last in (prefetch(decoded(), 2 * batch) if PREFETCH else decoded()):
        pending.append(x)
        where.append(pos[int(i)])
        if len(pending) == batch or last:
            flush()
    bar.close()
    total = time.perf_counter() - t0
    n = max(len(rows), 1)
    timing = {"clips": len(rows), "s_per_clip_model": t_model / n, "s_per_clip_total": total / n,
              "clips_per_s": len(rows) / total if total else float("nan")}
    if logits:
        timing["logits"] = zs
    return feats, timing


def file_sha(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


FEATURES_VERSION = "global-mean/3"  # what `models.swin.features` computes, and the logits beside them; a change
# invalidates cached features


def cache_path(ckpt: Path, pre: Preprocess, table: ClipTable, mode: str) -> Path:
    """Features are reused while the checkpoint's bytes, the preprocessing, the clip table, the inference
    mode asked for (`extract_mode`: bf16 or SDPA features differ from fp32's by ~1e-5, enough to move the
    detectors trained on them) and the definition of the feature vector are unchanged."""
    key = hashlib.sha256(json.dumps({"ckpt": file_sha(ckpt), "pre": pre.describe(), "table": table.key, "mode": mode,
                                     "features": FEATURES_VERSION}, sort_keys=True).encode()).hexdigest()[:16]
    return paths.feature_cache(key)


# what inference must take from the checkpoint: the clip and the preprocessing it was trained on
INFERENCE_KEYS = ("fps", "clip_frames", "resize", "crop", "frames_kept")


def preprocess_of(ck: dict, params: dict, ckpt: Path) -> Preprocess:
    """The preprocessing a checkpoint was trained with (clip length, frame rate, resize, crop, frames),
    built from its metadata. Parameters that disagree stop here, naming both values: features computed
    on clips the network never saw the like of are a silent train/inference mismatch."""
    meta = ck["meta"]
    pre = dict(meta["preprocess"])
    trained = {"fps": meta["fps"], "clip_frames": meta["clip_frames"], "resize": pre["resize"], "crop": pre["crop"],
               "frames_kept": pre["frames_kept"]}
    wrong = [k for k in INFERENCE_KEYS if params[k] != trained[k]]
    if wrong:
        raise ValueError(f"{ckpt}: the parameters ({params['name']}) disagree with the checkpoint: " + "; ".join(
            f"{k} is {params[k]!r} in the parameters, {trained[k]!r} in the checkpoint" for k in wrong)
            + ". Use the parameters it was trained with, or fine-tune again.")
    return Preprocess(pre["resize"], pre["crop"], pre["frames_kept"], pre.get("grayscale", False), pre.get("normalize", True))


def save_features(path: Path, clip_ids, feats: np.ndarray, info: dict, logits: np.ndarray) -> None:
    """Features and the classifier's logits of the same clips (the online-decoded action: `phase_blocks`)."""
    with paths.atomic_write(path) as tmp:
        np.savez(tmp, clip_id=np.asarray(clip_ids, dtype=str), features=feats, logits=logits, info=json.dumps(info))


def merge_shards(out: Path, table: ClipTable, world: int, info: dict) -> None:
    """The torchrun ranks' shards into one cache file in the table's row order (equal to one process)."""
    shards = [paths.feature_shard(out, r, world) for r in range(world)]
    missing = [s for s in shards if not s.exists()]
    if missing:
        raise FileNotFoundError(f"feature shard(s) missing: {missing}")
    ids, feats, logits = [], [], []
    for s in shards:
        z = np.load(s)
        ids += list(z["clip_id"])
        feats.append(z["features"])
        logits.append(z["logits"])
    index = {c: i for i, c in enumerate(ids)}
    order = [index[c] for c in table.clips.clip_id]
    save_features(out, table.clips.clip_id, np.concatenate(feats)[order], info, np.concatenate(logits)[order])
    for s in shards:
        s.unlink()


def load_features(path: Path, table: ClipTable, what: str = "features") -> np.ndarray:
    """Features (or, `what="logits"`, the classifier's logits) aligned to the table's rows; an error if a clip
    is missing."""
    z = np.load(path)
    index = {c: i for i, c in enumerate(z["clip_id"])}
    missing = [c for c in table.clips.clip_id if c not in index]
    if missing:
        raise ValueError(f"{path}: no features for {len(missing)} clips (e.g. {missing[0]}); re-run extraction")
    return z[what][[index[c] for c in table.clips.clip_id]]
