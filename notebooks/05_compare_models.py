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
# # 05 · Compare the models
#
# **Input:** `results/<name>/models/*/scores.parquet` of notebooks 03 and 04.  
# **Output:** `results/<name>/metrics.csv` (one row per model x evaluation set x anomaly kind),
# `roc.png`, `error_traces.png`, `kde.png`.
#
# `paper`: clips of anomalous test videos (the paper's evaluation set); `full`: every test video. AUROC
# intervals: 95 % bootstrap over test videos. `f1_paper` is an offline oracle (per-video min-max, best
# threshold with the labels); `f1_deploy` thresholds at the 95th percentile of normal validation errors.

# %%
from madri_core import notebook, params, report, tracking
from madri_core.pipeline import compare

# %% tags=["parameters"]
params_file = "default.yaml"  # parameter set in params/ (or a path)
run_id = ""  # MLflow run to log into (the sweep creates one); empty: a new run
overrides = {}  # any key of params/base.yaml, e.g. {"data_dir": "/path/to/recordings"}
record_to = ""  # JSON file for the recorded values (the sweep sets it beside the executed notebook)

# %%
p = params.with_overrides(params.load(params_file), overrides)
{k: p[k] for k in ["models", "test_participants"]}

# %%
with tracking.run(run_id, name="compare " + p["name"], params=p):
    result = compare.run(p)
print("missing models:", result.missing or "none")
print(report.format_table(result.summary))

# %% [markdown]
# ## ROC of every model (like the paper's Fig. 7)

# %%
result.figures["roc.png"]

# %% [markdown]
# ## Reconstruction error over time, one test video per anomaly kind (like Figs. 5-6)
# The red line is the anomaly's onset.

# %%
result.figures["error_traces.png"]

# %% [markdown]
# ## Normal against anomalous errors

# %%
result.figures["kde.png"]

# %% [markdown]
# ## Per anomaly kind (AUROC on the paper's set)

# %%
m = result.metrics
m[(m.eval_set == "paper")].pivot_table(index="model", columns="kind", values="auroc").round(2)

# %%
notebook.record({f"{r.model}/{r.eval_set}": float(r.auroc) for r in result.summary.itertuples()}, record_to)
