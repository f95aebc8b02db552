"""Figures of a dataset for notebooks/00_simulated_dataset.ipynb: frames, torques, scene graphs."""
from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from .io.bags import ARM_TOPIC, GRIPPER_TOPIC, read_joint_states
from .io.scene_graphs import clip_matrix, read_sidecar
from .io.video import read_frames
from .vocab import ACTIONS, AG_OBJECTS, AG_PREDICATES


def load_manifest(root: Path) -> pd.DataFrame:
    root = Path(root)
    m = pd.read_csv(root / "manifest.csv", dtype={"anomaly_type": str}, keep_default_na=False)
    m["anomaly_onset_s"] = pd.to_numeric(m["anomaly_onset_s"], errors="coerce")
    return m


def load_labels(root: Path, row) -> pd.DataFrame:
    return pd.read_csv(Path(root) / row["labels"], keep_default_na=False)


def summary(root: Path) -> pd.DataFrame:
    """Episodes, failures and duration per participant."""
    m = load_manifest(root)
    m["failure"] = m["anomaly_type"].replace("", "normal")
    t = m.pivot_table(index="participant", columns="failure", values="episode", aggfunc="count", fill_value=0)
    t["minutes"] = m.groupby("participant")["duration_s"].sum() / 60
    return t


def action_frames(root: Path, max_cols: int = 7):
    """One frame from the middle of each action's first occurrence in the first normal episode."""
    m = load_manifest(root)
    row = m[m["anomaly_type"] == ""].iloc[0]
    lab = load_labels(root, row)
    picks = []
    for a in ACTIONS:
        idx = lab.index[lab["action"] == a]
        if len(idx):
            run = idx[: np.argmax(np.diff(np.r_[idx, idx[-1] + 2]) > 1) + 1]
            picks.append((a, int(run[len(run) // 2])))
    frames = read_frames(Path(root) / row["video"], [i for _, i in picks])
    fig, axes = plt.subplots(1, len(picks), figsize=(2.4 * len(picks), 2.2))
    for ax, (a, i), f in zip(np.atleast_1d(axes), picks, frames):
        ax.imshow(f)
        ax.set_title(f"{a}\nframe {i}", fontsize=8)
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
        n = int(round(row["duration_s"] * 15))
        idx = [int(np.clip(round((row["anomaly_onset_s"] + o) * 15), 0, n - 1)) for o in offsets_s]
        frames = read_frames(Path(root) / row["video"], sorted(set(idx)))
        lookup = dict(zip(sorted(set(idx)), frames))
        for c, (o, i) in enumerate(zip(offsets_s, idx)):
            ax = axes[r, c]
            ax.imshow(lookup[i])
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"onset {o:+.0f} s", fontsize=8)
            if c == 0:
                ax.set_ylabel(f"{row['anomaly_type']}\n{row['episode']}", fontsize=8)
    fig.tight_layout()
    return fig


def torque_traces(root: Path, episodes=None):
    """Measured joint torques and finger positions from the bags, the failure onset in red."""
    m = load_manifest(root)
    if episodes is None:
        episodes = [m[m["anomaly_type"] == ""].iloc[0]["episode"]] + list(
            m[m["anomaly_type"] != ""].drop_duplicates("anomaly_type")["episode"])
    rows = m.set_index("episode").loc[list(episodes)]
    fig, axes = plt.subplots(len(rows), 2, figsize=(12, 1.9 * len(rows)), squeeze=False,
                             gridspec_kw={"width_ratios": [3, 1]})
    for r, (ep, row) in enumerate(rows.iterrows()):
        bag = Path(root) / row["bag"]
        t, tau = read_joint_states(bag, ARM_TOPIC, "effort")
        tg, fq = read_joint_states(bag, GRIPPER_TOPIC, "position")
        t0 = row["video_start_s"]
        axes[r, 0].plot(t - t0, tau, lw=0.8)
        axes[r, 1].plot(tg - t0, fq * 1000, lw=0.8)
        axes[r, 0].set_ylabel(f"{ep}\n{row['anomaly_type'] or 'normal'}\nNm", fontsize=8)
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


def scene_graph_clip(root: Path, episode: str, start_frame: int, length: int = 32):
    """One clip's person-object relations, clean against noisy, as objects x predicates heatmaps."""
    m = load_manifest(root).set_index("episode")
    row = m.loc[episode]
    mats = {k: clip_matrix(read_sidecar(Path(root) / row[k]), start_frame, start_frame + length)
            for k in ("scene_graph_clean", "scene_graph")}
    used = np.where((mats["scene_graph_clean"] + mats["scene_graph"]).sum(1) > 0)[0]
    fig, axes = plt.subplots(1, 2, figsize=(13, 0.35 * len(used) + 2.0), sharey=True)
    for ax, (k, mat) in zip(axes, mats.items()):
        im = ax.imshow(mat[used], vmin=0, vmax=1, cmap="viridis", aspect="auto")
        ax.set_yticks(range(len(used)), [AG_OBJECTS[i] for i in used], fontsize=8)
        ax.set_xticks(range(len(AG_PREDICATES)), AG_PREDICATES, rotation=90, fontsize=7)
        ax.set_title(f"{k.replace('_', ' ')}: {episode}, frames {start_frame}-{start_frame + length - 1}", fontsize=9)
    fig.colorbar(im, ax=axes, shrink=0.8, label="max score over the clip")
    return fig, mats
