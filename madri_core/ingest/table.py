"""The clip table: every clip of a dataset with its labels and modality blocks, cached on disk.

Rows are clips; `blocks` holds one (clips, width) array per modality (`sensor`, `scene_graph`,
`scene_graph_clean`; `vision` joins after feature extraction), `dynamics` (each sensor channel's fast motion at
its own rate, `sensors.dynamics_block`), `effort` (the joint torques, the first group of `sensor_channels`) and
`motion` (the `motion_inputs` channels and their rates) on a grid of `motion_points` instants
(`sensors.grid_block`: what `detectors.ExternalTorque` models), `silence` (the longest gap of each stream the
clip's end can see, `gaps.silence_columns`) plus `frames`, the source frame index
at each tick, and `actions`, the fraction of the clip's frames labelled with each of the 7 actions
(its soft label; `action` is the majority). Problems are recorded in `issues` (episode, file, kind, modality, reason):
  error      a broken input (unreadable file, a bag from another recording, a frame without a label): fix it;
  exclusion  a recording or modality left out with a reason (no bag, no scene graph, too short a video);
  note       kept, but worth knowing (clips whose sensor bins had to be left empty: missing in those clips).
The cache key hashes the manifest, every input's size and mtime, the parameters that shape the table
and the code version, so a changed input or parameter rebuilds it."""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
from tqdm.auto import tqdm

from .. import paths
from ..sim import releases
from ..vocab import ACTIONS
from .contract import MANIFEST, MANIFEST_NUMERIC, MANIFEST_OPTIONAL, MANIFEST_REQUIRED
from .clips import ClipSpec, VideoError, clip_windows, frame_times, resample
from .gaps import longest_gap
from .graphs import GraphError, frame_matrices, graph_block
from .sensors import GRID_BLOCKS, SensorError, dynamics_block, grid_blocks, read_streams, sensor_block, time_range

VERSION = "clip-table/6"
PATH_COLUMNS = ("video", "bag", "labels", "scene_graph", "scene_graph_clean")
ALLOW_OUTSIDE = "MADRI_ALLOW_PATHS_OUTSIDE_DATA"  # "1": a manifest may name files outside its folder
TABLE_PARAMS = ("fps", "clip_frames", "clip_stride", "partial_clip", "anomaly_fraction", "sensor_channels",
                "sensor_bins", "sensor_max_gap_s", "scene_graph_format", "motion_inputs", "motion_points")


@dataclass
class ClipTable:
    clips: pd.DataFrame
    blocks: dict[str, np.ndarray]
    issues: pd.DataFrame = field(default_factory=lambda: pd.DataFrame(columns=["episode", "file", "kind", "modality", "reason"]))
    root: Path | None = None
    key: str = ""

    def __len__(self) -> int:
        return len(self.clips)

    def subset(self, mask) -> "ClipTable":
        mask = np.asarray(mask)
        return ClipTable(self.clips[mask].reset_index(drop=True), {k: v[mask] for k, v in self.blocks.items()},
                         self.issues, self.root, self.key)

    def errors(self) -> pd.DataFrame:
        return self.issues[self.issues.kind == "error"]

    def to_parquet(self, path: Path) -> None:
        """One row per clip; each block as a list column."""
        df = self.clips.copy()
        for k, v in self.blocks.items():
            df[k] = list(v)
        with paths.atomic_write(Path(path)) as tmp:
            df.to_parquet(tmp, index=False)


def read_manifest(root: Path) -> pd.DataFrame:
    root = Path(root)
    path = root / MANIFEST
    if not path.exists():
        raise FileNotFoundError(f"{path}: no {MANIFEST} in the dataset folder (see docs/data-contract.md)")
    releases.note_once(root.resolve())
    m = pd.read_csv(path, keep_default_na=False, dtype=str)
    missing = [c for c in MANIFEST_REQUIRED if c not in m.columns]
    if missing:
        raise ValueError(f"{path}: missing column(s) {missing} (required: {list(MANIFEST_REQUIRED)})")
    if m.episode.duplicated().any():
        raise ValueError(f"{path}: duplicated episode {m.episode[m.episode.duplicated()].iloc[0]!r}")
    for c in MANIFEST_OPTIONAL:
        if c not in m.columns:
            m[c] = ""
    for c in MANIFEST_REQUIRED:  # an empty path must never stand for the dataset folder itself
        empty = m[c].str.strip() == ""
        if empty.any():
            raise ValueError(f"{path}: episode {m.episode[empty].iloc[0] or '(row ' + str(int(empty.idxmax()) + 2) + ')'!r}"
                             f": empty {c!r} (required: {', '.join(MANIFEST_REQUIRED)})")
    for c in MANIFEST_NUMERIC:
        if c in m.columns:
            bad = m[c].ne("") & pd.to_numeric(m[c], errors="coerce").isna()
            if bad.any():
                raise ValueError(f"{path}: episode {m.episode[bad].iloc[0]!r}: {c} {m[c][bad].iloc[0]!r} is not a number")
    if os.environ.get(ALLOW_OUTSIDE, "") != "1":
        base = root.resolve()
        for col in PATH_COLUMNS:
            for ep, rel in zip(m.episode, m[col]):
                if rel and not (base / rel).resolve().is_relative_to(base):
                    raise ValueError(f"{path}: episode {ep!r}: {col} {rel!r} leaves the dataset folder {base}; "
                                     f"a manifest's files live inside it (set {ALLOW_OUTSIDE}=1 to allow this one)")
    return m


