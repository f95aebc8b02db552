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
# # 04 · Full-video reconstruction baseline
#
# **Input:** the dataset's videos as grayscale clips (`pixel_frames` x `pixel_size`^2).  
# **Output:** `results/<name>/models/pixel_baseline/` like notebook 03; a grid of input and
# reconstructed frames in MLflow. Scored with the same protocols as the feature models.

# %%
from madri_core import notebook, params, tracking
from madri_core.pipeline import pixel

# %% tags=["parameters"]
params_file = "default.yaml"  # parameter set in params/ (or a path)
run_id = ""  # MLflow run to log into (the sweep creates one); empty: a new run
overrides = {}  # any key of params/base.yaml, e.g. {"data_dir": "/path/to/recordings"}
record_to = ""  # JSON file for the recorded values (the sweep sets it beside the executed notebook)

# %%
p = params.with_overrides(params.load(params_file), overrides)
{k: p[k] for k in ["pixel_frames", "pixel_size", "pixel_channels", "pixel_epochs"]}

# %%
with tracking.run(run_id, name="pixel " + p["name"], params=p):
    result = pixel.run(p)

# %% [markdown]
# ## Input (top) and reconstruction (bottom) of an anomalous test clip

# %%
result.figure

# %%
result.metrics[["eval_set", "kind", "auroc", "auroc_lo", "auroc_hi", "f1_paper", "f1_deploy"]].round(3)

# %%
notebook.record({"auroc_paper": result.auroc_paper, "auroc_full": result.auroc_full, "epochs": result.epochs},
                record_to)
