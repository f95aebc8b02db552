"""Feature extraction: head removed, sharded extraction equal to one process, the cache, inference modes."""
import numpy as np
import pytest
import torch

from madri_core import features as fx
from madri_core import params as P
from madri_core.ingest import table as tables
from madri_core.ingest.preprocess import Preprocess
from madri_core.models.swin import build_backbone, features

SMOKE = P.load("smoke.yaml")


@pytest.fixture(scope="module")
def setup(smoke):
    torch.manual_seed(0)
    model, _ = build_backbone(SMOKE, 7)
    t = tables.load(smoke, SMOKE, progress=False)
    return model.eval(), t, Preprocess.from_params(SMOKE)


@pytest.mark.parametrize("bins", [1, 2])
def test_features_are_the_pooled_vector_the_head_sees(bins):
    torch.manual_seed(0)
    model, _ = build_backbone({**SMOKE, "time_bins": bins}, 7)
    model.eval()
    seen = []
    model.head.register_forward_pre_hook(lambda m, a: seen.append(a[0]))
    x = torch.randn(2, 3, SMOKE["frames_kept"], SMOKE["crop"], SMOKE["crop"])
    with torch.inference_mode():
        f = features(model, x)
        model(x)
    assert f.shape == (2, model.num_features)
    # one bin: exactly the head's input; several: their mean (the bins are channel-major, C x bins)
    torch.testing.assert_close(f, seen[0].view(2, model.num_features, bins).mean(-1))


def test_sharded_extraction_equals_one_process(setup):
    model, t, pre = setup
    whole, info = fx.extract(model, t, pre, batch=4, mode="fp32", progress=False)
    assert whole.shape == (len(t), model.num_features) and info["clips"] == len(t)
    parts = [fx.shard_of(t, r, 2) for r in range(2)]
    assert not set(parts[0]) & set(parts[1]) and len(parts[0]) + len(parts[1]) == len(t)
    assert not set(t.clips.episode.iloc[parts[0]]) & set(t.clips.episode.iloc[parts[1]])  # by recording
    merged = np.zeros_like(whole)
    for rows in reversed(parts):  # rank 1 first: order does not matter
        f, _ = fx.extract(model, t, pre, batch=3, mode="fp32", rows=rows, progress=False)
        merged[rows] = f
    np.testing.assert_allclose(merged, whole, rtol=1e-4, atol=1e-5)


def test_sharded_stage_merges_and_the_cache_is_reused(smoke, monkeypatch):
    from madri_core import finetune as ft
    from madri_core import paths
    from madri_core.pipeline import extract
    p = {**SMOKE, "data_dir": str(smoke), "name": "feat_test"}
    torch.manual_seed(0)
    model, source = build_backbone(p, 7)
    ft.save({"model": model.state_dict(), "meta": ft.checkpoint_meta(p, model, source)}, paths.checkpoint(p["name"]))
    r1 = extract.run(p, progress=False, rank=1, world=2)  # rank 1 writes its shard
    r0 = extract.run(p, progress=False, rank=0, world=2)  # rank 0 writes its own and merges
    assert not r0.reused and not r1.reused
    t = extract.feature_table(p)
    one, _ = fx.extract(model.eval(), t, Preprocess.from_params(p), mode="fp32", progress=False)
    np.testing.assert_allclose(t.blocks["vision"], one, rtol=1e-4, atol=1e-5)
    calls = []
    monkeypatch.setattr(fx, "extract", lambda *a, **k: calls.append(1))
    assert extract.run(p, progress=False).reused and not calls
    ck, pre = paths.checkpoint(p["name"]), Preprocess.from_params(p)
    assert fx.cache_path(ck, pre, t, "fp32").exists()
    assert not fx.cache_path(ck, pre, t, "bf16").exists()  # another inference mode is not served fp32's features
    assert not list(paths.cache_dir("features").glob("*shard*"))


def test_choose_mode_keeps_a_mode_that_matches_fp32(setup):
    model, _, _ = setup
    x = torch.randn(2, 3, SMOKE["frames_kept"], SMOKE["crop"], SMOKE["crop"])
    r = fx.choose_mode(model, x, candidates=("fp32", "bf16"), repeats=1)
    assert r["mode"] in ("fp32", "bf16") and r["timings"]["fp32"]["min_cosine"] == pytest.approx(1.0)
    assert r["timings"][r["mode"]]["min_cosine"] >= 0.999


