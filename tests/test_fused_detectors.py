"""The fused detectors' parts: the watchdog (silence is evidence), phase-conditioned normality (k-NN and
Gaussian), missing blocks, the fusion's false-alarm rate under the null, and calibration on data of its own."""
import numpy as np
import pandas as pd
import pytest
from scipy.stats import beta, binomtest
from sklearn.metrics import roc_auc_score

from madri_core.detectors import Detector, FusedDetector, combine_pvalues, windowed_pvalues
from madri_core.ingest.gaps import longest_gap, silence_columns

# rows: [phase | vision 12 | sensor 6 | silence 3 (video, arm, gripper)]
BLOCKS = {"phase": 1, "vision": 12, "sensor": 6, "silence": 3}
PHASE_MEANS = np.random.default_rng(5).normal(0, 3, (4, 6))  # each phase has its own normal sensor values


def rows(rng, n, phase=None, wrong_phase=False, silent=False):
    """Normal rows of four phases; `wrong_phase`: sensors normal for another phase (normal overall, wrong here);
    `silent`: the arm's topic stopped (its gap grows, its sensor values are missing)."""
    ph = rng.integers(0, 4, n) if phase is None else np.full(n, phase)
    vis = rng.normal(size=(n, 12))
    sens_of = (ph + 2) % 4 if wrong_phase else ph
    sens = PHASE_MEANS[sens_of] + 0.3 * rng.normal(size=(n, 6))
    gaps = np.column_stack([1 / 15 + 0.002 * rng.random(n), 0.01 + 0.001 * rng.random(n), 0.02 + 0.002 * rng.random(n)])
    if silent:
        sens[:] = np.nan
        gaps[:, 1] = rng.uniform(0.8, 2.0, n)
    return np.column_stack([ph, vis, sens, gaps]).astype(np.float32)


def fit(scorer, rng, **kw):
    X = rows(rng, 400)
    groups = np.repeat(np.arange(40), 10)  # 40 recordings of 10 clips
    det = FusedDetector(BLOCKS, "cauchy", scorer=scorer, bottleneck=4, layers=1, lr=3e-3, epochs=20, patience=20,
                        dropout=0.0, progress=False, **kw)
    return det.fit(X, X_val=rows(rng, 60), X_cal=rows(rng, 100), groups=groups)


@pytest.mark.parametrize("scorer", ["knn", "gauss"])
def test_phase_conditioned_scorers_catch_values_normal_elsewhere_but_wrong_in_this_phase(scorer, tmp_path):
    """Sensor values that are normal for another phase are anomalous in this one: k-NN to the phase's memory
    bank and the phase's Gaussian both see it (the sensor block fires); same contract and save/load as every
    detector; the held-out calibration is whole recordings."""
    rng = np.random.default_rng(0)
    det = fit(scorer, rng)
    assert det.threshold_ == pytest.approx(np.percentile(det.val_scores_, 95)) and len(det.val_scores_) == 100
    assert {len(c) for c in det.calibration_.values()} == {120}  # 12 of the 40 recordings, whole
    normal, wrong = rows(rng, 200), rows(rng, 200, wrong_phase=True)
    X, y = np.vstack([normal, wrong]), np.r_[np.zeros(200), np.ones(200)]
    s = det.decision_function(X)
    assert np.isfinite(s).all() and roc_auc_score(y, s) > 0.95
    ev = det.block_errors(wrong)
    assert (np.nanargmax(np.column_stack([ev[b] for b in ("vision", "sensor", "silence")]), 1) == 1).mean() > 0.9
    assert (s[:200] > det.threshold_).mean() < 0.12  # the calibrated threshold holds on new normal rows
    back = Detector.load(det.save(tmp_path / scorer))
    np.testing.assert_allclose(back.decision_function(X), s, rtol=1e-6)
    assert back.scorer == scorer and back.threshold_ == det.threshold_


def test_phase_conditioning_is_what_catches_them():
    """The same rows with every clip given one phase: the pooled normal data cover the wrong-phase values, so
    the detection falls to chance-like levels (the phase column is what the scorer conditions on)."""
    rng = np.random.default_rng(1)
    det = fit("knn", rng)
    normal, wrong = rows(rng, 200), rows(rng, 200, wrong_phase=True)
    y = np.r_[np.zeros(200), np.ones(200)]
    conditioned = roc_auc_score(y, det.decision_function(np.vstack([normal, wrong])))
    flat = np.vstack([normal, wrong]).copy()
    flat[:, 0] = 9  # a phase the bank never saw: the whole bank
    pooled = roc_auc_score(y, det.decision_function(flat))
    assert conditioned > 0.95 and pooled < conditioned - 0.2


@pytest.mark.parametrize("scorer", ["ae", "knn", "gauss"])
def test_a_stopped_topic_is_the_loudest_signal_and_the_clip_is_never_dropped(scorer):
    """The arm's topic stopped: the sensor block is missing (left out of the combination, not the row) and the
    watchdog's p-value for the arm's gap is tiny, so the clip scores above every normal clip and 'silence' fired."""
    rng = np.random.default_rng(2)
    det = fit(scorer, rng)
    normal, silent = rows(rng, 200), rows(rng, 50, silent=True)
    s_norm, s_sil = det.decision_function(normal), det.decision_function(silent)
    assert np.isfinite(s_sil).all() and s_sil.min() > s_norm.max()
    ev = det.block_errors(silent)
    assert np.isnan(ev["sensor"]).all() and (ev["silence"] > 5).all()
    P = det.parts_["silence"].stream_pvalues(silent[:, -3:])
    assert (P[:, 1] < 1e-6).all() and (P[:, 0] > 1e-3).all()  # the arm's stream, not the video's


