"""The Swin3D backbone: weights files, the small configuration learning, DDP equal to one process,
checkpoints that carry their meta and resume."""
import os

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp

from madri_core import finetune as ft
from madri_core import params as P
from madri_core.models.swin import WeightsError, build_backbone, features, find_weights, weights_filename
from madri_core.vocab import ACTIONS

from .untrusted import Payload

SMOKE = P.load("smoke.yaml")


def test_a_state_dict_file_loads_into_swin3d_t(tmp_path, monkeypatch):
    from torchvision.models.video import swin3d_t
    ref = swin3d_t(weights=None)  # Kinetics-shaped: 400 classes
    path = tmp_path / "k400.pth"
    torch.save(ref.state_dict(), path)
    cfg = {**P.load("base.yaml"), "weights": str(path)}
    model, source = build_backbone(cfg, len(ACTIONS))
    assert str(path) in source and model.head.out_features == 7 and model.num_features == 768
    key = "features.0.0.attn.qkv.weight"
    assert torch.equal(model.state_dict()[key], ref.state_dict()[key])
    # the torchvision cache under TORCH_HOME, under the file's original name
    cache = tmp_path / "th" / "hub" / "checkpoints"
    cache.mkdir(parents=True)
    os.replace(path, cache / weights_filename("swin3d_t"))
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "th"))
    assert find_weights("swin3d_t") == cache / "swin3d_t-7615ae03.pth"
    _, source = build_backbone({**cfg, "weights": ""}, 7)
    assert "swin3d_t-7615ae03.pth" in source
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "empty"))
    _, source = build_backbone({**cfg, "weights": ""}, 7)
    assert source.startswith("random initialisation")


def test_missing_corrupt_and_mismatched_weights_fail_clearly(tmp_path):
    cfg = P.load("base.yaml")
    with pytest.raises(WeightsError, match="nothere.pth: weights file not found"):
        build_backbone({**cfg, "weights": str(tmp_path / "nothere.pth")}, 7)
    bad = tmp_path / "corrupt.pth"
    bad.write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(WeightsError, match="corrupt.pth: not a readable PyTorch state dict"):
        build_backbone({**cfg, "weights": str(bad)}, 7)
    small, _ = build_backbone(SMOKE, 7)  # another architecture's weights
    other = tmp_path / "other.pth"
    torch.save(small.state_dict(), other)
    with pytest.raises(WeightsError, match="other.pth: does not match SwinTransformer3d.*missing keys"):
        build_backbone({**cfg, "weights": str(other)}, 7)


def _no_stochastic_depth(model):
    """Stochastic depth drops random samples: different draws in different processes by design."""
    from torchvision.ops import StochasticDepth
    for m in model.modules():
        if isinstance(m, StochasticDepth):
            m.p = 0.0
    return model


def _batch(n=8, seed=0, pad=0):
    """`pad`: clips `pad` pixels wider on each side, as training preprocesses them for crop jitter."""
    g = torch.Generator().manual_seed(seed)
    p = SMOKE
    x = torch.randn(n, 3, p["frames_kept"], p["crop"] + 2 * pad, p["crop"] + 2 * pad, generator=g)
    y = torch.arange(n) % len(ACTIONS)
    x[:, 0] += y.view(-1, 1, 1, 1).float()  # learnable: the class shifts the first channel
    return x, y


def test_the_small_configuration_trains_and_its_loss_falls():
    torch.manual_seed(0)
    model, _ = build_backbone(SMOKE, len(ACTIONS))
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    x, y = _batch()
    w = ft.class_weights(y.numpy())
    losses = [ft.train_step(model, opt, x, y, w) for _ in range(12)]
    assert losses[-1] < 0.8 * losses[0] and sum(losses[-3:]) < sum(losses[:3]), losses


