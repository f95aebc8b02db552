"""The study's analysis: every finished run's clip scores pooled over folds and seeds, matched AUROC per model and
per failure kind with intervals from resampling videos, the paired claims, the threshold curve."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from .. import events, modalities, paths, scoring, tracking
from .plan import detector_seeds, backbone_seeds, plan, run_name

# (a, b, the paper's AUROC of a minus b): the MADRI paper's ROC AUCs (Ribeiro et al., CITATION.cff; pixel 0.64,
# vision 0.70, vision+scene graph 0.60, vision+sensor 0.78, all 0.79); None: the paper does not report it.
BEST_PAIR, BEST_RULE = "best two-modality model", "best reference scorer"
CLAIMS = [("vision", modalities.PIXEL, 0.06), ("vision+sensor", "vision", 0.08),
          ("vision+scene_graph", "vision", -0.10), ("vision+scene_graph_clean", "vision+scene_graph", None),
          ("all", BEST_PAIR, 0.01), ("fused", "all", None), ("phase_knn", "all", None), ("phase_gauss", "all", None)]
PAIRS = ("vision+sensor", "vision+scene_graph", "vision+scene_graph_clean")
KEEP = ["clip_id", "episode", "participant", "anomaly_type", "clip", "start_s", "end_s", "onset_s", "anomaly",
        "action", "split", "score", "alarm"]


# ---------------------------------------------------------------- plan


def detector_runs(p: dict):
    """(fold, backbone seed, model, detector seed) of every detector run the study plans."""
    for f in plan(p):
        for bb in backbone_seeds(p, f.index):
            for m in p["models"]:
                for d in detector_seeds(p, m, bb):
                    yield f.index, bb, m, d


def collect(p: dict) -> pd.DataFrame:
    """Every finished run's clip scores (validation and test), with fold, backbone, seed and model."""
    parts = []
    for f, bb, m, d in detector_runs(p):
        path = paths.scores_file(run_name(p, f, bb, d), m)
        if path.exists():
            parts.append(pd.read_parquet(path)[KEEP].assign(fold=f, backbone=bb, seed=d, model=m))
    if not parts:
        raise FileNotFoundError(f"{paths.run_dir(p['name'])}: no finished detector run to analyse")
    return pd.concat(parts, ignore_index=True)


def _runs(scores: pd.DataFrame, model: str, split: str, clips: pd.Index | None = None) -> tuple[np.ndarray, pd.DataFrame]:
    """runs x clips scores of one model on one split (all folds side by side, NaN where a run belongs to
    another fold), and the clips' table, in clip-id order. `clips`: keep only these clip ids."""
    s = scores[(scores.model == model) & (scores.split == split)]
    if clips is not None:
        s = s[s.clip_id.isin(clips)]
    wide = s.pivot_table(index=["backbone", "seed"], columns="clip_id", values="score", aggfunc="first")
    info = s.drop_duplicates("clip_id").set_index("clip_id").loc[wide.columns]
    return wide.to_numpy(float), info.reset_index()  # NaN: a run of another fold (pairs stay within a fold)


def common_clips(scores: pd.DataFrame, models, split: str = "test") -> pd.Index:
    """Clip ids every model scored (finite) in every run: a model without a modality for a clip drops it."""
    keep = None
    for m in models:
        s = scores[(scores.model == m) & (scores.split == split)]
        ok = s.groupby("clip_id").score.apply(lambda x: bool(np.isfinite(x).all()))
        ids = pd.Index(ok.index[ok.to_numpy()])
        keep = ids if keep is None else keep.intersection(ids)
    return keep if keep is not None else pd.Index([])


