"""The task-script decoder: it tells apart the pairs one clip cannot, online uses no future clip, its
filter is the exact HMM posterior, evidence can still break the script, bad input fails clearly."""
import itertools

import numpy as np
import pandas as pd
import pytest

from madri_core.grammar import Grammar, occurrences, sequences
from madri_core.vocab import ACTIONS

I, M, HH, W, PL, PK, RH = (ACTIONS.index(a) for a in ("Idle", "Move No Cup", "Human Handover", "Move with Cup",
                                                     "Place", "Robot Picking Object", "Robot Handover"))
SCRIPT = [I, M, HH, W, PL, PK, W, RH, M, I]
TWINS = {PL: PK, PK: PL, HH: RH, RH: HH}


def ambiguous_logits(truth, confidence=4.0):
    """Each clip is sure of its action up to its twin: placing and picking up score the same."""
    lg = np.zeros((len(truth), len(ACTIONS)))
    for t, a in enumerate(truth):
        lg[t, a] = confidence
        if a in TWINS:
            lg[t, TWINS[a]] = confidence
    return lg


def table(episodes):
    rows = [{"episode": ep, "clip": c, "action_idx": a, "anomaly_type": ""} for ep, labels in episodes.items()
            for c, a in enumerate(labels)]
    return pd.DataFrame(rows)


def test_occurrences_count_stretches_not_clips():
    assert occurrences([I, I, M, W, PL, W, I]) == [(I, 1), (I, 1), (M, 1), (W, 1), (PL, 1), (W, 2), (I, 2)]


def test_the_script_separates_what_one_clip_cannot():
    g = Grammar.fit([SCRIPT, SCRIPT[:4] + [W] + SCRIPT[4:]], len(ACTIONS))
    lg = ambiguous_logits(SCRIPT)
    single = lg.argmax(1)
    assert (single != np.array(SCRIPT)).any()  # a tie between twins: one clip cannot tell
    assert g.offline(lg).tolist() == SCRIPT
    assert g.online(lg).argmax(1).tolist() == SCRIPT
    assert np.allclose(g.online(lg).sum(1), 1)


def test_online_uses_no_later_clip_and_offline_may():
    g = Grammar.fit([SCRIPT], len(ACTIONS))
    lg = ambiguous_logits(SCRIPT)
    other = lg.copy()
    other[6:] = np.random.default_rng(0).normal(0, 5, other[6:].shape)
    assert np.allclose(g.online(lg)[:6], g.online(other)[:6])
    assert not np.allclose(g.online(lg)[6:], g.online(other)[6:])


def test_the_online_posterior_is_the_filtered_hmm_posterior():
    # brute force: sum over every state path of the prefix
    g = Grammar.fit([[I, M, I], [I, I, M]], len(ACTIONS), smoothing=0.5)
    lg = np.random.default_rng(1).normal(0, 2, (4, len(ACTIONS)))
    e = g._emissions(lg)
    n = len(g.states)
    for t in range(len(lg)):
        w = np.zeros(n)
        for path in itertools.product(range(n), repeat=t + 1):
            p = g.startprob[path[0]] * np.exp(e[0, path[0]])
            for k in range(1, t + 1):
                p *= g.transmat[path[k - 1], path[k]] * np.exp(e[k, path[k]])
            w[path[-1]] += p
        want = np.bincount(g.actions, weights=w / w.sum(), minlength=len(ACTIONS))
        assert np.allclose(g.online(lg)[t], want, atol=1e-9)


def test_strong_evidence_still_breaks_the_script():
    g = Grammar.fit([SCRIPT], len(ACTIONS), smoothing=0.1)
    truth = [I, M, HH, W, I, I]  # the robot stops after carrying the cup: never in training
    lg = ambiguous_logits(truth, confidence=12.0)
    assert g.offline(lg).tolist() == truth and g.online(lg).argmax(1).tolist() == truth


