"""The full-video baseline: shapes at the configured sizes, training lowers the loss, injected visual
anomalies score above normal clips."""
import numpy as np
import pytest
import torch
from sklearn.metrics import roc_auc_score

from madri_core import params as P
from madri_core.detectors import PixelAEDetector
from madri_core.finetune import clip_tensors
from madri_core.ingest import table as tables
from madri_core.ingest.preprocess import Preprocess
from madri_core.models.pixel_autoencoder import PixelAutoencoder


@pytest.mark.parametrize("name", ["smoke.yaml", "default.yaml", "base.yaml"])
def test_output_shape_equals_input_shape_at_the_configured_sizes(name):
    p = P.load(name)
    net = PixelAutoencoder(1, p["pixel_channels"]).eval()
    x = torch.rand(1, 1, p["pixel_frames"], p["pixel_size"], p["pixel_size"])
    with torch.inference_mode():
        assert net(x).shape == x.shape
    with pytest.raises(ValueError, match="divisible"):
        net(torch.rand(1, 1, p["pixel_frames"], p["pixel_size"] + 4, p["pixel_size"]))


@pytest.fixture(scope="module")
def pixel_clips(smoke):
    p = P.load("smoke.yaml")
    t = tables.load(smoke, p, progress=False)
    pre = Preprocess(32, 32, 8, grayscale=True, normalize=False)
    X = (clip_tensors(t, pre, progress=False).float() * 255).round().to(torch.uint8)
    normal = (t.clips.anomaly_type == "").to_numpy()
    return X[torch.as_tensor(np.array(normal))], t.clips[normal]


def test_training_lowers_the_loss_and_injected_anomalies_score_higher(pixel_clips):
    X, clips = pixel_clips
    train = torch.from_numpy((clips.participant != "P3").to_numpy())
    Xtr, Xte = X[train], X[~train]
    det = PixelAEDetector(channels=(8, 16), epochs=25, batch_size=4, lr=3e-3, patience=25, progress=False)
    det.fit(Xtr)
    h = det.history_["train_loss"]
    assert h[-1] < 0.6 * h[0], h
    normal = det.decision_function(Xte)
    dark = Xte.clone()
    dark[..., 10:20, 12:22] = 0  # a dark object pasted into every frame
    chk = (torch.arange(10)[:, None] // 2 + torch.arange(10)[None] // 2) % 2 * 255
    textured = Xte.clone()
    textured[..., 10:20, 12:22] = chk.to(torch.uint8)  # a textured one
    flipped = torch.flip(Xte, dims=[-2])  # the scene upside down
    frozen = Xte[:, :, :1].expand_as(Xte).clone()  # every frame frozen on the first
    y = np.r_[np.zeros(len(Xte)), np.ones(len(Xte))]
    assert roc_auc_score(y, np.r_[normal, det.decision_function(dark)]) > 0.95
    assert roc_auc_score(y, np.r_[normal, det.decision_function(textured)]) > 0.95
    assert roc_auc_score(y, np.r_[normal, det.decision_function(flipped)]) > 0.95
    # Frozen frames are NOT caught: a still clip is easier to reconstruct than a moving one, so it
    # scores at or below normal. A limitation of pixel reconstruction, stated by this assertion.
    assert roc_auc_score(y, np.r_[normal, det.decision_function(frozen)]) < 0.6


def test_the_detector_trains_in_channels_last_and_scores_as_the_default_layout_does(pixel_clips, tmp_path):
    """The pixel autoencoder runs in channels-last layout (its training step 1.4-1.8x faster here): the same
    arithmetic as the default layout, and a saved detector scores exactly as the one that was fitted."""
    from madri_core.detectors import Detector
    X, _ = pixel_clips
    det = PixelAEDetector(channels=(8, 16), epochs=2, batch_size=4, progress=False).fit(X[:12], X_val=X[12:16])
    conv = det.net_.encoder[3].weight  # the second convolution (the first has one input channel: both layouts)
    assert conv.is_contiguous(memory_format=torch.channels_last_3d) and not conv.is_contiguous()
    plain = PixelAutoencoder(1, (8, 16))
    plain.load_state_dict({k: v.contiguous() for k, v in det.net_.state_dict().items()})
    plain.eval()
    with torch.inference_mode():
        ref = (plain(X[16:].float() / 255) - X[16:].float() / 255).abs().flatten(1).mean(1).numpy()
    scores = det.decision_function(X[16:])
    np.testing.assert_allclose(scores, ref, rtol=1e-5)
    det.save(tmp_path / "pixel")
    np.testing.assert_array_equal(Detector.load(tmp_path / "pixel").decision_function(X[16:]), scores)
