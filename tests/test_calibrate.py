"""Calibrated alarms: conformal p-values hold their rate, the k-of-n rule counts as stated, the chosen rule
keeps its false-alarm rate on fresh normal streams; the online action filter and the one-pass features
agree with the batch code."""
import numpy as np
import pytest
import torch

from madri_core.events import count, target_verdict, upper_rate
from madri_core.live.calibrate import (AlarmRule, AlarmState, Calibration, DetectorWindows, choose_rule,
                                      leave_one_out_pvalues, pvalues)

CLIP_S = 8 / 15  # stride 8 at 15 FPS


def test_conformal_pvalues_hold_their_false_alarm_rate_on_exchangeable_normal_scores():
    rng = np.random.default_rng(0)
    cal = rng.gamma(2.0, 1.0, 2000)
    fresh = rng.gamma(2.0, 1.0, 200_000)
    p = pvalues(cal, fresh)
    for a in (0.005, 0.01, 0.05, 0.1):
        rate = (p <= a).mean()
        assert rate <= a + 0.003 and rate >= a - 0.006, (a, rate)


def test_pvalue_by_hand():
    cal = np.array([1.0, 2.0, 3.0, 4.0])
    np.testing.assert_allclose(pvalues(cal, [0.5, 2.0, 3.5, 9.0]), [5 / 5, 4 / 5, 2 / 5, 1 / 5])
    with pytest.raises(ValueError, match="at least one calibration score"):
        pvalues([], [1.0])


def test_per_phase_pvalues_hold_their_rate_in_every_phase_where_pooled_ones_do_not():
    """Two task phases whose normal scores sit at different levels (a handover is noisier than carrying):
    pooled p-values flag the noisy phase far beyond alpha, per-phase ones hold alpha in each phase."""
    rng = np.random.default_rng(1)
    level = {0: 0.0, 1: 2.0}
    ph_cal = rng.integers(0, 2, 3000)
    cal = rng.normal(0, 1, 3000) + np.vectorize(level.get)(ph_cal)
    ph = rng.integers(0, 2, 100_000)
    fresh = rng.normal(0, 1, 100_000) + np.vectorize(level.get)(ph)
    c = Calibration(cal, ph_cal)
    assert set(c.by_phase) == {0, 1}
    per, pooled = c.pvalues(fresh, ph), c.pvalues(fresh)
    for a in (0.01, 0.05):
        for k in (0, 1):  # valid given the calibration draw, to within its own spread (~1500 clips a phase)
            assert abs((per[ph == k] <= a).mean() - a) < 3 * np.sqrt(a * (1 - a) / 1500), (a, k)
        # pooled: the noisy phase takes nearly all the alarms (twice alpha), the quiet one almost none
        assert (pooled[ph == 1] <= a).mean() > 1.8 * a and (pooled[ph == 0] <= a).mean() < 0.2 * a
    # a phase with too few calibration clips takes the pooled scores; an unseen one too
    few = Calibration(cal[:25], np.r_[np.zeros(22, int), np.ones(3, int)], min_per_phase=20)
    assert set(few.by_phase) == {0}
    np.testing.assert_array_equal(few.pvalues([0.3, 0.3, 0.3], [1, 7, 0])[:2], pvalues(cal[:25], [0.3, 0.3]))
    np.testing.assert_array_equal(few.pvalues([0.3], [0]), pvalues(cal[:25][:22], [0.3]))
    assert few.floor([0]) == 1 / 23 and few.floor([1]) == 1 / 26 and few.floor() == 1 / 26
    with pytest.raises(ValueError, match="3 phases for 2"):
        Calibration([1.0, 2.0], [0, 1, 1])


def test_leave_one_out_per_phase_uses_only_the_other_videos_of_the_same_phase():
    a, b, c = np.array([1.0, 5.0]), np.array([2.0, 6.0]), np.array([3.0, 7.0])
    phases = [np.array([0, 1])] * 3
    loo, floor = leave_one_out_pvalues([a, b, c], phases, min_per_phase=2)
    # video a, phase 0: against {2, 3} -> p(1) = 3/3; phase 1: against {6, 7} -> p(5) = 3/3
    np.testing.assert_allclose(loo[0], [1.0, 1.0])
    np.testing.assert_allclose(loo[2], [1 / 3, 1 / 3])  # 3 against {1, 2}: none >= 3
    assert floor == 1 / 3
    pooled, floor_pooled = leave_one_out_pvalues([a, b, c])
    np.testing.assert_allclose(pooled[2], [(1 + 2) / 5, 1 / 5])  # 3 against {1, 5, 2, 6}; 7 against the same
    assert floor_pooled == 1 / 5