def test_the_watchdog_gives_little_evidence_for_a_message_a_little_late():
    rng = np.random.default_rng(3)
    det = fit("knn", rng)
    late = rows(rng, 50)
    late[:, -2] = 0.011 + 0.01  # one arm message missed (one extra period)
    p = det.parts_["silence"].stream_pvalues(late[:, -3:])[:, 1]
    assert (p > 1e-3).all()


@pytest.mark.parametrize("how", ["cauchy", "fisher", "bonferroni"])
def test_the_fusions_false_alarm_rate_under_the_null_matches_its_nominal_level(how):
    """Independent uniform block p-values (the null: every block normal), some missing: the combined p-value is
    below alpha in a share of rows within the binomial 99.9 % interval of alpha (Bonferroni: at most alpha)."""
    rng = np.random.default_rng(4)
    n, alpha = 20000, 0.05
    P = rng.random((n, 4))
    P[rng.random((n, 4)) < 0.2] = np.nan
    P[np.isnan(P).all(1), 0] = rng.random(int(np.isnan(P).all(1).sum()))
    combined = 10.0 ** -combine_pvalues(P, how)
    k = int((combined <= alpha).sum())
    lo, hi = binomtest(int(alpha * n), n, alpha).proportion_ci(0.999)
    if how == "bonferroni":
        assert k / n <= hi
    else:
        assert lo <= k / n <= hi, (how, k / n)
    assert np.isnan(combine_pvalues(np.full((2, 3), np.nan), how)).all()  # no block: no score, never a zero


@pytest.mark.parametrize("scorer", ["gauss", "knn"])
def test_cross_fitted_calibration_scores_every_training_recording_out_of_fold_and_stays_calibrated(scorer, tmp_path):
    """`calibration_folds` 5: every normal training row is a block's calibration score, each by the block's
    scorer fitted without its recording's fold (a fold holds whole recordings); the kept scorer is fitted on
    all of them; new normal rows get block p-values at most alpha in a share within the 99.9 % interval of a
    conformal p-value's coverage given n calibration scores; the setting survives save and load; an autoencoder scorer and 1 fold are refused."""
    from madri_core.detectors import PhaseGauss, PhaseKNN
    rng = np.random.default_rng(11)
    X, groups = rows(rng, 400), np.repeat(np.arange(40), 10)
    det = FusedDetector(BLOCKS, scorer=scorer, progress=False, calibration_folds=5, spread_floor=0.3).fit(X, groups=groups)
    folds = det._folds(len(X), groups)
    assert all(len(set(folds[groups == g])) == 1 for g in range(40)) and np.bincount(folds).tolist() == [80] * 5
    ph, sens = X[:, 0].astype(np.int64), X[:, 13:19].astype(np.float64)
    assert len(det.calibration_["sensor"]) == len(X)  # the held-out share would give about 0.3 of them
    make = (lambda: PhaseGauss(16, 0.3)) if scorer == "gauss" else (lambda: PhaseKNN(3, 0.3))
    for k in (0, 3):  # a fold's calibration scores: the scorer fitted on the other folds
        out = folds == k
        oof = make().fit(sens[~out], ph[~out]).score(sens[out], ph[out])
        np.testing.assert_allclose(det.calibration_["sensor"][out], oof, rtol=1e-9)
    np.testing.assert_allclose(det.parts_["sensor"].score(sens[:20], ph[:20]), make().fit(sens, ph).score(sens[:20], ph[:20]),
                               rtol=1e-9)
    P = det.block_pvalues(rows(rng, 4000))["sensor"]
    # given its n calibration scores, a conformal p-value's coverage of alpha is Beta(a, n + 1 - a), a = alpha (n + 1)
    alpha, n = 0.05, len(X)
    a = int(alpha * (n + 1))
    lo, hi = beta.ppf([0.0005, 0.9995], a, n + 1 - a)
    assert lo - 0.01 <= float(np.mean(P <= alpha)) <= hi + 0.01, float(np.mean(P <= alpha))  # 0.01: 4000 rows
    back = Detector.load(det.save(tmp_path / "crossfit"))
    assert back.calibration_folds == 5 and det.describe()["calibration_folds"] == 5
    T = rows(rng, 50)
    np.testing.assert_allclose(back.decision_function(T), det.decision_function(T), rtol=1e-6)
    with pytest.raises(ValueError, match="phase scorers"):
        FusedDetector(BLOCKS, scorer="ae", calibration_folds=5)
    with pytest.raises(ValueError, match="at least 2"):
        FusedDetector(BLOCKS, scorer=scorer, calibration_folds=1)
    with pytest.raises(ValueError, match="cannot fill 5 cross-fitting folds"):
        FusedDetector(BLOCKS, scorer=scorer, calibration_folds=5, progress=False).fit(X[:40], groups=groups[:40] % 4)