def _matched(runs, info: pd.DataFrame, key: str, n: int, seed: int, kind: str | None = None,
             against=None) -> dict:
    """Matched AUROC of `runs` (runs x clips scores) over `info`'s clips (`scoring.matched_auroc_over_runs`), or
    with `against` (another model's runs x the same clips), the paired difference (`scoring.paired_bootstrap`);
    `kind`: one failure kind's videos against every normal video; `videos`: anomalous videos counted (the interval
    is NaN with fewer than 2)."""
    y = info.anomaly.to_numpy(bool)
    if kind is not None:  # one failure kind: its videos' anomalous clips against every normal video
        keep = (info.anomaly_type == kind).to_numpy() | scoring.normal_video(y, info.episode.to_numpy())
        runs, info, y = runs[:, keep], info[keep], y[keep]
        against = None if against is None else against[:, keep]
    k = info["clip"].to_numpy() if key == "index" else info.action.to_numpy()
    args = (y, info.episode.to_numpy(), k, info.fold.to_numpy(), n, seed)
    r = (scoring.matched_auroc_over_runs(runs, *args) if against is None
         else scoring.paired_bootstrap(runs, against, *args))
    r["videos"] = int(info[info.anomaly].episode.nunique())
    if r["videos"] < 2:  # one anomalous video: resampling says nothing about other videos of its kind
        r["lo"] = r["hi"] = np.nan
    return r


def pooled(scores: pd.DataFrame, p: dict, split: str = "test") -> pd.DataFrame:
    """Per model, pooled over folds: matched AUROC by index and by phase with 95 % intervals (resampling
    videos), its spread over seeds, the clip-time scorer's matched AUROC on the same clips (the trivial
    reference), events at each run's deployable threshold (mean over runs), the paper protocol per fold."""
    rows = []
    for m in [m for m in p["models"] if (scores.model == m).any()]:
        runs, info = _runs(scores, m, split, common_clips(scores, [m], split))
        if not info.anomaly.any():
            continue
        row = {"model": m, "runs": len(runs), "clips": len(info),
               "anomalous_videos": int(info[info.anomaly].episode.nunique()),
               "normal_videos": int(info[~info.episode.map(info.groupby("episode").anomaly.any())].episode.nunique())}
        for key in ("index", "phase"):
            r = _matched(runs, info, key, p["study_bootstrap"], p["seed"])
            row.update({f"auroc_{key}": r["auroc"], f"auroc_{key}_lo": r["lo"], f"auroc_{key}_hi": r["hi"]})
            row[f"auroc_{key}_clip_time"] = _matched(info.start_s.to_numpy(float)[None, :], info, key, 10, p["seed"])["auroc"]
        s = scores[(scores.model == m) & (scores.split == split) & scores.clip_id.isin(info.clip_id)]
        row["auroc_index_seed_sd"] = _spread(s, "seed", s.backbone == p["seed"])
        row["auroc_index_backbone_sd"] = _spread(s, "backbone", s.fold.isin(p["study_backbone_folds"]))
        ev = [events.event_metrics(g.alarm.to_numpy(), g) for _, g in s.groupby(["backbone", "seed"])]
        for k in ("detection_rate", "median_delay_s", "false_events_per_min", "event_precision"):
            row[k] = _mean([e[k] for e in ev])
        paper = s[s.anomaly_type != ""]
        aucs = [scoring.auroc(g.anomaly.to_numpy(), g.score.to_numpy()) for _, g in paper.groupby(["fold", "backbone", "seed"])]
        row["auroc_paper_protocol"] = _mean(aucs)
        row["auroc_paper_clip_time"] = _mean([scoring.auroc(g.anomaly.to_numpy(), g.start_s.to_numpy())
                                                         for _, g in paper.groupby("fold")])
        rows.append(row)
    return pd.DataFrame(rows)


def _mean(values) -> float:
    """The mean of the finite values; NaN when there are none (no run detected anything, say)."""
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    return float(v.mean()) if len(v) else np.nan


