"""Fine-tuning the Swin3D backbone on the 7 HRI actions: data, steps, checkpoints, resume, DDP.

Runs in one process or under `torchrun` (DDP over gloo on CPUs, nccl on GPUs): every rank takes a
disjoint part of each epoch (DistributedSampler); rank 0 evaluates, logs and saves."""
from __future__ import annotations

import hashlib
import json
import math
import os
import pickle
from contextlib import contextmanager
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.distributed as dist
from sklearn.metrics import confusion_matrix, f1_score
from torch import nn
from torch.utils.data import DataLoader, DistributedSampler, RandomSampler, TensorDataset
from tqdm.auto import tqdm

from . import paths
from .ingest.clips import load_clip_frames
from .ingest.preprocess import Preprocess
from .ingest.table import ClipTable
from .models.swin import build_backbone
from .vocab import ACTIONS

BACKBONE_KEYS = ("backbone", "embed_dim", "depths", "num_heads", "window_size", "patch_size", "stem", "time_bins", "pos_embed",
                 "frames_kept", "crop")  # the input size: a position embedding is built for it


def clip_tensors(table: ClipTable, pre: Preprocess, progress: bool = True, desc: str = "decode clips",
                 dtype: torch.dtype = torch.float16) -> torch.Tensor:
    """Every clip of the table, preprocessed: (clips, C, T, H, W), decoded once per video, into one tensor
    allocated up front (after `resources.require_memory`: a table too large to hold stops before decoding).
    float16, or uint8 for [0, 1] pixels (rounded x 255, from the same float16 values)."""
    from . import resources
    channels = 1 if pre.grayscale else 3
    shape = (len(table), channels, pre.frames_kept, pre.crop, pre.crop)
    item = torch.empty(0, dtype=dtype).element_size()
    resources.require_memory(math.prod(shape) * item, table.root or "the clip table",
                             f"holding {len(table):,} clips of {channels}x{pre.frames_kept}x{pre.crop}x{pre.crop} "
                             f"({desc})", "Train on fewer clips (a larger ft_train_stride, fewer participants) or "
                             "smaller ones (crop, frames_kept, pixel_size), or set MADRI_MEMORY_LIMIT if the figure "
                             "above is wrong.")
    out = torch.empty(shape, dtype=dtype)
    frames = table.blocks["frames"]
    bar = tqdm(total=len(table), desc=desc, unit="clip", disable=not progress)
    keep = pre.keep(frames.shape[1])  # decode to RGB only the frames the model sees
    for video, idx in table.clips.groupby("video", sort=False).indices.items():
        for i, clip in zip(idx, load_clip_frames(Path(video), [frames[i][keep] for i in idx])):
            x = pre(clip).half()
            out[i] = (x.float() * 255).round().to(torch.uint8) if dtype == torch.uint8 else x.to(dtype)
            bar.update()
    bar.close()
    return out


def world() -> tuple[int, int]:
    return (dist.get_rank(), dist.get_world_size()) if dist.is_available() and dist.is_initialized() else (0, 1)


def class_weights(y: np.ndarray, n: int = len(ACTIONS)) -> torch.Tensor:
    """Inverse class frequency, normalised to mean 1 over the classes present; absent classes get 0."""
    counts = np.bincount(y, minlength=n).astype(float)
    w = np.where(counts > 0, 1.0 / np.maximum(counts, 1), 0.0)
    return torch.tensor(w / w[counts > 0].mean(), dtype=torch.float32)


def loss_fn(logits: torch.Tensor, y: torch.Tensor, weights: torch.Tensor | None) -> torch.Tensor:
    """Weighted cross-entropy averaged over the batch's rows (not over the weights), so that the mean
    of DDP shards' losses equals the loss of the whole batch. `y`: class indices, or (rows, classes)
    probabilities (soft targets)."""
    loss = nn.functional.cross_entropy(logits, y, weight=weights, reduction="none")
    return loss.mean()


def device() -> torch.device:
    """This rank's GPU under torchrun (LOCAL_RANK) when there is one, else the CPU."""
    if torch.cuda.is_available():
        return torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
    return torch.device("cpu")