def test_calibration_by_participant_scores_each_person_by_blocks_fitted_without_them():
    """`fused_calibration_unit` participant: a phase scorer's folds are the training people (each person's
    calibration scores from the block fitted on the others), so a block whose normal values shift with the
    person gives a new person's normal clips the modest evidence the shift deserves, where folds of recordings
    (each scored by a block that saw the same person) make it strong; recordings stay the unit for the
    autoencoders, without folds, and with fewer people than folds."""
    from madri_core.detectors import PhaseGauss
    from madri_core.pipeline.data import calibration_groups
    rng = np.random.default_rng(3)
    shift = np.zeros(19 + 3)
    shift[13:19] = 1.5  # the sensor block: where each person's normal values sit
    people = {"A": -1.0, "B": 1.0}
    X = np.vstack([rows(rng, 200) + people[who] * shift for who in people]).astype(np.float32)
    clips = pd.DataFrame({"participant": np.repeat(list(people), 200), "episode": np.repeat([f"e{i}" for i in range(40)], 10)})
    p = {"fused_calibration_unit": "participant", "fused_calibration_folds": 2}
    everything = np.ones(len(clips), bool)
    groups = calibration_groups(clips, p, "phase_gauss", everything)
    assert (groups == clips.participant).all()
    for q, model, mask in [({**p, "fused_calibration_unit": "recording"}, "phase_gauss", everything),
                           (p, "fused", everything), ({**p, "fused_calibration_folds": 0}, "phase_gauss", everything),
                           (p, "phase_gauss", (clips.participant == "A").to_numpy())]:
        assert (calibration_groups(clips, q, model, mask) == clips.episode[mask]).all(), (q, model)
    by_person = FusedDetector(BLOCKS, scorer="gauss", calibration_folds=2, spread_floor=0.3, progress=False).fit(X, groups=groups)
    ph, sens = X[:, 0].astype(np.int64), X[:, 13:19].astype(np.float64)
    a = (clips.participant == "A").to_numpy()
    np.testing.assert_allclose(by_person.calibration_["sensor"][a], PhaseGauss(16, 0.3).fit(sens[~a], ph[~a]).score(sens[a], ph[a]),
                               rtol=1e-9)
    by_recording = FusedDetector(BLOCKS, scorer="gauss", calibration_folds=2, spread_floor=0.3, progress=False).fit(
        X, groups=clips.episode.to_numpy())
    new_person = (rows(rng, 300) + 3.0 * shift).astype(np.float32)  # as far from B as B is from A: normal, elsewhere
    ev = {k: float(np.median(d.block_errors(new_person)["sensor"])) for k, d in [("person", by_person), ("recording", by_recording)]}
    assert ev["person"] < 1.0 < ev["recording"], ev


def test_longest_gap_counts_the_silence_a_clips_end_can_see():
    s = np.arange(0, 10.0, 0.01)  # 100 Hz for 10 s, then nothing
    assert longest_gap(s, 2.0, 4.0) == pytest.approx(0.01)
    assert longest_gap(s, 9.5, 11.5) == pytest.approx(11.5 - s[-1])  # the stream stopped: the gap runs to the end
    assert longest_gap(s[s < 3.0], 4.0, 5.0) == pytest.approx(5.0 - s[s < 3.0][-1])  # silent since before the clip
    assert longest_gap(np.array([]), 1.0, 3.0) == pytest.approx(2.0)
    assert silence_columns(["/a:x|/b:y", "/c:z"]) == ["video", "sensor:/a:x", "sensor:/c:z", "scene_graph"]


def test_validation_parts_are_disjoint_recordings_or_disjoint_halves_in_time():
    """Early stopping and calibration: disjoint normal recordings of the validation participants (at least 4),
    together all of them, the same for the same seed; with fewer, each recording's first and second half in
    time, at any stride (no clip of one part overlaps a clip of the other)."""
    from madri_core.pipeline.data import validation_parts
    eps = [f"e{i}" for i in range(9)]
    clips = pd.DataFrame({"episode": np.repeat(eps, 5), "clip": np.tile(np.arange(5), 9),
                          "participant": np.repeat(["P1", "P1", "P1", "P2", "P2", "P2", "P2", "P2", "P2"], 5),
                          "anomaly_type": np.repeat(["", "", "", "", "", "drop_cup", "", "", ""], 5)})
    clips["start_s"], clips["end_s"] = clips["clip"] * 2.0, clips["clip"] * 2.0 + 2.0
    clips["clip_id"] = clips.episode + "/" + clips["clip"].astype(str)
    p = {"train_participants": ["P1"], "val_participants": ["P2"], "test_participants": [], "seed": 0}
    stop, cal = validation_parts(clips, p)
    assert not set(clips.clip_id[stop]) & set(clips.clip_id[cal])
    assert not set(clips.episode[stop]) & set(clips.episode[cal])
    assert set(clips.episode[stop | cal]) == {"e3", "e4", "e6", "e7", "e8"} and clips.episode[cal].nunique() == 3
    again = validation_parts(clips, p)
    assert (again[0] == stop).all() and (again[1] == cal).all()
    # two validation recordings, cut at a stride of a quarter clip: halves in time
    few = clips[clips.episode.isin(["e3", "e4", "e0"])]
    fine = few.assign(start_s=few.start_s / 4, end_s=few.start_s / 4 + 2.0)  # overlapping clips, quarter stride
    for c in (few, fine):
        stop, cal = validation_parts(c, p)
        assert stop.any() and cal.any() and set(c.episode[stop]) == set(c.episode[cal]) == {"e3", "e4"}
        for ep in ("e3", "e4"):
            mine = (c.episode == ep).to_numpy()
            assert c.end_s[stop & mine].max() <= c.start_s[cal & mine].min()
    with pytest.raises(ValueError, match="no normal recording"):
        validation_parts(clips, {**p, "val_participants": ["P9"]})


