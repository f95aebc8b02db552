"""Notebook 01: fine-tune the backbone, fit the task's script, score val and test clips."""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import pandas as pd

from .. import paths, tracking
from ..ingest.preprocess import Preprocess
from .data import clip_table, data_root, publish, split_of

DECODING_LABELS = {"": "single clip", "online": "online", "offline": "offline", "script": "script alone (no video)"}


@dataclass
class FinetuneResult:
    epochs: int
    best_epoch: int
    weights_source: str
    metrics: dict          # val_/test_ macro_f1 and accuracy, single clip and per decoding (`_online`, ...)
    counts: dict           # train_clips, val_clips, test_clips
    decoding: pd.DataFrame  # split x decoding -> macro_f1, accuracy
    history: pd.DataFrame   # one row per epoch
    confusion: object       # matplotlib figures
    timelines: object


def run(p: dict, run_id: str = "", progress: bool = True, max_epochs: int | None = None) -> FinetuneResult | None:
    """Train (or resume) and evaluate; under torchrun, ranks other than 0 train and return None."""
    from .. import finetune
    from .. import report
    from ..grammar import Grammar
    from ..grammar import sequences as grammar_sequences
    from ..vocab import ACTIONS
    jitter = p["ft_crop_jitter"]
    pre = Preprocess(p["resize"], p["crop"] + 2 * jitter, p["frames_kept"])
    eval_t = clip_table(p, progress)
    split = split_of(eval_t.clips, p)
    val_t = eval_t.subset((split == "val") & _usable(p, eval_t.clips))
    test_t = eval_t.subset(split == "test")
    # the task's script, learnt from the training participants' clip labels, decodes each episode (fitted
    # first: training participants without a normal episode fail here, before any training)
    try:
        gram = Grammar.fit(grammar_sequences(eval_t.clips[split == "train"]), len(ACTIONS), p["grammar_smoothing"])
    except ValueError as e:
        raise ValueError(f"{data_root(p)}, train_participants {p['train_participants']}: {e}") from e
    yva = val_t.clips.action_idx.to_numpy()
    out, Xva, n_train, train_s = _train_or_adopt(p, pre, val_t, run_id, progress, max_epochs)
    if finetune.world()[0] != 0:
        return None
    print(f"backbone: {out['meta']['weights_source']}")
    tracking.set_tag("weights_source", out["meta"]["weights_source"])
    best = finetune.load_checkpoint(out["best"])
    model = finetune.model_from_checkpoint(best)
    centred = Preprocess(p["resize"], p["crop"], p["frames_kept"])  # the test clips uncropped by any jitter
    Xte = finetune.clip_tensors(test_t, centred, progress, "decode test clips")
    if jitter:
        Xva = finetune.center(Xva, jitter)
    gram.save(paths.grammar_file(p["name"]))
    y = {"val": yva, "test": test_t.clips.action_idx.to_numpy()}
    pred = _predictions(gram, {"val": val_t.clips, "test": test_t.clips},
                        {"val": finetune.logits(model, Xva), "test": finetune.logits(model, Xte)})
    res = {k: finetune.scores(y[k.split("_")[0]], v) for k, v in pred.items()}
    metrics, rows = _decoding_metrics(res)
    best_names = {"val_macro_f1": "best_val_macro_f1", "val_accuracy": "best_val_accuracy"}  # the best epoch's
    tracking.log_metrics({**{best_names.get(k, k): v for k, v in metrics.items()},
                          "best_epoch": best["meta"]["epoch"], "train_s": train_s})
    fig = report.confusion({"validation, single clip": res["val"]["confusion"],
                            "held-out test, single clip": res["test"]["confusion"],
                            "validation, decoded online": res["val_online"]["confusion"],
                            "held-out test, decoded online": res["test_online"]["confusion"]})
    publish(fig, paths.finetune_figure(p["name"], "confusion.png"))
    tl = report.action_timelines(test_t.clips, {"true": y["test"], "single clip": pred["test"],
                                                "decoded online": pred["test_online"]})
    publish(tl, paths.finetune_figure(p["name"], "timelines.png"))
    tracking.log_artifact(out["best"], "checkpoint")
    tracking.log_artifact(paths.grammar_file(p["name"]), "checkpoint")
    return FinetuneResult(epochs=int(out["state"]["epoch"]), best_epoch=int(best["meta"]["epoch"]),
                          weights_source=out["meta"]["weights_source"], metrics=metrics,
                          counts={"train_clips": n_train, "val_clips": int(len(yva)), "test_clips": int(len(test_t))},
                          decoding=pd.DataFrame(rows), history=pd.DataFrame(out["state"]["history"]),
                          confusion=fig, timelines=tl)


