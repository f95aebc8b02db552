"""What the notebooks call: each stage loads its inputs from the previous stages' outputs (paths.py),
does its work, logs to the active MLflow run and returns a small dict the notebook records."""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pandas as pd

from . import modalities, paths
from .ingest import table as tables
from .ingest.preprocess import Preprocess

SPLITS = ("train", "val", "test")


def data_root(p: dict) -> Path:
    d = Path(p["data_dir"])
    return d if d.is_absolute() else (paths.ROOT / d).resolve()


def clip_table(p: dict, progress: bool = True, **override) -> tables.ClipTable:
    """The clip table of the run's dataset; broken inputs stop the run with every error listed."""
    q = {**p, **override}
    t = tables.load(data_root(q), q, progress=progress)
    errs = t.errors()
    if len(errs):
        raise ValueError(f"{len(errs)} broken input(s) in {data_root(q)} (run `python -m madri_core prepare "
                         "--data ...` for the full report):\n" + "\n".join(errs.reason.head(10)))
    return t


def split_of(clips: pd.DataFrame, p: dict) -> np.ndarray:
    s = np.full(len(clips), "", dtype=object)
    for name in SPLITS:
        s[clips.participant.isin(p[f"{name}_participants"]).to_numpy()] = name
    return s


# ---------------------------------------------------------------- 01 fine-tuning
def finetune(p: dict, run_id: str = "", progress: bool = True, max_epochs: int | None = None) -> dict:
    import mlflow
    import torch

    from . import finetune as ft
    from . import report
    from .grammar import DECODINGS, Grammar
    from .grammar import sequences as grammar_sequences
    from .vocab import ACTIONS
    jitter = p["ft_crop_jitter"]
    pre = Preprocess(p["resize"], p["crop"] + 2 * jitter, p["frames_kept"])
    train_t = clip_table(p, progress, clip_stride=p["ft_train_stride"])
    train_t = train_t.subset(split_of(train_t.clips, p) == "train")
    eval_t = clip_table(p, progress)
    split = split_of(eval_t.clips, p)
    val_t, test_t = eval_t.subset(split == "val"), eval_t.subset(split == "test")
    # the task's script, learnt from the training participants' clip labels, decodes each episode (fitted
    # first: training participants without a normal episode fail here, before any training)
    try:
        gram = Grammar.fit(grammar_sequences(eval_t.clips[split == "train"]), len(ACTIONS), p["grammar_smoothing"])
    except ValueError as e:
        raise ValueError(f"{data_root(p)}, train_participants {p['train_participants']}: {e}") from e
    Xtr = ft.clip_tensors(train_t, pre, progress, "decode train clips")
    Xva = ft.clip_tensors(val_t, pre, progress, "decode val clips")
    ytr, yva = train_t.clips.action_idx.to_numpy(), val_t.clips.action_idx.to_numpy()
    rank, _ = ft.world()
    logging = rank == 0 and mlflow.active_run() is not None  # under torchrun only rank 0 logs and saves
    if logging:
        mlflow.log_params({"train_clips": len(Xtr), "val_clips": len(Xva)})
    t0 = time.perf_counter()
    out = ft.fit(p, Xtr, ytr, Xva, yva, paths.finetune_dir(p["name"]), run_id,
                 on_epoch=(lambda ep, m: mlflow.log_metrics(m, step=ep)) if logging else None, progress=progress,
                 max_epochs=max_epochs, soft=train_t.blocks["actions"])
    train_s = time.perf_counter() - t0
    if rank != 0:
        return {"state": out["state"]}
    print(f"backbone: {out['meta']['weights_source']}")
    mlflow.set_tag("weights_source", out["meta"]["weights_source"])
    best = ft.load_checkpoint(out["best"])
    model = ft.model_from_checkpoint(best)
    del Xtr
    Xte = ft.clip_tensors(test_t, Preprocess(p["resize"], p["crop"], p["frames_kept"]), progress, "decode test clips")
    if jitter:
        Xva = ft.center(Xva, jitter)
    gram.save(paths.finetune_dir(p["name"]) / "grammar.json")
    lg = {"val": ft.logits(model, Xva), "test": ft.logits(model, Xte)}
    y = {"val": yva, "test": test_t.clips.action_idx.to_numpy()}
    clips = {"val": val_t.clips, "test": test_t.clips}
    pred = {}
    for name in ("val", "test"):
        pred[name] = lg[name].argmax(1)
        for how in DECODINGS:
            pred[f"{name}_{how}"] = gram.decode(clips[name], lg[name], how)
        # the script alone, no video: each clip gets the likeliest action at its place in the episode
        pred[f"{name}_script"] = gram.decode(clips[name], np.zeros_like(lg[name]), "online")
    res = {k: ft.scores(y[k.split("_")[0]], v) for k, v in pred.items()}
    val, test = res["val"], res["test"]
    metrics = {"best_val_macro_f1": val["macro_f1"], "best_val_accuracy": val["accuracy"],
               "test_macro_f1": test["macro_f1"], "test_accuracy": test["accuracy"],
               "best_epoch": best["meta"]["epoch"], "train_s": train_s}
    for k, r in res.items():
        name, _, how = k.partition("_")
        if how:
            metrics.update({f"{name}_macro_f1_{how}": r["macro_f1"], f"{name}_accuracy_{how}": r["accuracy"]})
    mlflow.log_metrics(metrics)
    fig = report.confusion({"validation, single clip": val["confusion"], "held-out test, single clip": test["confusion"],
                            "validation, decoded online": res["val_online"]["confusion"],
                            "held-out test, decoded online": res["test_online"]["confusion"]})
    fig.savefig(paths.finetune_dir(p["name"]) / "confusion.png", dpi=110, bbox_inches="tight")
    mlflow.log_figure(fig, "confusion.png")
    tl = report.action_timelines(test_t.clips, {"true": y["test"], "single clip": pred["test"],
                                                "decoded online": pred["test_online"]})
    tl.savefig(paths.finetune_dir(p["name"]) / "timelines.png", dpi=110, bbox_inches="tight")
    mlflow.log_figure(tl, "timelines.png")
    mlflow.log_artifact(str(out["best"]), "checkpoint")
    mlflow.log_artifact(str(paths.finetune_dir(p["name"]) / "grammar.json"), "checkpoint")
    hist = pd.DataFrame(out["state"]["history"])
    label = {"": "single clip", "script": "script alone (no video)"}
    decoded = pd.DataFrame([{"split": k.partition("_")[0], "decoding": label.get(k.partition("_")[2], k.partition("_")[2]),
                             "macro_f1": r["macro_f1"], "accuracy": r["accuracy"]} for k, r in res.items()])
    return {"epochs": int(out["state"]["epoch"]), "best_epoch": int(best["meta"]["epoch"]),
            "val_macro_f1": val["macro_f1"], "val_accuracy": val["accuracy"], "test_macro_f1": test["macro_f1"],
            "test_accuracy": test["accuracy"],
            **{f"{name}_macro_f1_{how}": res[f"{name}_{how}"]["macro_f1"] for name in ("val", "test") for how in DECODINGS},
            "decoding": decoded, "train_clips": int(len(ytr)), "val_clips": int(len(yva)),
            "test_clips": int(len(test_t)), "history": hist, "val_confusion": val["confusion"],
            "test_confusion": test["confusion"], "weights_source": out["meta"]["weights_source"],
            "train_s": train_s, "figure": fig, "timelines": tl}


