"""Development scores, never on the test participants nor the confirmation set: each model fitted as the
pipeline fits it (`pipeline.detect.make_detector` / `design`: normal training clips, the validation split's
early-stopping and calibration parts), then scored on a development set, with the time-matched AUROC per failure
kind, the share of normal clips over the calibrated threshold, and the fit time.

The development set is either the validation participants' videos (whose normal clips also serve early stopping
and calibration: biased in the autoencoders' favour, and the default's validation participant has 2 failure
kinds), or, with --eval-data, every recording of a dataset of its own (`simulate --profile dev_people --seed 0
--out data/sim_dev_people_seed0`: people the default split never uses), scored by the detectors fitted on the
run's training participants; with --stride, cut at the monitor's stride (the share of normal clips over the
threshold is then the one the monitor sees).

    python tools/dev_validation.py --params default.yaml --eval-data data/sim_dev_people_seed0 --stride 8 \
        --models phase_mass all --live --calibrate-on P7,P8 P9,P10 --target 0.02

With --outcomes FOLDER each model's monitored recordings are written as `monitor-eval` writes them, so two arms
read on the same set compare pairwise: `python -m madri_core monitor-compare A/<model>_t<target> B/<model>_t<target>
--names A B --out DIR` (exact McNemar of the detections, exact conditional test of the false alarms).
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pandas as pd

from madri_core import params as P, paths, report
from madri_core.grammar import Grammar
from madri_core.pipeline import extract
from madri_core.pipeline.data import calibration_groups, validation_parts
from madri_core.pipeline.detect import design, make_detector, model_blocks


def table_of(q: dict, stride: int | None = None):
    """The feature table of `q`'s dataset, its features extracted by the run's backbone where the feature cache
    lacks them (a development dataset, or a clip table that changed since notebook 02)."""
    try:
        return extract.feature_table(q, stride=stride)
    except FileNotFoundError:
        extract.run(q if stride is None else {**q, "clip_stride": stride})
        return extract.feature_table(q, stride=stride)


def scores_of(det, X: np.ndarray, clips: pd.DataFrame) -> np.ndarray:
    """The clips' scores as the pipeline scores whole recordings (`Detector.stream_scores`: a fused detector's
    block evidence accumulated over its stream)."""
    return det.stream_scores(X, clips.episode.to_numpy(), clips.end_s.to_numpy(float))


def monitored(fold: int, g: pd.DataFrame, rule, calib, normal: bool) -> dict:
    """One recording's clips (in time order) monitored with `rule` against `calib`, as `monitor-eval` counts it:
    its false alarms, whether and when a failure is detected; `normal`: its minutes count as normal video."""
    from madri_core import events
    t_end, kind = g.end_s.to_numpy(float), g.anomaly_type.iloc[0]
    onset = float(g.onset_s.iloc[0]) if kind else np.nan
    return {"fold": fold, "episode": str(g.episode.iloc[0]), "participant": str(g.participant.iloc[0]),
            "kind": kind or "normal", "normal_min": t_end.max() / 60.0 if normal else 0.0,
            **events.recording(rule.alarms(calib.pvalues(g.score.to_numpy())), t_end, onset)}


def live_estimate(p: dict, clips, scores: np.ndarray, target_per_min: float = 0.1, seed: int = 0) -> pd.DataFrame:
    """The live monitor's outcome estimated from clip scores (use --stride 8), in two folds: the development
    set's normal recordings are split in halves (seeded); each half calibrates the alarm rule as `export` does
    (`choose_rule`, conformal p-values against its clip scores) for the other half and every failure recording,
    monitored with it (`AlarmRule.alarms`). False-alarm events per minute of normal video before any onset (both
    halves), and per failure kind whether an alarmed clip ends past the onset and how long after it (as
    `monitor-eval` counts; each failure once per fold). Calibrated on some people, monitoring the others (as a
    bundle is used): `people_folds`."""
    from madri_core.live.calibrate import Calibration, choose_rule
    df = clips.assign(score=scores)
    streams = {ep: g.sort_values("clip") for ep, g in df.groupby("episode")}
    normal = sorted(ep for ep, g in streams.items() if g.anomaly_type.iloc[0] == "")
    order = list(np.random.default_rng(seed).permutation(normal))
    halves = [set(order[:len(order) // 2]), set(order[len(order) // 2:])]
    rows, rules = [], []
    for fold, cal_eps in enumerate(halves):
        cal = [streams[ep].score.to_numpy() for ep in sorted(cal_eps)]
        minutes = float(sum(streams[ep].end_s.max() for ep in cal_eps) / 60.0)
        rule, _ = choose_rule(cal, minutes, target_per_min)
        rules.append(f"alpha {rule.alpha:g}, {rule.k} of {rule.n}")
        calib = Calibration(np.concatenate(cal))
        rows += [monitored(fold, g, rule, calib, ep in halves[1 - fold]) for ep, g in streams.items() if ep not in cal_eps]
    return summarise(pd.DataFrame(rows), rules)


def people_folds(p: dict, df: pd.DataFrame, det, X: np.ndarray, groups: list[list[str]], target_per_min: float,
                 block_calibration: bool = False, seed: int = 0, outcomes: Path | None = None) -> pd.DataFrame:
    """The live monitor's outcome on people no calibration saw, a fold per group of `groups`: the group's normal
    recordings calibrate the rule (with `block_calibration`, a seeded half of each person's re-calibrates the
    fused detector's blocks first, `FusedDetector.calibrate_blocks`, and the other half the rule, as `export
    --block-calibration` does), every recording of the other people is monitored with it; pooled over folds.
    `outcomes`: a folder that gets each monitored recording's outcome as `monitor-eval` writes it
    (`recordings.csv`), so that two arms read on the same recordings compare with `monitor-compare`'s paired
    exact tests."""
    import copy
    from madri_core.live.bundle import block_halves
    from madri_core.live.calibrate import Calibration, choose_rule
    rows, rules = [], []
    who = df.participant.astype(str).to_numpy()
    normal = (df.anomaly_type == "").to_numpy()
    for fold, group in enumerate(groups):
        mine = np.isin(who, group) & normal
        d, skip = det, np.zeros(len(df), bool)
        if block_calibration:
            d = copy.deepcopy(det)
            skip = mine & block_halves(df.reset_index(drop=True), seed + fold)
            d.calibrate_blocks(X[skip])
        g_all = df.assign(score=scores_of(d, X, df))
        cal = [g.sort_values("clip").score.to_numpy() for _, g in g_all[mine & ~skip].groupby("episode")]
        minutes = float(g_all[mine & ~skip].groupby("episode").end_s.max().sum() / 60.0)
        rule, _ = choose_rule(cal, minutes, target_per_min)
        rules.append(f"{'+'.join(group)}: alpha {rule.alpha:g}, {rule.k} of {rule.n}, {minutes:.1f} min")
        calib = Calibration(np.concatenate(cal))
        rows += [monitored(fold, g.sort_values("clip"), rule, calib, g.anomaly_type.iloc[0] == "")
                 for _, g in g_all[~np.isin(who, group)].groupby("episode")]
    per = pd.DataFrame(rows)
    if outcomes is not None:
        write_outcomes(per, Path(outcomes))
    return summarise(per, rules)


def write_outcomes(per: pd.DataFrame, folder: Path) -> Path:
    """`people_folds`' per-recording outcomes as a `monitor-eval` folder's `recordings.csv` (each recording once:
    the folds' groups must not share a person)."""
    from madri_core.live.compare import COLUMNS
    twice = per.episode[per.episode.duplicated()]
    if len(twice):
        raise ValueError(f"{folder}: recordings monitored by more than one fold ({', '.join(sorted(set(twice))[:5])}): "
                         "the --calibrate-on groups share a person")
    out = folder / "recordings.csv"
    with paths.atomic_write(out) as tmp:
        per[[*COLUMNS, "delay_s", "fold"]].to_csv(tmp, index=False)
    return out


def summarise(per: pd.DataFrame, rules: list[str]) -> pd.DataFrame:
    """False alarms per minute of the monitored normal recordings, detection and median delay per kind."""
    from madri_core import events
    counted = per[per.normal_min > 0]  # the normal recordings each fold monitored (not the failures before onset)
    fa, mins = int(counted.false_alarms.sum()), float(counted.normal_min.sum())
    out = [{"kind": "false alarms / min", "value": round(fa / mins, 3), "detail": f"{fa} in {mins:.1f} min "
            f"(upper 95 % {events.upper_rate(fa, mins):.2f}); rules: {'; '.join(rules)}"}]
    f = per[per.kind != "normal"]
    for kind, g in [*f.groupby("kind"), ("all failures", f)]:
        out.append({"kind": kind, "value": round(float(g.detected.mean()), 2), "detail": f"{int(g.detected.sum())}/"
                    f"{len(g)}, median delay {np.nanmedian(g.delay_s) if g.detected.any() else np.nan:.2f} s"})
    return pd.DataFrame(out)


def _evidence(df: pd.DataFrame, evidence: dict) -> tuple[pd.DataFrame, np.ndarray]:
    """(each block's evidence per clip of `df`, a block without data in a clip 0; which clips are of normal
    recordings)."""
    ev = pd.DataFrame({b: np.nan_to_num(v, nan=0.0) for b, v in evidence.items()}, index=df.index)
    return ev, (df.anomaly_type == "").to_numpy()


def trace(df: pd.DataFrame, evidence: dict, episodes: list[str]) -> pd.DataFrame:
    """Per clip of `episodes`: its end, the true and decoded action, whether it ends past the onset, the combined
    score and each block's evidence; first row: the normal clips' 99th percentile of each."""
    ev, normal = _evidence(df, evidence)
    ev = ev.round(1)
    q99 = ev[normal].quantile(0.99).round(1).to_frame("normal q99").T.assign(score=round(float(np.quantile(
        df.score[normal], 0.99)), 1))
    cols = [c for c in ("episode", "end_s", "action", "anomaly") if c in df.columns]
    rows = df[cols].assign(score=df.score.round(1)).join(ev)[df.episode.isin(episodes).to_numpy()]
    return pd.concat([q99, rows.round({"end_s": 2})])


def last_clip_tails(df: pd.DataFrame, evidence: dict) -> pd.DataFrame:
    """Per block, over the normal recordings: the share of clips above the normal clips' 99th percentile, each
    recording's last clip (padded when short) against all the others, and the medians of both."""
    ev, normal = _evidence(df, evidence)
    ev["score"] = df.score
    last = (df.groupby("episode").cumcount(ascending=False) == 0).to_numpy()
    q99 = ev[normal].quantile(0.99)
    return pd.DataFrame({"normal q99": q99, f"last clip above ({int((normal & last).sum())})": (ev[normal & last] > q99).mean(),
                         f"others above ({int((normal & ~last).sum())})": (ev[normal & ~last] > q99).mean(),
                         "last median": ev[normal & last].median(), "others median": ev[normal & ~last].median()}).round(3)


def normal_tail(df: pd.DataFrame, windowed: dict, share: float = 0.01, decoded: np.ndarray | None = None) -> pd.DataFrame:
    """What leads the normal clips' highest scores (the ones a calibrated rule has to stay above): over the normal
    recordings' clips whose score is in the top `share`, per block, how often it has the largest windowed evidence
    (-log10 p, as the blocks combine) and its median there, beside each person's 99th percentile of it. With
    `decoded` (each clip's decoded action, `df.action_idx`'s codes): per block, the share of its own top `share` of
    normal clips whose decoded action is not the label's, and that share over all normal clips (`all clips` row)."""
    ev, normal = _evidence(df, windowed)
    s = df.score.to_numpy()
    top = normal & (s >= np.quantile(s[normal], 1 - share))
    lead = ev[top].idxmax(axis=1).value_counts().reindex(ev.columns, fill_value=0)
    out = pd.DataFrame({f"leads top {share:g} ({int(top.sum())})": lead, "median there": ev[top].median()})
    if decoded is not None:
        wrong = np.asarray(decoded) != df.action_idx.to_numpy()
        own_top = {b: normal & (ev[b].to_numpy() >= np.quantile(ev[b].to_numpy()[normal], 1 - share)) for b in ev}
        out["decoded != label"] = pd.Series({b: float(wrong[m].mean()) for b, m in own_top.items()})
        out.loc["all clips", "decoded != label"] = float(wrong[normal].mean())
    who = df.participant.astype(str)
    for person in sorted(who[normal].unique()):
        out[f"{person} q99"] = ev[normal & (who == person).to_numpy()].quantile(0.99)
    return out.round(2)


def eval_table(p: dict, data: str | None, stride: int | None = None):
    if not data:
        return None
    return table_of(P.with_overrides(p, {"data_dir": str(Path(data).resolve())}, "--eval-data"), stride)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--params", default="default.yaml")
    ap.add_argument("--models", nargs="+", default=["all", "fused", "phase_knn", "phase_gauss"])
    ap.add_argument("--eval-data", help="a development dataset: score every recording of it")
    ap.add_argument("--stride", type=int, help="with --eval-data: its clips cut at this stride (frames), decoded as "
                    "the monitor decodes them (default: the run's clip_stride)")
    ap.add_argument("--live", action="store_true", help="with --eval-data: the live monitor's outcome estimated "
                    "on it (`live_estimate`; use the monitor's --stride)")
    ap.add_argument("--calibrate-on", nargs="+", metavar="PARTICIPANT", help="with --live: calibrate the rule on "
                    "these participants' normal recordings and monitor the others (as a bundle is used); groups "
                    "joined by commas (P7,P8 P9,P10) are folds: each calibrates for the other people, pooled")
    ap.add_argument("--block-calibration", action="store_true", help="with --calibrate-on groups: fused models "
                    "also with half of each calibration person's recordings re-calibrating the blocks (as export "
                    "does), the other half the rule")
    ap.add_argument("--target", type=float, nargs="+", default=[0.1], help="with --live: the rule's false alarms "
                    "per minute (several: one estimate each)")
    ap.add_argument("--blocks", action="store_true", help="fused models: also each block's evidence on its own")
    ap.add_argument("--trace", nargs="*", default=[], metavar="EPISODE", help="fused models: each clip's block "
                    "evidence (-log10 p) in these development recordings, beside the normal clips' 99th percentile")
    ap.add_argument("--last-clip", action="store_true", help="fused models: each block's share of normal clips "
                    "above its normal 99th percentile, each recording's last clip against the others")
    ap.add_argument("--tail", action="store_true", help="fused models: which blocks lead the normal clips' highest "
                    "scores (their windowed evidence, as the blocks combine), and each person's 99th percentile of it")
    ap.add_argument("--outcomes", metavar="FOLDER", help="with --calibrate-on groups: each monitored recording's "
                    "outcome into FOLDER/<model>_t<target>[_blocks]/recordings.csv, for `monitor-compare` (paired "
                    "exact tests of two arms on the same recordings)")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=YAML", help="parameter overrides")
    a = ap.parse_args()
    p = P.load(a.params)
    if a.set:
        import yaml
        p = P.with_overrides(p, {k: yaml.safe_load(v) for k, v in (s.split("=", 1) for s in a.set)}, "--set")
    t = table_of(p)
    dev = eval_table(p, a.eval_data, a.stride)
    rows = []
    for model in a.models:
        X, ok, split, normal_video = design(p, model, t)
        tr = ok & (split == "train") & normal_video
        stop, cal = validation_parts(t.clips, p)
        det = make_detector(p, model, {b: v.shape[1] for b, v in model_blocks(p, model, t).items()}, progress=False)
        t0 = time.perf_counter()
        c = t.clips[ok & cal]
        det.fit(X[tr], X_val=X[ok & stop], X_cal=X[ok & cal], groups=calibration_groups(t.clips, p, model, tr),
                cal_streams=(c.episode.to_numpy(), c.end_s.to_numpy(float)))
        fit_s = time.perf_counter() - t0
        if dev is None:
            keep, clips, Xs = ok & (split == "val"), t.clips, X
        else:
            Xs, okd, _, _ = design(p, model, dev)
            keep, clips = okd & dev.clips.labelled.to_numpy(bool), dev.clips
        df = clips[keep].copy()
        t1 = time.perf_counter()
        df["split"], df["score"] = "test", scores_of(det, Xs[keep], df)
        score_ms = 1000 * (time.perf_counter() - t1) / max(int(keep.sum()), 1)
        m = report.model_metrics({**p, "bootstrap": 50}, model, df, det.threshold_, det.threshold_)
        full = m[m.eval_set == "full"].set_index("kind")
        normal_rows = df[df.anomaly_type == ""]
        row = {"model": model, "fit_s": round(fit_s, 1), "ms/clip": round(score_ms, 2),
               "left_out": int((~keep).sum()), **full.auroc_matched.round(2).to_dict(),
               "fa_share": round(float((normal_rows.score > det.threshold_).mean()), 3)}
        rows.append(row)
        print(pd.DataFrame([row]).to_string(index=False), flush=True)
        if a.live and dev is not None and a.calibrate_on:  # P1 P2 P3: one group; P7,P8 P9,P10: two folds
            groups = [g.split(",") for g in a.calibrate_on] if any("," in g for g in a.calibrate_on) else [a.calibrate_on]
            for target in a.target:
                for blocks in [False, True] if a.block_calibration and hasattr(det, "calibrate_blocks") else [False]:
                    print(f"{model}: {'blocks and rule' if blocks else 'rule'} calibrated on each group, target "
                          f"{target:g}/min", flush=True)
                    where = Path(a.outcomes) / f"{model}_t{target:g}{'_blocks' if blocks else ''}" if a.outcomes else None
                    print(people_folds(p, df, det, Xs[keep], groups, target, blocks, int(p["seed"]), where)
                          .to_string(index=False), flush=True)
                    if where is not None:
                        print(f"outcomes: {where / 'recordings.csv'}", flush=True)
        elif a.live and dev is not None:
            for target in a.target:
                print(live_estimate(p, df, df.score.to_numpy(), target).to_string(index=False), flush=True)
        evidence = det.block_errors(Xs[keep]) if hasattr(det, "block_errors") and (
            a.blocks or a.trace or a.last_clip) else None  # once, for every view of it asked for
        if a.blocks and hasattr(det, "block_pvalues"):  # each block's evidence as a scorer of its own
            for b, ev in evidence.items():
                dfb = df.assign(score=np.nan_to_num(ev, nan=0.0))
                mb = report.model_metrics({**p, "bootstrap": 50}, f"{model}:{b}", dfb, 1.0, 1.0)
                fb = mb[mb.eval_set == "full"].set_index("kind")
                rows.append({"model": f"  {model}:{b}", **fb.auroc_matched.round(2).to_dict()})
        if a.trace and evidence is not None:
            print(trace(df, evidence, a.trace).to_string(), flush=True)
        if a.tail and hasattr(det, "stream_block_pvalues"):
            windowed = det.stream_block_pvalues(Xs[keep], df.episode.to_numpy(), df.end_s.to_numpy(float))
            decoded = Grammar.load(paths.grammar_file(p["name"])).actions[dev.blocks["phase"][keep, 0].astype(int)] \
                if dev is not None and "phase" in dev.blocks else None
            print(normal_tail(df, {b: -np.log10(v) for b, v in windowed.items()}, decoded=decoded).to_string(), flush=True)
        if a.last_clip and evidence is not None:
            print(last_clip_tails(df, evidence).to_string(), flush=True)
    print(pd.DataFrame(rows).to_string(index=False))


if __name__ == "__main__":
    main()