def test_k_of_n_alarms_and_events_by_hand():
    p = np.array([0.5, 0.01, 0.5, 0.01, 0.01, 0.5, 0.5, 0.5, 0.01])
    r = AlarmRule(alpha=0.02, k=2, n=3)
    #           suspicious: 0 1 0 1 1 0 0 0 1 ; windows of 3: sums 0 1 1 2 2 2 1 0 1
    np.testing.assert_array_equal(r.alarms(p), [0, 0, 0, 1, 1, 1, 0, 0, 0])
    assert count(r.alarms(p)) == 1
    live = AlarmState(r)
    np.testing.assert_array_equal([live.step(x) for x in p], r.alarms(p))


def test_a_k_of_n_window_never_mixes_two_detectors_p_values():
    """A stream scored by `all`, then (the arm silent) by `vision+scene_graph`, then by `all` again: each window
    holds the consecutive p-values of the detector deciding, under its own rule. Mixed, the second detector's first
    clip would alarm on the first detector's suspicious p-values."""
    strict, loose = AlarmRule(alpha=0.01, k=2, n=2), AlarmRule(alpha=0.05, k=2, n=3)
    stream = [("all", strict, 0.005), ("all", strict, 0.5), ("vsg", loose, 0.04), ("vsg", loose, 0.5),
              ("vsg", loose, 0.03), ("all", strict, 0.005), ("all", strict, 0.008)]
    w = DetectorWindows()
    got = [w.step(name, rule, p) for name, rule, p in stream]
    #   all: 0.005 0.5 -> no, no; vsg (its own window): 0.04 no, 0.5 no, 0.03 -> 2 of 3 <= 0.05: alarm;
    #   all again, from an empty window: 0.005 no, 0.008 -> 2 of 2 <= 0.01: alarm
    assert got == [False, False, False, False, True, False, True]
    mixed = AlarmRule(alpha=0.05, k=2, n=3).alarms(np.array([p for _, _, p in stream]))
    assert bool(mixed[2])  # one window over both detectors would have alarmed at the first vsg clip


def _ar1_streams(rng, n, length, phi=0.8):
    out = []
    for _ in range(n):
        e = rng.normal(size=length)
        x = np.zeros(length)
        for i in range(length):
            x[i] = phi * (x[i - 1] if i else 0.0) + e[i]
        out.append(np.exp(0.3 * x))  # positive, skewed, autocorrelated: like overlapping clips' errors
    return out


def test_the_chosen_rule_keeps_its_false_alarm_rate_on_fresh_normal_streams():
    rng = np.random.default_rng(1)
    cal = _ar1_streams(rng, 40, 120)
    minutes = sum(len(s) for s in cal) * CLIP_S / 60
    target = 0.5
    rule, summary = choose_rule(cal, minutes, target)
    assert summary["met_on_calibration"] and summary["calibration_per_min"] <= target
    fresh = _ar1_streams(rng, 300, 120)
    allcal = np.concatenate(cal)
    ev = sum(count(rule.alarms(pvalues(allcal, s))) for s in fresh)
    rate = ev / (sum(len(s) for s in fresh) * CLIP_S / 60)
    assert rate <= 1.5 * target, (rule, rate)
    # and it is not a rule that never fires: a shifted (anomalous) stream alarms
    shifted = [s * 3.0 for s in _ar1_streams(rng, 20, 60)]
    assert all(rule.alarms(pvalues(allcal, s)).any() for s in shifted)


def test_a_rule_that_cannot_fire_on_calibration_is_never_chosen():
    rng = np.random.default_rng(2)
    cal = _ar1_streams(rng, 3, 40)  # 80 scores leaving a video out: no p-value below 1/81
    rule, _ = choose_rule(cal, 120 * CLIP_S / 60, 0.1)
    assert rule.alpha >= 1 / 81


