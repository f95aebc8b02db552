"""Replay a recording through the monitor as a stream: video frames as they decode, the bag's messages
and the scene graph's frames merged in time order (at wall-clock pace with `realtime`). Writes
decisions.jsonl (one line per clip or stream event), frames.csv (each frame scored by the clips that
cover it) and timeline.png. A truncated video or a bag that ends early ends the replay with what it saw."""
from __future__ import annotations

import heapq
import json
import time
from pathlib import Path
from typing import Iterator

import numpy as np
import pandas as pd

from .monitor import Monitor

SENSOR, SCENE, VIDEO = 0, 1, 2  # at equal times: state first, then the frame that may complete a clip


def bag_messages(bag: Path, topics: set, problems: list) -> Iterator[tuple[float, int, tuple]]:
    """(stamp, SENSOR, (topic, message)) in the bag's order; a broken bag ends the stream (noted)."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    try:
        with AnyReader([Path(bag)], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
            conns = [c for c in reader.connections if c.topic in topics]
            for conn, bag_ns, raw in reader.messages(connections=conns):
                msg = reader.deserialize(raw, conn.msgtype)
                h = getattr(msg, "header", None)
                t = h.stamp.sec + h.stamp.nanosec * 1e-9 if h is not None else bag_ns * 1e-9
                yield t, SENSOR, (conn.topic, msg)
    except Exception as e:  # rosbags raises its own types; the stream ends here, said so
        problems.append(f"{bag}: the bag ended with an error ({type(e).__name__}: {e})")


def bag_topics(bag: Path) -> set:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    try:
        with AnyReader([Path(bag)], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
            return {c.topic for c in reader.connections}
    except Exception as e:
        raise ValueError(f"{bag}: not a readable ROS bag ({type(e).__name__}: {e})") from e


def video_frames(video: Path, start: float, problems: list, done: dict | None = None) -> Iterator[tuple[float, int, tuple]]:
    """(clock, VIDEO, (video time, frame)); `done["video"]` turns True when the video has ended, `done["last"]`
    is the last frame's clock."""
    from ..ingest.clips import VideoError, iter_frames
    t0 = None
    try:
        for t, f in iter_frames(video):
            t0 = t if t0 is None else t0
            if done is not None:
                done["last"] = start + (t - t0)
            yield start + (t - t0), VIDEO, (t - t0, f)
    except VideoError as e:
        problems.append(f"video ended early: {e}")
    finally:
        if done is not None:
            done["video"] = True


def scene_frames(path: Path, start: float) -> Iterator[tuple[float, int, tuple]]:
    from ..ingest.graphs import frame_matrices
    t, m = frame_matrices(path)
    for ti, mi in zip(t, m):
        yield start + float(ti), SCENE, (float(ti), mi)


def find_video_start(video: Path) -> tuple[float, dict] | None:
    """(video_start_s, manifest row) from a manifest.csv in a folder above the video, when it lists it."""
    video = Path(video).resolve()
    for folder in video.parents:
        m = folder / "manifest.csv"
        if m.is_file():
            df = pd.read_csv(m, keep_default_na=False, dtype=str)
            for _, row in df.iterrows():
                if (folder / row["video"]).resolve() == video:
                    return float(row["video_start_s"]), dict(row, root=str(folder))
            return None
    return None


def episode_paths(data: Path, episode: str) -> dict:
    """video, bag, scene_graph (paths or None) of one recording of a dataset's manifest."""
    from ..ingest.table import read_manifest
    m = read_manifest(data)
    row = m[m.episode == episode]
    if not len(row):
        raise ValueError(f"{data / 'manifest.csv'}: no episode {episode!r} (e.g. {', '.join(m.episode.head(3))})")
    r = row.iloc[0]
    return {k: (str(Path(data) / r[k]) if r[k] else None) for k in ("video", "bag", "scene_graph")}


def replay(monitor: Monitor, video: Path, bag: Path | None = None, scene_graph: Path | None = None,
           realtime: bool = False, on_output=None) -> dict:
    """Stream one recording through `monitor`; every decision and event goes to `on_output` (and is returned)."""
    problems: list = []
    done = {"video": False, "last": float("-inf")}
    sources = [video_frames(video, monitor.video_start_s, problems, done)]
    if bag is not None:
        topics = bag_topics(bag)
        monitor.select_topics(topics)
        sources.append(bag_messages(bag, topics, problems))
    if scene_graph is not None:
        sources.append(scene_frames(scene_graph, monitor.video_start_s))
    outputs, lag = [], []
    wall0 = clock0 = None
    emit = on_output or (lambda o: None)
    for clock, kind, item in heapq.merge(*sources, key=lambda x: (x[0], x[1])):
        if done["video"] and clock > done["last"] + 2.0 / monitor.spec.fps:  # no clip reaches this far
            break
        if realtime:
            if wall0 is None:
                wall0, clock0 = time.perf_counter(), clock
            ahead = (clock - clock0) - (time.perf_counter() - wall0)
            if ahead > 0:
                time.sleep(ahead)
            lag.append(max(0.0, -ahead))
        if kind == SENSOR:
            topic, msg = item
            monitor.push_sensor(topic, clock, msg)
        elif kind == SCENE:
            monitor.push_scene_graph_matrix(*item)
        else:
            for o in monitor.push_frame(*item):
                outputs.append(o)
                emit(o)
    for o in monitor.close():
        outputs.append(o)
        emit(o)
    return {"outputs": outputs, "problems": problems, "lag_s": lag}


