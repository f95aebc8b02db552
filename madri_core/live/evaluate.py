"""The monitor's trade-off on held-out participants: every recording replayed as a stream through a bundle.

Per recording: alarm events before the onset (or in the whole normal video) are false alarms; a failure is
detected when an alarm's clip reaches past the onset (its end after the onset), with delay = the first
such clip's end - onset (the decision comes one frame period later). Reported beside each detection rate:
the chance a detector raising false alarms at the same rate at random would "detect" the failure
(1 - exp(-rate x the minutes after the onset)), which is what a rate without evidence looks like."""
from __future__ import annotations

import numpy as np
import pandas as pd
from tqdm.auto import tqdm


def evaluate(bundle, data, participants=None, stride=None, progress=True, enrol: int = 0,
             min_clips: int | None = None) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(per recording, summary) of a bundle (its folder, or one already loaded); `summary.attrs["events"]`: one row per alarm event. With `enrol` = N: each
    participant's first N normal recordings (by trial) enrol them (live/enrol.py) and leave the evaluation;
    the rest are replayed with their enrolment, and again without it (`summary.attrs["without_enrolment"]`:
    (per recording, summary, alarm events) on the same recordings)."""
    from ..ingest.table import read_manifest
    from .bundle import Bundle, load as load_bundle
    from .enrol import MIN_CLIPS, enrol as enrol_operator, manifest_recordings
    b = bundle if isinstance(bundle, Bundle) else load_bundle(bundle)
    participants = list(participants or b.meta["params"]["test_participants"])
    m = read_manifest(data)
    m = m[m.participant.isin(participants)]
    unlabelled = m[m.labels == ""]
    m = m[m.labels != ""]  # without labels a recording is neither normal nor anomalous: it cannot be counted
    if not len(m):
        raise ValueError(f"{data}: no labelled recording of the participants {participants}")
    if len(unlabelled) and progress:
        print(f"left out, no labels: {', '.join(unlabelled.episode)}")
    never = (m.anomaly_type != "") & (m.anomaly_onset_s.str.strip() == "")
    if never.any():  # a failure that never happened (no onset): its frames are all normal, as the offline metrics count it
        if progress:
            print(f"counted as normal, a failure kind but no onset: {', '.join(m.episode[never])}")
        m = m.assign(anomaly_type=m.anomaly_type.where(~never, ""))
    enrolments = {}
    if enrol:
        for part, g in m.groupby("participant"):
            normal = g[g.anomaly_type == ""]
            normal = normal.iloc[np.argsort(pd.to_numeric(normal.trial, errors="coerce").fillna(np.inf).to_numpy(),
                                            kind="stable")]  # trial order (the manifest's trial is text)
            if len(normal) <= enrol:
                raise ValueError(f"{data}: {part} has {len(normal)} normal recording(s); enrolling with {enrol} "
                                 f"leaves none to count false alarms on")
            take = list(normal.episode[:enrol])
            enrolments[part] = enrol_operator(b, manifest_recordings(data, take), part, stride,
                                              min_clips or MIN_CLIPS)
            m = m[~m.episode.isin(take)]
    per, streams, ev = _replay_all(b, m, data, stride, progress, enrolments)
    summary = _summarise(per, streams, unlabelled)
    summary.attrs["events"] = ev
    if enrol:
        per0, streams0, ev0 = _replay_all(b, m, data, stride, progress, {})
        summary.attrs["without_enrolment"] = (per0, _summarise(per0, streams0, unlabelled), ev0)
        summary.attrs["enrolments"] = enrolments
    return per, summary


def _replay_all(b, m: pd.DataFrame, data, stride, progress: bool, enrolments: dict):
    """(per recording, streams, events): events has one row per alarm event (its first clip: when, which
    modality fired and its share of the error, the online action, the detector; false or after the onset)."""
    from .. import events
    from .monitor import Decision, Monitor
    from .replay import replay
    rows, streams, alarm_events = [], [], []
    desc = "monitor, enrolled" if enrolments else "monitor"
    for _, r in tqdm(list(m.iterrows()), desc=desc, unit="recording", disable=not progress):
        mon = Monitor(b, stride=stride, video_start_s=float(r.video_start_s), enrolment=enrolments.get(r.participant))
        res = replay(mon, data / r.video, data / r.bag if r.bag else None, data / r.scene_graph if r.scene_graph else None)
        dec = [d for d in res["outputs"] if isinstance(d, Decision)]
        onset = float(r.anomaly_onset_s) if r.anomaly_onset_s else np.nan
        end = max((d.end_s for d in dec), default=0.0)
        a = np.array([d.alarm for d in dec], bool)
        t_end = np.array([d.end_s for d in dec])
        outcome = events.recording(a, t_end, onset)
        lat = [d.latency_s for d in dec]
        alarm_events += event_rows(dec, onset, episode=r.episode, participant=r.participant,
                                   kind=r.anomaly_type or "normal")
        streams.append({"p": np.array([d.p_value for d in dec]), "t_end": t_end, "onset": onset})
        rows.append({"episode": r.episode, "participant": r.participant, "kind": r.anomaly_type or "normal",
                     "onset_s": onset, "duration_s": end, "clips": len(dec),
                     "normal_min": (min(onset, end) if np.isfinite(onset) else end) / 60.0,
                     "after_onset_min": max(0.0, end - onset) / 60.0 if np.isfinite(onset) else 0.0,
                     **outcome,
                     "missing_share": float(np.mean([bool(d.missing) for d in dec])) if dec else np.nan,
                     "enrolled_share": float(np.mean([d.enrolled for d in dec])) if dec else np.nan,
                     "latency_p95_s": float(np.quantile(lat, 0.95)) if lat else np.nan,
                     "problems": "; ".join(res["problems"])})
    return pd.DataFrame(rows), streams, pd.DataFrame(alarm_events, columns=EVENT_COLUMNS)


EVENT_COLUMNS = ["episode", "participant", "kind", "start_s", "end_s", "to_recording_end_s", "false_alarm", "fired",
                 "fired_share", "action", "detector", "p_value"]


def event_rows(dec: list, onset: float, **ids) -> list[dict]:
    """One row per alarm event of a recording's decisions (a run of alarmed clips), from its first clip: a
    false alarm when that clip ends at or before the onset (or the recording is normal)."""
    from .. import events
    end = max((d.end_s for d in dec), default=0.0)
    out = []
    for i in np.flatnonzero(events.starts([d.alarm for d in dec])):
        d = dec[i]
        out.append({**ids, "start_s": d.start_s, "end_s": d.end_s, "to_recording_end_s": end - d.end_s,
                    "false_alarm": events.is_false(d.end_s, onset), "fired": d.fired,
                    "fired_share": d.shares[d.fired], "action": d.action, "detector": d.detector,
                    "p_value": d.p_value})
    return out


def _summarise(per: pd.DataFrame, streams: list, unlabelled: pd.DataFrame) -> pd.DataFrame:
    from ..events import upper_rate
    fa, minutes = int(per.false_alarms.sum()), float(per.normal_min.sum())
    rate = fa / minutes if minutes else np.nan
    out = [{"kind": "false alarms", "videos": len(per), "value": rate, "detail": f"{fa} events in {minutes:.1f} min of "
            f"normal video (95 % upper bound {upper_rate(fa, minutes):.2f}/min)"}]
    for kind, g in per[per.kind != "normal"].groupby("kind"):
        chance = float(np.mean(1 - np.exp(-rate * g.after_onset_min))) if np.isfinite(rate) else np.nan
        out.append({"kind": kind, "videos": len(g), "value": float(g.detected.mean()),
                    "detail": f"detected {int(g.detected.sum())}/{len(g)}, median delay "
                              f"{np.nanmedian(g.delay_s) if g.detected.any() else float('nan'):.2f} s; chance at this "
                              f"false-alarm rate {chance:.2f}", "median_delay_s": float(np.nanmedian(g.delay_s))
                    if g.detected.any() else np.nan, "chance": chance})
    f = per[per.kind != "normal"]
    if len(f):
        chance = float(np.mean(1 - np.exp(-rate * f.after_onset_min)))
        out.append({"kind": "all failures", "videos": len(f), "value": float(f.detected.mean()),
                    "detail": f"detected {int(f.detected.sum())}/{len(f)}, median delay "
                              f"{np.nanmedian(f.delay_s) if f.detected.any() else float('nan'):.2f} s; chance {chance:.2f}",
                    "median_delay_s": float(np.nanmedian(f.delay_s)) if f.detected.any() else np.nan, "chance": chance})
    summary = pd.DataFrame(out)
    if len(unlabelled):
        summary = pd.concat([summary, pd.DataFrame([{"kind": "unlabelled, left out", "videos": len(unlabelled),
                                                     "value": np.nan, "detail": ", ".join(unlabelled.episode)}])],
                            ignore_index=True)
    summary["latency_p95_s"] = float(per.latency_p95_s.max())
    summary.attrs["tradeoff"] = tradeoff(streams)
    return summary


def paired_events(with_: int, without: int) -> float:
    """Two-sided exact test of equal false-alarm rates on the same minutes of video: conditional on the total,
    the count with enrolment is binomial(total, 1/2) under equal rates."""
    from scipy.stats import binomtest
    n = with_ + without
    return float(binomtest(with_, n, 0.5).pvalue) if n else 1.0


def tradeoff(streams: list[dict]) -> pd.DataFrame:
    """Every candidate alarm rule applied to the same streams of p-values: false alarms per minute of
    normal video, the share of failures detected, the median delay. On the participants it is computed
    on: a description of the trade-off there, never a way to choose the rule (calibration does that)."""
    from .. import events
    from .calibrate import ALPHAS, WINDOWS, AlarmRule
    minutes = sum((min(s["onset"], s["t_end"].max()) if np.isfinite(s["onset"]) else s["t_end"].max()) / 60
                  for s in streams if len(s["t_end"]))
    rows = []
    for a in ALPHAS:
        for k, n in WINDOWS:
            rule = AlarmRule(a, k, n)
            fa, det, delays, nf = 0, 0, [], 0
            for s in streams:
                if not len(s["p"]):
                    continue
                out = events.recording(rule.alarms(s["p"]), s["t_end"], s["onset"])
                fa += out["false_alarms"]
                if np.isfinite(s["onset"]):
                    nf += 1
                    if out["detected"]:
                        det += 1
                        delays.append(out["delay_s"])
            rows.append({"alpha": a, "k": k, "n": n, "false_alarms_per_min": fa / minutes if minutes else np.nan,
                         "detection_rate": det / nf if nf else np.nan,
                         "median_delay_s": float(np.median(delays)) if delays else np.nan})
    return pd.DataFrame(rows)


def tradeoff_figure(t: pd.DataFrame, chosen: dict, title: str):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    sc = ax.scatter(t.false_alarms_per_min, t.detection_rate, c=t.k, cmap="viridis", s=18)
    fig.colorbar(sc, label="k (of n clips)")
    c = t[(t.alpha == chosen["alpha"]) & (t.k == chosen["k"]) & (t.n == chosen["n"])]
    ax.scatter(c.false_alarms_per_min, c.detection_rate, s=120, facecolors="none", edgecolors="r",
               label=f"chosen on calibration: {chosen['k']} of {chosen['n']}, p <= {chosen['alpha']:g}")
    ax.axvline(0.1, color="k", ls=":", lw=1, label="1 per 10 min")
    ax.set_xscale("symlog", linthresh=0.1)
    ax.set_xlim(left=0)
    ax.set_xlabel("false alarms per minute of normal video")
    ax.set_ylabel("failures detected (share)")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    return fig
