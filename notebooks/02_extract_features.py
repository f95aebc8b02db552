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
# # 02 · Extract features (Swin3D, head removed)
#
# **Input:** `results/<name>/finetune/best.pt`, the dataset.  
# **Output:** one `feature_dim`-long vector per clip (the last stage's global average) in
# `results/cache/features/<key>.npz`, reused while the checkpoint, the preprocessing, the clip table, the
# inference mode asked for and the feature definition are unchanged. The clip length, frame rate and preprocessing come from the
# checkpoint; parameters that disagree with it stop here, naming both values. With `extract_mode: auto`
# fp32, bf16 autocast, fused SDPA attention and bf16+SDPA are timed on the device and the fastest whose
# features match fp32 (min cosine >= 0.999) is kept.
# `torchrun --nproc-per-node N -m madri_core extract --params ...` shards the same work by recording.

# %%
from madri_core import notebook, params, tracking
from madri_core.pipeline import extract

# %% tags=["parameters"]
params_file = "default.yaml"  # parameter set in params/ (or a path)
run_id = ""  # MLflow run to log into (the sweep creates one); empty: a new run
overrides = {}  # any key of params/base.yaml, e.g. {"data_dir": "/path/to/recordings"}
record_to = ""  # JSON file for the recorded values (the sweep sets it beside the executed notebook)

# %%
p = params.with_overrides(params.load(params_file), overrides)
{k: p[k] for k in ["extract_mode", "extract_batch", "frames_kept", "crop"]}

# %%
with tracking.run(run_id, name="extract " + p["name"], params=p):
    result = extract.run(p)
{k: v for k, v in vars(result).items() if k != "mode_timings"}

# %%
result.mode_timings

# %%
notebook.record({"mode": result.mode, "clips": result.clips, "dim": result.dim, "reused": result.reused,
                 "s_per_clip_total": result.s_per_clip_total}, record_to)
