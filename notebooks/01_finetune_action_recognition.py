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
# # 01 · Fine-tune action recognition (Swin3D)
#
# **Input:** a dataset in the manifest layout, a parameter set (`params/`).  
# **Output:** `results/<name>/finetune/best.pt` (weights + classes, clip length, frame rate,
# preprocessing, configuration, MLflow run id) and `last.pt` (resumable), `grammar.json` (the task's
# script, for decoding), the confusion matrices and action timelines, per-epoch loss / accuracy /
# macro-F1 in MLflow.
#
# Train and validation clips come from different participants (`train_participants`,
# `val_participants`); the test participants are only scored at the end. Re-running resumes from
# `last.pt` when nothing that shapes the weights changed (`finetune.config_id`).

# %%
from madri_core import notebook, params, tracking
from madri_core.pipeline import finetune

# %% tags=["parameters"]
params_file = "default.yaml"  # parameter set in params/ (or a path)
run_id = ""  # MLflow run to log into (the sweep creates one); empty: a new run
overrides = {}  # any key of params/base.yaml, e.g. {"data_dir": "/path/to/recordings"}
record_to = ""  # JSON file for the recorded values (the sweep sets it beside the executed notebook)

# %%
p = params.with_overrides(params.load(params_file), overrides)
{k: p[k] for k in ["backbone", "embed_dim", "depths", "frames_kept", "crop", "ft_epochs", "ft_lr",
                   "train_participants", "val_participants", "ft_from"]}

# %%
with tracking.run(run_id, name="finetune " + p["name"], params=p) as run:
    result = finetune.run(p, run.info.run_id)
result.weights_source

# %% [markdown]
# ## Training curves

# %%
result.history.plot(subplots=True, figsize=(8, 6), marker="o");

# %% [markdown]
# ## Confusion matrices of the best epoch (like the paper's Fig. 3)

# %%
result.confusion

# %% [markdown]
# ## Decoding with the task's script
# Within one 2-second clip, placing the cup and picking it up again are the same scene in opposite
# orders, and so are the two handovers; where the clip sits in the episode tells them apart.
# `madri_core/grammar.py` learns the script from the training participants' clip labels (states: an
# action and how many stretches of it came before) and decodes each episode's classifier scores:
# **online** calls each clip from it and the clips before it (what a robot can use live), **offline**
# takes the most likely path of the whole episode (Viterbi). *Single clip* is the network alone, *script
# alone* the likeliest action at each clip's place in the episode without looking at the video (how much
# the order alone gives away); the features for anomaly detection are the same either way.

# %%
result.decoding.pivot(index="decoding", columns="split", values="macro_f1").loc[
    ["single clip", "online", "offline", "script alone (no video)"]].round(3)

# %%
result.timelines

# %%
# recorded for tests and for the comparison
notebook.record({"epochs": result.epochs, "best_epoch": result.best_epoch, "weights_source": result.weights_source,
                 **result.counts, **result.metrics}, record_to)