def test_soft_targets_teach_each_actions_share_of_the_clip():
    """`ft_label: fraction`: a clip half one action and half another is trained towards 0.5 / 0.5."""
    torch.manual_seed(0)
    model, _ = _no_stochastic_depth(build_backbone(SMOKE, len(ACTIONS))[0]), None
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    x, y = _batch(8)
    x[0, 1] += 4.0  # clip 0 looks like no other clip (the others shift channel 0 by their class)
    soft = torch.nn.functional.one_hot(y, len(ACTIONS)).float()
    soft[0] = 0.0
    soft[0, [2, 5]] = 0.5  # clip 0: half "Human Handover", half "Robot Picking Object"
    # the loss is cross-entropy against the shares
    logits = torch.randn(8, len(ACTIONS))
    manual = -(soft * logits.log_softmax(1)).sum(1).mean()
    torch.testing.assert_close(ft.loss_fn(logits, soft, None), manual)
    for _ in range(25):
        ft.train_step(model, opt, x, soft, None)
    model.eval()
    with torch.no_grad():
        prob = model(x[:1]).softmax(1)[0]
    assert prob[2] > 0.25 and prob[5] > 0.25 and prob[2] + prob[5] > 0.7, prob


def test_fraction_labels_need_the_shares_and_warm_up_then_anneal(tmp_path):
    x, y = _batch(8)
    with pytest.raises(ValueError, match="action fractions"):
        ft.fit({**SMOKE, "ft_label": "fraction"}, x, y.numpy(), x, y.numpy(), tmp_path, progress=False)
    lr = [ft.lr_lambda(i, 4, 20) for i in range(21)]
    assert lr[:4] == [0.25, 0.5, 0.75, 1.0] and lr[4] == 1.0 and lr[20] == pytest.approx(0.0, abs=1e-12)
    assert all(a >= b for a, b in zip(lr[4:], lr[5:]))  # the cosine only falls after the warm-up


def _ddp_worker(rank, world, port, x, y, out):
    import torch.distributed as dist
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=world)
    torch.manual_seed(0)
    model = _no_stochastic_depth(build_backbone(SMOKE, len(ACTIONS))[0])
    net = torch.nn.parallel.DistributedDataParallel(model)
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    w = ft.class_weights(y.numpy())
    half = len(x) // world
    ft.train_step(net, opt, x[rank * half:(rank + 1) * half], y[rank * half:(rank + 1) * half], w)
    if rank == 0:
        torch.save(model.state_dict(), out)
    dist.destroy_process_group()


def test_two_gloo_processes_equal_one_process_on_the_same_batch(tmp_path):
    x, y = _batch(8, seed=1)
    torch.manual_seed(0)
    model = _no_stochastic_depth(build_backbone(SMOKE, len(ACTIONS))[0])
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    ft.train_step(model, opt, x, y, ft.class_weights(y.numpy()))
    out = tmp_path / "ddp.pt"
    port = 29500 + os.getpid() % 1000
    mp.spawn(_ddp_worker, args=(2, port, x, y, str(out)), nprocs=2, join=True)
    ddp = torch.load(out)
    for k, v in model.state_dict().items():
        torch.testing.assert_close(ddp[k], v, rtol=1e-4, atol=1e-6, msg=k)


def test_training_in_channels_last_is_the_same_arithmetic_and_checkpoints_stay_contiguous(tmp_path, monkeypatch):
    """fit trains the stem in channels-last layout (faster on the CPU); a step gives the weights a step in the
    default layout gives, and what fit saves is in the default layout (safetensors export needs it)."""
    x, y = _batch(4, seed=3)
    after = {}
    for fmt in (torch.contiguous_format, torch.channels_last_3d):
        monkeypatch.setattr(ft, "CHANNELS_LAST", fmt)
        torch.manual_seed(0)
        model = _no_stochastic_depth(build_backbone(SMOKE, len(ACTIONS))[0]).to(memory_format=fmt)
        ft.train_step(model, torch.optim.SGD(model.parameters(), lr=0.1), x, y, None)
        after[fmt] = model.state_dict()
    stem = next(k for k, v in after[torch.channels_last_3d].items() if v.dim() == 5)
    assert after[torch.channels_last_3d][stem].is_contiguous(memory_format=torch.channels_last_3d)
    assert not after[torch.channels_last_3d][stem].is_contiguous()
    for k, v in after[torch.contiguous_format].items():
        torch.testing.assert_close(after[torch.channels_last_3d][k], v, rtol=1e-4, atol=1e-6, msg=k)
    monkeypatch.setattr(ft, "CHANNELS_LAST", torch.channels_last_3d)
    j = SMOKE["ft_crop_jitter"]
    x8, y8 = _batch(8, pad=j)
    ft.fit({**SMOKE, "ft_epochs": 1}, x8, y8.numpy(), x8[:4], y8[:4].numpy(), tmp_path / "ck", progress=False)
    for name in ("best", "last"):
        state = ft.load_checkpoint(tmp_path / "ck" / f"{name}.pt")["model"]
        assert state[stem].dim() == 5 and all(v.is_contiguous() for v in state.values()), name


