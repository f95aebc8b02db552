"""Layered, flat, validated parameter files: unknown keys and wrong types fail before any work."""
import pytest

from madri_core import params as P


def test_layering_applies_base_then_parents_then_the_file(tmp_path):
    p = P.load("smoke.yaml")
    d = P.load("default.yaml")
    b = P.load("base.yaml")
    assert b["backbone"] == "swin3d_t" and b["crop"] == 224 and b["clip_frames"] == 32
    assert d["backbone"] == "custom" and d["crop"] == 112 and d["ae_multi_bottleneck"] == b["ae_multi_bottleneck"]
    assert p["crop"] == 56 and p["backbone"] == "custom" and p["name"] == "smoke" and d["name"] == "default"
    f = tmp_path / "mine.yaml"
    f.write_text(f"extends: {P.paths.PARAMS / 'default.yaml'}\nae_epochs: 7\nft_lr: 1\n")
    q = P.load(f)
    assert q["ae_epochs"] == 7 and q["ft_lr"] == 1.0 and isinstance(q["ft_lr"], float) and q["name"] == "mine"


@pytest.mark.parametrize("text,match", [
    ("ae_epoch: 3\n", r"bad.yaml: unknown parameter 'ae_epoch'"),
    ("ae_epochs: three\n", r"bad.yaml: ae_epochs must be int"),
    ("ft_class_weights: 1\n", r"bad.yaml: ft_class_weights must be bool"),
    ("depths: 3\n", r"bad.yaml: depths must be list"),
    ("partial_clip: keep\n", r"partial_clip must be drop or pad"),
    ("models: [vision, telepathy]\n", r"unknown model 'telepathy'"),
    ("grammar_smoothing: 0\n", r"grammar_smoothing must be > 0"),
    ("val_participants: [P1]\n", r"more than one split"),
    ("extends: nowhere.yaml\n", r"extends 'nowhere.yaml', which does not exist"),
    ("- a\n- b\n", r"flat mapping"),
    ("a: [\n", r"not valid YAML"),
])
def test_bad_files_fail_with_the_file_and_the_reason(tmp_path, text, match):
    f = tmp_path / "bad.yaml"
    f.write_text(text)
    with pytest.raises(P.ParamsError, match=match):
        P.load(f)


def test_overrides_are_checked_like_a_file():
    p = P.load("smoke.yaml")
    assert P.with_overrides(p, {"ae_epochs": 2})["ae_epochs"] == 2
    with pytest.raises(P.ParamsError, match="unknown parameter 'nope'"):
        P.with_overrides(p, {"nope": 1})
    with pytest.raises(P.ParamsError, match="crop must be int"):
        P.with_overrides(p, {"crop": "big"})


def test_every_parameter_has_one_home_among_the_sections_and_each_section_is_typed():
    """params.SECTIONS holds each key of base.yaml exactly once (a new key must be placed, and so decides which
    stages' identities it joins); `sections` gives each as a frozen dataclass typed like base.yaml's defaults."""
    import dataclasses
    base = P.load("base.yaml")
    placed = [k for keys in P.SECTIONS.values() for k in keys]
    assert sorted(placed) == sorted(base) and len(placed) == len(set(placed))
    assert set(P.STAGES["detect"]) >= set(P.STAGES["finetune"]) and "run" not in P.STAGES["detect"]
    S = P.sections(P.load("default.yaml"))
    assert S["finetune"].ft_lr == P.load("default.yaml")["ft_lr"] and P.section_of("ft_lr") == "finetune"
    assert {f.name: f.type for f in dataclasses.fields(S["detect"])}["ae_epochs"] is int
    with pytest.raises(dataclasses.FrozenInstanceError):
        S["detect"].ae_epochs = 1


def test_a_dataset_regenerated_in_place_by_another_simulator_is_another_identity(tmp_path):
    """The stages' identities name the dataset by its folder and by what is in it: the fine-tuning's resume
    identity (`finetune.config_id`) and a detector run's change when the dataset in the same folder was made by
    another simulator version (a simulated dataset's dataset.json) or lists other recordings (a real cell's
    manifest.csv), and not when only the commit that generated it differs."""
    import json

    from madri_core import finetune
    data = tmp_path / "sim"
    data.mkdir()
    (data / "manifest.csv").write_text("episode,participant\np1_t01,P1\n")
    q = {**P.load("default.yaml"), "data_dir": str(data)}
    no_json = finetune.config_id(q), P.identity(q, "detect")
    assert no_json[1]["dataset"].startswith("manifest:")
    (data / "manifest.csv").write_text("episode,participant\np1_t01,P1\np1_t02,P1\n")
    assert finetune.config_id(q) != no_json[0] and P.identity(q, "detect") != no_json[1]
    ident = {"generator": "0.4.0", "profile": "default", "seed": 0, "commit": "aaaa"}
    (data / "dataset.json").write_text(json.dumps(ident))
    old = finetune.config_id(q), P.identity(q, "detect")
    (data / "dataset.json").write_text(json.dumps({**ident, "commit": "bbbb"}))
    assert (finetune.config_id(q), P.identity(q, "detect")) == old  # the same version makes the same data
    (data / "dataset.json").write_text(json.dumps({**ident, "generator": "0.5.0"}))
    assert finetune.config_id(q) != old[0] and P.identity(q, "detect")["dataset"] != old[1]["dataset"]
    assert P.identity({**q, "data_dir": str(tmp_path / "absent")}, "finetune")["dataset"] == ""
