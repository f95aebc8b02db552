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


def test_the_resume_identity_hashes_every_key_but_the_listed_ones():
    base = P.load("base.yaml")
    assert set(ft.NOT_WEIGHTS) <= set(base), "every exempt key is a real parameter"
    ref = ft.config_id(SMOKE)
    for k, v in SMOKE.items():
        changed = {**SMOKE, k: (v + 1 if isinstance(v, (int, float)) and not isinstance(v, bool) else
                                (not v if isinstance(v, bool) else (v + ["x"] if isinstance(v, list) else f"{v}x")))}
        assert (ft.config_id(changed) == ref) == (k in ft.NOT_WEIGHTS), k
    assert ft.config_id({**SMOKE, "some_new_key": 1}) != ref  # a key added later counts unless it is exempted


def test_a_checkpoint_holding_a_pickle_that_would_run_code_is_refused_naming_the_file(tmp_path):
    mark = tmp_path / "ran"
    bad = tmp_path / "shared.pt"
    torch.save({"model": {}, "meta": Payload(mark)}, bad)
    with pytest.raises(ValueError, match=r"shared\.pt: refused: .*could run code"):
        ft.load_checkpoint(bad)
    assert not mark.exists()
