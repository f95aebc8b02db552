"""Alarm events on hand-computed cases, and one definition for every caller: the offline metrics (`Events`), the
live monitor's summary, `monitor-eval`'s per-recording outcome and its trade-off give the same answer on the
same decisions."""
import numpy as np
import pandas as pd
import pytest

from madri_core import events


def test_events_are_runs_of_alarmed_decisions():
    a = np.array([1, 1, 0, 1, 0, 0, 1], bool)
    assert events.count(a) == 3 and events.starts(a).tolist() == [1, 0, 0, 1, 0, 0, 1]
    assert events.count(np.zeros(0, bool)) == 0


def test_a_recording_false_alarms_detection_and_delay_by_hand():
    # clips end at 1..8 s, onset 4.5 s: alarms at clips ending 2-3 (one false event), 5 (past the onset) and 7-8
    end = np.arange(1.0, 9.0)
    a = np.array([0, 1, 1, 0, 1, 0, 1, 1], bool)
    out = events.recording(a, end, 4.5)
    assert out == {"false_alarms": 1, "detected": True, "delay_s": pytest.approx(0.5)}
    assert events.recording(a, end, np.nan) == {"false_alarms": 3, "detected": False, "delay_s": pytest.approx(np.nan, nan_ok=True)}
    # a clip ending exactly at the onset is before it: a false alarm, not a detection
    at = events.recording(np.array([0, 0, 0, 1, 0, 0, 0, 0], bool), end, 4.0)
    assert at["false_alarms"] == 1 and not at["detected"] and events.is_false(4.0, 4.0) and not events.is_false(4.1, 4.0)


def test_detection_delays_per_anomalous_video():
    # video a anomalous from 3.0 s; clips end at 2, 4, 6, 8; alarms at the clip ending 2 (before the onset: a false
    # alarm, not a detection) and 6 -> delay 3.0 s. Video b normal.
    end = np.array([2, 4, 6, 8, 2, 4, 6, 8.0])
    df = pd.DataFrame({"a": [1, 0, 1, 0, 0, 1, 0, 0], "y": [0, 1, 1, 1, 0, 0, 0, 0], "v": list("aaaabbbb"),
                       "onset": [3.0] * 4 + [np.nan] * 4})
    assert events.detection_delays(df.a, df.y, df.v, end, df.onset).to_dict() == {"a": 3.0}
    assert np.isnan(events.detection_delays(np.zeros(8, bool), df.y, df.v, end, df.onset)["a"])


def _event_case():
    # video a (normal, 5 clips of 2 s): alarms at clips 1, 2 (one event) and 4 (another): 2 false events in 10 s
    # video b (anomalous from 5.0 s, clips 0-4): alarms at clip 0 (before the onset: false) and clips 3, 4 (one
    # true event; the first alarmed clip past the onset is clip 3, ending at 8 s: delay 3 s)
    # video c (anomalous from 1.0 s): no alarm: missed
    rows = []
    for ep, onset, alarms in (("a", np.nan, [0, 1, 1, 0, 1]), ("b", 5.0, [1, 0, 0, 1, 1]), ("c", 1.0, [0, 0, 0, 0, 0])):
        for i, a in enumerate(alarms):
            rows.append({"episode": ep, "clip": i, "start_s": 2.0 * i, "end_s": 2.0 * i + 2, "onset_s": onset,
                         "anomaly": bool(np.isfinite(onset) and 2.0 * i + 2 > onset), "a": bool(a)})
    return pd.DataFrame(rows)


def test_event_metrics_of_a_clip_table_on_a_hand_computed_case():
    df = _event_case()
    ev = events.alarm_events(df.a, df)
    assert len(ev) == 4 and ev.true.tolist() == [False, False, False, True]  # a: 2 events, b: 1 false + 1 true
    m = events.event_metrics(df.a.to_numpy(), df)
    assert m["anomalous_videos"] == 2 and m["videos_detected"] == 1 and m["detection_rate"] == 0.5
    assert m["median_delay_s"] == pytest.approx(3.0)
    assert m["false_events_per_min"] == pytest.approx(2 / (10 / 60))  # the false events of normal video a
    assert m["event_precision"] == pytest.approx(1 / 4) and m["event_recall"] == 0.5 and m["events"] == 4


def test_the_event_curve_trades_false_alarms_for_detection():
    rng = np.random.default_rng(2)
    rows = [{"episode": f"e{v}", "clip": k, "start_s": 2.0 * k, "end_s": 2.0 * k + 2, "anomaly": v < 10 and k >= 5,
             "onset_s": 10.0 if v < 10 else np.nan} for v in range(20) for k in range(10)]
    df = pd.DataFrame(rows)
    c = events.event_curve(rng.normal(0, 1, len(df)) + 2.0 * df.anomaly.to_numpy(), df)
    assert (np.diff(c.threshold) > 0).all()
    assert (np.diff(c.detection_rate) <= 1e-12).all() and (np.diff(c.false_events_per_min) <= 1e-12).all()
    assert c.detection_rate.iloc[-1] == 0 and c.false_events_per_min.iloc[-1] == 0  # above every score: silence


@pytest.mark.parametrize("onset", [7.5, 4.0, 100.0, np.nan])
def test_offline_metrics_the_monitors_summary_and_monitor_eval_agree_on_the_same_decisions(onset):
    """One recording's alarms through every caller: the offline clip table's `Events`, the monitor's `summary`,
    `monitor-eval`'s per-recording outcome and its rule trade-off."""
    from madri_core.live.calibrate import AlarmRule
    from madri_core.live.evaluate import tradeoff
    from madri_core.live.monitor import Decision
    from madri_core.live.replay import summary
    rng = np.random.default_rng(4)
    p = np.where(rng.random(24) < 0.3, 0.001, 0.5)
    rule = AlarmRule(0.01, 1, 1)
    a = rule.alarms(p)
    start = np.arange(24) * 0.5
    end = start + 2.0
    live = events.recording(a, end, onset)
    dec = [Decision(i, start[i], end[i], 0.0, p[i], bool(a[i]), "m", [], "vision", {"vision": 1.0}, {}, "Idle", 0.01)
           for i in range(24)]
    s = summary(dec, {"lag_s": [], "problems": []}, onset)
    clips = pd.DataFrame({"episode": "e", "clip": np.arange(24), "start_s": start, "end_s": end, "onset_s": onset,
                          "anomaly": end > onset if np.isfinite(onset) else np.zeros(24, bool)})
    failure = bool(np.isfinite(onset) and (end > onset).any())
    if failure:
        off = events.event_metrics(a, clips)
        assert off["videos_detected"] == int(live["detected"])
        assert off["median_delay_s"] == pytest.approx(live["delay_s"], nan_ok=True)
        t = tradeoff([{"p": p, "t_end": end, "onset": onset}]).set_index(["alpha", "k", "n"]).loc[(0.01, 1, 1)]
        assert t.detection_rate == float(live["detected"])
        assert t.median_delay_s == pytest.approx(live["delay_s"], nan_ok=True)
    assert s["alarm_events"] == events.count(a)
    assert (s["delay_s"] is None) == (not live["detected"])
    if live["detected"]:
        assert s["delay_s"] == pytest.approx(live["delay_s"])