def test_checkpoints_carry_their_meta_and_training_resumes(tmp_path, capsys):
    p = {**SMOKE, "ft_epochs": 3, "ft_patience": 10}
    j = p["ft_crop_jitter"]
    x, y = _batch(8, pad=j)
    xv, yv = _batch(7, seed=2, pad=j)
    ck_dir = tmp_path / "ck"
    ft.fit(p, x, y.numpy(), xv, yv.numpy(), ck_dir, run_id="abc", progress=False, max_epochs=2)  # "interrupted"
    last = ft.load_checkpoint(ck_dir / "last.pt")
    assert last["state"]["epoch"] == 2
    best = ft.load_checkpoint(ck_dir / "best.pt")
    meta = best["meta"]
    assert meta["classes"] == list(ACTIONS) and meta["clip_frames"] == 32 and meta["fps"] == 15
    assert meta["preprocess"]["crop"] == p["crop"] and meta["config"]["embed_dim"] == p["embed_dim"]
    assert meta["mlflow_run_id"] == "abc" and "random initialisation" in meta["weights_source"]
    out = ft.fit(p, x, y.numpy(), xv, yv.numpy(), ck_dir, progress=True)
    assert "resuming" in capsys.readouterr().out
    assert out["state"]["epoch"] == 3 and len(out["state"]["history"]) == 3
    # the resumed run equals an uninterrupted one
    fresh = ft.fit(p, x, y.numpy(), xv, yv.numpy(), tmp_path / "fresh", progress=False)
    a, b = ft.load_checkpoint(ck_dir / "last.pt")["model"], ft.load_checkpoint(tmp_path / "fresh" / "last.pt")["model"]
    for k in a:
        torch.testing.assert_close(a[k], b[k], msg=k)
    model = ft.model_from_checkpoint(best)
    assert model(ft.center(x[:2], j)).shape == (2, 7)
    (tmp_path / "bad.pt").write_bytes(b"junk")
    with pytest.raises(ValueError, match="bad.pt: not a readable checkpoint"):
        ft.load_checkpoint(tmp_path / "bad.pt")
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        ft.load_checkpoint(tmp_path / "none.pt")


def test_time_reversal_plays_clips_backwards_and_swaps_the_paired_actions():
    pairs = [["Place", "Robot Picking Object"], ["Human Handover", "Robot Handover"]]
    m = ft.reversal_map(pairs)
    idx = ACTIONS.index
    assert m[idx("Place")] == idx("Robot Picking Object") and m[idx("Robot Handover")] == idx("Human Handover")
    assert m[idx("Idle")] == idx("Idle") and m[idx("Move with Cup")] == idx("Move with Cup")
    x = torch.arange(3.0).view(1, 1, 3, 1, 1).repeat(64, 2, 1, 4, 4)  # frames 0, 1, 2
    y = torch.arange(64) % len(ACTIONS)
    soft = torch.nn.functional.one_hot(y, len(ACTIONS)).float() * 0.75
    soft[:, idx("Idle")] += 0.25
    g = torch.Generator().manual_seed(0)
    xr, yr = ft.time_reversal(x, y, m, g)
    g = torch.Generator().manual_seed(0)
    xs, ys = ft.time_reversal(x, soft, m, g)
    flipped = xr[:, 0, 0, 0, 0] == 2.0
    assert 10 < flipped.sum() < 54  # about half
    assert torch.equal(xr[flipped, :, :, 0, 0], x[flipped, :, :, 0, 0].flip(2)) and torch.equal(xr[~flipped], x[~flipped])
    assert torch.equal(yr[flipped], m[y[flipped]]) and torch.equal(yr[~flipped], y[~flipped])
    assert torch.equal(xs, xr) and torch.equal(ys.argmax(1), yr)  # shares move with their action
    assert torch.allclose(ys[:, idx("Idle")][yr != idx("Idle")], torch.tensor(0.25))
    with pytest.raises(P.ParamsError, match="unknown action"):
        P.with_overrides(SMOKE, {"ft_time_reversal": [["Place", "Juggling"]]})
    with pytest.raises(P.ParamsError, match="twice"):
        P.with_overrides(SMOKE, {"ft_time_reversal": [["Place", "Idle"], ["Idle", "Robot Handover"]]})