def _fingerprint(root: Path, m: pd.DataFrame) -> list:
    out = []
    for col in ("video", "bag", "labels", "scene_graph", "scene_graph_clean"):
        for rel in m[col]:
            if not rel:
                continue
            p = root / rel
            files = sorted(x for x in p.rglob("*") if x.is_file()) if p.is_dir() else [p]
            for f in files:
                try:
                    st = f.stat()
                    out.append((str(f.relative_to(root)), st.st_size, st.st_mtime_ns))
                except OSError:
                    out.append((str(f), None, None))
    return out


def cache_key(root: Path, params: dict) -> str:
    root = Path(root).resolve()
    m = read_manifest(root)
    h = hashlib.sha256()
    h.update(json.dumps({"version": VERSION, "root": str(root), "manifest": (root / MANIFEST).read_text(),
                         "files": _fingerprint(root, m), "params": {k: params[k] for k in TABLE_PARAMS}},
                        sort_keys=True, default=str).encode())
    return h.hexdigest()[:16]


def _labels(path: Path) -> pd.DataFrame:
    try:
        lab = pd.read_csv(path, keep_default_na=False)
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: unreadable labels ({e})") from e
    for c in ("frame", "action", "anomaly"):
        if c not in lab.columns:
            raise ValueError(f"{path}: labels need the columns frame, action, anomaly (missing {c!r})")
    bad = sorted(set(lab.action) - set(ACTIONS))
    if bad:
        raise ValueError(f"{path}: unknown action {bad[0]!r} (known: {', '.join(ACTIONS)})")
    return lab.set_index("frame")


def _episode(root: Path, row, params: dict, spec: ClipSpec, issues: list) -> tuple[list[dict], dict] | None:
    """The clip rows and blocks of one manifest row; None (with the reason in `issues`) when its video, labels or
    a label of a frame cannot be read. A missing or broken bag or scene graph is noted and leaves its blocks empty."""
    ep = row["episode"]

    def note(kind, file, modality, reason):
        issues.append({"episode": ep, "file": str(file), "kind": kind, "modality": modality, "reason": reason})

    video = root / row["video"]
    try:
        times = frame_times(video)
    except VideoError as e:
        note("error", video, "video", str(e))
        return None
    ticks = resample(times, spec.fps)
    windows = clip_windows(len(ticks), spec)
    if not windows:
        note("exclusion", video, "video", f"{video}: {len(ticks)} frames at {spec.fps:g} FPS, shorter than one "
             f"clip of {spec.length} (partial_clip: drop)")
        return None
    lab = None
    if not row["labels"]:
        note("exclusion", row["video"], "labels", "no labels: its clips are extracted and scored, left out of "
             "fine-tuning, detector training and metrics")
    else:
        try:
            lab = _labels(root / row["labels"])
        except ValueError as e:
            note("error", root / row["labels"], "labels", str(e))
            return None
    streams = _episode_streams(root, row, params, video, times, note)
    motion = None if streams is None else _motion_streams(root / row["bag"], params, note)
    graphs = _episode_graphs(root, row, params, note)
    rows, blocks = [], {"frames": [], "actions": [], "sensor": [], "scene_graph": [], "scene_graph_clean": [],
                        "silence": [], "dynamics": [], "effort": [], "motion": []}
    ctx = {"row": row, "params": params, "spec": spec, "video": video, "video_t": times - times[0],
           "start_clock": float(row["video_start_s"]), "streams": streams, "graphs": graphs,
           "motion": None if motion is None else [streams[0], *motion],  # the torques, then motion_inputs
           "onset": float(row["anomaly_onset_s"]) if row["anomaly_onset_s"] else np.nan}
    for i, w in enumerate(windows):
        src = ticks[w]
        real = len(np.unique(w))  # ticks that are not padding
        if lab is not None:
            labs = lab.reindex(src[:real])
            if labs.action.isna().any():
                note("error", root / row["labels"], "labels", f"{root / row['labels']}: no label for frame "
                     f"{int(src[:real][labs.action.isna().to_numpy()][0])}")
                return None
        else:
            labs = None
        r, parts = _clip(ctx, i, w, src, real, labs)
        for k, v in parts.items():
            blocks[k].append(v)
        rows.append(r)
    if streams is not None and any(not r["sensor_ok"] for r in rows):
        bad = sum(not r["sensor_ok"] for r in rows)
        note("note", row["bag"], "sensor", f"{bad} of {len(rows)} clips have a sensor bin with no sample within "
             f"{params['sensor_max_gap_s']} s (incomplete: left out of runs that need sensors)")
    return rows, blocks


