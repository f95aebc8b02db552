"""One contract over every detector; planted anomalies above an AUROC floor; save/load; attribution."""
import numpy as np
import pytest
import torch
from sklearn.metrics import roc_auc_score

from madri_core.detectors import Detector, FeatureAEDetector, PixelAEDetector, ReferenceDetector, RuleScorer
from madri_core.models.autoencoder import FeatureAutoencoder

from .untrusted import Payload


def normal_data(n, rng, dim=40):
    """Normal rows lie near a 4-d subspace (as features of normal behaviour do), on an offset scale."""
    basis = np.random.default_rng(99).normal(size=(4, dim))
    return (rng.normal(size=(n, 4)) @ basis + 0.05 * rng.normal(size=(n, dim))) * 3 + 10


def feature_detectors():
    return [FeatureAEDetector(bottleneck=4, enc_layers=2, dec_layers=2, lr=3e-3, epochs=40, batch_size=32, patience=40,
                              dropout=0.0, progress=False),
            FeatureAEDetector(bottleneck=8, enc_layers=1, dec_layers=1, lr=3e-3, epochs=40, batch_size=32, patience=40,
                              dropout=0.1, progress=False),
            ReferenceDetector("iforest"), ReferenceDetector("ocsvm"), ReferenceDetector("pca")]


@pytest.mark.parametrize("det", feature_detectors(), ids=lambda d: f"{d.name}")
def test_contract_and_planted_anomalies(det, tmp_path):
    """The same contract for the autoencoders and the scikit-learn references: fit returns self, learns a
    threshold from the normal validation rows, scores planted anomalies above a floor, predicts 0/1 from
    that threshold, and survives save/load."""
    rng = np.random.default_rng(0)
    Xtr, Xva = normal_data(400, rng), normal_data(100, rng)
    normal = normal_data(100, rng)
    planted = normal_data(100, rng) + rng.normal(0, 3, (100, 40))  # off the normal subspace
    with pytest.raises(ValueError, match="no threshold"):
        det.fit(Xtr).predict(normal)  # without validation rows nothing to calibrate on
    assert det.fit(Xtr, X_val=Xva) is det
    learned = [k for k in vars(det) if k.endswith("_")]
    assert {"threshold_", "val_scores_"} <= set(learned), "learned statistics end in _"
    assert det.threshold_ == pytest.approx(np.percentile(det.decision_function(Xva), 95))
    X = np.vstack([normal, planted])
    s = det.decision_function(X)
    assert s.shape == (200,) and np.isfinite(s).all()
    auroc = roc_auc_score(np.r_[np.zeros(100), np.ones(100)], s)
    floor = 0.7 if det.name == "iforest" else 0.9  # an isolation forest is weak in 40-d against subspace outliers
    assert auroc > floor, auroc
    pred = det.predict(X)
    assert set(np.unique(pred)) <= {0, 1}
    np.testing.assert_array_equal(pred, (s > det.threshold_).astype(int))  # the threshold learnt at fit time
    assert pred[:100].mean() < 0.2 and pred[100:].mean() > pred[:100].mean()
    path = det.save(tmp_path / "det")
    back = Detector.load(path)
    assert back.threshold_ == det.threshold_
    np.testing.assert_array_equal(back.predict(X), pred)
    np.testing.assert_allclose(back.decision_function(normal), det.decision_function(normal), rtol=1e-5)
    with pytest.raises(ValueError, match="NaN"):
        det.decision_function(np.where(np.eye(5, 40) > 0, np.nan, normal[:5]))


def test_the_threshold_method_is_a_constructor_argument():
    rng = np.random.default_rng(3)
    Xtr, Xva = normal_data(200, rng), normal_data(60, rng)
    det = ReferenceDetector("pca", threshold="mean_std", k=2.0).fit(Xtr, X_val=Xva)
    v = det.decision_function(Xva)
    assert det.threshold_ == pytest.approx(v.mean() + 2.0 * v.std())
    assert ReferenceDetector("pca", percentile=80.0).fit(Xtr, X_val=Xva).threshold_ == pytest.approx(np.percentile(v, 80))
    with pytest.raises(ValueError, match="unknown threshold method"):
        ReferenceDetector("pca", threshold="minimum").fit(Xtr, X_val=Xva)