def _spread(s: pd.DataFrame, by: str, where) -> float:
    """The standard deviation over `by` (detector or backbone seeds) of the matched AUROC: per value of
    `by`, the mean over its runs of each run's matched AUROC (pairs within a fold and clip index)."""
    s = s[np.asarray(where)]
    vals = []
    for _, g in s.groupby(by):
        runs = [scoring.matched_auroc(r.score, r.anomaly, r.episode, r.fold.astype(str) + "/" + r["clip"].astype(str))[0]
                for _, r in g.groupby(["backbone", "seed"])]
        vals.append(_mean(runs))
    return float(np.std(vals)) if len(vals) > 1 else np.nan


def by_kind(scores: pd.DataFrame, p: dict) -> pd.DataFrame:
    rows = []
    kinds = sorted(k for k in scores.anomaly_type.unique() if k)
    for m in [m for m in p["models"] if (scores.model == m).any()]:
        runs, info = _runs(scores, m, "test", common_clips(scores, [m]))
        for kind in kinds:
            if not ((info.anomaly_type == kind) & info.anomaly).any():
                continue
            r = _matched(runs, info, "index", p["study_bootstrap"], p["seed"], kind)
            rows.append({"model": m, "kind": kind, "videos": r["videos"], "auroc_index": r["auroc"],
                         "lo": r["lo"], "hi": r["hi"]})
    return pd.DataFrame(rows)


def resolve_claims(scores: pd.DataFrame, p: dict) -> list[tuple[str, str, float | None]]:
    """The claims with their 'best' models chosen on the validation participants (never on the test ones):
    the best two-modality model and the best reference scorer by validation matched AUROC."""
    val = pooled(scores, p, "val") if (scores.split == "val").any() else pd.DataFrame(columns=["model", "auroc_index"])
    best = lambda names: (val[val.model.isin(names)].sort_values("auroc_index", ascending=False).model.tolist() or [None])[0]  # noqa: E731
    have = set(scores.model)
    pair, rule = best([m for m in PAIRS if m in have]), best([m for m in modalities.RULES if m in have])
    out = []
    for a, b, paper in CLAIMS:
        b = {BEST_PAIR: pair}.get(b, b)
        if a in have and b in have:
            out.append((a, b, paper))
    if rule is not None:
        out += [(m, rule, None) for m in p["models"] if m in modalities.LEARNED and m in have]
    return out


def claims(scores: pd.DataFrame, p: dict) -> pd.DataFrame:
    """claim | paper | ours: matched AUROC difference [95 % CI] by a paired bootstrap over videos, both
    models on exactly the same clips, pooled over folds and seeds | verdict; overall, then per kind."""
    rows = []
    kinds = [None] + sorted(k for k in scores.anomaly_type.unique() if k)
    for a, b, paper in resolve_claims(scores, p):
        ids = common_clips(scores, [a, b])
        runs_a, info = _runs(scores, a, "test", ids)
        runs_b, info_b = _runs(scores, b, "test", ids)
        assert (info_b.clip_id.to_numpy() == info.clip_id.to_numpy()).all()  # both in clip-id order
        for kind in kinds:
            if kind is not None and not ((info.anomaly_type == kind) & info.anomaly).any():
                continue
            r = _matched(runs_a, info, "index", p["study_bootstrap"], p["seed"], kind, against=runs_b)
            rows.append({"claim": f"{a} > {b}", "a": a, "b": b, "kind": kind or "all", "videos": r["videos"],
                         "clips": int(len(info)) if kind is None else int(((info.anomaly_type == kind) | (info.anomaly_type == "")).sum()),
                         "paper": "" if paper is None else f"{paper:+.2f}",
                         "auroc_a": r["auroc_a"], "auroc_b": r["auroc_b"], "diff": r["diff"], "lo": r["lo"], "hi": r["hi"],
                         "verdict": scoring.verdict(r["lo"], r["hi"], 1.0 if paper is None else paper)})
    return pd.DataFrame(rows)


