"""Figures of a dataset for notebooks/00_simulated_dataset.ipynb: frames, torques, scene graphs — read
with the pipeline's own readers (ingest/: frames by timestamp at the clip rate, sensor channels with
their `tau_J | effort` alternatives, scene graphs by `t_s`), so the overview shows what the models see."""
from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from . import params
from .ingest.clips import frame_times, load_clip_frames, resample
from .ingest.graphs import frame_matrices, graph_block
from .ingest.sensors import read_streams
from .ingest.table import read_manifest
from .vocab import ACTIONS, AG_OBJECTS, AG_PREDICATES

BASE = params.load("base.yaml")  # fps, clip length, sensor channels: the pipeline's defaults


def load_manifest(root: Path) -> pd.DataFrame:
    m = read_manifest(Path(root))
    for c in ("anomaly_onset_s", "duration_s", "video_start_s"):
        m[c] = pd.to_numeric(m[c], errors="coerce")
    return m


def load_labels(root: Path, row) -> pd.DataFrame:
    return pd.read_csv(Path(root) / row["labels"], keep_default_na=False)


def frames_at(video: Path, seconds, fps: float = BASE["fps"]) -> list[np.ndarray]:
    """RGB frames shown at these times (s from the first frame) on the pipeline's `fps` ticks: the
    latest frame at or before each tick, as the clip table resamples."""
    src = resample(frame_times(video), fps)
    ticks = np.clip(np.round(np.asarray(seconds, float) * fps).astype(int), 0, len(src) - 1)
    order = np.argsort(src[ticks], kind="stable")
    clip = next(load_clip_frames(Path(video), [src[ticks][order]]))
    out = [None] * len(ticks)
    for k, i in enumerate(order):
        out[i] = clip[k]
    return out


def summary(root: Path) -> pd.DataFrame:
    """Episodes, failures and duration per participant."""
    m = load_manifest(root)
    m["failure"] = m["anomaly_type"].replace("", "normal")
    t = m.pivot_table(index="participant", columns="failure", values="episode", aggfunc="count", fill_value=0)
    t["minutes"] = m.groupby("participant")["duration_s"].sum() / 60
    return t


