"""Recordings without labels (what a lab has before annotating, or at deployment): their clips are
extracted and scored, left out of fine-tuning, the task grammar, detector training, thresholds and
metrics, and counted in the report. Empty optional fields never stand for the dataset folder."""
import shutil

import numpy as np
import pandas as pd
import pytest

from madri_core import finetune as ft
from madri_core import grammar, params, paths
from madri_core.ingest import table as tables
from madri_core.pipeline.data import UNLABELLED, split_of

NAME = "smoke_unlabelled"


class _Stop(Exception):
    pass


@pytest.fixture(scope="module")
def unlabelled(smoke, tmp_path_factory):
    """The smoke dataset with the labels of a training participant's failure recording (its only normal one
    must stay: the task grammar is learnt from it) and a test participant's left empty in the manifest."""
    root = tmp_path_factory.mktemp("unlabelled") / "data"
    shutil.copytree(smoke, root)
    m = pd.read_csv(root / "manifest.csv", keep_default_na=False, dtype=str)
    train = m[(m.participant == "P1") & (m.anomaly_type != "")].index[0]
    test = m[(m.participant == "P3") & (m.anomaly_type != "")].index[0]
    m.loc[[train, test], "labels"] = ""
    m.to_csv(root / "manifest.csv", index=False)
    return root, {m.episode[train], m.episode[test]}


def _params(root):
    return params.with_overrides(params.load("smoke.yaml"), {"data_dir": str(root), "name": NAME})


def test_unlabelled_recordings_give_clips_without_labels_counted_in_the_report(unlabelled, smoke):
    root, eps = unlabelled
    p = _params(root)
    t = tables.load(root, p, progress=False)
    full = tables.load(smoke, p, progress=False)
    assert not t.errors().size, t.errors()
    un = t.clips[t.clips.episode.isin(eps)]
    assert len(un) and not un.labelled.any() and (un.action == "").all() and (un.action_idx == -1).all()
    assert not un.anomaly.any() and un.anomaly_frac.isna().all()
    # the same clips as with labels (video, sensors, graphs), only the labels are gone
    assert list(t.clips.clip_id) == list(full.clips.clip_id)
    np.testing.assert_array_equal(t.blocks["sensor"], full.blocks["sensor"])
    np.testing.assert_array_equal(t.blocks["scene_graph"], full.blocks["scene_graph"])
    assert (t.blocks["actions"][~t.clips.labelled.to_numpy()] == 0).all()
    rest = t.clips[t.clips.labelled]
    assert rest.action.tolist() == full.clips[~full.clips.episode.isin(eps)].action.tolist()
    assert set(split_of(t.clips, p)[~t.clips.labelled.to_numpy()]) == {UNLABELLED}
    rep = tables.report(t)
    assert f"{len(un)} clips of 2 unlabelled recordings" in rep
    assert sum("no labels" in r for r in t.issues.reason) == 2


def test_an_empty_required_field_or_a_bad_number_is_an_error_naming_the_episode(smoke, tmp_path):
    m = pd.read_csv(smoke / "manifest.csv", keep_default_na=False, dtype=str)
    for col, value, says in (("video", "", "empty 'video'"), ("video_start_s", "", "empty 'video_start_s'"),
                             ("video_start_s", "noon", "'noon' is not a number"),
                             ("anomaly_onset_s", "soon", "'soon' is not a number")):
        bad = m.copy()
        bad.loc[2, col] = value
        bad.to_csv(tmp_path / "manifest.csv", index=False)
        with pytest.raises(ValueError, match=says) as e:
            tables.read_manifest(tmp_path)
        assert m.episode[2] in str(e.value) and "manifest.csv" in str(e.value)


@pytest.mark.e2e
def test_unlabelled_clips_are_scored_but_never_fitted_on_nor_counted(unlabelled, sweep, smoke, monkeypatch):
    from madri_core.pipeline import detect, extract
    from madri_core.pipeline import finetune as ft_stage
    assert sweep.returncode == 0, sweep.stderr[-2000:]
    root, eps = unlabelled
    p = _params(root)
    # fine-tuning and its task grammar: what they are handed (stopped before training)
    seen = {}
    tensors, sequences = ft.clip_tensors, grammar.sequences

    def clip_tensors(table, pre, progress=True, desc="", **kw):
        seen[desc] = set(table.clips.episode)
        if desc == "decode val clips":
            raise _Stop
        return tensors(table, pre, progress, desc, **kw)

    def grammar_sequences(clips):
        seen["grammar"] = set(clips.episode)
        return sequences(clips)

    monkeypatch.setattr(ft, "clip_tensors", clip_tensors)
    monkeypatch.setattr(grammar, "sequences", grammar_sequences)
    with pytest.raises(_Stop):
        ft_stage.run(p, progress=False)
    assert seen["decode train clips"] and seen["grammar"]
    assert not (seen["decode train clips"] | seen["grammar"] | seen["decode val clips"]) & eps
    monkeypatch.undo()
    # extraction and a detector on the smoke sweep's fine-tuned backbone
    shutil.copytree(paths.finetune_dir("smoke"), paths.finetune_dir(NAME), dirs_exist_ok=True)
    extract.run(p, progress=False)
    res = detect.run(p, "vision", progress=False)
    s = pd.read_parquet(paths.scores_file(NAME, "vision"))
    un = s[s.split == UNLABELLED]
    assert set(un.episode) == eps and np.isfinite(un.score).all()  # scored, the training participant's too
    assert not eps & set(s[s.split != UNLABELLED].episode)
    full = res.metrics[(res.metrics.kind == "all") & (res.metrics.eval_set == "full")].iloc[0]
    labelled_test = s[s.split == "test"]
    assert full.n_clips == len(labelled_test) and full.n_videos == labelled_test.episode.nunique()
    assert full.anomalous_videos == labelled_test[labelled_test.anomaly].episode.nunique()