def test_the_motion_stem_sees_what_moved_and_which_way():
    cfg = P.with_overrides(SMOKE, {"stem": "motion"})
    torch.manual_seed(0)
    model, _ = build_backbone(cfg, len(ACTIONS))
    stem = model.patch_embed
    first = stem.body[0]
    assert first.in_channels == 6  # RGB and the frame-to-frame difference, from a 3-channel input
    with torch.no_grad():
        first.weight[:, :3] = 0  # only the difference channels are left
    model.eval()
    t, h = cfg["frames_kept"], cfg["crop"]
    static = torch.rand(1, 3, 1, h, h).repeat(1, 1, t, 1, 1)
    ramp = torch.linspace(0, 1, t).view(1, 1, t, 1, 1)
    with torch.no_grad():
        # a still scene of any content gives what an empty one gives: the static part is cancelled
        assert torch.allclose(stem(static), stem(torch.zeros_like(static)), atol=1e-5)
        # a brightening and a darkening scene (the same frames, reversed) are told apart
        up, down = stem(static + ramp), stem(static + ramp.flip(2))
        assert not torch.allclose(up, down, atol=1e-3)
        assert model(static + ramp).shape == (1, len(ACTIONS))
    with pytest.raises(P.ParamsError, match="custom backbone only"):
        P.with_overrides(P.load("base.yaml"), {"stem": "motion"})
    with pytest.raises(P.ParamsError, match="stem must be"):
        P.with_overrides(SMOKE, {"stem": "convolution"})


def test_time_bins_keep_the_order_of_events_for_the_head_and_the_checkpoint(tmp_path):
    cfg = P.with_overrides(SMOKE, {"time_bins": 2})
    torch.manual_seed(0)
    model, _ = build_backbone(cfg, len(ACTIONS))
    model.eval()
    flat, _ = build_backbone({**SMOKE, "time_bins": 1}, len(ACTIONS))
    x = _batch(3)[0].float()
    with torch.no_grad():
        tok = model.norm(model.features(model.patch_embed(x))).mean(dim=(2, 3))  # B T C
        half = tok.shape[1] // 2
        bins = torch.stack([tok[:, :half].mean(1), tok[:, half:].mean(1)], -1).flatten(1)  # the first half, then the second
        torch.testing.assert_close(model.head(bins), model(x))  # the head sees both halves, in order
        assert model.head.in_features == 2 * model.num_features == 2 * flat.num_features
        # the feature vector stays the global average, num_features long: the mean of the bins
        torch.testing.assert_close(features(model, x), tok.mean(1))
        assert features(model, x).shape == (3, flat.num_features)
    p = {**cfg, "ft_epochs": 1, "ft_crop_jitter": 0}
    x8, y8 = _batch(8)
    ft.fit(p, x8, y8.numpy(), x8[:4], y8[:4].numpy(), tmp_path / "ck", progress=False)
    best = ft.load_checkpoint(tmp_path / "ck" / "best.pt")
    assert best["meta"]["config"]["time_bins"] == 2 and best["meta"]["feature_dim"] == flat.num_features
    again = ft.model_from_checkpoint(best)
    old = dict(best, meta={**best["meta"], "config": {k: v for k, v in best["meta"]["config"].items() if k != "time_bins"}})
    with pytest.raises(RuntimeError, match="size mismatch"):  # a checkpoint without the key pooled globally
        ft.model_from_checkpoint(old)
    assert again.head.in_features == 2 * flat.num_features and torch.equal(again.head.weight, best["model"]["head.weight"])
    with pytest.raises(P.ParamsError, match="time_bins"):
        P.with_overrides(SMOKE, {"time_bins": 0})