# Training runs in channels-last layout (the conv stem's weights and the clips): the same arithmetic, ~13 % less
# time per step at the CPU default, most of it in the stem's convolution backward (bench/bench_train.py).
# Checkpoints are saved contiguous, so nothing outside training sees the layout.
CHANNELS_LAST = torch.channels_last_3d


def train_step(model: nn.Module, opt: torch.optim.Optimizer, x: torch.Tensor, y: torch.Tensor,
               weights: torch.Tensor | None) -> float:
    model.train()
    dev = next(model.parameters()).device
    x = x.to(dev, torch.float32, memory_format=CHANNELS_LAST)  # one copy: device, dtype and layout
    loss = loss_fn(model(x), y.to(dev), None if weights is None else weights.to(dev))
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return loss.item()


@torch.inference_mode()
def logits(model: nn.Module, X: torch.Tensor, batch: int = 16) -> np.ndarray:
    """(clips, classes) scores of the classifier, in eval mode."""
    model.eval()
    dev = next(model.parameters()).device
    if not len(X):
        return np.zeros((0, len(ACTIONS)), np.float32)
    return torch.cat([model(X[i:i + batch].to(dev).float()).float().cpu() for i in range(0, len(X), batch)]).numpy()


def predict(model: nn.Module, X: torch.Tensor, batch: int = 16) -> np.ndarray:
    return logits(model, X, batch).argmax(1)


def scores(y_true, y_pred) -> dict:
    labels = list(range(len(ACTIONS)))
    present = sorted(set(y_true))
    return {"accuracy": float(np.mean(np.asarray(y_true) == np.asarray(y_pred))) if len(y_true) else float("nan"),
            "macro_f1": float(f1_score(y_true, y_pred, labels=present, average="macro", zero_division=0.0)),
            "confusion": confusion_matrix(y_true, y_pred, labels=labels).tolist()}


def config_id(params: dict) -> str:
    """The resume identity of fine-tuning: a hash of the sections it consumes (`params.identity`)."""
    from .params import identity
    q = identity(params, "finetune")
    return hashlib.sha256(json.dumps(q, sort_keys=True, default=str).encode()).hexdigest()[:12]


def checkpoint_meta(params: dict, model: nn.Module, source: str, run_id: str = "") -> dict:
    """What a checkpoint carries to be used alone: classes, clip length, frame rate, preprocessing (extraction
    builds its own from these), the backbone's configuration, where its weights came from, the MLflow run."""
    return {"classes": list(ACTIONS), "clip_frames": params["clip_frames"], "fps": params["fps"],
            "preprocess": Preprocess.from_params(params).describe(), "config": {k: params[k] for k in BACKBONE_KEYS},
            "weights_source": source, "mlflow_run_id": run_id, "config_id": config_id(params),
            "feature_dim": model.num_features, "params_name": params["name"]}


def save(obj: dict, path: Path) -> None:
    with paths.atomic_write(Path(path)) as tmp:
        torch.save(obj, tmp)


