"""The checkpoint drives inference; the resume identity of fine-tuning covers every key that can change
the weights."""
import pytest
import torch

from madri_core import features as fx
from madri_core import finetune as ft
from madri_core import params as P
from madri_core import paths
from madri_core.ingest.preprocess import Preprocess
from madri_core.models.swin import build_backbone

from .untrusted import Payload

SMOKE = P.load("smoke.yaml")


@pytest.fixture()
def checkpoint(tmp_path, monkeypatch):
    monkeypatch.setenv("MADRI_RESULTS", str(tmp_path))
    torch.manual_seed(0)
    model, source = build_backbone(SMOKE, 7)
    path = paths.checkpoint(SMOKE["name"])
    ft.save({"model": model.state_dict(), "meta": ft.checkpoint_meta(SMOKE, model, source)}, path)
    return path


def test_extraction_takes_its_preprocessing_from_the_checkpoint(checkpoint):
    pre = fx.preprocess_of(ft.load_checkpoint(checkpoint), SMOKE, checkpoint)
    assert pre == Preprocess.from_params(SMOKE)


@pytest.mark.parametrize("key, value", [("crop", 48), ("resize", 72), ("frames_kept", 4), ("clip_frames", 16), ("fps", 30)])
def test_parameters_that_disagree_with_the_checkpoint_stop_naming_both_values(checkpoint, smoke, key, value):
    from madri_core.pipeline import extract
    p = {**SMOKE, key: value, "data_dir": str(smoke)}
    msg = rf"{key} is {value!r} in the parameters, {SMOKE[key]!r} in the checkpoint"
    with pytest.raises(ValueError, match=msg):
        fx.preprocess_of(ft.load_checkpoint(checkpoint), p, checkpoint)
    with pytest.raises(ValueError, match=str(checkpoint).replace("/", ".")):  # the stage stops, naming the file
        extract.run(p, progress=False)
    assert not list(paths.cache_dir("features").glob("*.npz"))


def test_the_resume_identity_hashes_the_sections_fine_tuning_consumes_and_nothing_else():
    """Changing a key moves the fine-tuning's identity exactly when its section is one fine-tuning consumes
    (`params.STAGES`); no detector, pixel-baseline, study or run key can, nor a key outside base.yaml."""
    consumed = {k for sec in P.STAGES["finetune"] for k in P.SECTIONS[sec]}
    base = P.load("base.yaml")
    detector_keys = {k for k in base if k.startswith(("ae_", "fused_", "pixel_", "threshold_", "study_"))}
    assert detector_keys and not detector_keys & consumed, "a detector's parameter must not move the fine-tuning's identity"
    ref = ft.config_id(SMOKE)
    for k, v in SMOKE.items():
        changed = {**SMOKE, k: (v + 1 if isinstance(v, (int, float)) and not isinstance(v, bool) else
                                (not v if isinstance(v, bool) else (v + ["x"] if isinstance(v, list) else f"{v}x")))}
        assert (ft.config_id(changed) != ref) == (k in consumed), k
    assert ft.config_id({**SMOKE, "some_new_key": 1}) == ref  # only a key placed in a consumed section counts


def test_a_checkpoint_holding_a_pickle_that_would_run_code_is_refused_naming_the_file(tmp_path):
    mark = tmp_path / "ran"
    bad = tmp_path / "shared.pt"
    torch.save({"model": {}, "meta": Payload(mark)}, bad)
    with pytest.raises(ValueError, match=r"shared\.pt: refused: .*could run code"):
        ft.load_checkpoint(bad)
    assert not mark.exists()


def _finished_run(name: str, params: dict, epoch: int = 3, seed: int = 0) -> None:
    """A run folder as a finished fine-tuning leaves it: best.pt and last.pt."""
    torch.manual_seed(seed)
    model, source = build_backbone(params, 7)
    meta = ft.checkpoint_meta({**params, "name": name}, model, source)
    ft.save({"model": model.state_dict(), "meta": {**meta, "epoch": epoch}}, paths.checkpoint(name, "best"))
    ft.save({"model": model.state_dict(), "meta": meta, "state": {"epoch": epoch, "best_f1": 0.5, "history": []}},
            paths.checkpoint(name, "last"))


def test_ft_from_takes_the_other_runs_checkpoints_byte_for_byte_and_again_when_they_change(tmp_path, monkeypatch):
    monkeypatch.setenv("MADRI_RESULTS", str(tmp_path))
    _finished_run("src", SMOKE)
    p = {**SMOKE, "name": "dst", "ft_from": "src"}
    out = ft.adopt(p, paths.finetune_dir("dst"))
    assert out["state"]["epoch"] == 3 and out["meta"]["params_name"] == "src"
    for which in ("best", "last"):
        assert paths.checkpoint("dst", which).read_bytes() == paths.checkpoint("src", which).read_bytes()
    stamp = paths.checkpoint("dst").stat().st_mtime_ns
    ft.adopt(p, paths.finetune_dir("dst"))  # a re-run: the same files, not rewritten
    assert paths.checkpoint("dst").stat().st_mtime_ns == stamp
    _finished_run("src", SMOKE, epoch=5, seed=1)  # the other run fine-tuned again: taken again
    assert ft.adopt(p, paths.finetune_dir("dst"))["state"]["epoch"] == 5
    assert paths.checkpoint("dst").read_bytes() == paths.checkpoint("src").read_bytes()


def test_ft_from_refuses_a_missing_run_and_a_backbone_trained_on_other_clips_copying_nothing(tmp_path, monkeypatch):
    monkeypatch.setenv("MADRI_RESULTS", str(tmp_path))
    with pytest.raises(FileNotFoundError, match=r"the run 'nowhere' named by ft_from has no finished fine-tuning"):
        ft.adopt({**SMOKE, "name": "dst", "ft_from": "nowhere"}, paths.finetune_dir("dst"))
    _finished_run("src", SMOKE)
    with pytest.raises(ValueError, match=r"src/finetune/best\.pt: .*crop is 48 in the parameters"):
        ft.adopt({**SMOKE, "name": "dst", "ft_from": "src", "crop": 48}, paths.finetune_dir("dst"))
    assert not paths.finetune_dir("dst").exists() or not list(paths.finetune_dir("dst").iterdir())


@pytest.mark.parametrize("value", ["smoke", "../default", "a/b"])
def test_ft_from_must_name_another_run(value):
    with pytest.raises(P.ParamsError, match="ft_from must name another run"):
        P.with_overrides(SMOKE, {"ft_from": value})


def test_the_study_refuses_ft_from_it_fine_tunes_every_fold(tmp_path, monkeypatch):
    from madri_core import study
    monkeypatch.setenv("MADRI_RESULTS", str(tmp_path))
    f = tmp_path / "study_from.yaml"
    f.write_text(f"extends: {paths.PARAMS / 'smoke_study.yaml'}\nft_from: smoke\n")
    with pytest.raises(P.ParamsError, match=r"study_from\.yaml: ft_from \('smoke'\) is for a single run"):
        study.run(str(f))
    assert not (tmp_path / "study_from").exists()