def action_frames(root: Path):
    """One frame from the middle of each action's first occurrence in the first normal episode."""
    m = load_manifest(root)
    row = m[m["anomaly_type"] == ""].iloc[0]
    lab = load_labels(root, row)
    picks = []
    for a in ACTIONS:
        idx = lab.index[lab["action"] == a]
        if len(idx):
            run = idx[: np.argmax(np.diff(np.r_[idx, idx[-1] + 2]) > 1) + 1]
            picks.append((a, float(lab.t_s[run[len(run) // 2]])))
    frames = frames_at(Path(root) / row["video"], [t for _, t in picks])
    fig, axes = plt.subplots(1, len(picks), figsize=(2.4 * len(picks), 2.2))
    for ax, (a, t), f in zip(np.atleast_1d(axes), picks, frames):
        ax.imshow(f)
        ax.set_title(f"{a}\n{t:.1f} s", fontsize=8)
        ax.axis("off")
    fig.suptitle(f"actions of {row['episode']} (normal)")
    fig.tight_layout()
    return fig


def anomaly_frames(root: Path, offsets_s=(-1.0, 0.0, 1.0, 2.0)):
    """For the first episode of each failure kind: frames around the onset."""
    m = load_manifest(root)
    rows = m[m["anomaly_type"] != ""].drop_duplicates("anomaly_type")
    fig, axes = plt.subplots(len(rows), len(offsets_s), figsize=(2.4 * len(offsets_s), 2.0 * len(rows)), squeeze=False)
    for r, (_, row) in enumerate(rows.iterrows()):
        frames = frames_at(Path(root) / row["video"], [max(row["anomaly_onset_s"] + o, 0.0) for o in offsets_s])
        for c, (o, f) in enumerate(zip(offsets_s, frames)):
            ax = axes[r, c]
            ax.imshow(f)
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"onset {o:+.0f} s", fontsize=8)
            if c == 0:
                ax.set_ylabel(f"{row['anomaly_type']}\n{row['episode']}", fontsize=8)
    fig.tight_layout()
    return fig


def torque_traces(root: Path, episodes=None, channels=BASE["sensor_channels"]):
    """Measured joint torques and finger positions from the bags (the pipeline's sensor channels), the
    failure onset in red."""
    m = load_manifest(root)
    if episodes is None:
        episodes = [m[m["anomaly_type"] == ""].iloc[0]["episode"]] + list(
            m[m["anomaly_type"] != ""].drop_duplicates("anomaly_type")["episode"])
    rows = m.set_index("episode").loc[list(episodes)]
    fig, axes = plt.subplots(len(rows), 2, figsize=(12, 1.9 * len(rows)), squeeze=False,
                             gridspec_kw={"width_ratios": [3, 1]})
    for r, (ep, row) in enumerate(rows.iterrows()):
        torques, fingers = read_streams(Path(root) / row["bag"], channels)
        t0 = row["video_start_s"]
        axes[r, 0].plot(torques.stamps - t0, torques.values, lw=0.8)
        axes[r, 1].plot(fingers.stamps - t0, fingers.values * 1000, lw=0.8)
        axes[r, 0].set_ylabel(f"{ep}\n{row['anomaly_type'] or 'normal'}\n{torques.field}, Nm", fontsize=8)
        axes[r, 1].set_ylabel("finger mm", fontsize=8)
        if not np.isnan(row["anomaly_onset_s"]):
            for ax in axes[r]:
                ax.axvline(row["anomaly_onset_s"], color="red", lw=1.2)
        for ax in axes[r]:
            ax.axvline(row["duration_s"], color="grey", ls=":", lw=1)
    axes[0, 0].legend([f"j{i}" for i in range(1, 8)], ncol=7, fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel("s from the first video frame (red: onset, dotted: video end)")
    fig.tight_layout()
    return fig


def scene_graph_clip(root: Path, episode: str, clip: int, clip_frames: int = BASE["clip_frames"],
                     fps: float = BASE["fps"]):
    """One clip's person-object relations, clean against noisy, as objects x predicates heatmaps (the
    clip table's graph block: the highest score over the frames whose t_s falls in the clip)."""
    row = load_manifest(root).set_index("episode").loc[episode]
    start, end = clip * clip_frames / fps, (clip + 1) * clip_frames / fps
    mats = {k: graph_block(*frame_matrices(Path(root) / row[k]), start, end)[0].reshape(len(AG_OBJECTS), len(AG_PREDICATES))
            for k in ("scene_graph_clean", "scene_graph")}
    used = np.where((mats["scene_graph_clean"] + mats["scene_graph"]).sum(1) > 0)[0]
    fig, axes = plt.subplots(1, 2, figsize=(13, 0.35 * len(used) + 2.0), sharey=True)
    for ax, (k, mat) in zip(axes, mats.items()):
        im = ax.imshow(mat[used], vmin=0, vmax=1, cmap="viridis", aspect="auto")
        ax.set_yticks(range(len(used)), [AG_OBJECTS[i] for i in used], fontsize=8)
        ax.set_xticks(range(len(AG_PREDICATES)), AG_PREDICATES, rotation=90, fontsize=7)
        ax.set_title(f"{k.replace('_', ' ')}: {episode}, clip {clip} ({start:.2f}-{end:.2f} s)", fontsize=9)
    fig.colorbar(im, ax=axes, shrink=0.8, label="max score over the clip")
    return fig, mats


def _info(root: Path, row) -> dict:
    """The simulator's record of one episode (simulated datasets only)."""
    import json
    f = Path(root) / Path(row["video"]).parent / "info.json"
    return json.loads(f.read_text()) if f.exists() else {}


FAMILY_FIELDS = ("anomaly_onset_s", "drop_carry", "drop_fraction", "collision_offset_m", "intruder_walk_s", "fault_joint",
                 "fault_keep", "reflex_s", "grasp_drift_scale", "handover_failure")


def failure_families(root: Path) -> pd.DataFrame:
    """Each failure episode with what was drawn for it: which carry a drop happens in and how far into it,
    the lamp's offset from the path, which joint faults and what share of its torque it keeps, ..."""
    m = load_manifest(root)
    rows = []
    for _, row in m[m["anomaly_type"] != ""].iterrows():
        info = _info(root, row)
        rows.append({"episode": row["episode"], "kind": row["anomaly_type"],
                     **{k: info[k] for k in FAMILY_FIELDS if k in info}})
    df = pd.DataFrame(rows)
    return df[["episode", "kind", *[c for c in FAMILY_FIELDS if c in df]]].set_index("episode").sort_values("kind")


def joint_limits(root: Path) -> pd.DataFrame:
    """Per participant, normal and failure episodes apart: how many pass a joint limit and by how much at most
    (`joint_limit_excursion_rad`: a real Panda stops there, so a normal one should not), and how far the handover
    points were moved towards the robot to stay within reach (`handover_moved_in_m`), how many move a joint faster
    than its speed limit and the fastest as a share of it (`joint_speed_ratio`; NaN where not recorded).
    Empty for recordings without the simulator's record."""
    m = load_manifest(root)
    rows = []
    for _, row in m.iterrows():
        info = _info(root, row)
        if "joint_limit_excursion_rad" not in info:
            continue
        exc = np.asarray(info["joint_limit_excursion_rad"], float)
        moved = info.get("handover_moved_in_m") or [0.0]
        speed = max(info.get("joint_speed_ratio") or [np.nan])
        rows.append({"participant": row["participant"], "episodes": "failure" if row["anomaly_type"] else "normal",
                     "n": 1, "past a limit": int(exc.max() > 0), "largest excursion (rad)": float(exc.max()),
                     "joint": int(exc.argmax()) + 1 if exc.max() > 0 else 0, "handover moved (cm, max)": 100 * max(moved),
                     "past a speed limit": int(speed > 1), "fastest (x limit)": speed})
    if not rows:
        return pd.DataFrame()
    df = pd.DataFrame(rows)
    g = df.groupby(["participant", "episodes"])
    return pd.DataFrame({"episodes": g["n"].sum(), "past a limit": g["past a limit"].sum(),
                         "largest excursion (rad)": g["largest excursion (rad)"].max().round(3),
                         "handover moved (cm, max)": g["handover moved (cm, max)"].max().round(1),
                         "past a speed limit": g["past a speed limit"].sum(),
                         "fastest (x limit)": g["fastest (x limit)"].max().round(2)})


def torque_sensor_noise(root: Path, episodes: int = 12) -> pd.DataFrame:
    """The measured torque's noise per joint, from the bags alone: tau_J (measured) minus tau_J_d (the
    applied motor torque) of FrankaState, robust sigma of first differences / sqrt(2) (the estimator the
    anchors used on a real Panda's log), beside the configured value and the real log's."""
    from .sim.config import REAL_TAU_J_NOISE
    m = load_manifest(root).head(episodes)
    sig, conf = [], None
    for _, row in m.iterrows():
        try:
            tau_j, tau_d = read_streams(Path(root) / row["bag"], ["/franka_state_controller/franka_states:tau_J",
                                                                  "/franka_state_controller/franka_states:tau_J_d"])
        except ValueError:
            continue  # a bag without FrankaState
        d = np.diff(tau_j.values - tau_d.values, axis=0)
        sig.append(1.4826 * np.median(np.abs(d - np.median(d, 0)), 0) / np.sqrt(2))
        conf = _info(root, row).get("scene", {}).get("torque_noise", conf)
    out = pd.DataFrame({"measured (median over episodes)": np.median(sig, 0) if sig else np.nan,
                        "configured": conf if conf is not None else np.nan, "real Panda log": REAL_TAU_J_NOISE},
                       index=[f"joint {i}" for i in range(1, 8)])
    return out.round(4)


def scene_graph_distance(root: Path) -> pd.DataFrame:
    """Per kind of episode: how far the noisy clip matrices lie from the clean ones after the clip
    maximum (recorded by the simulator per episode: the share of true relations missing, false relations
    per clip, mean absolute difference per cell)."""
    m = load_manifest(root)
    rows = []
    for _, row in m.iterrows():
        d = _info(root, row).get("scene_graph_clip_distance")
        if d:
            rows.append({"kind": row["anomaly_type"] or "normal", **d})
    if not rows:
        return pd.DataFrame()
    df = pd.DataFrame(rows)
    out = df.groupby("kind")[["missed_share", "false_per_clip", "mean_abs_diff"]].mean()
    out.loc["all"] = df[["missed_share", "false_per_clip", "mean_abs_diff"]].mean()
    return out.round(4)