# ---------------------------------------------------------------- 02 extraction
def extract(p: dict, run_id: str = "", progress: bool = True, rank: int = 0, world: int = 1) -> dict:
    """Features of every clip into the feature cache (reused when checkpoint, preprocessing and clip
    table are unchanged). With world > 1, this rank extracts its shard; rank 0 merges all shards."""
    import torch

    from . import features as fx
    from . import finetune as ft
    ckpt = paths.finetune_dir(p["name"]) / "best.pt"
    model = ft.model_from_checkpoint(ft.load_checkpoint(ckpt)).to(ft.device())
    pre = Preprocess(p["resize"], p["crop"], p["frames_kept"])
    t = clip_table(p, progress)
    out = fx.cache_path(ckpt, pre, t)
    if out.exists():
        print(f"features reused: {out}")
        info = json.loads(str(np.load(out)["info"]))
        return {"cache": str(out), "reused": True, **info}
    rows = fx.shard_of(t, rank, world)
    mode = p["extract_mode"]
    choice = None
    if mode == "auto":
        sample = torch.stack([pre(c) for c in _first_clips(t, p["extract_batch"])])
        choice = fx.choose_mode(model, sample)
        mode = choice["mode"]
        print("inference modes (s per clip, min cosine to fp32): " + ", ".join(
            f"{m} {v['s_per_clip']:.4f} / {v['min_cosine']:.5f}" for m, v in choice["timings"].items()) + f" -> {mode}")
    feats, timing = fx.extract(model, t, pre, p["extract_batch"], mode, rows, progress)
    info = {**timing, "shard_clips": timing["clips"], "mode": mode, "clips": len(t), "dim": int(feats.shape[1]),
            "world": world, "mode_timings": choice["timings"] if choice else {}}
    if world == 1:
        fx.save_features(out, t.clips.clip_id, feats, info)
    else:
        shard = out.with_name(out.stem + f".shard{rank}of{world}.npz")
        fx.save_features(shard, t.clips.clip_id.iloc[rows], feats, info)
        if torch.distributed.is_initialized():
            torch.distributed.barrier()
        if rank == 0:
            merge_shards(out, t, world, info)
    try:
        import mlflow
        if mlflow.active_run():
            mlflow.log_metrics({"s_per_clip_total": timing["s_per_clip_total"],
                                "s_per_clip_model": timing["s_per_clip_model"], "clips_per_s": timing["clips_per_s"]})
            mlflow.log_params({"inference_mode": mode, "feature_dim": int(feats.shape[1]), "clips": len(t)})
    except ImportError:
        pass
    return {"cache": str(out), "reused": False, **info}


