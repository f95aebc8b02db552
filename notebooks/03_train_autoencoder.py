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
# # 03 · Train a feature autoencoder (or a reference detector)
#
# **Input:** the clip table and the features of notebook 02; `model` names the modalities
# (`vision`, `vision+sensor`, `vision+scene_graph`, `vision+scene_graph_clean`, `all`, `sensor`,
# `scene_graph`) or a reference detector on the `all` features (`iforest`, `ocsvm`, `pca`).  
# **Output:** `results/<name>/models/<model>/`: `detector/` (JSON + safetensors, with its alarm threshold),
# `scores.parquet` (val and test clips, the error split by modality), `metrics.csv`; metrics in MLflow.
#
# Architecture and training come from the parameter set (`ae_single_*` for one modality, `ae_multi_*`
# for several, `ae_epochs`, `ae_dropout`, ...); change them with `overrides`. The detector trains on
# normal videos of the training participants only; its threshold is learnt at fit time from the normal
# validation videos (`threshold_percentile`).

# %%
from madri_core import notebook, params, tracking
from madri_core.pipeline import detect

# %% tags=["parameters"]
model = "all"  # modalities joined by +, or iforest / ocsvm / pca
params_file = "default.yaml"  # parameter set in params/ (or a path)
run_id = ""  # MLflow run to log into (the sweep creates one); empty: a new run
overrides = {}  # any key of params/base.yaml, e.g. {"data_dir": "/path/to/recordings"}
record_to = ""  # JSON file for the recorded values (the sweep sets it beside the executed notebook)

# %%
p = params.with_overrides(params.load(params_file), overrides)
{k: p[k] for k in ["ae_single_layers", "ae_single_bottleneck", "ae_multi_enc_layers", "ae_multi_dec_layers",
                   "ae_multi_bottleneck", "ae_epochs"]}

# %%
with tracking.run(run_id, name=model + " " + p["name"], tags={"model": model}, params=p):
    result = detect.run(p, model)

# %% [markdown]
# ## Metrics on the held-out participants
# `paper`: clips of anomalous test videos only (the paper's set); `full`: every test video. `f1_paper`
# is the paper's per-video min-max threshold sweep — an **offline oracle** (it sees the labels and each
# whole video); `f1_deploy` uses the detector's threshold (the 95th percentile of normal validation
# errors), applied clip by clip.

# %%
result.metrics[["eval_set", "kind", "auroc", "auroc_lo", "auroc_hi", "aupr", "f1_paper", "f1_deploy", "delay_s",
                "false_alarms_per_min"]].round(3)

# %%
notebook.record({"model": model, "auroc_paper": result.auroc_paper, "auroc_full": result.auroc_full,
                 "threshold": result.threshold}, record_to)