def test_the_threshold_comes_from_the_calibration_rows_not_the_early_stopping_rows():
    from madri_core.detectors import FeatureAEDetector
    rng = np.random.default_rng(6)
    X, V, C = rng.normal(size=(200, 8)), rng.normal(size=(50, 8)), rng.normal(3, 1, size=(50, 8))
    det = FeatureAEDetector(bottleneck=2, enc_layers=1, dec_layers=1, epochs=3, progress=False)
    det.fit(X, X_val=V, X_cal=C)
    assert det.threshold_ == pytest.approx(np.percentile(det.decision_function(C), 95))
    assert det.threshold_ > np.percentile(det.decision_function(V), 95)


def _script_grammar():
    from madri_core.grammar import Grammar
    return Grammar.fit([[0, 0, 1, 2, 2, 3]] * 5, n_actions=4, smoothing=0.05)


def test_the_phase_is_the_decoded_script_position_never_the_label():
    """`phase_blocks` decodes the classifier's logits online: the labels of the clips do not enter; the second
    stretch of an action is a state of its own; time in phase counts the run; the surprise is high where the
    classifier sees an action the script does not expect next."""
    from madri_core.pipeline.extract import phase_blocks
    g = _script_grammar()
    seq = [0, 0, 1, 2, 2, 3]
    logits = np.full((6, 4), -4.0)
    logits[np.arange(6), seq] = 4.0
    clips = pd.DataFrame({"episode": "e", "clip": np.arange(6), "start_s": np.arange(6) * 2.0,
                          "end_s": np.arange(6) * 2.0 + 2.0, "action": ["x"] * 6})
    out = phase_blocks(clips, logits, g)
    shuffled = phase_blocks(clips.assign(action=list("abcdef")), logits, g)
    np.testing.assert_array_equal(out["phase"], shuffled["phase"])
    states = [g.states[int(s)] for s in out["phase"][:, 0]]
    assert [a for a, _ in states] == seq
    np.testing.assert_allclose(out["context"][:, 0], [2, 4, 2, 2, 4, 2])
    wrong = logits.copy()
    wrong[3] = -4.0
    wrong[3, 0] = 4.0  # "idle" where the script expects the second action's continuation
    surprise = phase_blocks(clips, wrong, g)["context"][:, 1]
    assert surprise[3] > 3 * max(out["context"][1:, 1].max(), 0.05)


def test_grammar_track_interleaves_filters_as_the_monitor_does():
    g = _script_grammar()
    rng = np.random.default_rng(0)
    logits = rng.normal(size=(9, 4))
    tr = g.track(logits, interleave=3)
    b = {}
    for n, row in enumerate(logits):
        b[n % 3] = g.filter_step(b.get(n % 3), row)
        assert tr["state"][n] == int(b[n % 3].argmax())
        assert tr["action"][n] == int(g.action_posterior(b[n % 3]).argmax())
    assert (tr["surprise"] >= 0).all()


def test_a_single_training_recording_holds_out_rows_instead_of_recordings():
    rng = np.random.default_rng(7)
    det = FusedDetector(BLOCKS, "cauchy", scorer="gauss", progress=False)
    det.fit(rows(rng, 100), X_cal=rows(rng, 30), groups=np.zeros(100))
    assert {len(c) for c in det.calibration_.values()} == {30}  # 30 % of the rows


def test_the_cauchy_combination_keeps_the_order_of_evidence_far_past_float_precision():
    """A block p-value of 1e-20 and one of 1e-200 must not tie (float64 rounds 1/2 - p to 1/2 below 1e-16):
    the combined evidence keeps growing, close to -log10 of the smallest p times the number of blocks."""
    P = np.array([[1e-20, 0.5, 0.5], [1e-200, 0.5, 0.5], [1e-6, 0.5, 0.5], [1e-9, 0.5, 0.5]])
    c = combine_pvalues(P, "cauchy")
    assert c[1] > c[0] > c[3] > c[2]
    assert c[1] == pytest.approx(200 - np.log10(3), abs=0.01) and c[0] == pytest.approx(20 - np.log10(3), abs=0.01)
    below, above = combine_pvalues(np.array([[0.999e-8, 0.5], [1.001e-8, 0.5]]), "cauchy")  # across the switch
    assert below == pytest.approx(above, abs=1e-3)


@pytest.mark.parametrize("scorer", ["knn", "gauss"])
def test_a_phase_whose_normal_clips_are_all_alike_cannot_turn_a_small_difference_into_overwhelming_evidence(scorer):
    """Fingers open all through a phase: without a floor on the phase's spread, a clip a hair away from it gets
    an astronomical score (and the alarm level rises above every failure); with it, the score stays modest,
    while a value another phase has is still caught."""
    from madri_core.detectors import PhaseGauss, PhaseKNN
    rng = np.random.default_rng(3)
    ph = np.repeat([0, 1], 200)
    spread = np.column_stack([rng.uniform(0.0, 0.04, 400), rng.normal(size=400)])
    V = np.where((ph == 0)[:, None], [0.04, 0.0], spread) + 1e-6 * rng.normal(size=(400, 2))
    make = (lambda f: PhaseKNN(3, f)) if scorer == "knn" else (lambda f: PhaseGauss(2, f))
    near = np.array([[0.039, 0.0]])  # fingers a millimetre less open
    far = np.array([[0.0, 0.0]])     # fingers closed: normal in phase 1, wrong in phase 0
    bare, floored = make(0.0).fit(V, ph), make(0.3).fit(V, ph)

    def ref(m):  # a typical normal score of the phase with a genuine spread
        return float(np.median(m.score(V[ph == 1], ph[ph == 1])))

    assert bare.score(near, np.array([0]))[0] > 1e3 * ref(bare)
    assert floored.score(near, np.array([0]))[0] < 30 * ref(floored)
    assert floored.score(far, np.array([0]))[0] > 10 * floored.score(near, np.array([0]))[0]