def test_standardisation_is_fitted_on_the_training_rows_only():
    rng = np.random.default_rng(1)
    Xtr, Xva = normal_data(200, rng), normal_data(50, rng) + 100
    for det in (FeatureAEDetector(bottleneck=4, enc_layers=1, dec_layers=1, epochs=2, progress=False),
                ReferenceDetector("ocsvm")):
        det.fit(Xtr, X_val=Xva)
        scaler = det.scaler_ if isinstance(det, FeatureAEDetector) else det.pipeline_["scale"]
        np.testing.assert_allclose(scaler.mean_, Xtr.mean(0), rtol=1e-5)
        np.testing.assert_allclose(scaler.scale_, Xtr.std(0), rtol=1e-4)


def test_block_attribution_names_the_modality_that_raised_the_alarm():
    rng = np.random.default_rng(2)
    X = np.hstack([normal_data(500, rng, 30), normal_data(500, rng, 10)[:, ::-1]])
    det = FeatureAEDetector(bottleneck=8, enc_layers=2, dec_layers=2, lr=3e-3, epochs=60, patience=60, dropout=0.0,
                            blocks={"vision": 30, "sensor": 10}, progress=False).fit(X[:400], X_val=X[400:])
    odd = X[400:].copy()
    odd[:, 30:] += rng.normal(0, 5, (100, 10))  # only the sensor block is off
    e = det.block_errors(odd)
    n = det.block_errors(X[400:])
    rel = {b: e[b] / n[b].mean() for b in e}  # error relative to the block's normal error
    assert rel["sensor"].mean() > 1.2 * rel["vision"].mean()  # the error leaks through the bottleneck, less
    assert (rel["sensor"] > rel["vision"]).mean() > 0.7
    with pytest.raises(ValueError, match="add up to"):
        FeatureAEDetector(blocks={"vision": 3}, progress=False).fit(X[:10])


def test_the_authors_architecture():
    m = FeatureAutoencoder(1765, bottleneck=16, enc_layers=3, dec_layers=2)
    lin = [l for l in m.modules() if isinstance(l, torch.nn.Linear)]
    assert [(l.in_features, l.out_features) for l in lin] == [(1765, 1182), (1182, 599), (599, 16), (16, 890),
                                                              (890, 1765)]
    assert isinstance(m.decoder[-1], torch.nn.Linear)  # the last decoder layer is a plain Linear
    blocks = [b for b in m.encoder] + [b for b in m.decoder[:-1]]
    assert all([type(x) for x in b] == [torch.nn.Linear, torch.nn.BatchNorm1d, torch.nn.ReLU, torch.nn.Dropout]
               for b in blocks)
    v = FeatureAutoencoder(768, bottleneck=32, enc_layers=1, dec_layers=1)
    assert [(l.in_features, l.out_features) for l in v.modules() if isinstance(l, torch.nn.Linear)] == [(768, 32), (32, 768)]


def test_the_pixel_baseline_follows_the_same_contract(tmp_path):
    rng = np.random.default_rng(0)
    X = (rng.random((12, 1, 8, 32, 32)) * 40 + 100).astype(np.uint8)
    det = PixelAEDetector(channels=(4, 8), epochs=2, batch_size=4, progress=False)
    assert det.fit(X[:8], X_val=X[8:]) is det
    assert det.threshold_ == pytest.approx(np.percentile(det.decision_function(X[8:]), 95))
    s = det.decision_function(X)
    assert s.shape == (12,)
    back = Detector.load(det.save(tmp_path / "px"))
    np.testing.assert_allclose(back.decision_function(X), s, rtol=1e-5)
    np.testing.assert_array_equal(back.predict(X), (s > det.threshold_).astype(int))
    with pytest.raises(ValueError, match="trained on"):
        det.decision_function(X[:, :, :, :16, :16])