def merge_shards(out: Path, t: tables.ClipTable, world: int, info: dict) -> None:
    shards = [out.with_name(out.stem + f".shard{r}of{world}.npz") for r in range(world)]
    missing = [s for s in shards if not s.exists()]
    if missing:
        raise FileNotFoundError(f"feature shard(s) missing: {missing}")
    ids, feats = [], []
    for s in shards:
        z = np.load(s)
        ids += list(z["clip_id"])
        feats.append(z["features"])
    index = {c: i for i, c in enumerate(ids)}
    merged = np.concatenate(feats)[[index[c] for c in t.clips.clip_id]]
    from .features import save_features
    save_features(out, t.clips.clip_id, merged, info)
    for s in shards:
        s.unlink()


def _first_clips(t: tables.ClipTable, n: int):
    from .ingest.clips import load_clip_frames
    first = t.clips.video.iloc[0]
    idx = np.flatnonzero(t.clips.video.to_numpy() == first)[:n]
    return list(load_clip_frames(Path(first), [t.blocks["frames"][i] for i in idx]))


def feature_table(p: dict, progress: bool = False) -> tables.ClipTable:
    """The clip table with the `vision` block from the feature cache."""
    from . import features as fx
    ckpt = paths.finetune_dir(p["name"]) / "best.pt"
    t = clip_table(p, progress)
    path = fx.cache_path(ckpt, Preprocess(p["resize"], p["crop"], p["frames_kept"]), t)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no features for this checkpoint and clip table; run notebook 02 first")
    t.blocks["vision"] = fx.load_features(path, t)
    return t


# ---------------------------------------------------------------- 03 / 04 detectors
def make_detector(p: dict, model: str, blocks: dict, progress: bool = True):
    from .detectors import FeatureAEDetector, SklearnDetector
    if model in modalities.REFERENCE:
        return SklearnDetector(model, seed=p["seed"])
    if len(blocks) == 1:
        arch = dict(bottleneck=p["ae_single_bottleneck"], enc_layers=p["ae_single_layers"],
                    dec_layers=p["ae_single_layers"], lr=p["ae_single_lr"])
    else:
        arch = dict(bottleneck=p["ae_multi_bottleneck"], enc_layers=p["ae_multi_enc_layers"],
                    dec_layers=p["ae_multi_dec_layers"], lr=p["ae_multi_lr"])
    return FeatureAEDetector(**arch, dropout=p["ae_dropout"], weight_decay=p["ae_weight_decay"], epochs=p["ae_epochs"],
                             batch_size=p["ae_batch_size"], patience=p["ae_patience"], seed=p["seed"], blocks=blocks,
                             progress=progress)


