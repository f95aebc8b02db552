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
# # 00 · The simulated handover dataset
#
# **Input:** a dataset folder in the manifest layout (`python -m madri_core simulate`).  
# **Output:** this report: episodes per participant, a frame of each action, frames around each failure,
# torque traces with the onset marked, the failure families, the torque sensor's noise, the scene-graph
# generator's errors after the clip maximum, one clip's scene graph (clean against noisy). Everything is read
# with the same readers as the pipeline (`madri_core/ingest/`).

# %%
from pathlib import Path

from madri_core import notebook, overview

# %% tags=["parameters"]
data_dir = "../data/sim_default_seed0"  # dataset folder holding manifest.csv
graph_episode = ""  # episode whose scene graph is shown; empty: the first failure
graph_clip = 2  # which 32-frame clip of it
record_to = ""  # JSON file for the recorded values (the sweep sets it beside the executed notebook)

# %%
root = Path(data_dir).resolve()
manifest = overview.load_manifest(root)
graph_episode = graph_episode or manifest.loc[manifest.anomaly_type != "", "episode"].iloc[0]
overview.summary(root)

# %% [markdown]
# ## The seven actions
# One frame from the middle of each action in a normal episode.

# %%
overview.action_frames(root);

# %% [markdown]
# ## The failures
# Each row: one failure kind, frames one second before its onset to two after.

# %%
overview.anomaly_frames(root);

# %% [markdown]
# ## Joint torques and fingers from the ROS bags
# Measured torques (`tau_J` of `franka_msgs/FrankaState` where the bag has it, else `effort` of
# `/franka_state_controller/joint_states`, as the pipeline reads them) and finger positions, the onset in
# red, the video's end dotted (after a joint fault's safety stop the arm's data stop, the video goes on).
# The simulator's torques are PyBullet's motor torques (gravity, the cup's load, contacts) through a sensor
# model: noise, drifting bias, resolution.

# %%
overview.torque_traces(root);

# %% [markdown]
# ## Failure families
# A kind is a family: severity and timing are drawn per episode (the simulator's `info.json`).

# %%
overview.failure_families(root)

# %% [markdown]
# ## Joint limits
# Per participant: episodes in which the arm passes a joint limit (a real Panda stops there, so a normal episode
# should not), the largest excursion, how far the simulator moved handover points towards the robot to keep them
# within reach, and episodes in which a joint moves faster than its speed limit (a real Panda stops there too; the
# simulator holds the commands within 0.95 of the limits, a collision can still push the arm faster).

# %%
limits = overview.joint_limits(root)
limits

# %% [markdown]
# ## The torque sensor
# `tau_J` (measured) minus `tau_J_d` (the motor torque the physics applied), per joint: white noise and a
# slowly drifting bias, as configured — beside a real Panda's log (robust σ of first differences / √2).

# %%
noise = overview.torque_sensor_noise(root)
noise

# %% [markdown]
# ## The scene-graph generator's errors after the clip maximum
# The detectors see each clip's maximum over its frames; the generator's errors persist over runs of
# frames, so they survive it. Per kind: the share of the clean matrix's relations missing from the noisy
# one, false relations per clip, mean absolute difference per cell.

# %%
sg_distance = overview.scene_graph_distance(root)
sg_distance

# %% [markdown]
# ## One clip's scene graph
# The person's relations over one 32-frame clip, the highest score of each (object, predicate): the
# simulator's truth against the noisy generator's output.

# %%
fig, mats = overview.scene_graph_clip(root, graph_episode, graph_clip)

# %%
# recorded for tests and later notebooks
notebook.record({"episodes": len(manifest), "failures": int((manifest.anomaly_type != "").sum()),
                 "graph_relations_clean": int((mats["scene_graph_clean"] > 0).sum()),
                 "graph_relations_noisy": int((mats["scene_graph"] > 0).sum()),
                 "sg_missed_share": float(sg_distance.loc["all", "missed_share"]) if len(sg_distance) else None,
                 "torque_noise_measured": noise.iloc[:, 0].tolist(),
                 "normal_past_joint_limits": int(limits.xs("normal", level="episodes")["past a limit"].sum())
                 if len(limits) else None,
                 "normal_past_speed_limits": int(limits.xs("normal", level="episodes")["past a speed limit"].sum())
                 if len(limits) else None}, record_to)