def per_frame(decisions: list, fps: float, length: int) -> pd.DataFrame:
    """Each tick scored by the clips covering it: the largest score, the smallest p-value, any alarm."""
    if not decisions:
        return pd.DataFrame(columns=["tick", "t_s", "score_max", "p_min", "alarm", "clips"])
    n = int(round(max(d.end_s for d in decisions) * fps))
    score = np.full(n, -np.inf)
    p = np.full(n, np.inf)
    alarm = np.zeros(n, bool)
    count = np.zeros(n, int)
    for d in decisions:
        a, b = int(round(d.start_s * fps)), min(n, int(round(d.start_s * fps)) + length)
        score[a:b] = np.maximum(score[a:b], d.score)
        p[a:b] = np.minimum(p[a:b], d.p_value)
        alarm[a:b] |= d.alarm
        count[a:b] += 1
    df = pd.DataFrame({"tick": np.arange(n), "t_s": np.arange(n) / fps, "score_max": score, "p_min": p,
                       "alarm": alarm, "clips": count})
    return df.replace([np.inf, -np.inf], np.nan)


def timeline(decisions: list, events: list, title: str, onset_s: float | None = None):
    """Score against its calibrated p-value, alarms shaded, the true onset when known."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (ax, bx) = plt.subplots(2, 1, figsize=(10, 4.5), sharex=True, height_ratios=[2, 1])
    t = np.array([d.end_s for d in decisions])
    ax.plot(t, [d.score for d in decisions], lw=1.2, label="score (clip end)")
    for d in decisions:
        if d.alarm:
            ax.axvspan(d.end_s - 0.5 * (t[1] - t[0] if len(t) > 1 else 0.5), d.end_s, color="tab:red", alpha=0.25, lw=0)
    bx.semilogy(t, [d.p_value for d in decisions], lw=1, color="tab:purple", label="p-value")
    alphas = [d.rule.get("alpha", np.nan) for d in decisions]
    bx.step(t, alphas, where="post", color="k", lw=0.8, ls="--", label="alpha (rule)")
    if onset_s is not None and np.isfinite(onset_s):
        for a in (ax, bx):
            a.axvline(onset_s, color="k", lw=1.5)
        ax.text(onset_s, ax.get_ylim()[1], " onset", va="top")
    for e in events:
        if e.get("event") == "silent":
            ax.axvline(e["last_message_s"], color="tab:orange", ls=":", lw=1.5)
            ax.text(e["last_message_s"], ax.get_ylim()[0], f" {e['stream']} silent", color="tab:orange", va="bottom")
    missing = [d.end_s for d in decisions if d.missing]
    if missing:
        ax.plot(missing, [ax.get_ylim()[0]] * len(missing), "|", color="tab:gray", label="a modality missing")
    ax.set_ylabel("reconstruction error")
    ax.set_title(title + " (red: alarms)")
    ax.legend(loc="upper left", fontsize=8)
    bx.set_ylabel("p-value")
    bx.set_xlabel("video time (s)")
    bx.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    return fig


def write_outputs(out: Path, result: dict, monitor: Monitor, title: str, onset_s: float | None) -> dict:
    """decisions.jsonl, frames.csv, timeline.png (each written whole or not at all)."""
    from .. import paths
    from .monitor import Decision
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    decisions = [o for o in result["outputs"] if isinstance(o, Decision)]
    events = [o for o in result["outputs"] if isinstance(o, dict)]
    with paths.atomic_write(out / "decisions.jsonl") as tmp:
        with open(tmp, "w") as f:
            for o in result["outputs"]:
                f.write(json.dumps(o.to_dict() if isinstance(o, Decision) else o) + "\n")
            for p in result["problems"]:
                f.write(json.dumps({"type": "event", "event": "ended", "message": p}) + "\n")
    with paths.atomic_write(out / "frames.csv") as tmp:
        per_frame(decisions, monitor.spec.fps, monitor.spec.length).to_csv(tmp, index=False)
    if decisions:
        fig = timeline(decisions, events, title, onset_s)
        with paths.atomic_write(out / "timeline.png") as tmp:
            fig.savefig(tmp, dpi=110)
        import matplotlib.pyplot as plt
        plt.close(fig)
    return summary(decisions, result, onset_s)


def summary(decisions: list, result: dict, onset_s: float | None) -> dict:
    from .. import events
    lat = np.array([d.latency_s for d in decisions]) if decisions else np.zeros(0)
    a = np.array([d.alarm for d in decisions], bool)
    end = np.array([d.end_s for d in decisions], float)
    onset = np.nan if onset_s is None else float(onset_s)
    outcome = events.recording(a, end, onset)
    # the first alarm past the onset (of a normal recording: the first alarm), and its delay
    first = float(end[a & events.past_onset(end, onset)][0]) if outcome["detected"] else \
        (float(end[a][0]) if a.any() and not np.isfinite(onset) else None)
    return {"clips": len(decisions), "alarmed_clips": int(a.sum()),
            "alarm_events": events.count(a),
            "first_alarm_s": first,
            "delay_s": outcome["delay_s"] if outcome["detected"] else None,
            "latency_p50_s": float(np.median(lat)) if lat.size else None,
            "latency_p95_s": float(np.quantile(lat, 0.95)) if lat.size else None,
            "max_lag_s": float(max(result["lag_s"])) if result["lag_s"] else None,
            "problems": result["problems"]}