def test_rule_choice_refuses_bad_input():
    with pytest.raises(ValueError, match="at least 2 calibration videos"):
        choose_rule([np.ones(10)], 1.0, 0.1)
    with pytest.raises(ValueError, match="must be > 0"):
        choose_rule([np.ones(10), np.ones(10)], 1.0, 0.0)


def test_poisson_upper_bound():
    assert upper_rate(0, 1.0) == pytest.approx(2.9957, abs=1e-3)  # -ln(0.05)
    assert upper_rate(0, 10.0) == pytest.approx(0.29957, abs=1e-4)


def test_a_false_alarm_target_is_met_only_when_its_upper_bound_is_within_it():
    """0 events in 30 minutes bound the rate at 0.0999/min: one in ten minutes is shown; in 29 minutes, or with one
    event in 40 (0.025/min, bound 0.12), it is only consistent; 13 in 10.5 minutes are above it."""
    assert target_verdict(0, 30.0, 0.1) == "met"
    assert target_verdict(0, 29.0, 0.1) == "consistent"
    assert target_verdict(1, 40.0, 0.1) == "consistent"
    assert target_verdict(13, 10.5, 0.1) == "above"
    assert target_verdict(1, 5.0, 0.1) == "above"


def test_the_online_filter_step_by_step_equals_the_grammars_online_decoding():
    from madri_core.grammar import Grammar
    g = Grammar.fit([[0, 1, 2, 3], [0, 1, 1, 2, 3], [0, 2, 3]], n_actions=5)
    logits = np.random.default_rng(3).normal(size=(9, 5)) * 2
    want = g.online(logits)
    b = None
    for i, row in enumerate(logits):
        b = g.filter_step(b, row)
        np.testing.assert_allclose(g.action_posterior(b), want[i], atol=1e-9)


def test_one_pass_features_and_logits_equal_the_separate_ones():
    from madri_core.models.swin import build_backbone, features, features_and_logits
    cfg = dict(backbone="custom", stem="conv", pos_embed=True, frames_kept=8, crop=32, patch_size=[4, 4, 4],
               embed_dim=8, depths=[1, 1], num_heads=[1, 2], window_size=[2, 4, 4], time_bins=2, weights="")
    torch.manual_seed(0)
    model, _ = build_backbone(cfg, 7)
    model.eval()
    x = torch.randn(2, 3, 8, 32, 32)
    with torch.inference_mode():
        f, lg = features_and_logits(model, x)
        torch.testing.assert_close(f, features(model, x))
        torch.testing.assert_close(lg, model(x))


def test_alarm_events_are_runs_of_alarmed_clips_false_before_the_onset_and_name_what_fired():
    """monitor-eval's events.csv: one row per run of alarmed decisions, from its first clip; false when that
    clip ends at or before the onset; the number of false ones is what the recording's false alarms count."""
    from madri_core.live.evaluate import event_rows
    from madri_core.live.monitor import Decision
    alarms = [0, 1, 1, 0, 0, 1, 0, 1, 1, 1]
    dec = [Decision(i, 0.5 * i, 0.5 * i + 2.0, 1.0, 0.5, bool(a), "all", [], "sensor" if i < 5 else "vision",
                    {"sensor": 0.7 if i < 5 else 0.2, "vision": 0.3 if i < 5 else 0.8}, {}, "Idle", 0.01)
           for i, a in enumerate(alarms)]
    onset = 4.4  # clip 5 ends at 4.5: the second and third events come after it
    rows = event_rows(dec, onset, episode="e")
    assert [r["start_s"] for r in rows] == [0.5, 2.5, 3.5]
    assert [r["false_alarm"] for r in rows] == [True, False, False]
    assert [(r["fired"], r["fired_share"]) for r in rows] == [("sensor", 0.7), ("vision", 0.8), ("vision", 0.8)]
    assert sum(r["false_alarm"] for r in rows) == count(np.array(alarms, bool)[[d.end_s <= onset for d in dec]])
    assert rows[-1]["to_recording_end_s"] == 1.0 and rows[0]["episode"] == "e"  # 6.5 - 5.5
    assert all(r["false_alarm"] for r in event_rows(dec, float("nan")))  # a normal recording: every event