def _episode_streams(root: Path, row, params: dict, video: Path, times: np.ndarray, note):
    """The bag's sensor streams, or None (noted): no bag, an unreadable one, or one whose time range misses the video."""
    if not row["bag"]:
        note("exclusion", row["video"], "sensor", "no bag in the manifest: excluded from runs that need sensors")
        return None
    bag = root / row["bag"]
    try:
        streams = read_streams(bag, params["sensor_channels"])
        b0, b1 = time_range(streams)
    except SensorError as e:
        note("error", bag, "sensor", str(e))
        return None
    start_clock = float(row["video_start_s"])
    v1 = start_clock + (times[-1] - times[0])
    if b1 < start_clock or b0 > v1:
        note("error", bag, "sensor", f"{bag}: its time range [{b0:.3f}, {b1:.3f}] s does not overlap the video "
             f"{video} [{start_clock:.3f}, {v1:.3f}] s (video_start_s): a bag of another recording?")
        return None
    return streams


def _motion_streams(bag: Path, params: dict, note):
    """The bag's `motion_inputs` streams, or None (noted: the `effort` / `motion` blocks stay empty)."""
    if not params["motion_inputs"]:
        return None
    try:
        return read_streams(bag, params["motion_inputs"])
    except SensorError as e:
        note("exclusion", bag, "motion", f"{e} (motion_inputs): the effort and motion blocks are missing")
        return None


def _episode_graphs(root: Path, row, params: dict, note) -> dict:
    """column -> (frame times, matrices) of the row's readable scene-graph files (the others noted)."""
    graphs = {}
    for col in ("scene_graph", "scene_graph_clean"):
        if row[col]:
            try:
                graphs[col] = frame_matrices(root / row[col], fmt=params["scene_graph_format"])
            except GraphError as e:
                note("error", root / row[col], col, str(e))
        elif col == "scene_graph":
            note("exclusion", row["video"], col, "no scene graph in the manifest")
    return graphs


def _clip(ctx: dict, i: int, w, src, real: int, labs) -> tuple[dict, dict]:
    """(the clip table's row, the clip's part of each block) of window `w` of an episode (`ctx`: what `_episode`
    read); `labs`: the labels of its real frames (None: an unlabelled recording)."""
    row, params, spec, streams, graphs = ctx["row"], ctx["params"], ctx["spec"], ctx["streams"], ctx["graphs"]
    start_s, end_s = w[0] / spec.fps, (w[0] + real) / spec.fps
    if labs is not None:
        actions = labs.action.to_numpy()
        vals, counts = np.unique(actions, return_counts=True)
        action, frac = vals[np.argmax(counts)], float(labs.anomaly.astype(int).mean())
    else:  # an unlabelled clip: no action, no anomaly flag (split "unlabelled" keeps it out of fitting and metrics)
        actions, action, frac = np.array([], object), "", np.nan
    ep, t0 = row["episode"], ctx["start_clock"] + start_s
    r = {"clip_id": f"{ep}/{i:04d}", "episode": ep, "participant": row["participant"], "trial": row["trial"],
         "anomaly_type": row["anomaly_type"], "onset_s": ctx["onset"], "clip": i, "start_s": start_s, "end_s": end_s,
         "t0_clock": t0, "t1_clock": ctx["start_clock"] + end_s, "real_frames": real,
         "action": action, "anomaly_frac": frac, "anomaly": bool(frac > params["anomaly_fraction"]),
         "labelled": labs is not None, "video": str(ctx["video"])}
    r["action_idx"] = ACTIONS.index(action) if action else -1
    parts = {"frames": src,
             "actions": np.array([np.mean(actions == a) if len(actions) else 0.0 for a in ACTIONS], np.float32)}
    if streams is not None:
        parts["sensor"], r["sensor_ok"] = sensor_block(streams, t0, r["t1_clock"], params["sensor_bins"],
                                                       params["sensor_max_gap_s"])
    else:
        parts["sensor"], r["sensor_ok"] = None, False
    parts["dynamics"] = dynamics_block(streams, t0, r["t1_clock"])[0] if streams is not None else None
    parts["effort"], parts["motion"] = grid_blocks(ctx["motion"], t0, r["t1_clock"], params["motion_points"],
                                                   params["sensor_max_gap_s"])
    gaps = [longest_gap(ctx["video_t"], start_s, end_s)]
    gaps += [longest_gap(s.stamps, t0, r["t1_clock"]) for s in streams] if streams is not None \
        else [np.nan] * len(params["sensor_channels"])
    gaps.append(longest_gap(graphs["scene_graph"][0], start_s, end_s) if "scene_graph" in graphs else np.nan)
    parts["silence"] = np.asarray(gaps, np.float32)
    for col in ("scene_graph", "scene_graph_clean"):
        parts[col], r[f"{col}_ok"] = graph_block(*graphs[col], start_s, end_s) if col in graphs else (None, False)
    return r, parts