def curve(scores: pd.DataFrame, p: dict, quantiles=None) -> pd.DataFrame:
    """Per model: the threshold at each quantile of its run's normal validation scores (deployable), the
    test clips' events, pooled over folds and averaged over runs."""
    quantiles = np.linspace(0.5, 1.0, 26) if quantiles is None else quantiles
    keys = ("detection_rate", "median_delay_s", "false_events_per_min", "event_precision")
    rows = []
    for m in [m for m in p["models"] if (scores.model == m).any()]:
        per_run = []
        for _, g in scores[scores.model == m].groupby(["backbone", "seed"]):
            test = g[g.split == "test"]
            ev, folds = events.Events(test), test.fold.to_numpy()
            vals = {f: np.sort(gf[(gf.split == "val") & (gf.anomaly_type == "") & np.isfinite(gf.score)].score.to_numpy())
                    for f, gf in g.groupby("fold")}
            out = []
            for qv in quantiles:
                thr = np.full(len(test), np.inf)  # a fold without normal validation scores raises no alarm
                for f, v in vals.items():
                    if len(v):
                        thr[folds == f] = np.quantile(v, qv)
                out.append(ev.metrics(test.score.to_numpy() > thr))
            per_run.append(out)
        for i, qv in enumerate(quantiles):
            rows.append({"model": m, "quantile": float(qv), **{k: _mean([r[i][k] for r in per_run]) for k in keys}})
    return pd.DataFrame(rows)


def analyse(p: dict, log: bool = False) -> dict:
    """Everything the notebook presents, into results/<name>/ (atomically)."""
    scores = collect(p)
    out = {"scores": scores}
    metrics = [pd.read_csv(path, keep_default_na=False).assign(fold=f, backbone=bb, seed=d)
               for f, bb, m, d in detector_runs(p) if (path := paths.model_metrics(run_name(p, f, bb, d), m)).exists()]
    out["metrics"] = pd.concat(metrics, ignore_index=True)
    out["pooled"] = pooled(scores, p)
    out["by_kind"] = by_kind(scores, p)
    out["claims"] = claims(scores, p)
    out["curve"] = curve(scores, p)
    folder = paths.run_dir(p["name"])
    with paths.atomic_write(folder / "scores.parquet") as tmp:
        scores.to_parquet(tmp, index=False)
    for k in ("metrics", "pooled", "by_kind", "claims", "curve"):
        with paths.atomic_write(folder / f"{k}.csv") as tmp:
            out[k].to_csv(tmp, index=False)
    from ..report import study_markdown
    with paths.atomic_write(folder / "tables.md") as tmp:
        Path(tmp).write_text(study_markdown(out["pooled"], out["claims"].assign(paper=out["claims"].paper.fillna("")),
                                            out["by_kind"]))
    if log:
        for _, r in out["pooled"].iterrows():
            tracking.log_metrics({f"pooled/{modalities.metric_name(r.model)}/{k}": float(r[k])
                                  for k in ("auroc_index", "auroc_index_lo", "auroc_index_hi", "auroc_phase",
                                            "detection_rate", "false_events_per_min") if np.isfinite(r[k])})
        for f in ("claims", "pooled", "by_kind"):
            tracking.log_artifact(folder / f"{f}.csv")
    return out


def read_claims(path: Path) -> pd.DataFrame:
    """claims.csv as written (`paper` stays text: empty where the paper reports no number)."""
    c = pd.read_csv(path, dtype={"paper": str})
    c["paper"] = c.paper.fillna("")
    return c


def format_claims(c: pd.DataFrame) -> str:
    """The overall claims as a printed table."""
    c = c[c.kind == "all"]
    lines = [f"{'claim':48s} {'paper':>6s}  {'ours: matched AUROC a - b [95 % CI]':38s} verdict"]
    for _, r in c.iterrows():
        lines.append(f"{r.claim:48s} {r.paper or '-':>6s}  {float(r['diff']):+.3f} [{float(r.lo):+.3f}, {float(r.hi):+.3f}]"
                     f" ({float(r.auroc_a):.2f} vs {float(r.auroc_b):.2f})    {r.verdict}")
    return "\n".join(lines)