def test_the_position_embedding_tells_tokens_where_and_when_they_are(tmp_path):
    cfg = P.with_overrides(SMOKE, {"stem": "conv", "pos_embed": True})
    torch.manual_seed(0)
    model, _ = build_backbone(cfg, len(ACTIONS))
    plain, _ = build_backbone({**cfg, "pos_embed": False}, len(ACTIONS))
    t, h = cfg["frames_kept"], cfg["crop"]
    empty = torch.zeros(1, 3, t, h, h)
    with torch.no_grad():
        tok, flat = model.patch_embed(empty), plain.patch_embed(empty)  # B T' H' W' C
    assert torch.allclose(flat, flat[:, :1, :1, :1].expand_as(flat))  # without it an empty scene is the same everywhere
    assert not torch.allclose(tok[:, 0], tok[:, -1]) and not torch.allclose(tok[:, :, 1, 1], tok[:, :, -2, -2])
    with pytest.raises(ValueError, match=r"position embedding is for clips of \(8, 56, 56\)"):
        model(torch.zeros(1, 3, t, h + 8, h + 8))
    x8, y8 = _batch(8)
    ft.fit({**cfg, "ft_epochs": 1, "ft_crop_jitter": 0}, x8, y8.numpy(), x8[:4], y8[:4].numpy(), tmp_path / "ck", progress=False)
    best = ft.load_checkpoint(tmp_path / "ck" / "best.pt")
    again = ft.model_from_checkpoint(best)
    assert torch.equal(again.patch_embed.pos_embed, best["model"]["patch_embed.pos_embed"])
    # a custom state-dict file of this configuration (binned head, position embedding) loads as `weights`
    torch.save(best["model"], tmp_path / "custom.pt")
    loaded, source = build_backbone({**cfg, "weights": str(tmp_path / "custom.pt")}, len(ACTIONS))
    assert "custom.pt" in source and torch.equal(loaded.head.weight, best["model"]["head.weight"])
    with pytest.raises(P.ParamsError, match="pos_embed needs stem conv or motion"):
        P.with_overrides(SMOKE, {"stem": "patch", "pos_embed": True})


def test_same_seed_same_gradients_the_relative_position_bias_included(tmp_path):
    """The default's windows are large enough that the CPU's threaded backward of the relative position
    bias gather accumulates in a different order each time unless deterministic algorithms are on."""
    p = P.load("default.yaml")
    torch.manual_seed(0)
    model = _no_stochastic_depth(build_backbone(p, len(ACTIONS))[0])
    x, y = torch.randn(2, 3, p["frames_kept"], p["crop"], p["crop"]), torch.tensor([0, 4])

    def grads():
        model.zero_grad()
        torch.nn.functional.cross_entropy(model(x), y).backward()
        return {k: v.grad.clone() for k, v in model.named_parameters()}

    with ft.deterministic():
        runs = [grads() for _ in range(3)]
    for g in runs[1:]:
        for k in g:
            assert torch.equal(g[k], runs[0][k]), k
    # fit trains under it and restores the setting afterwards
    seen = []
    x8, y8 = _batch(8, pad=SMOKE["ft_crop_jitter"])
    ft.fit({**SMOKE, "ft_epochs": 1}, x8, y8.numpy(), x8[:4], y8[:4].numpy(), tmp_path / "ck", progress=False,
           on_epoch=lambda ep, m: seen.append(torch.are_deterministic_algorithms_enabled()))
    assert seen == [True] and not torch.are_deterministic_algorithms_enabled()


def test_a_weights_file_holding_a_pickle_that_would_run_code_is_refused(tmp_path):
    from madri_core.models.swin import load_state_dict
    mark = tmp_path / "ran"
    bad = tmp_path / "shared.pth"
    torch.save({"patch_embed.proj.weight": Payload(mark)}, bad)
    with pytest.raises(WeightsError, match="shared.pth: not a readable PyTorch state dict"):
        load_state_dict(torch.nn.Linear(2, 2), bad)
    assert not mark.exists()