def _model_clips_and_fp32(cfg: str, n: int):
    """A seeded backbone of that configuration, n random clips and their eager fp32 features."""
    p = P.load(cfg)
    torch.manual_seed(0)
    model, _ = build_backbone(p, 7)
    model.eval()
    x = torch.randn(n, 3, p["frames_kept"], p["crop"], p["crop"])
    return model, x, fx.runner(model, "fp32")(x)


@pytest.mark.parametrize("cfg", ["smoke.yaml", "default.yaml"])
def test_sdpa_window_attention_equals_torchvision(cfg):
    """The fused path gives torchvision's numbers, shifted windows and padding included."""
    model, x, ref = _model_clips_and_fp32(cfg, 2)
    fast = fx.runner(model, "sdpa")(x)
    torch.testing.assert_close(fast, ref, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(fx.runner(model, "fp32")(x), ref)  # the original model is left as it was
    with pytest.raises(ValueError, match="unknown inference mode"):
        fx.runner(model, "fp16")


@pytest.mark.parametrize("cfg", ["smoke.yaml", "default.yaml"])
def test_openvino_features_equal_fp32_deterministically_whatever_the_batch(cfg):
    """OpenVINO (its PyTorch frontend, fp32 on the CPU): torch's fp32 features and logits to ~1e-6, the same
    numbers twice, and a clip's features do not depend on the batch it came in (the batch size is dynamic) to 1e-6."""
    model, x, ref = _model_clips_and_fp32(cfg, 5)
    run = fx.runner(model, "openvino")
    got = run(x)
    torch.testing.assert_close(got, ref, rtol=1e-4, atol=1e-5)
    assert torch.nn.functional.cosine_similarity(got, ref, dim=1).min() >= 0.99999
    assert torch.equal(run(x), got)  # deterministic
    # batches of 2, 1 and 2: identical bytes on the AVX2 machine; other CPUs may pick GEMM kernels by batch size
    torch.testing.assert_close(torch.cat([run(x[:2]), run(x[2:3]), run(x[3:])]), got, rtol=1e-6, atol=1e-7)
    f, z = fx.runner(model, "openvino", logits=True)(x)
    f_ref, z_ref = fx.runner(model, "fp32", logits=True)(x)
    torch.testing.assert_close(f, f_ref, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(z, z_ref, rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="unknown inference mode"):
        fx.runner(model, "bf16+openvino")


def test_auto_considers_openvino_on_the_cpu_and_a_missing_package_is_a_clear_error(setup, monkeypatch):
    import builtins
    model, _, _ = setup
    x = torch.randn(2, 3, SMOKE["frames_kept"], SMOKE["crop"], SMOKE["crop"])
    r = fx.choose_mode(model, x, repeats=1)
    assert set(r["timings"]) == {"fp32", "bf16", "sdpa", "bf16+sdpa", "openvino"}
    assert r["timings"]["openvino"]["min_cosine"] >= 0.99999 and r["timings"][r["mode"]]["min_cosine"] >= 0.999
    real = builtins.__import__
    monkeypatch.setattr(builtins, "__import__",
                        lambda name, *a, **k: (_ for _ in ()).throw(ImportError(name)) if name == "openvino" else real(name, *a, **k))
    assert not fx.openvino_available()
    assert "openvino" not in fx.choose_mode(model, x, repeats=1)["timings"]
    with pytest.raises(ValueError, match="extract_mode 'openvino' needs the openvino package"):
        fx.runner(model, "openvino")


def test_prefetched_extraction_equals_decoding_in_line(setup, monkeypatch):
    """Decoding ahead in a background thread changes when a clip is decoded, not what the backbone sees: the
    features must be the same to the bit, in the same rows (batches cut at the same recording boundaries)."""
    model, t, pre = setup
    got = {}
    for on in (False, True):
        monkeypatch.setattr(fx, "PREFETCH", on)
        got[on], _ = fx.extract(model, t, pre, batch=3, mode="fp32", progress=False)
    assert np.array_equal(got[False], got[True])
    assert np.abs(got[True]).sum(1).min() > 0  # every row written