def test_the_rule_scorers_measure_distance_from_the_normal_value_of_the_phase():
    from madri_core.detectors import RuleScorer
    rng = np.random.default_rng(0)
    phase = np.repeat([0, 1], 50).astype(float)
    normal = np.where(phase[:, None] == 0, 1.0, 5.0) + rng.normal(0, 0.1, (100, 3))  # phase 1's normal is 5, not 1
    X = np.hstack([phase[:, None], normal])
    torque = RuleScorer("torque_rule").fit(X[::2], X_val=X[1::2])
    # a value normal in phase 1 is far off in phase 0: phase decides, in units of the normal spread
    probe = np.array([[0, 5.0, 1.0, 1.0], [1, 5.0, 5.0, 5.0], [0, 1.0, 1.0, 1.0]])
    s = torque.decision_function(probe)
    assert s[0] > 25 and s[1] < 4 and s[2] < 4  # (5 - 1) / 0.1 = 40 normal spreads
    assert torque.predict(probe).tolist() == [1, 0, 0]
    grip = RuleScorer("gripper_rule").fit(X[::2])
    g = grip.decision_function(np.array([[0, 1.3, 1.0, 1.0], [1, 5.0, 5.0, 4.0]]))
    assert g[0] == pytest.approx(0.3, abs=0.05) and g[1] == pytest.approx(1.0, abs=0.05)  # metres from the normal
    unseen = torque.decision_function(np.array([[6, 3.0, 3.0, 3.0]]))  # a phase never seen: all phases' statistics
    assert np.isfinite(unseen).all()
    t = RuleScorer("clip_time").fit(np.array([[0.0], [2.0]]), X_val=np.array([[1.0], [3.0]]))
    np.testing.assert_array_equal(t.decision_function(np.array([[4.0], [0.5]])), [4.0, 0.5])
    with pytest.raises(ValueError, match="unknown rule"):
        RuleScorer("elbow_rule")
    with pytest.raises(ValueError, match="phase"):
        RuleScorer("torque_rule").fit(np.zeros((5, 1)))


def test_detectors_save_as_json_safetensors_and_skops_and_refuse_anything_that_could_run_code(tmp_path):
    import json
    import pickle
    import zipfile
    rng = np.random.default_rng(0)
    X = rng.normal(size=(80, 6)).astype(np.float32)
    for det in (ReferenceDetector("iforest", seed=0), RuleScorer("torque_rule"),
                FeatureAEDetector(bottleneck=2, enc_layers=1, dec_layers=1, epochs=2, progress=False)):
        Xd = np.hstack([rng.integers(0, 3, (80, 1)).astype(np.float32), X]) if det.name == "torque_rule" else X
        det.fit(Xd[:60], X_val=Xd[60:])
        path = det.save(tmp_path / det.name)
        assert sorted(p.suffix for p in path.iterdir()) <= [".json", ".safetensors", ".skops"]
        back = Detector.load(path)
        np.testing.assert_array_equal(back.decision_function(Xd), det.decision_function(Xd))
        assert back.threshold_ == det.threshold_ and np.array_equal(back.val_scores_, det.val_scores_)
    mark = tmp_path / "ran"
    # a skops file holding a type outside the trusted list is refused before it is built
    f = tmp_path / "iforest" / "pipeline.skops"
    with zipfile.ZipFile(f) as z:
        members = {n: z.read(n) for n in z.namelist()}
    schema = json.loads(members["schema.json"])
    schema["__module__"], schema["__class__"] = "os", "system"
    members["schema.json"] = json.dumps(schema).encode()
    with zipfile.ZipFile(f, "w") as z:
        for n, b in members.items():
            z.writestr(n, b)
    with pytest.raises(ValueError, match=r"pipeline\.skops: refused: .*os\.system"):
        Detector.load(tmp_path / "iforest")
    # a pickle where the weights should be, and a class the format does not know
    (tmp_path / "torque_rule" / "weights.safetensors").write_bytes(pickle.dumps(Payload(mark)))
    with pytest.raises(ValueError, match="not a readable safetensors file"):
        Detector.load(tmp_path / "torque_rule")
    meta = json.loads((tmp_path / "feature_ae" / "detector.json").read_text())
    (tmp_path / "feature_ae" / "detector.json").write_text(json.dumps({**meta, "class": "Popen"}))
    with pytest.raises(ValueError, match="is not a MADRI detector"):
        Detector.load(tmp_path / "feature_ae")
    assert not mark.exists()


def _blocks_with_one_anomalous(rng, n, planted: bool):
    """Three blocks as the modalities are: a wide one (vision-like), a narrow one (sensor-like), a sparse wide
    one; `planted` rows break only the narrow block's normal structure."""
    wide, narrow, sparse = normal_data(n, rng, 120), normal_data(n, rng, 8), normal_data(n, rng, 160)
    if planted:
        narrow = narrow + rng.normal(0, 15, narrow.shape)
    return np.hstack([wide, narrow, sparse])


BLOCKS = {"vision": 120, "sensor": 8, "scene_graph": 160}


