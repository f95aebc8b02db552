"""Figures and tables of the reports (notebooks 01, 04, 05, 06)."""
from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from sklearn.metrics import auc, roc_curve

from .scoring import evaluate
from .vocab import ACTIONS

MAIN_COLUMNS = ["model", "eval_set", "auroc", "auroc_lo", "auroc_hi", "auroc_matched", "auroc_clip_time", "aupr",
                "prevalence", "f1_paper", "f1_flag_all", "f1_deploy", "delay_s", "false_alarms_per_min", "videos_detected",
                "anomalous_videos"]


def confusion(panels: dict):
    """One heat map per {title: confusion matrix}, two per row; rows normalised, counts written in."""
    import seaborn as sns
    n = len(panels)
    rows = -(-n // 2)
    fig, axes = plt.subplots(rows, min(n, 2), figsize=(13 if n > 1 else 6.5, 5.2 * rows), squeeze=False)
    short = [a.replace("Robot ", "R. ").replace("Human ", "H. ") for a in ACTIONS]
    for ax, (title, cm) in zip(axes.flat, panels.items()):
        cm = np.asarray(cm, float)
        norm = cm / np.maximum(cm.sum(1, keepdims=True), 1)
        sns.heatmap(norm, annot=cm.astype(int), fmt="d", cmap="Blues", vmin=0, vmax=1, ax=ax, cbar=False,
                    xticklabels=short, yticklabels=short)
        ax.set(title=f"Confusion, {title}", xlabel="predicted", ylabel="true")
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    fig.tight_layout()
    return fig


def action_timelines(clips: pd.DataFrame, labels: dict, episodes: int = 6):
    """Each of the first `episodes` episodes of a clip table as strips of clips coloured by action, one
    strip per {name: action index per clip} (e.g. the truth, the classifier, the decoded labels)."""
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch
    colours = plt.get_cmap("tab10").colors[:len(ACTIONS)]
    names = list(labels)
    eps = list(dict.fromkeys(clips.episode))[:episodes]
    fig, axes = plt.subplots(len(eps), 1, figsize=(11, 0.45 * len(names) * len(eps) + 1.2), squeeze=False)
    for ax, ep in zip(axes[:, 0], eps):
        idx = np.flatnonzero((clips.episode == ep).to_numpy())
        idx = idx[np.argsort(clips["clip"].to_numpy()[idx], kind="stable")]
        grid = np.array([np.asarray(labels[k])[idx] for k in names])
        ax.imshow(grid, cmap=ListedColormap(colours), vmin=-0.5, vmax=len(ACTIONS) - 0.5, aspect="auto",
                  interpolation="nearest")
        wrong = grid[1:] != grid[0]
        for r, c in zip(*np.nonzero(wrong)):
            ax.text(c, r + 1, "x", ha="center", va="center", fontsize=8, color="white")
        anomaly = clips.anomaly_type.iloc[idx[0]] if "anomaly_type" in clips else ""
        ax.set_yticks(range(len(names)), names, fontsize=8)
        ax.set_xticks(range(len(idx)))
        ax.set_title(f"{ep}" + (f" ({anomaly})" if anomaly else ""), fontsize=9, loc="left")
    secs = float((clips.end_s - clips.start_s).median()) if "end_s" in clips and len(clips) else float("nan")
    axes[-1, 0].set_xlabel(f"clip ({secs:.2f} s each); x: differs from the truth")
    fig.legend(handles=[Patch(color=c, label=a) for c, a in zip(colours, ACTIONS)], loc="upper center",
               ncol=4, fontsize=8, bbox_to_anchor=(0.5, 1.0))
    fig.tight_layout(rect=(0, 0, 1, 0.94))
    return fig


def model_metrics(p: dict, model: str, df: pd.DataFrame, thr: float, thr_k: float) -> pd.DataFrame:
    """Rows per evaluation set (paper: anomalous test videos; full: every test video) x kind."""
    test = df[df.split == "test"]
    rows = []
    kinds = sorted(k for k in test.anomaly_type.unique() if k)
    for eval_set in ("paper", "full"):
        base = test if eval_set == "full" else test[test.anomaly_type != ""]
        for kind in ["all"] + kinds:
            sub = base if kind == "all" else base[base.anomaly_type.isin(["", kind])]  # paper: no "" rows
            if sub.empty or not sub.anomaly.any():
                continue
            m = evaluate(sub.score.to_numpy(), sub, thr, thr_k, p["n_thresholds"], p["bootstrap"], p["seed"])
            rows.append({"model": model, "eval_set": eval_set, "kind": kind, **m})
    return pd.DataFrame(rows)


def summary_table(metrics: pd.DataFrame) -> pd.DataFrame:
    return metrics[metrics.kind == "all"][MAIN_COLUMNS].reset_index(drop=True)


def format_table(summary: pd.DataFrame) -> str:
    s = summary.copy()
    s["auroc [95% CI]"] = [f"{a:.2f} [{lo:.2f}, {hi:.2f}]" for a, lo, hi in zip(s.auroc, s.auroc_lo, s.auroc_hi)]
    s["detected"] = [f"{d}/{n}" for d, n in zip(s.videos_detected, s.anomalous_videos)]
    # each metric beside what a trivial scorer gets on the same rows: the clip's start time (AUROC), chance
    # (AUPR = the anomalous fraction), flagging every clip (F1); `matched`: against normal-video clips at the
    # same clip index, where the start time scores 0.5
    s["aupr (chance)"] = [f"{a:.2f} ({p:.2f})" for a, p in zip(s.aupr, s.prevalence)]
    s["f1_paper (all)"] = [f"{a:.2f} ({p:.2f})" for a, p in zip(s.f1_paper, s.f1_flag_all)]
    s = s.rename(columns={"auroc_matched": "matched", "auroc_clip_time": "start time"})
    cols = ["model", "eval_set", "auroc [95% CI]", "start time", "matched", "aupr (chance)", "f1_paper (all)", "f1_deploy",
            "delay_s", "false_alarms_per_min", "detected"]
    return s[cols].to_string(index=False, float_format=lambda v: f"{v:.2f}", na_rep="-")


def roc_figure(scores: dict[str, pd.DataFrame]):
    fig, axes = plt.subplots(1, 2, figsize=(12, 5.2))
    for ax, eval_set in zip(axes, ("paper", "full")):
        for model, df in scores.items():
            t = df[df.split == "test"]
            if eval_set == "paper":
                t = t[t.anomaly_type != ""]
            if t.anomaly.nunique() < 2:
                continue
            fpr, tpr, _ = roc_curve(t.anomaly, t.score)
            color = "black" if model == "pixel_baseline" else plt.cm.tab10(list(scores).index(model) % 10)
            ax.plot(fpr, tpr, lw=2 if "pixel" in model or model in ("vision", "all") else 1.2, color=color,
                    ls="--" if model in ("iforest", "ocsvm", "pca") else "-", label=f"{model} ({auc(fpr, tpr):.2f})")
        ax.plot([0, 1], [0, 1], color="grey", lw=0.8, ls=":")
        ax.set(xlabel="false positive rate", ylabel="true positive rate",
               title="clips of anomalous test videos (paper)" if eval_set == "paper" else "every test video")
        ax.legend(fontsize=7, loc="lower right")
    fig.suptitle("ROC, held-out participants")
    fig.tight_layout()
    return fig


def error_traces(scores: dict[str, pd.DataFrame], models=("pixel_baseline", "vision", "vision+sensor", "all")):
    """Per anomaly kind, one test video: each model's min-max error over time, the onset in red."""
    models = [m for m in models if m in scores] or list(scores)[:4]
    ref = scores[models[0]]
    test = ref[(ref.split == "test") & (ref.anomaly_type != "")]
    kinds = sorted(test.anomaly_type.unique())
    fig, axes = plt.subplots(max(len(kinds), 1), 1, figsize=(10, 2.1 * max(len(kinds), 1)), squeeze=False)
    for ax, kind in zip(axes[:, 0], kinds):
        ep = sorted(test[test.anomaly_type == kind].episode.unique())[0]
        for m in models:
            d = scores[m]
            d = d[d.episode == ep].sort_values("start_s")
            if len(d):
                s = d.score.to_numpy()
                s = (s - s.min()) / (np.ptp(s) or 1)
                ax.step(d.end_s, s, where="post", label=m)
        onset = test[test.episode == ep].onset_s.iloc[0]
        ax.axvline(onset, color="red", lw=1.5)
        ax.set(ylabel="error (min-max)", title=f"{kind}: {ep}", ylim=(-0.05, 1.05))
    axes[-1, 0].set_xlabel("seconds from the first frame (clip end)")
    axes[0, 0].legend(fontsize=7, ncol=len(models), loc="upper left")
    fig.tight_layout()
    return fig


def kde_figure(scores: dict[str, pd.DataFrame], models=("pixel_baseline", "vision", "vision+sensor", "all")):
    import seaborn as sns
    models = [m for m in models if m in scores] or list(scores)[:4]
    fig, axes = plt.subplots(1, len(models), figsize=(3.6 * len(models), 3.2), squeeze=False)
    for ax, m in zip(axes[0], models):
        t = scores[m][scores[m].split == "test"]
        for lab, name in ((False, "normal"), (True, "anomalous")):
            v = t[t.anomaly == lab].score
            if len(v) > 1 and v.std() > 0:
                sns.kdeplot(v, ax=ax, fill=True, label=name, warn_singular=False)
        ax.set(title=m, xlabel="reconstruction error")
        ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def pixel_grid(x: np.ndarray, recon: np.ndarray, n: int = 6):
    """Input frames (top) against reconstructions (bottom) of one clip (1, 1, T, H, W)."""
    T = x.shape[2]
    idx = np.linspace(0, T - 1, n).round().astype(int)
    fig, axes = plt.subplots(2, n, figsize=(1.8 * n, 3.8))
    for j, t in enumerate(idx):
        axes[0, j].imshow(x[0, 0, t], cmap="gray", vmin=0, vmax=1)
        axes[1, j].imshow(recon[0, 0, t], cmap="gray", vmin=0, vmax=1)
        axes[0, j].set_title(f"frame {t}", fontsize=8)
        for a in axes[:, j]:
            a.axis("off")
    axes[0, 0].text(-0.1, 0.5, "input", transform=axes[0, 0].transAxes, rotation=90, ha="right", va="center")
    axes[1, 0].text(-0.1, 0.5, "reconstruction", transform=axes[1, 0].transAxes, rotation=90, ha="right", va="center")
    fig.tight_layout()
    return fig


# ---------------------------------------------------------------- the study (notebook 06)
def study_table(pooled: pd.DataFrame) -> pd.DataFrame:
    """The pooled results, each number beside its chance and trivial-scorer value."""
    p = pooled
    return pd.DataFrame({
        "model": p.model, "runs": p.runs,
        "matched AUROC [95% CI] (chance 0.5)": [f"{a:.2f} [{lo:.2f}, {hi:.2f}]" for a, lo, hi in
                                                zip(p.auroc_index, p.auroc_index_lo, p.auroc_index_hi)],
        "seed sd": p.auroc_index_seed_sd.round(3), "clip time, matched": p.auroc_index_clip_time.round(2),
        "phase-matched AUROC [95% CI]": [f"{a:.2f} [{lo:.2f}, {hi:.2f}]" for a, lo, hi in
                                         zip(p.auroc_phase, p.auroc_phase_lo, p.auroc_phase_hi)],
        "clip time, phase": p.auroc_phase_clip_time.round(2),
        "detected": [f"{d:.2f}" for d in p.detection_rate], "median delay s": p.median_delay_s.round(1),
        "false alarms / min": p.false_events_per_min.round(2), "event precision": p.event_precision.round(2),
        "paper protocol AUROC (clip time)": [f"{a:.2f} ({t:.2f})" for a, t in zip(p.auroc_paper_protocol,
                                                                              p.auroc_paper_clip_time)],
        "videos (anomalous / normal)": [f"{a} / {n}" for a, n in zip(p.anomalous_videos, p.normal_videos)]})


def study_markdown(pooled: pd.DataFrame, claims: pd.DataFrame, by_kind: pd.DataFrame) -> str:
    """The study's four tables as Markdown (written to tables.md): pooled,
    overall claims, matched AUROC per kind, paired differences per kind. Reference scorers in italics."""
    from .modalities import RULES

    def name(m):
        return f"*{m}*" if m in RULES else m

    def ci(a, lo, hi):
        return f"{a:.2f} [{lo:.2f}, {hi:.2f}]"

    def sd(v):
        return "–" if not np.isfinite(v) else f"{v:.3f}"

    out = ["| model | runs | matched AUROC [95 % CI] | detector-seed sd | fine-tuning-seed sd | phase-matched AUROC "
           "[95 % CI] | detected | median delay (s) | false alarms / min | event precision | paper protocol AUROC |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]
    for _, r in pooled.iterrows():
        out.append(f"| {name(r.model)} | {int(r.runs)} | **{ci(r.auroc_index, r.auroc_index_lo, r.auroc_index_hi)}** | "
                   f"{sd(r.auroc_index_seed_sd)} | {sd(r.auroc_index_backbone_sd)} | "
                   f"{ci(r.auroc_phase, r.auroc_phase_lo, r.auroc_phase_hi)} | {r.detection_rate:.2f} | "
                   f"{r.median_delay_s:.1f} | {r.false_events_per_min:.1f} | {r.event_precision:.2f} | "
                   f"{r.auroc_paper_protocol:.2f} |")
    overall = claims[claims.kind == "all"]
    out += ["", "| claim | paper | ours: matched AUROC a − b [95 % CI] (a vs b) | verdict |", "|---|---|---|---|"]
    for _, r in overall.iterrows():
        out.append(f"| {r.claim} | {r.paper or '–'} | {float(r['diff']):+.3f} [{float(r.lo):+.3f}, {float(r.hi):+.3f}] "
                   f"({float(r.auroc_a):.2f} vs {float(r.auroc_b):.2f}) | {r.verdict} |")
    kinds = sorted(by_kind.kind.unique())
    videos = by_kind.groupby("kind").videos.max()
    out += ["", "| model | " + " | ".join(f"{k.replace('_', ' ')} ({int(videos[k])})" for k in kinds) + " |",
            "|---|" + "---|" * len(kinds)]
    grid = by_kind.pivot_table(index="model", columns="kind", values="auroc_index", sort=False)
    for m, row in grid.iterrows():
        out.append(f"| {name(m)} | " + " | ".join("–" if not np.isfinite(row.get(k, np.nan)) else f"{row[k]:.2f}"
                                                   for k in kinds) + " |")
    per_kind = claims[(claims.kind != "all") & ~claims.b.isin(RULES)]
    mark = {"holds": " ✓", "reversed": " ✗", "not shown": ""}
    out += ["", "| claim | " + " | ".join(k.replace("_", " ") for k in kinds) + " |", "|---|" + "---|" * len(kinds)]
    for c, g in per_kind.groupby("claim", sort=False):
        g = g.set_index("kind")
        cells = ["–" if k not in g.index else f"{float(g.loc[k, 'diff']):+.2f} [{float(g.loc[k, 'lo']):+.2f}, "
                 f"{float(g.loc[k, 'hi']):+.2f}]{mark[g.loc[k, 'verdict']]}" for k in kinds]
        out.append(f"| {c} | " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"


def kind_heatmap(by_kind: pd.DataFrame):
    """Models x failure kinds: pooled matched AUROC, its 95 % interval written in each cell."""
    import seaborn as sns
    grid = by_kind.pivot_table(index="model", columns="kind", values="auroc_index", sort=False)
    lo = by_kind.pivot_table(index="model", columns="kind", values="lo", sort=False).reindex_like(grid)
    hi = by_kind.pivot_table(index="model", columns="kind", values="hi", sort=False).reindex_like(grid)
    videos = by_kind.groupby("kind").videos.max().reindex(grid.columns)
    text = np.vectorize(lambda a, l_, h: "" if not np.isfinite(a) else
                        f"{a:.2f}\n[{l_:.2f}, {h:.2f}]" if np.isfinite(l_) else f"{a:.2f}\n(1 video)")(grid, lo, hi)
    fig, ax = plt.subplots(figsize=(1.6 * grid.shape[1] + 2.5, 0.55 * grid.shape[0] + 1.8))
    sns.heatmap(grid, annot=text, fmt="", cmap="RdBu_r", center=0.5, vmin=0.0, vmax=1.0, ax=ax,
                annot_kws={"fontsize": 7}, cbar_kws={"label": "matched AUROC (0.5 = chance)"})
    ax.set_xticklabels([f"{k}\n({int(v)} videos)" for k, v in videos.items()], rotation=0, fontsize=8)
    ax.set(xlabel="", ylabel="", title="Per failure kind: anomalous clips against normal-video clips at the same "
           "clip index, pooled over folds and seeds")
    fig.tight_layout()
    return fig


def matched_roc(scores: pd.DataFrame, models) -> plt.Figure:
    """Per fold: the time-matched ROC (normal-video clips weighted so each clip index counts as many
    times as it has anomalous clips), the first backbone and detector seed of each model."""
    folds = sorted(scores.fold.unique())
    fig, axes = plt.subplots(1, len(folds), figsize=(5.6 * len(folds), 5), squeeze=False)
    for ax, f in zip(axes[0], folds):
        for i, m in enumerate(models):
            s = scores[(scores.model == m) & (scores.fold == f) & (scores.split == "test") & np.isfinite(scores.score)]
            if s.empty:
                continue
            s = s[(s.backbone == s.backbone.min()) & (s.seed == s.seed.min())]
            normal = ~s.groupby("episode").anomaly.transform("any")
            pos = s[s.anomaly].groupby("clip").size()
            neg = s[normal].groupby("clip").size()
            w = np.where(s.anomaly, 1.0, s["clip"].map(pos).fillna(0).to_numpy() / s["clip"].map(neg).to_numpy())
            w = np.where(s.anomaly | normal, w, 0.0)
            if not (w[~s.anomaly.to_numpy()] > 0).any():
                continue
            fpr, tpr, _ = roc_curve(s.anomaly, s.score, sample_weight=w)
            ls = ":" if m in ("clip_time", "gripper_rule", "torque_rule") else ("--" if m in ("iforest", "ocsvm", "pca") else "-")
            ax.plot(fpr, tpr, ls=ls, color="black" if m == "pixel_baseline" else plt.cm.tab20(i % 20),
                    label=f"{m} ({auc(fpr, tpr):.2f})")
        ax.plot([0, 1], [0, 1], color="grey", lw=0.8, ls=":")
        tp = ", ".join(sorted(scores[(scores.fold == f) & (scores.split == "test")].participant.unique()))
        ax.set(xlabel="false positive rate (index-matched normal clips)", ylabel="true positive rate",
               title=f"fold {f}: test {tp}")
        ax.legend(fontsize=6.5, loc="lower right")
    fig.tight_layout()
    return fig


def event_curve_figure(curve: pd.DataFrame, models) -> plt.Figure:
    """False alarms per minute of normal video against the share of anomalous videos detected and the
    median delay, as the threshold moves over quantiles of the normal validation scores."""
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8))
    for i, m in enumerate(models):
        c = curve[curve.model == m].sort_values("false_events_per_min")
        if c.empty:
            continue
        kw = dict(color="black" if m == "pixel_baseline" else plt.cm.tab20(i % 20),
                  ls=":" if m in ("clip_time", "gripper_rule", "torque_rule") else "-", label=m, marker=".", ms=3)
        axes[0].plot(c.false_events_per_min, c.detection_rate, **kw)
        axes[1].plot(c.false_events_per_min, c.median_delay_s, **kw)
    axes[0].set(xlabel="false alarms per minute of normal video", ylabel="anomalous videos detected",
                title="detection against false alarms (thresholds: quantiles of normal validation scores)")
    axes[1].set(xlabel="false alarms per minute of normal video", ylabel="median delay from onset (s)",
                title="delay against false alarms")
    for ax in axes:
        ax.set_xscale("symlog", linthresh=0.1)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, ncol=2)
    fig.tight_layout()
    return fig