def train_detector(p: dict, model: str, progress: bool = True) -> dict:
    """Fit one feature detector on normal clips of normal training videos; score val and test clips."""
    import mlflow
    t = feature_table(p)
    names = modalities.parse(model)
    missing = [b for b in names if b not in t.blocks]
    if missing:
        raise ValueError(f"model {model!r} needs the {missing[0]!r} block, which this dataset lacks")
    X = np.hstack([t.blocks[b] for b in names])
    ok = np.isfinite(X).all(1)
    split = split_of(t.clips, p)
    normal_video = (t.clips.anomaly_type == "").to_numpy()
    excluded = {s: int(((split == s) & ~ok).sum()) for s in SPLITS}
    if sum(excluded.values()):
        print(f"left out (incomplete {'+'.join(names)}): {excluded}")
    tr = ok & (split == "train") & normal_video
    va = ok & (split == "val") & normal_video
    det = make_detector(p, model, {b: t.blocks[b].shape[1] for b in names}, progress)
    mlflow.log_params({"model": model, "input_dim": X.shape[1], "train_clips": int(tr.sum()), "val_clips": int(va.sum()),
                       **{f"excluded_{s}": v for s, v in excluded.items()}, **getattr(det, "config", {})})
    t0 = time.perf_counter()
    det.fit(X[tr], X[va])
    fit_s = time.perf_counter() - t0
    keep = ok & np.isin(split, ("val", "test"))
    extra = {}
    if hasattr(det, "block_errors"):
        extra = {f"err_{k}": v for k, v in det.block_errors(X[keep]).items()}
        for k, h in enumerate(det.history_["val_loss"]):
            mlflow.log_metrics({"train_loss": det.history_["train_loss"][k], "val_loss": h}, step=k + 1)
    return finish_detector(p, model, det, t.clips[keep], det.decision_function(X[keep]), split[keep], fit_s, extra)


def finish_detector(p: dict, model: str, det, clips: pd.DataFrame, scores: np.ndarray, split: np.ndarray,
                    fit_s: float, extra: dict | None = None) -> dict:
    """Save the detector and its clip scores; thresholds from normal val clips; metrics to MLflow."""
    import mlflow

    from . import report
    from .scoring import fit_threshold
    out = paths.model_dir(p["name"], model)
    out.mkdir(parents=True, exist_ok=True)
    det.save(out / "detector.joblib")
    df = clips[["clip_id", "episode", "participant", "anomaly_type", "clip", "start_s", "end_s", "onset_s",
                "anomaly", "action"]].copy()
    df["split"], df["score"] = split, scores
    for k, v in (extra or {}).items():
        df[k] = v
    normal_val = df[(df.split == "val") & (df.anomaly_type == "")].score
    thr = fit_threshold(normal_val, "percentile", p["threshold_percentile"])
    thr_k = fit_threshold(normal_val, "mean_std", k=p["threshold_k"])
    df["alarm"] = df.score > thr
    df.to_parquet(out / "scores.parquet", index=False)
    metrics = report.model_metrics(p, model, df, thr, thr_k)
    metrics.to_csv(out / "metrics.csv", index=False)
    main = metrics[metrics.kind == "all"].set_index("eval_set")
    for es, row in main.iterrows():
        mlflow.log_metrics({f"{es}/{k}": float(row[k]) for k in ("auroc", "aupr", "f1_paper", "f1_deploy",
                                                                "delay_s", "false_alarms_per_min") if np.isfinite(row[k])})
    mlflow.log_metrics({"threshold_percentile": thr, "threshold_mean_std": thr_k, "fit_s": fit_s})
    mlflow.log_artifact(str(out / "scores.parquet"))
    return {"model": model, "threshold": thr, "fit_s": fit_s, "metrics": metrics,
            "auroc_paper": float(main.loc["paper", "auroc"]), "auroc_full": float(main.loc["full", "auroc"])}