def _usable(p: dict, clips) -> pd.Series | bool:
    """The clips fine-tuning learns from: ft_episodes "normal" trains (and selects its epoch) on normal episodes
    only."""
    return clips.anomaly_type == "" if p["ft_episodes"] == "normal" else True


def _train_or_adopt(p: dict, pre, val_t, run_id: str, progress: bool, max_epochs: int | None):
    """The backbone: trained (or resumed) on the training participants' clips (decoded before the validation
    clips), or with ft_from another run's, nothing trained here. Returns finetune.fit's result, the validation
    clips' tensors, the number of training clips and the seconds it took."""
    from .. import finetune
    yva = val_t.clips.action_idx.to_numpy()
    if p["ft_from"]:  # another run's backbone, scored on this run's participants
        Xva = finetune.clip_tensors(val_t, pre, progress, "decode val clips")
        tracking.log_params({"train_clips": 0, "val_clips": len(Xva)})
        t0 = time.perf_counter()
        out = finetune.adopt(p, paths.finetune_dir(p["name"]))
        print(f"fine-tuning taken from the run {p['ft_from']!r} (ft_from): {out['best']}")
        tracking.set_tag("ft_from", p["ft_from"])
        return out, Xva, 0, time.perf_counter() - t0
    train_t = clip_table(p, progress, clip_stride=p["ft_train_stride"])
    train_t = train_t.subset((split_of(train_t.clips, p) == "train") & _usable(p, train_t.clips))
    Xtr = finetune.clip_tensors(train_t, pre, progress, "decode train clips")
    Xva = finetune.clip_tensors(val_t, pre, progress, "decode val clips")
    tracking.log_params({"train_clips": len(Xtr), "val_clips": len(Xva)})
    t0 = time.perf_counter()
    out = finetune.fit(p, Xtr, train_t.clips.action_idx.to_numpy(), Xva, yva, paths.finetune_dir(p["name"]), run_id,
                 on_epoch=lambda ep, m: tracking.log_metrics(m, step=ep), progress=progress,
                 max_epochs=max_epochs, soft=train_t.blocks["actions"])
    return out, Xva, int(len(Xtr)), time.perf_counter() - t0


def _predictions(gram, clips: dict, logits: dict) -> dict:
    """Each split's actions: the single clip's argmax, each grammar decoding of the logits, and the script alone
    (no video: each clip gets the likeliest action at its place in the episode)."""
    from ..grammar import DECODINGS
    pred = {}
    for name in clips:
        pred[name] = logits[name].argmax(1)
        for how in DECODINGS:
            pred[f"{name}_{how}"] = gram.decode(clips[name], logits[name], how)
        pred[f"{name}_script"] = gram.decode(clips[name], np.zeros_like(logits[name]), "online")
    return pred


def _decoding_metrics(res: dict) -> tuple[dict, list]:
    """Macro-F1 and accuracy per split and decoding: as MLflow metrics, and as the decoding table's rows."""
    metrics, rows = {}, []
    for k, r in res.items():
        name, _, how = k.partition("_")
        suffix = f"_{how}" if how else ""
        metrics.update({f"{name}_macro_f1{suffix}": r["macro_f1"], f"{name}_accuracy{suffix}": r["accuracy"]})
        rows.append({"split": name, "decoding": DECODING_LABELS[how], "macro_f1": r["macro_f1"], "accuracy": r["accuracy"]})
    return metrics, rows