@pytest.mark.parametrize("scorer", ["knn", "gauss"])
def test_a_scene_graph_whose_relations_vanish_outweighs_a_few_rare_false_positives(scorer):
    """A relation's confidence is one unit: the person leaving (every usual relation gone at once) must weigh
    more in the scene-graph block than a few relations normal clips seldom show (a generator's false positives).
    Standardised, the rare columns' tiny spread lets the false positives win."""
    from madri_core.detectors import FusedDetector
    rng = np.random.default_rng(5)
    n, n_true, n_noise = 600, 10, 120
    present = rng.random((n, n_true)) < 0.85  # the person's usual relations, missed now and then
    true = np.where(present, rng.uniform(0.85, 1.0, (n, n_true)), 0.0)
    noise = np.where(rng.random((n, n_noise)) < 0.02, rng.uniform(0.5, 0.9, (n, n_noise)), 0.0)
    X = np.column_stack([np.zeros(n), true, noise]).astype(np.float32)  # one phase
    groups = np.repeat(np.arange(30), n // 30)
    det = FusedDetector({"phase": 1, "scene_graph": n_true + n_noise}, scorer=scorer, components=8,
                        spread_floor=0.3, progress=False).fit(X, groups=groups)
    gone = np.zeros((1, X.shape[1]), np.float32)  # nobody there: no relation of the person
    fp = X[:1].copy()
    fp[0, 1:1 + n_true] = 0.92
    fp[0, 1 + n_true + rng.choice(n_noise, 4, replace=False)] = 0.85  # four false positives on a full scene
    p = det.block_pvalues(np.vstack([gone, fp]))["scene_graph"]
    assert p[0] < p[1] / 5


def test_seconds_in_phase_at_a_finer_stride_run_per_filter_and_take_the_trained_strides_values():
    """Cut at stride 8 (4 filters for a grammar fitted at stride 32), each filter's clips follow each other at
    the trained stride: the seconds in phase are counted along that chain, so they take the values a stride-32
    table has, however the filters disagree between themselves."""
    from madri_core.pipeline.extract import seconds_in_phase
    length, fps, n = 32, 15.0, 24
    clips = pd.DataFrame({"episode": "e", "clip": np.arange(n), "start_s": np.arange(n) * 8 / fps,
                          "end_s": (np.arange(n) * 8 + length) / fps})
    phase = np.where(np.arange(n) % 4 == 1, 5, np.arange(n) // 12)  # filter 1 disagrees with the others
    s = seconds_in_phase(clips, phase, interleave=4)
    grid = length / fps * np.arange(1, 7)  # stride 32: 1, 2, ... clips into the run
    on_grid = lambda v: np.abs(np.asarray(v, float)[:, None] - grid[None]).min(1) < 1e-4  # noqa: E731
    assert on_grid(s).all()
    assert s[1::4].tolist() == pytest.approx(grid[:6].tolist())  # filter 1 never left its phase 5
    shared = seconds_in_phase(clips, phase)  # one chain for all: the runs break at every disagreement
    assert not on_grid(shared).all()


EMBED = np.random.default_rng(11).normal(0, 3, (2, 12))  # a recording's clips walk round a circle in 12 dimensions


def walk(rng, recordings, clips=10, jump=False):
    """Rows [phase | vision 12 | sequence 24] of recordings whose clips advance 0.5 rad round a circle, one clip
    to the next; `jump`: each recording's last clip lands half a turn on instead (a normal place to be, the
    wrong place to be next). Returns (rows, whether each row is a jump)."""
    out, jumped = [], []
    for _ in range(recordings):
        theta = rng.uniform(0, 2 * np.pi) + 0.5 * np.arange(clips) + 0.05 * rng.normal(size=clips)
        if jump:
            theta[-1] = theta[-2] + np.pi
        vis = np.column_stack([np.cos(theta), np.sin(theta)]) @ EMBED + 0.1 * rng.normal(size=(clips, 12))
        prev = np.vstack([np.full((1, 12), np.nan), vis[:-1]])
        out.append(np.column_stack([np.zeros(clips), vis, prev, vis]))
        jumped.append(np.arange(clips) == clips - 1 if jump else np.zeros(clips, bool))
    return np.vstack(out).astype(np.float32), np.concatenate(jumped)


def test_a_clip_normal_in_itself_but_not_after_the_one_before_it_is_caught_in_context(tmp_path):
    """Context across clips (`sequence`, `NextClip`): a clip half a turn from where the last one predicts it
    resembles normal clips (the vision block cannot tell), yet the prediction from its predecessor misses it
    (the sequence block fires); a recording's first clip has no predecessor and is scored without the block;
    the detector saves and loads with it."""
    rng = np.random.default_rng(3)
    blocks = {"phase": 1, "vision": 12, "sequence": 24}
    X, _ = walk(rng, 60)
    det = FusedDetector(blocks, "cauchy", scorer="gauss", components=4, progress=False).fit(
        X, X_cal=walk(rng, 10)[0], groups=np.repeat(np.arange(60), 10))
    T, jumped = walk(rng, 40, jump=True)
    ev = det.block_errors(T)
    second = np.tile(np.arange(10), 40) > 0
    assert roc_auc_score(jumped[second], ev["sequence"][second]) > 0.95
    assert roc_auc_score(jumped[second], ev["vision"][second]) < 0.7
    first = ~second
    assert np.isnan(ev["sequence"][first]).all() and np.isfinite(det.decision_function(T)).all()
    back = Detector.load(det.save(tmp_path / "seq"))
    np.testing.assert_allclose(back.decision_function(T), det.decision_function(T), rtol=1e-6)


def test_the_sequence_block_pairs_each_clip_with_its_filters_last_one_trained_stride_before():
    """Offline, as the monitor pairs them: clip n beside clip n - interleave of its recording (clip order),
    NaN before a chain's first clip; recordings never mix."""
    from madri_core.pipeline.extract import sequence_block
    clips = pd.DataFrame({"episode": ["a"] * 5 + ["b"] * 3, "clip": [0, 2, 1, 3, 4, 0, 1, 2]})
    vision = np.arange(8, dtype=np.float32)[:, None] * np.ones((1, 2), np.float32)
    S = sequence_block(clips, vision, interleave=2)
    prev_of = {0: None, 2: None, 1: 0, 3: 2, 4: 1, 5: None, 6: None, 7: 5}  # row -> its predecessor's row
    for row, pred in prev_of.items():
        np.testing.assert_array_equal(S[row, 2:], vision[row])
        if pred is None:
            assert np.isnan(S[row, :2]).all()
        else:
            np.testing.assert_array_equal(S[row, :2], vision[pred])


def arm_clips(rng, n, points=16, push=False):
    """Clips of a two-joint arm: `motion` = the joint angles, velocities and accelerations at each instant,
    `effort` = gravity and inertia through them plus sensor noise; `push`: an external 0.8 Nm on joint 1
    for a third of the clip (a collision), which leaves the torques inside their normal range."""
    E, M = [], []
    for _ in range(n):
        t = np.linspace(0, 2, points)
        a, w, ph = rng.uniform(0.3, 0.8, 2), rng.uniform(1, 2, 2), rng.uniform(0, 2 * np.pi, 2)
        q = rng.uniform(-0.5, 0.5, 2) + a * np.sin(w * t[:, None] + ph)
        dq = a * w * np.cos(w * t[:, None] + ph)
        ddq = -a * w ** 2 * np.sin(w * t[:, None] + ph)
        tau = np.column_stack([3 * np.cos(q[:, 0]) + np.cos(q.sum(1)) + 0.4 * ddq[:, 0], np.cos(q.sum(1)) + 0.2 * ddq[:, 1]])
        tau += 0.05 * rng.normal(size=tau.shape)
        if push:
            tau[points // 3: 2 * points // 3, 0] += 0.8
        E.append(tau.reshape(-1))
        M.append(np.column_stack([q, dq, ddq]).reshape(-1))
    return np.column_stack([np.zeros(n), np.array(E), np.array(M)]).astype(np.float32)


def test_a_torque_the_arms_motion_does_not_explain_is_caught_though_the_torques_look_normal(tmp_path):
    """The external torque (`effort` with `motion`, `ExternalTorque`): a push on the arm keeps every torque
    within its normal range, so the torques alone (a phase Gaussian on them) barely see it, while the residual
    of the dynamics model learned on normal clips does; a clip whose motion is missing (the arm's topics
    stopped) is scored without the block; the detector saves and loads with it."""
    rng = np.random.default_rng(4)
    points = 16
    blocks = {"phase": 1, "effort": 2 * points, "motion": 6 * points}
    det = FusedDetector(blocks, "cauchy", scorer="gauss", components=4, progress=False, motion_points=points).fit(
        arm_clips(rng, 300, points), groups=np.repeat(np.arange(60), 5))
    T = np.vstack([arm_clips(rng, 100, points), arm_clips(rng, 100, points, push=True)])
    y = np.r_[np.zeros(100), np.ones(100)]
    auc = roc_auc_score(y, det.block_errors(T)["effort"])
    torques_only = FusedDetector({"phase": 1, "sensor": 2 * points}, scorer="gauss", components=4,
                                 progress=False).fit(arm_clips(rng, 300, points)[:, :1 + 2 * points],
                                                     groups=np.repeat(np.arange(60), 5))
    auc_torques = roc_auc_score(y, torques_only.decision_function(T[:, :1 + 2 * points]))
    assert auc > 0.93 and auc_torques < auc - 0.15  # measured: 0.96 and 0.71
    silent = T.copy()
    silent[:5, 1 + 2 * points:] = np.nan
    ev = det.block_errors(silent)
    assert np.isnan(ev["effort"][:5]).all() and np.isfinite(ev["effort"][5:]).all()
    back = Detector.load(det.save(tmp_path / "ext"))
    np.testing.assert_allclose(back.decision_function(T), det.decision_function(T), rtol=1e-6)
    with pytest.raises(ValueError, match="needs both or neither"):
        FusedDetector({"phase": 1, "effort": 2 * points})


def graph_clips(rng, n, person_left=False):
    """[phase | a scene graph of 400 relation confidences]: 24 relations the person may be the subject of, each
    seen half the time (looking at or not, beside or in front of: which ones changes from clip to clip) with a
    confidence of 0.5-1, and 376 a generator reports falsely now and then (one time in a hundred, 0.3-1).
    `person_left`: the person's relations are gone; the false ones stay. A clip without the person is then no
    farther from the normal mean than a normal clip is: half-present relations vary as much as they weigh."""
    person = rng.uniform(0.5, 1.0, (n, 24)) * (rng.random((n, 24)) < 0.5)
    if person_left:
        person[:] = 0.0
    false = rng.uniform(0.3, 1.0, (n, 376)) * (rng.random((n, 376)) < 0.01)
    return np.column_stack([np.zeros(n), person, false]).astype(np.float32)


def test_the_relation_mass_view_sees_a_person_leave_that_the_scene_graph_block_barely_shows(tmp_path):
    """The `scene_mass` view (`ingest.graphs.relation_mass`, computed by the detector from the scene-graph
    columns, none of its own): the person leaving takes 12 relations away, a change the 400-dimensional block
    scored as it is (shared unit) weighs against the generator's false relations, while the one number of the
    view falls far outside its normal range; a clip without a scene graph has neither; the detector saves and
    loads with its view."""
    rng = np.random.default_rng(8)
    blocks = {"phase": 1, "scene_graph": 400}
    train, groups = graph_clips(rng, 400), np.repeat(np.arange(40), 10)
    det = FusedDetector(blocks, scorer="gauss", components=8, progress=False, views=("scene_mass",)).fit(
        train, groups=groups)
    T = np.vstack([graph_clips(rng, 100), graph_clips(rng, 100, person_left=True)])
    y = np.r_[np.zeros(100), np.ones(100)]
    ev = det.block_errors(T)
    assert set(ev) == {"scene_graph", "scene_mass"} and det.scored_blocks() == ["scene_graph", "scene_mass"]
    auc_view, auc_block = roc_auc_score(y, ev["scene_mass"]), roc_auc_score(y, ev["scene_graph"])
    assert auc_view > 0.97 and auc_block < auc_view - 0.1
    assert np.median(ev["scene_mass"][100:]) > np.quantile(ev["scene_mass"][:100], 0.99) + 1
    missing = T.copy()
    missing[:5, 1:] = np.nan
    ev = det.block_errors(missing)
    assert np.isnan(ev["scene_mass"][:5]).all() and np.isnan(ev["scene_graph"][:5]).all()
    assert np.isfinite(ev["scene_mass"][5:]).all()
    back = Detector.load(det.save(tmp_path / "mass"))
    assert back.views == ("scene_mass",)
    np.testing.assert_allclose(back.decision_function(T), det.decision_function(T), rtol=1e-6)
    with pytest.raises(ValueError, match="computed from the scene_graph block"):
        FusedDetector({"phase": 1, "vision": 4}, scorer="gauss", views=("scene_mass",))
    with pytest.raises(ValueError, match="phase scorer"):
        FusedDetector(blocks, scorer="ae", views=("scene_mass",))


def test_a_block_that_never_varies_in_normal_clips_fits_and_scores_any_departure_as_strong_evidence():
    """A block constant in every normal clip (a scene-graph relation the generator never reports, a channel that
    never moves) gives the phase Gaussian a direction without variance: it still fits, a normal clip scores
    as normal, and a clip that departs from the constant is far past every normal clip."""
    rng = np.random.default_rng(3)
    phase = np.repeat([0.0, 1.0, 2.0], 40)
    X = np.column_stack([phase, rng.normal(size=(120, 4)), np.zeros((120, 3))]).astype(np.float32)
    det = FusedDetector({"phase": 1, "vision": 4, "scene_graph": 3}, scorer="gauss", components=4,
                        progress=False).fit(X, groups=np.repeat(np.arange(24), 5))
    T = np.vstack([X[:20], X[:20]])
    T[20:, 5:] = 0.5  # relations normal clips never show
    ev = det.block_errors(T)
    assert np.isfinite(ev["scene_graph"]).all() and np.isfinite(det.decision_function(T)).all()
    assert ev["scene_graph"][:20].max() < 1 and ev["scene_graph"][20:].min() > 10


def test_a_block_the_axes_span_scores_one_clip_as_it_scores_a_batch():
    """A block of no more columns than components (the seconds in phase and the surprise: 2): the axes span it,
    so the residual off them is rounding noise. Scaled by its own normal mean (noise too) it turned rounding
    into evidence of order 1, and a clip scored alone (the monitor) scored apart from the same clip in a batch
    (the pipeline). The score is the phase's Mahalanobis distance alone, the same one row at a time."""
    from madri_core.detectors import PhaseGauss
    rng = np.random.default_rng(7)
    ph = np.repeat([0, 1, 2], 60)
    V = rng.normal(size=(180, 2)) * [0.5, 2.0] + ph[:, None]
    g = PhaseGauss(16).fit(V, ph)
    T, tph = rng.normal(size=(40, 2)) + 1.0, np.tile([0, 1], 20)
    batch = g.score(T, tph)
    one = np.array([g.score(T[i:i + 1], tph[i:i + 1])[0] for i in range(len(T))])
    np.testing.assert_allclose(one, batch, rtol=1e-9)
    Y, _ = g._project(g.scaler_.transform(T))
    maha = np.array([(y - g.phase_[p][0]) @ g.phase_[p][1] @ (y - g.phase_[p][0]) / 2 for y, p in zip(Y, tph)])
    np.testing.assert_allclose(batch, maha, rtol=1e-6, atol=1e-9)


def test_the_grid_samples_each_channel_inside_its_window_with_its_rate():
    """`sensors.grid_block`: a 30 Hz stream of a ramp sampled at the centres of equal stretches of the window
    (values and slopes exact for a line), samples outside the window unused, a gap longer than the limit NaN."""
    from madri_core.ingest.sensors import Stream, grid_block
    t = np.arange(0, 3, 1 / 30)
    s = Stream("/arm", "position", t, np.column_stack([2 * t + 1, -t]))
    block, ok = grid_block([s], 1.0, 2.0, points=4, max_gap_s=0.2, rates=True)
    G = block.reshape(4, 4)
    centres = 1.0 + (np.arange(4) + 0.5) / 4
    np.testing.assert_allclose(G[:, 0], 2 * centres + 1, atol=1e-5)
    np.testing.assert_allclose(G[:, 1], -centres, atol=1e-5)
    np.testing.assert_allclose(G[:, 2:], np.tile([2.0, -1.0], (4, 1)), atol=1e-4)
    assert ok
    s.values[:, 0][(t > 1.1) & (t < 1.9)] = np.nan  # 0.8 s without the first channel
    block, ok = grid_block([s], 1.0, 2.0, points=4, max_gap_s=0.2)
    G = block.reshape(4, 2)
    assert not ok and np.isnan(G[1:3, 0]).all() and np.isfinite(G[[0, 3], 0]).all() and np.isfinite(G[:, 1]).all()


def test_windowed_evidence_adds_up_what_persists_and_discounts_a_single_clip():
    """Fisher's combination over the clips ending within the window: p 0.01 four times in a row gives ~1e-5, once
    among three of 0.5 ~0.1; window 0 (or one clip in it) leaves every p-value as it is; a block without
    data in a clip is left out of its window, a window with none stays NaN; clips out of time order refused."""
    t = np.arange(6) * 0.5
    P = np.column_stack([[0.5, 0.01, 0.01, 0.01, 0.01, 0.5], [0.5, 0.5, 0.01, 0.5, 0.5, 0.5],
                         [np.nan, np.nan, 0.3, np.nan, np.nan, np.nan]])
    np.testing.assert_array_equal(windowed_pvalues(P, t, 0.0), P)
    np.testing.assert_array_equal(windowed_pvalues(P, t, 0.4), P)  # shorter than the stride: one clip each
    W = windowed_pvalues(P, t, 1.9)  # four clips
    assert W[4, 0] < 2e-4 and W[4, 1] > 0.05 and W[2, 1] > 0.01  # persistent: stronger; single: weaker than 0.01
    assert W[0, 0] == 0.5 and W[5, 2] == pytest.approx(0.3) and np.isnan(W[0, 2]) and np.isnan(W[:2, 2]).all()
    with pytest.raises(ValueError, match="time order"):
        windowed_pvalues(P, t[::-1], 1.0)


def test_windowed_evidence_under_the_null_keeps_its_nominal_level_for_independent_clips():
    """Independent uniform p-values (clips that do not overlap): each windowed p-value is Fisher's, uniform, so
    it is below alpha in a share within the binomial 99.9 % interval of alpha."""
    rng = np.random.default_rng(11)
    n, alpha = 20000, 0.05
    W = windowed_pvalues(rng.random((n, 2)), np.arange(n, dtype=float), 3.5)  # four clips a window
    lo, hi = binomtest(int(alpha * n), n, alpha).proportion_ci(0.999)
    assert all(lo <= (W[3:, j] <= alpha).mean() <= hi for j in range(2))


def test_a_moderate_departure_that_persists_is_caught_better_with_the_window(tmp_path):
    """Sensor values a little off in every clip of a stretch of recording: each clip alone is moderate evidence
    in one block of three; accumulated over 2 s the stretch separates from normal recordings better. Rows in any
    order give the same scores; window 0 is `decision_function`; the window is saved and loaded with the rest."""
    rng = np.random.default_rng(12)
    det = fit("gauss", rng, window_s=2.0)
    clips, X, y = [], [], []
    for r in range(40):
        Xr = rows(rng, 12)
        bad = r % 2 == 1
        if bad:
            Xr[4:, 13:19] += 0.45  # every sensor channel a little off from clip 4 on
        X.append(Xr)
        y += [0] * 4 + [int(bad)] * 8
        clips.append(pd.DataFrame({"episode": f"r{r}", "end_s": 2.133 + 0.533 * np.arange(12)}))
    X, y, clips = np.vstack(X), np.asarray(y), pd.concat(clips, ignore_index=True)
    windowed = det.stream_scores(X, clips.episode, clips.end_s)
    per_clip = det.decision_function(X)
    assert roc_auc_score(y, windowed) > roc_auc_score(y, per_clip) + 0.1 and roc_auc_score(y, windowed) > 0.85
    shuffle = rng.permutation(len(X))
    np.testing.assert_allclose(det.stream_scores(X[shuffle], clips.episode[shuffle], clips.end_s[shuffle]),
                               windowed[shuffle])
    back = Detector.load(det.save(tmp_path / "windowed"))
    assert back.window_s == 2.0
    np.testing.assert_allclose(back.stream_scores(X, clips.episode, clips.end_s), windowed, rtol=1e-6)
    det.window_s = 0.0
    np.testing.assert_array_equal(det.stream_scores(X, clips.episode, clips.end_s), per_clip)
    with pytest.raises(ValueError, match="window_s"):
        FusedDetector(BLOCKS, window_s=-1.0)