def pixel_baseline(p: dict, progress: bool = True) -> dict:
    """The full-video baseline: grayscale pixel clips, 3D-conv autoencoder, the same scoring."""
    import mlflow
    import torch

    from . import report
    from .detectors import PixelAEDetector
    from .finetune import clip_tensors
    t = clip_table(p, progress)
    pre = Preprocess(p["pixel_size"], p["pixel_size"], p["pixel_frames"], grayscale=True, normalize=False)
    split = split_of(t.clips, p)
    normal_video = (t.clips.anomaly_type == "").to_numpy()
    use = np.isin(split, SPLITS)
    X = (clip_tensors(t.subset(use), pre, progress, "decode pixel clips").float() * 255).round().to(torch.uint8)
    split, normal_video, clips = split[use], normal_video[use], t.clips[use].reset_index(drop=True)
    tr, va = (split == "train") & normal_video, (split == "val") & normal_video
    det = PixelAEDetector(p["pixel_channels"], p["pixel_lr"], p["pixel_epochs"], p["pixel_batch_size"],
                          p["ae_patience"], p["seed"], progress=progress)
    mlflow.log_params({"model": "pixel_baseline", "input": f"1x{p['pixel_frames']}x{p['pixel_size']}x{p['pixel_size']}",
                       "train_clips": int(tr.sum()), "val_clips": int(va.sum()), "channels": str(p["pixel_channels"])})
    t0 = time.perf_counter()
    det.fit(X[torch.from_numpy(tr)], X[torch.from_numpy(va)])
    fit_s = time.perf_counter() - t0
    for k, h in enumerate(det.history_["val_loss"]):
        mlflow.log_metrics({"train_loss": det.history_["train_loss"][k], "val_loss": h}, step=k + 1)
    keep = np.isin(split, ("val", "test"))
    t1 = time.perf_counter()
    scores = det.decision_function(X[torch.from_numpy(keep)])
    score_s = (time.perf_counter() - t1) / max(int(keep.sum()), 1)
    test_anom = np.flatnonzero((split == "test") & clips.anomaly.to_numpy())
    show = X[[int(test_anom[0]) if len(test_anom) else 0]]
    fig = report.pixel_grid(show.float().numpy() / 255, det.reconstruct(show))
    mlflow.log_figure(fig, "reconstruction_grid.png")
    mlflow.log_metrics({"score_s_per_clip": score_s, "epochs_run": len(det.history_["train_loss"])})
    res = finish_detector(p, "pixel_baseline", det, clips[keep], scores, split[keep], fit_s)
    res.update({"figure": fig, "epochs": len(det.history_["train_loss"]), "score_s_per_clip": score_s})
    return res


# ---------------------------------------------------------------- 05 comparison
def compare(p: dict) -> dict:
    """Collect every model's scores: metrics.csv, roc.png, error traces, KDEs, the printed table."""
    import mlflow

    from . import report
    run = paths.run_dir(p["name"])
    found = [m for m in p["models"] if (paths.model_dir(p["name"], m) / "scores.parquet").exists()]
    if not found:
        raise FileNotFoundError(f"no model scores under {run / 'models'}: run notebooks 03 and 04 first")
    lost = [m for m in p["models"] if m not in found]
    scores = {m: pd.read_parquet(paths.model_dir(p["name"], m) / "scores.parquet") for m in found}
    metrics = pd.concat([pd.read_csv(paths.model_dir(p["name"], m) / "metrics.csv") for m in found], ignore_index=True)
    tmp = run / "metrics.csv.tmp"
    metrics.to_csv(tmp, index=False)
    tmp.replace(run / "metrics.csv")
    figs = {"roc.png": report.roc_figure(scores), "error_traces.png": report.error_traces(scores),
            "kde.png": report.kde_figure(scores)}
    for name, fig in figs.items():
        fig.savefig(run / name, dpi=110, bbox_inches="tight")
        mlflow.log_figure(fig, name)
    mlflow.log_artifact(str(run / "metrics.csv"))
    summary = report.summary_table(metrics)
    for _, r in summary.iterrows():
        mlflow.log_metrics({f"{r.eval_set}/auroc/{modalities.metric_name(r.model)}": r.auroc})
    return {"models": found, "missing": lost, "metrics": metrics, "summary": summary, "figures": figs}