def test_decode_orders_each_episode_by_clip_and_keeps_rows_in_place():
    g = Grammar.fit([SCRIPT], len(ACTIONS))
    clips = table({"a": SCRIPT, "b": SCRIPT[:6]})
    lg = ambiguous_logits(clips.action_idx.tolist())
    shuffled = np.random.default_rng(2).permutation(len(clips))
    for how in ("online", "offline"):
        pred = g.decode(clips.iloc[shuffled].reset_index(drop=True), lg[shuffled], how)
        assert pred.tolist() == clips.action_idx.to_numpy()[shuffled].tolist()


def test_only_normal_episodes_teach_the_script():
    clips = pd.concat([table({"a": SCRIPT}), table({"b": [I, M, I]}).assign(anomaly_type="joint_fault")])
    assert sequences(clips) == [SCRIPT]


def test_a_saved_grammar_decodes_the_same(tmp_path):
    g = Grammar.fit([SCRIPT], len(ACTIONS))
    g.save(tmp_path / "grammar.json")
    h = Grammar.load(tmp_path / "grammar.json")
    lg = np.random.default_rng(3).normal(0, 3, (10, len(ACTIONS)))
    assert np.allclose(g.online(lg), h.online(lg)) and (g.offline(lg) == h.offline(lg)).all()
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ValueError, match="bad.json: not a task grammar file"):
        Grammar.load(tmp_path / "bad.json")


def test_bad_input_fails_with_the_reason():
    with pytest.raises(ValueError, match="at least one normal training episode"):
        Grammar.fit([], len(ACTIONS))
    with pytest.raises(ValueError, match="smoothing must be > 0"):
        Grammar.fit([SCRIPT], len(ACTIONS), smoothing=0)
    g = Grammar.fit([SCRIPT], len(ACTIONS))
    with pytest.raises(ValueError, match=r"logits must be \(clips, 7\), got \(3, 5\)"):
        g.online(np.zeros((3, 5)))
    with pytest.raises(ValueError, match="unknown decoding"):
        g.decode(table({"a": SCRIPT}), ambiguous_logits(SCRIPT), "psychic")
    with pytest.raises(ValueError, match="10 clips but 9 rows"):
        g.decode(table({"a": SCRIPT}), ambiguous_logits(SCRIPT)[:9], "online")


def test_fine_tuning_without_a_normal_training_episode_stops_before_training(smoke, tmp_path, monkeypatch):
    from madri_core import params
    from madri_core.pipeline import finetune
    monkeypatch.setenv("MADRI_RESULTS", str(tmp_path))
    p = params.with_overrides(params.load("smoke.yaml"), {"data_dir": str(smoke), "train_participants": ["P9"]})
    with pytest.raises(ValueError, match=r"train_participants \['P9'\]: the task grammar needs at least one normal"):
        finetune.run(p, progress=False)
    assert not (tmp_path / "smoke" / "finetune" / "last.pt").exists()


@pytest.mark.parametrize("episodes", ["normal", "all"])
def test_fine_tuning_on_normal_episodes_only_is_never_handed_a_failure(smoke, manifest, tmp_path, monkeypatch, episodes):
    """`ft_episodes: normal`: the clips fine-tuning trains and selects its epoch on come from normal
    episodes only; `all` (the default) hands it the training participants' failures too."""
    from madri_core import finetune as ft
    from madri_core import params
    from madri_core.pipeline import finetune
    monkeypatch.setenv("MADRI_RESULTS", str(tmp_path))
    p = params.with_overrides(params.load("smoke.yaml"), {"data_dir": str(smoke), "ft_episodes": episodes})
    handed = {}

    class Enough(Exception):
        pass

    def clip_tensors(table, pre, progress=True, desc=""):
        handed[desc] = set(table.clips.episode)
        if len(handed) == 2:  # train and val decoded: that is all this test needs
            raise Enough
        return np.zeros((len(table.clips), 1))

    monkeypatch.setattr(ft, "clip_tensors", clip_tensors)
    with pytest.raises(Enough):
        finetune.run(p, progress=False)
    kind = manifest.set_index("episode").anomaly_type
    people = manifest.set_index("episode").participant
    train, val = handed["decode train clips"], handed["decode val clips"]
    assert set(people[list(train)]) == set(p["train_participants"]) and set(people[list(val)]) == set(p["val_participants"])
    failures = {e for e in train | val if kind[e]}
    assert (not failures) if episodes == "normal" else failures
