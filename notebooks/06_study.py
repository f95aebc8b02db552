# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: MADRI (.venv)
#     language: python
#     name: madri
# ---

# %% [markdown]
# # 06 · The study: which modality detects which failure
#
# **Input:** the study's runs (`python -m madri_core study`, `make study`): `results/<name>/`.  
# **Output:** the figures `kinds.png`, `matched_roc.png`, `events.png` in `results/<name>/` (the tables
# are the study's: `pooled.csv`, `claims.csv`, `by_kind.csv`, `curve.csv`).
#
# Every participant is a test participant in exactly one fold; each fold fine-tunes its own backbone and
# fits every detector with several seeds. The leading metric is the **matched AUROC**: anomalous clips
# against clips of normal videos of the same fold at the same clip index, so a score that knows only
# where in the recording a clip sits gets 0.5 (the clip-time scorer's value is shown beside every
# number). Intervals: 95 %, resampling whole videos. The paper's protocol (clips of anomalous videos
# only) is kept in its own column: there the clip's start time alone scores far above chance.

# %%
import pandas as pd

from madri_core import modalities, notebook, params, paths, report, study
from madri_core.pipeline.data import publish

# %% tags=["parameters"]
params_file = "study.yaml"  # parameter set in params/ (or a path)
overrides = {}  # any key of params/base.yaml, e.g. {"data_dir": "/path/to/recordings"}
record_to = ""  # JSON file for the recorded values (the study sets it beside the executed notebook)

# %%
p = params.with_overrides(params.load(params_file), overrides)
folder = paths.run_dir(p["name"])
for f in study.plan(p):
    print(f"fold {f.index}: train {', '.join(f.train)} | val {', '.join(f.val)} | test {', '.join(f.test)}")
pooled = pd.read_csv(folder / "pooled.csv")
claims = study.read_claims(folder / "claims.csv")
kinds = pd.read_csv(folder / "by_kind.csv")
curve = pd.read_csv(folder / "curve.csv")
scores = pd.read_parquet(folder / "scores.parquet")

# %% [markdown]
# ## Pooled over folds and seeds, each number beside its chance and trivial reference
# `detected`, `median delay`, `false alarms / min` and `event precision` are at each run's deployable
# threshold (95th percentile of its normal validation scores); consecutive alarmed clips are one event.

# %%
report.study_table(pooled)

# %% [markdown]
# ## Claims: the paper's comparisons, paired
# Matched AUROC of a minus b on exactly the same clips, pooled over folds and seeds; 95 % paired bootstrap
# over videos. `holds`: the interval excludes 0 on the paper's side (a > b where the paper reports no
# number); `reversed`: it excludes 0 on the other side; `not shown`: it contains 0. The "best" models are
# chosen on the validation participants.

# %%
print(study.format_claims(claims))

# %%
by_kind = claims[claims.kind != "all"]
by_kind.pivot_table(index="claim", columns="kind", values="diff", sort=False).round(2)

# %% [markdown]
# ## Per failure kind

# %%
fig = report.kind_heatmap(kinds)
publish(fig, folder / "kinds.png")

# %% [markdown]
# ## Time-matched ROC per fold

# %%
shown = [m for m in p["models"] if m in set(scores.model)]
fig = report.matched_roc(scores, shown)
publish(fig, folder / "matched_roc.png")

# %% [markdown]
# ## False alarms against detection and delay, as the threshold moves

# %%
fig = report.event_curve_figure(curve, shown)
publish(fig, folder / "events.png")

# %%
notebook.record({"models": shown, "claims": {f"{r.claim}/{r.kind}": r.verdict for r in claims.itertuples()},
                 "matched_auroc": {r.model: float(r.auroc_index) for r in pooled.itertuples()},
                 "learned": [m for m in shown if m in modalities.LEARNED]}, record_to)