def load_checkpoint(path: Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no checkpoint (run notebook 01 / `python -m madri_core finetune` first)")
    try:  # weights_only: tensors and plain containers only; a pickle that would build objects (run code) is refused
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        raise ValueError(f"{path}: refused: it holds more than tensors and plain values (a pickle that could run "
                         f"code when opened); only load checkpoints written by MADRI") from e
    except Exception as e:
        raise ValueError(f"{path}: not a readable checkpoint ({type(e).__name__}: {e})") from e
    if not isinstance(ck, dict) or "meta" not in ck or "model" not in ck:
        raise ValueError(f"{path}: not a MADRI fine-tuning checkpoint (no meta / model)")
    return ck


def model_from_checkpoint(ck: dict) -> nn.Module:
    cfg = dict(ck["meta"]["config"], weights="")  # older checkpoints lack time_bins / pos_embed: build_backbone's defaults
    model, _ = build_backbone(cfg, len(ck["meta"]["classes"]))
    model.load_state_dict(ck["model"])
    return model.eval()


def lr_lambda(step: int, warmup: int, total: int) -> float:
    """Linear warm-up over `warmup` steps, then a cosine from 1 to 0 at step `total`."""
    if step < warmup:
        return (step + 1) / warmup
    return 0.5 * (1 + math.cos(math.pi * min(step - warmup, total - warmup) / max(total - warmup, 1)))


@contextmanager
def deterministic():
    """PyTorch's deterministic algorithms for the duration (restored after). Swin's relative position
    bias is a gather whose backward on the CPU accumulates in thread order by default: two runs with
    the same seed drifted apart after a few epochs (measured) until this was on."""
    before = torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled()
    torch.use_deterministic_algorithms(True, warn_only=True)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(before[0], warn_only=before[1])


def fit(params: dict, Xtr: torch.Tensor, ytr: np.ndarray, Xva: torch.Tensor, yva: np.ndarray, ckpt_dir: Path,
        run_id: str = "", on_epoch: Callable[[int, dict], None] | None = None, progress: bool = True,
        max_epochs: int | None = None, soft: np.ndarray | None = None) -> dict:
    """Train with AdamW + a schedule + early stopping on validation macro-F1. Writes
    `ckpt_dir/last.pt` (resumable, every epoch) and `ckpt_dir/best.pt` (the best weights + meta).
    `ytr` are the majority labels; with `ft_label: fraction` the targets are `soft` instead, each clip's
    share of frames per action (the clip table's `actions` block). Same seed, same run: deterministic
    algorithms are on while it trains."""
    with deterministic():
        return _fit(params, Xtr, ytr, Xva, yva, ckpt_dir, run_id, on_epoch, progress, max_epochs, soft)


def _select_epoch(model, Xva, yva, state: dict, meta: dict, ep: int, best_path) -> dict:
    """Rank 0, after each epoch: the validation clips' scores; the best checkpoint saved when the macro-F1 beat the
    best so far, else one more epoch without progress."""
    val = scores(yva, predict(model, Xva))
    if val["macro_f1"] > state["best_f1"] + 1e-9:
        state["best_f1"], state["bad"] = val["macro_f1"], 0
        save({"model": contiguous(model.state_dict()), "meta": {**meta, "epoch": ep, "val": val}}, best_path)
    else:
        state["bad"] += 1
    return {"val_accuracy": val["accuracy"], "val_macro_f1": val["macro_f1"]}


def _share_selection(state: dict, size: int) -> None:
    """Under torchrun, rank 0's early-stopping state (epochs without progress, best macro-F1) on every rank."""
    if size > 1:
        flag = torch.tensor([state["bad"], state["best_f1"]], dtype=torch.float64)
        dist.broadcast(flag, 0)
        state["bad"], state["best_f1"] = int(flag[0]), float(flag[1])


def _fit(params, Xtr, ytr, Xva, yva, ckpt_dir, run_id, on_epoch, progress, max_epochs, soft) -> dict:
    """Train until `ft_epochs` (or `max_epochs`) or `ft_patience` epochs without a better validation macro-F1,
    resuming from `ckpt_dir`'s last checkpoint of the same configuration; best and last checkpoints each epoch."""
    rank, size = world()
    targets = _targets(params, ytr, soft)
    torch.manual_seed(params["seed"])
    model, source = build_backbone(params, len(ACTIONS))
    meta = checkpoint_meta(params, model, source, run_id)
    opt = torch.optim.AdamW(model.parameters(), lr=params["ft_lr"], weight_decay=params["ft_weight_decay"])
    epochs = params["ft_epochs"]
    bs = max(1, params["ft_batch_size"] // size)
    ds = TensorDataset(Xtr, targets)
    per_rank = -(-len(ds) // size)  # what DistributedSampler gives each rank
    drop_last = per_rank > bs  # a partial last batch is dropped unless it is the only one
    sched = _scheduler(params, opt, per_rank // bs if drop_last else 1)
    state = {"epoch": 0, "best_f1": -1.0, "bad": 0, "history": []}
    last, best_path = paths.checkpoint_in(ckpt_dir, "last"), paths.checkpoint_in(ckpt_dir, "best")
    if last.exists():
        state = _resume(last, meta, model, opt, sched, run_id, rank == 0 and progress) or state
    weights = class_weights(ytr) if params["ft_class_weights"] else None
    dev = device()
    model.to(dev, memory_format=CHANNELS_LAST)
    net = model
    if size > 1:
        net = nn.parallel.DistributedDataParallel(model, device_ids=[dev.index] if dev.type == "cuda" else None)
    g = torch.Generator().manual_seed(params["seed"])
    sampler = DistributedSampler(ds, size, rank, shuffle=True, seed=params["seed"]) if size > 1 else RandomSampler(ds, generator=g)
    jitter = params["ft_crop_jitter"]
    stop_at = min(epochs, max_epochs or epochs)
    while state["epoch"] < stop_at and state["bad"] < params["ft_patience"]:
        ep = state["epoch"] + 1
        torch.manual_seed(params["seed"] * 1000 + ep)  # stochastic depth: the same draws after a resume
        if size > 1:
            sampler.set_epoch(ep)
        else:
            g.manual_seed(params["seed"] * 1000 + ep)  # the same order after a resume
        loader = DataLoader(ds, batch_size=bs, sampler=sampler, drop_last=drop_last)
        losses = _train_epoch(params, net, opt, sched, loader, weights, g,
                              tqdm_args={"desc": f"epoch {ep}/{epochs}", "disable": not progress or rank})
        tr_loss = float(np.mean(losses)) if losses else float("nan")
        metrics = {"train_loss": tr_loss, "lr": opt.param_groups[0]["lr"]}
        if rank == 0:
            metrics.update(_select_epoch(model, center(Xva, jitter) if jitter else Xva, yva, state, meta, ep, best_path))
        _share_selection(state, size)
        if params["ft_schedule"] == "plateau":
            sched.step(state["best_f1"])
        state["epoch"] = ep
        state["history"].append(metrics)
        if rank == 0:
            save({"model": contiguous(model.state_dict()), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                   "state": state, "meta": meta}, last)
            if on_epoch:
                on_epoch(ep, metrics)
            if progress:
                print(f"epoch {ep}: " + ", ".join(f"{k} {v:.4f}" for k, v in metrics.items()), flush=True)
    return {"state": state, "meta": meta, "best": best_path, "last": last}


def _targets(params, ytr, soft):
    """The training targets: class indices, or (`ft_label: fraction`) each clip's action fractions."""
    if params["ft_label"] == "fraction":
        if soft is None or len(soft) != len(ytr):
            raise ValueError("ft_label: fraction needs the training clips' action fractions (the clip table's `actions` block)")
        return torch.as_tensor(np.asarray(soft, np.float32))
    return torch.tensor(np.asarray(ytr), dtype=torch.long)


def _scheduler(params, opt, per_epoch: int):
    """Cosine with warm-up, stepped every batch (`per_epoch` batches an epoch), or halving on a validation plateau."""
    if params["ft_schedule"] == "cosine":
        warm, total = params["ft_warmup_epochs"] * per_epoch, max(params["ft_epochs"] * per_epoch, 1)
        return torch.optim.lr_scheduler.LambdaLR(opt, lambda i: lr_lambda(i, warm, total))
    return torch.optim.lr_scheduler.ReduceLROnPlateau(opt, mode="max", factor=0.5, patience=3)


def _resume(last: Path, meta: dict, model, opt, sched, run_id, say: bool) -> dict | None:
    """The training state of `last` loaded into model, optimiser and scheduler when it has this configuration
    (`config_id`), else None (start afresh)."""
    ck = load_checkpoint(last)
    if ck["meta"]["config_id"] != meta["config_id"]:
        return None
    model.load_state_dict(ck["model"])
    opt.load_state_dict(ck["optimizer"])
    sched.load_state_dict(ck["scheduler"])
    meta["mlflow_run_id"] = run_id or ck["meta"]["mlflow_run_id"]
    if say:
        print(f"resuming from {last} after epoch {ck['state']['epoch']}")
    return ck["state"]


def _train_epoch(params, net, opt, sched, loader, weights, g, tqdm_args: dict) -> list[float]:
    """One pass over `loader`, augmented (crop, colour, time reversal: drawn from `g`); each batch's loss."""
    jitter, reversal = params["ft_crop_jitter"], reversal_map(params["ft_time_reversal"])
    losses = []
    for xb, yb in tqdm(loader, unit="batch", leave=False, **tqdm_args):
        if jitter:
            xb = random_crop(xb, jitter, g)
        if params["ft_color_jitter"]:
            xb = color_jitter(xb, params["ft_color_jitter"], g)
        if params["ft_time_reversal"]:
            xb, yb = time_reversal(xb, yb, reversal, g)
        losses.append(train_step(net, opt, xb, yb, weights))
        if params["ft_schedule"] == "cosine":
            sched.step()
    return losses


def adopt(params: dict, ckpt_dir: Path) -> dict:
    """`ft_from`: the run `params["ft_from"]`'s finished fine-tuning instead of a new one. Its `best.pt` and
    `last.pt` are copied into `ckpt_dir` (each atomically, only when their bytes differ: a re-run, or the other
    run fine-tuned again, ends with the same files) after checking that it was trained on the clips and the
    preprocessing these parameters ask for. Returns what `fit` returns."""
    import shutil

    from .features import file_sha, preprocess_of
    other = params["ft_from"]
    src = paths.finetune_dir(other)
    best, last = paths.checkpoint_in(src, "best"), paths.checkpoint_in(src, "last")
    if not best.is_file() or not last.is_file():
        raise FileNotFoundError(f"{best}: the run {other!r} named by ft_from has no finished fine-tuning to take "
                                f"(fine-tune it first: `python -m madri_core ablate --params {other}.yaml`)")
    preprocess_of(load_checkpoint(best), params, best)  # the same clip and preprocessing, or a clear error
    Path(ckpt_dir).mkdir(parents=True, exist_ok=True)
    mine = {}
    for which, path in (("best", best), ("last", last)):
        dst = paths.checkpoint_in(ckpt_dir, which)
        if not dst.exists() or file_sha(dst) != file_sha(path):
            with paths.atomic_write(dst) as tmp:
                shutil.copyfile(path, tmp)
        mine[which] = dst
    ck = load_checkpoint(mine["last"])
    return {"state": ck["state"], "meta": ck["meta"], "best": mine["best"], "last": mine["last"]}


def contiguous(state: dict) -> dict:
    """A state dict's tensors on the CPU in the default layout (safetensors and other readers expect it)."""
    return {k: v.cpu().contiguous() for k, v in state.items()}


def random_crop(x: torch.Tensor, jitter: int, g: torch.Generator) -> torch.Tensor:
    """B C T H W prepared with `jitter` extra pixels on each side -> a random crop of the base size."""
    h, w = x.shape[-2] - 2 * jitter, x.shape[-1] - 2 * jitter
    i, j = (int(v) for v in torch.randint(0, 2 * jitter + 1, (2,), generator=g))
    return x[..., i:i + h, j:j + w]


def color_jitter(x: torch.Tensor, amount: float, g: torch.Generator) -> torch.Tensor:
    """Per clip and channel, a random gain in [1 - a, 1 + a] and offset in [-a, a] (normalised units):
    people's clothes and the lighting change between participants, the actions do not."""
    b, c = x.shape[:2]
    gain = 1 + (torch.rand(b, c, 1, 1, 1, generator=g) * 2 - 1) * amount
    off = (torch.rand(b, c, 1, 1, 1, generator=g) * 2 - 1) * amount
    return x.float() * gain + off


def reversal_map(pairs: list) -> torch.Tensor:
    """Class index -> the class a clip of it shows when played backwards (itself unless paired)."""
    m = torch.arange(len(ACTIONS))
    for a, b in pairs:
        m[ACTIONS.index(a)], m[ACTIONS.index(b)] = ACTIONS.index(b), ACTIONS.index(a)
    return m


def time_reversal(x: torch.Tensor, y: torch.Tensor, mapping: torch.Tensor, g: torch.Generator):
    """Each clip (B C T H W) played backwards with probability 1/2, its label mapped to the action it
    then shows (placing played backwards is picking up): the pair differs only in the order of frames,
    so the network has to use the order. `y`: class indices or (B, classes) shares."""
    flip = torch.rand(len(x), generator=g) < 0.5
    if not flip.any():
        return x, y
    x, y = x.clone(), y.clone()
    x[flip] = x[flip].flip(2)
    if y.dim() == 1:
        y[flip] = mapping[y[flip]]
    else:
        inv = torch.argsort(mapping)  # shares: column c of the new target is column mapping^-1(c) of the old
        y[flip] = y[flip][:, inv]
    return x, y


def center(x: torch.Tensor, jitter: int) -> torch.Tensor:
    return x[..., jitter:x.shape[-2] - jitter, jitter:x.shape[-1] - jitter]