def _stack(parts: list, width: int | None) -> np.ndarray:
    if width is None:
        return np.zeros((len(parts), 0), np.float32)
    return np.stack([p if p is not None else np.full(width, np.nan, np.float32) for p in parts]).astype(np.float32)


def build(root: Path, params: dict, progress: bool = True) -> ClipTable:
    root = Path(root).resolve()
    m = read_manifest(root)
    spec = ClipSpec.from_params(params)
    rows, parts, issues = [], {"frames": [], "actions": [], "sensor": [], "scene_graph": [], "scene_graph_clean": [],
                               "silence": [], "dynamics": [], "effort": [], "motion": []}, []
    for _, row in tqdm(list(m.iterrows()), desc="clip table", unit="recording", disable=not progress):
        got = _episode(root, row, params, spec, issues)
        if got is None:
            continue
        r, b = got
        rows += r
        for k in parts:
            parts[k] += b[k]
    clips = pd.DataFrame(rows)
    blocks = {"frames": np.stack(parts["frames"]).astype(np.int32) if rows else np.zeros((0, spec.length), np.int32),
              "actions": np.stack(parts["actions"]) if rows else np.zeros((0, len(ACTIONS)), np.float32)}
    blocks["silence"] = np.stack(parts["silence"]) if rows else np.zeros((0, len(params["sensor_channels"]) + 2), np.float32)
    for k in ("sensor", "dynamics", *GRID_BLOCKS, "scene_graph", "scene_graph_clean"):
        width = next((len(p) for p in parts[k] if p is not None), None)
        if width is not None:
            blocks[k] = _stack(parts[k], width)
    return ClipTable(clips, blocks, pd.DataFrame(issues, columns=["episode", "file", "kind", "modality", "reason"]), root)


def load(root: Path, params: dict, progress: bool = True, cache: bool = True) -> ClipTable:
    """The clip table of a dataset, from the cache when its inputs and parameters are unchanged."""
    root = Path(root).resolve()
    key = cache_key(root, params)
    folder = paths.clip_table_cache(key)
    if cache and (folder / "done").exists():
        arrays = np.load(folder / "blocks.npz")
        return ClipTable(pd.read_parquet(folder / "clips.parquet"), {k: arrays[k] for k in arrays.files},
                         pd.read_csv(folder / "issues.csv", keep_default_na=False), root, key)
    table = build(root, params, progress)
    table.key = key
    if cache:
        with paths.atomic_write(folder) as tmp:
            tmp.mkdir(parents=True)
            table.clips.to_parquet(tmp / "clips.parquet", index=False)
            np.savez(tmp / "blocks.npz", **table.blocks)
            table.issues.to_csv(tmp / "issues.csv", index=False)
            (tmp / "done").write_text(key)
    return table


def report(t: ClipTable) -> str:
    """Per recording: clips, modalities found, exclusions and errors with their reasons."""
    lines = []
    eps = list(dict.fromkeys(list(t.clips.episode.unique() if len(t.clips) else []) + list(t.issues.episode.unique())))
    for ep in eps:
        c = t.clips[t.clips.episode == ep] if len(t.clips) else t.clips
        mods = ["video"] + [m for m in ("sensor", "scene_graph", "scene_graph_clean")
                            if len(c) and f"{m}_ok" in c and c[f"{m}_ok"].any()]
        lines.append(f"{ep:24s} {len(c):4d} clips  {'+'.join(mods) if len(c) else '-'}")
        for r in t.issues[t.issues.episode == ep].itertuples():
            lines.append(f"    {r.kind:9s} [{r.modality}] {r.reason}")
    n_err = int((t.issues.kind == "error").sum())
    n_exc = int((t.issues.kind == "exclusion").sum())
    unlabelled = t.clips[~t.clips.labelled] if len(t.clips) else t.clips
    lines.append(f"{len(t)} clips from {t.clips.episode.nunique() if len(t.clips) else 0} recordings"
                 + (f" ({len(unlabelled)} clips of {unlabelled.episode.nunique()} unlabelled recordings: scored, "
                    "not fitted on nor counted in metrics)" if len(unlabelled) else "")
                 + f"; {n_exc} exclusion(s), {n_err} error(s)")
    return "\n".join(lines)