def test_the_fused_detector_finds_one_modalitys_anomaly_and_names_it(tmp_path):
    """A failure that shows in one narrow block only: each block's own autoencoder, calibrated on held-out normal
    rows, gives that block a small p-value, and every fusion raises the score without the wide blocks diluting
    it; the block with the most evidence is the planted one. Same contract as every detector, save/load
    included."""
    from madri_core.detectors import FusedDetector
    rng = np.random.default_rng(1)
    Xtr, Xva = _blocks_with_one_anomalous(rng, 300, False), _blocks_with_one_anomalous(rng, 80, False)
    normal, planted = _blocks_with_one_anomalous(rng, 80, False), _blocks_with_one_anomalous(rng, 80, True)
    det = FusedDetector(BLOCKS, "cauchy", bottleneck=4, layers=1, lr=3e-3, epochs=25, patience=25, dropout=0.0,
                        progress=False)
    assert det.fit(Xtr, X_val=Xva) is det
    assert {len(c) for c in det.calibration_.values()} == {90}  # 30 % of the 300 training rows, held out
    X, y = np.vstack([normal, planted]), np.r_[np.zeros(80), np.ones(80)]
    s = det.decision_function(X)
    assert np.isfinite(s).all() and roc_auc_score(y, s) > 0.95
    for how in ("fisher", "bonferroni"):  # the same block p-values, combined otherwise
        det.combine = how
        assert roc_auc_score(y, det.decision_function(X)) > 0.95, how
    det.combine = "cauchy"
    ev = det.block_errors(planted)
    fired = np.array(list(ev))[np.argmax(np.column_stack(list(ev.values())), 1)]
    assert (fired == "sensor").mean() > 0.9
    p = det.block_pvalues(normal)
    assert all(0.2 < float(np.median(v)) < 0.8 for v in p.values())  # normal rows: p-values spread over (0, 1)
    back = Detector.load(det.save(tmp_path / "fused"))
    np.testing.assert_allclose(back.decision_function(X), s, rtol=1e-6)
    assert back.threshold_ == det.threshold_ and back.combine == "cauchy"


def test_tail_pvalues_are_conformal_inside_the_calibration_and_keep_falling_past_it():
    from madri_core.detectors import combine_pvalues, tail_pvalues
    cal = np.arange(1.0, 100.0)  # 99 calibration scores 1..99
    p = tail_pvalues(cal, np.array([0.0, 50.0, 99.0, 120.0, 200.0]))
    # (1 + #{calibration >= s}) / (n + 1)
    assert p[0] == 1.0 and p[1] == pytest.approx(51 / 100) and p[2] <= 2 / 100  # in the top tail: the fit
    assert 0 < p[4] < p[3] < p[2]  # past every calibration score the evidence still grows
    # a score tied with every calibration score (a stream that publishes like clockwork) is no evidence
    assert tail_pvalues(np.full(50, 0.0333), np.array([0.0333, 0.0666]))[0] == 1.0
    # heavy-tailed normal scores: on the log scale (a power-law tail) ten times the top calibration score is
    # strong evidence, far from the exponential tail's astronomical one
    heavy = np.exp(np.random.default_rng(1).exponential(1.0, 500))
    top = heavy.max()
    p_log, p_exp = tail_pvalues(heavy, np.array([10 * top]), log=True)[0], tail_pvalues(heavy, np.array([10 * top]))[0]
    assert 1e-6 < p_log < 1 / 501 and p_exp < 1e-100
    rng = np.random.default_rng(0)
    u = tail_pvalues(rng.normal(size=2000), rng.normal(size=2000))  # exchangeable: p-values ~ uniform
    assert abs(float(np.mean(u <= 0.1)) - 0.1) < 0.02 and abs(float(np.mean(u <= 0.5)) - 0.5) < 0.04
    P = np.array([[0.5, 0.5, 0.5], [1e-6, 0.9, 1.0], [1e-3, 1e-3, 1e-3]])
    for how in ("cauchy", "fisher", "bonferroni"):
        c = combine_pvalues(P, how)
        assert c[1] > 3 and c[2] > c[0] and c[0] < 1  # one strong block raises the score; no evidence stays low
    assert combine_pvalues(P[1:2], "bonferroni")[0] == pytest.approx(-np.log10(3e-6))
    with pytest.raises(ValueError, match="unknown combination"):
        combine_pvalues(P, "mean")
