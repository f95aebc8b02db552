"""A detector you can ship: one folder, JSON and safetensors only, so loading someone else's bundle cannot
run code.

    bundle.json                      format, versions, params, preprocessing, clip and sensor layout, the task
                                     grammar, and per detector: blocks, architecture, standardisation,
                                     calibration summary and alarm rule; `files`: sha256 of every other file
    backbone.safetensors             the fine-tuned backbone (head kept: the monitor decodes the action)
    detector-<model>.safetensors     the autoencoder's weights, the standardisation (`scaler.mean`,
                                     `scaler.scale`) and the sorted calibration scores (`calibration.scores`)

A bundle carries its model and every fitted sub-model of its modalities (for `all`: vision+sensor,
vision+scene_graph, vision, ...), so the monitor can go on when a stream stops. Loading refuses a file
the manifest does not list, any extension but .json / .safetensors, and a file whose sha256 differs.
"""
from __future__ import annotations

import itertools
import json
import platform
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from .. import __version__, modalities, paths
from .calibrate import MIN_PER_PHASE, AlarmRule, Calibration, choose_rule

FORMAT = "madri-bundle/1"
MANIFEST = "bundle.json"
ALLOWED = (".json", ".safetensors")


class BundleError(ValueError):
    pass


def _sha(path: Path) -> str:
    from ..features import file_sha
    return file_sha(path)


def _jsonable(v):
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.floating,)):
        return float(v)
    return v


def sub_models(model: str, available: list[str]) -> dict[tuple, str]:
    """blocks -> model name for the model and each of its modality subsets among `available` names (a fused
    model: itself alone, since it scores a clip with whichever of its blocks the clip has)."""
    if model not in modalities.EXPORTABLE:
        raise BundleError(f"{model!r}: only the feature autoencoders and the fused models can be exported "
                          f"({', '.join(modalities.EXPORTABLE)})")
    names = modalities.parse(model)
    if model in modalities.FUSED:
        return {names: model} if model in available else {}
    by_blocks = {modalities.parse(m): m for m in modalities.FEATURE_MODELS if m in available}
    out = {}
    for r in range(len(names), 0, -1):
        for sub in itertools.combinations(names, r):
            if sub in by_blocks:
                out[sub] = by_blocks[sub]
    return out


# ---------------------------------------------------------------------------------------------- export
def _calibration_clips(p: dict, t, rows: np.ndarray, backbone, pre, grammar, stride: int, progress: bool):
    """(blocks, clips) of some clips of a clip table cut at the monitor's `stride`, as the monitor computes
    them: features and logits by the bundle's backbone, the online action (`phase` column of the clips) and the
    fused models' blocks (channel groups, script position, context, each clip beside the one before it)."""
    from ..features import extract
    from ..pipeline.detect import sensor_groups, split_groups
    from ..pipeline.extract import phase_blocks, sequence_block
    mode = "fp32" if p["extract_mode"] == "auto" else p["extract_mode"]
    feats, info = extract(backbone, t, pre, p["extract_batch"], mode, rows, progress, logits=True)
    blocks = {"vision": feats, **{b: t.blocks[b][rows] for b in modalities.BLOCKS if b in t.blocks and b != "vision"}}
    clips = t.clips.iloc[rows].reset_index(drop=True)
    logits, interleave = info["logits"], max(1, int(p["clip_stride"]) // int(stride))
    clips["phase"] = -1
    for idx in clips.groupby("episode", sort=True).indices.values():
        idx = idx[np.argsort(clips["clip"].to_numpy()[idx])]
        clips.loc[idx, "phase"] = grammar.track(logits[idx], interleave)["action"]
    if "sensor" in blocks:  # the fused models' sensor and dynamics blocks: one per channel group
        blocks.update(split_groups(blocks, sensor_groups(t, p), p["sensor_bins"]))
    blocks.update(phase_blocks(clips, logits, grammar, interleave))  # the fused models' script position
    blocks[modalities.SEQUENCE] = sequence_block(clips, feats, interleave)  # each clip beside its filter's last
    return blocks, clips


def _extra_calibration(p: dict, data: Path, stride: int, backbone, pre, grammar, progress: bool, width: dict):
    """The normal recordings of a calibration dataset of their own (`export --calibration-data`): every
    participant but the run's test participants, scored by the detector as it is (it never saw them)."""
    from ..pipeline.data import clip_table
    data = Path(data).resolve()
    q = {**p, "data_dir": str(data)}
    t = clip_table({**q, "clip_stride": stride}, progress)
    keep = (t.clips.anomaly_type == "").to_numpy() & ~t.clips.participant.astype(str).isin(
        [str(x) for x in p["test_participants"]]).to_numpy()
    rows = np.flatnonzero(keep)
    if not len(rows):
        raise BundleError(f"{data}: no normal recording of a participant outside the test participants "
                          f"{', '.join(map(str, p['test_participants']))} to calibrate on")
    blocks, clips = _calibration_clips(q, t, rows, backbone, pre, grammar, stride, progress)
    clips["episode"] = "calibration:" + clips.episode.astype(str)  # never the name of a run's recording
    blocks = {b: blocks[b] if b in blocks else np.full((len(clips), w), np.nan, np.float32) for b, w in width.items()}
    return blocks, clips


def export(p: dict, model: str, out: Path | None = None, stride: int = 8, target_per_min: float = 0.1,
           progress: bool = True, per_phase: bool = False, cross: bool = False,
           calibration_data: Path | None = None, block_calibration: bool = False) -> Path:
    """Write the bundle of `model` from the run `p` (fine-tuning, grammar and detectors must exist).
    Calibration: every bundled detector scores the normal videos of the validation participants (held out
    from the detectors' training) cut at the monitor's `stride`; the alarm rule is chosen on them for
    `target_per_min` false alarms per minute. `per_phase`: p-values against the calibration clips of the
    same online-decoded action (where a phase has MIN_PER_PHASE of them). `cross`: the normal videos of
    every training participant join the calibration, each scored by a detector refitted without that
    participant (as `ablate` fits it otherwise): more minutes and more people, at the price that the
    backbone, unlike the detector, has seen them. `calibration_data`: a dataset of its own (normal operation
    recorded for calibration, e.g. at the cell where the bundle will run) whose normal recordings, of every
    participant but the test participants, join the calibration, scored by the detector as it is (with `cross`,
    a training participant's by the detector refitted without them: the detector as it is has learnt that
    person, and their scores would run low). `block_calibration` (with `calibration_data`): half of each of its
    people's normal recordings (seeded) re-calibrates every block of a fused detector
    (`FusedDetector.calibrate_blocks`), the other half joins the alarm rule's calibration; the two never share a
    recording."""
    from ..detectors import Detector, FeatureAEDetector, FusedDetector

    sub_models(model, [])  # only the feature autoencoders: says so before anything is loaded
    out = Path(out) if out else paths.bundle_dir(p["name"], model)
    ck, pre, backbone, grammar = _run_front_end(p)
    trained = [m for m in modalities.EXPORTABLE if paths.detector_file(p["name"], m).exists()]
    if model not in trained:
        raise FileNotFoundError(f"{paths.detector_file(p['name'], model)}: no fitted {model!r} detector in the run "
                                f"{p['name']!r} (run `python -m madri_core ablate` first)")
    subs = sub_models(model, trained)
    if stride < 1 or stride > p["clip_frames"]:
        raise BundleError(f"stride must be 1..{p['clip_frames']} frames, got {stride}")
    if block_calibration and calibration_data is None:
        raise BundleError("block calibration re-calibrates the blocks on a calibration dataset: give --calibration-data")
    cs = _calibration_set(p, stride, cross, calibration_data, backbone, pre, grammar, progress, block_calibration)
    tmp_files: dict[str, dict] = {}
    dets = {}
    for blocks, name in subs.items():
        if name in modalities.FUSED:
            blocks = modalities.fused_blocks(blocks, len(p["sensor_channels"]))
        det = Detector.load(paths.detector_file(p["name"], name))  # our own run's file
        if not isinstance(det, (FeatureAEDetector, FusedDetector)):
            raise BundleError(f"{name}: a {type(det).__name__} cannot be exported")
        X = np.hstack([cs.blocks[b] for b in blocks])
        if block_calibration and isinstance(det, FusedDetector):
            try:
                got = det.calibrate_blocks(X[cs.split == "blocks"])
            except ValueError as e:
                raise BundleError(f"{name}: block calibration on {calibration_data}: {e}") from e
            if progress:
                print(f"{name}: {len(got)} blocks re-calibrated on {int((cs.split == 'blocks').sum())} clips of "
                      f"{cs.extra['blocks']['videos']} recordings of {calibration_data}", flush=True)
        s_all = _calibration_scores(p, name, det, X, cs, progress)
        fname = f"detector-{name.replace('+', '-')}.safetensors"
        tmp_files[fname], entry = _bundled(det, s_all, cs, target_per_min, per_phase, ck["meta"]["classes"])
        dets[name] = {"blocks": {b: int(cs.blocks[b].shape[1]) for b in blocks}, "file": fname, **entry}
    tmp_files["backbone.safetensors"] = {k: v.detach().contiguous().clone() for k, v in backbone.state_dict().items()}
    _write(out, tmp_files, _meta(p, model, ck, pre, grammar, stride, dets, cs, cross, target_per_min))
    return out


def _run_front_end(p: dict):
    """The run's fine-tuned checkpoint, its preprocessing, the backbone built from it and the task grammar."""
    from ..features import preprocess_of
    from ..finetune import load_checkpoint, model_from_checkpoint
    from ..grammar import Grammar
    ckpt = paths.checkpoint(p["name"])
    ck = load_checkpoint(ckpt)
    gpath = paths.grammar_file(p["name"])
    if not gpath.exists():
        raise FileNotFoundError(f"{gpath}: no task grammar (run the fine-tuning stage first)")
    return ck, preprocess_of(ck, p, ckpt), model_from_checkpoint(ck), Grammar.load(gpath)


def _write(out: Path, tensor_files: dict, meta: dict) -> None:
    """The bundle folder, at once: each safetensors file, and the manifest with their sha256."""
    from safetensors.torch import save_file
    with paths.atomic_write(out) as tmp:
        tmp.mkdir(parents=True)
        files = {}
        for fname, tensors in tensor_files.items():
            save_file(tensors, str(tmp / fname))
            files[fname] = _sha(tmp / fname)
        meta["files"] = files
        (tmp / MANIFEST).write_text(json.dumps(_jsonable(meta), indent=1))


@dataclass
class _CalibrationSet:
    blocks: dict           # block -> (clips, width)
    clips: pd.DataFrame    # the calibration clips, with their online phase
    split: np.ndarray      # per clip: val, train (cross-calibration) or extra (calibration_data)
    held_out: list         # the training participants scored by refits without them (cross-calibration)
    extra: dict | None     # what the calibration dataset gave
    minutes: float
    train_table: object = None  # the run's feature table, for the refits


def _calibration_set(p, stride, cross, calibration_data, backbone, pre, grammar, progress,
                     block_calibration: bool = False) -> _CalibrationSet:
    """The calibration clips, cut at the monitor's `stride`: the calibration part of the validation participants'
    normal videos (never the part that picked the detectors' epochs), with `cross` every training participant's,
    with `calibration_data` that dataset's normal recordings (`_extra_calibration`); with `block_calibration`,
    half of each of its people's recordings split `blocks` (`block_halves`)."""
    from ..pipeline.data import clip_table, split_of, validation_parts
    t = clip_table({**p, "clip_stride": stride}, progress)
    split = split_of(t.clips, p)
    normal = (t.clips.anomaly_type == "").to_numpy()
    try:
        _, cal_part = validation_parts(t.clips, p)
    except ValueError as e:
        raise BundleError(str(e)) from e
    held_out = sorted(set(t.clips.participant.astype(str)[(split == "train") & normal])) if cross else []
    if cross and len(held_out) < 2:
        raise BundleError(f"cross-calibration refits each detector without one training participant: it needs at "
                          f"least 2 with normal videos, the run has {held_out}")
    rows = np.flatnonzero(cal_part | ((split == "train") & normal & cross))
    blocks_all, cal = _calibration_clips(p, t, rows, backbone, pre, grammar, stride, progress)
    cal_split = split[rows]
    extra = None
    if calibration_data is not None:
        b2, c2 = _extra_calibration(p, calibration_data, stride, backbone, pre, grammar, progress,
                                    {b: v.shape[1] for b, v in blocks_all.items()})
        blocks_all = {b: np.vstack([v, b2[b]]) for b, v in blocks_all.items()}
        cal = pd.concat([cal, c2], ignore_index=True)
        halves = block_halves(c2, int(p["seed"])) if block_calibration else np.zeros(len(c2), bool)
        cal_split = np.r_[cal_split, np.where(halves, "blocks", "extra").astype(object)]
        extra = {"data": str(Path(calibration_data).resolve()), "videos": int(c2.episode.nunique()),
                 "minutes": float(c2.groupby("episode").end_s.max().sum() / 60.0),
                 "participants": sorted(set(c2.participant.astype(str))),
                 "blocks": {"videos": int(c2.episode[halves].nunique()),
                            "minutes": float(c2[halves].groupby("episode").end_s.max().sum() / 60.0),
                            "rule": "each fused detector's blocks re-calibrated on these recordings "
                                    "(FusedDetector.calibrate_blocks); the alarm rule on the others"}
                 if block_calibration else None}
    train_table = None
    if cross:
        from ..pipeline.extract import feature_table
        train_table = feature_table(p)
    return _CalibrationSet(blocks_all, cal, cal_split, held_out, extra,
                           float(cal.groupby("episode").end_s.max().sum() / 60.0), train_table)


def block_halves(clips: pd.DataFrame, seed: int) -> np.ndarray:
    """True for the clips of the recordings that re-calibrate the blocks: of each participant's recordings, a
    seeded half (rounded down; a participant with one recording gives it to the alarm rule)."""
    rng = np.random.default_rng(seed)
    chosen = set()
    for _, g in clips.groupby(clips.participant.astype(str), sort=True):
        eps = sorted(set(g.episode.astype(str)))
        chosen.update(rng.permutation(eps)[:len(eps) // 2].tolist())
    return clips.episode.astype(str).isin(chosen).to_numpy()


def _calibration_scores(p, name, det, X, cs: _CalibrationSet, progress) -> np.ndarray:
    """Each calibration clip's score by a detector that never saw its recording: the run's own for the validation
    participants' and the calibration dataset's (a training participant's, with cross-calibration, by the refit
    without them, as the run's own recordings of them); NaN where the clip lacks what the detector needs."""
    from ..detectors import FusedDetector
    by = cs.clips.participant.astype(str).to_numpy()
    ok = np.ones(len(X), bool) if isinstance(det, FusedDetector) else np.isfinite(X).all(1)
    s_all = np.full(len(X), np.nan)
    val = ok & np.isin(cs.split, ["val", "extra"]) & ~np.isin(by, cs.held_out)
    ep, end = cs.clips.episode.to_numpy(), cs.clips.end_s.to_numpy(float)
    s_all[val] = det.stream_scores(X[val], ep[val], end[val])
    if progress and cs.held_out:
        print(f"{name}: calibration on the validation recordings scored; refitting without each of "
              f"{', '.join(cs.held_out)} (cross-calibration)", flush=True)
    if cs.held_out:
        from ..pipeline.detect import fit_without
    for q in cs.held_out:  # a training participant: scored by the detector that never saw them
        m = ok & (by == q)
        if m.any():
            t_fit = time.perf_counter()
            s_all[m] = fit_without(p, name, cs.train_table, q).stream_scores(X[m], ep[m], end[m])
            if progress:
                print(f"  {name} without {q}: refitted and scored {int(m.sum())} clips in "
                      f"{time.perf_counter() - t_fit:.0f} s", flush=True)
    return s_all


def _bundled(det, s_all, cs: _CalibrationSet, target_per_min, per_phase, classes) -> tuple[dict, dict]:
    """(tensors, entry) of one bundled detector: its own state beside its calibration scores (pooled and per
    phase), the alarm rule chosen on them for `target_per_min`, and what the calibration was."""
    import torch
    ok = np.isfinite(s_all)
    s, c = s_all[ok], cs.clips[ok]
    order = c["clip"].to_numpy()
    in_order = [idx[np.argsort(order[idx])] for idx in c.groupby("episode", sort=True).indices.values()]
    streams = [s[i] for i in in_order]
    ph = c.phase.to_numpy()
    mins = float(c.groupby("episode").end_s.max().sum() / 60.0)
    rule, summary = choose_rule(streams, mins, target_per_min, phases=[ph[i] for i in in_order] if per_phase else None)
    calib = Calibration(s, ph if per_phase else None)
    state, arrays, _ = det.to_state()  # the detector's own state, as its save() writes it
    tensors = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in arrays.items()}
    tensors["calibration.scores"] = torch.from_numpy(calib.pooled)
    for a, v in calib.by_phase.items():
        tensors[f"calibration.phase.{int(a)}"] = torch.from_numpy(v)
    entry = {"class": type(det).__name__, "state": state, "threshold_": float(det.threshold_),
             "rule": rule.to_dict(), "calibration": summary,
             "per_phase": {"min_per_phase": MIN_PER_PHASE, "phases": {
                 classes[int(a)]: int(v.size) for a, v in calib.by_phase.items()}} if per_phase else None,
             "calibration_score_quantiles": {q: float(np.quantile(s, float(q))) for q in ("0.5", "0.9", "0.95", "0.99")}}
    return tensors, entry


def _meta(p, model, ck, pre, grammar, stride, dets, cs: _CalibrationSet, cross, target_per_min) -> dict:
    """bundle.json but its files' hashes: formats, versions, the backbone, preprocessing, the sensor and
    scene-graph layouts, the grammar, the detectors, the calibration, the run's parameters."""
    import torch
    from ..vocab import AG_OBJECTS, AG_PREDICATES
    mode = "fp32" if p["extract_mode"] == "auto" else p["extract_mode"]
    return {
        "format": FORMAT, "model": model, "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "versions": {"madri": __version__, "torch": torch.__version__, "numpy": np.__version__,
                     "python": platform.python_version()},
        "backbone": {"config": ck["meta"]["config"], "classes": ck["meta"]["classes"], "file": "backbone.safetensors",
                     "feature_dim": int(ck["meta"]["feature_dim"]), "inference_mode": mode},
        "preprocess": {"fps": float(p["fps"]), "clip_frames": int(p["clip_frames"]), "partial_clip": p["partial_clip"],
                       "trained_clip_stride": int(p["clip_stride"]), "stride": int(stride), **pre.describe()},
        "sensor": {"channels": list(p["sensor_channels"]), "bins": int(p["sensor_bins"]),
                   "max_gap_s": float(p["sensor_max_gap_s"]), "motion_inputs": list(p["motion_inputs"]),
                   "motion_points": int(p["motion_points"])},
        "scene_graph": {"objects": list(AG_OBJECTS), "predicates": list(AG_PREDICATES)},
        "grammar": grammar.to_dict(),
        "detectors": dets,
        "calibration": {"participants": list(p["val_participants"]) + cs.held_out,
                        "videos": int(cs.clips.episode.nunique()), "clips": int(len(cs.clips)), "minutes": cs.minutes,
                        "stride": int(stride),
                        "cross": {"participants": cs.held_out, "rule": "each scored by its detector refitted without "
                                  "them; the backbone was fine-tuned with them"} if cross else None,
                        "extra": cs.extra,
                        "target_false_alarms_per_min": float(target_per_min)},
        "params": _jsonable({k: v for k, v in p.items()}),
    }


# ------------------------------------------------------------------------------------------------ load
@dataclass
class BundledDetector:
    name: str
    blocks: dict          # block -> width, in column order
    detector: object      # a FeatureAEDetector or FusedDetector (the batch pipeline's scoring code)
    calibration: Calibration
    rule: AlarmRule
    info: dict

    @property
    def fused(self) -> bool:
        return self.name in modalities.FUSED

    def required(self) -> set:
        """The blocks a clip must have: every one for an autoencoder; for a fused model the phase and the
        watchdog (it scores the other blocks a clip has and leaves out those it lacks)."""
        if not self.fused:
            return set(self.blocks)
        return {b for b in self.blocks if b in (modalities.PHASE, modalities.CONTEXT, modalities.SILENCE)}

    def can_score(self, have: dict) -> bool:
        return self.required() <= set(have)

    def row(self, have: dict) -> np.ndarray:
        """The detector's input row from a clip's blocks (a missing block of a fused model: NaN)."""
        return np.concatenate([have[b] if b in have else np.full(w, np.nan, np.float32)
                               for b, w in self.blocks.items()])[None].astype(np.float32)

    def score(self, X: np.ndarray) -> np.ndarray:
        return self.detector.decision_function(X)

    @property
    def window_s(self) -> float:
        """The seconds over which the detector accumulates each block's evidence (a fused detector's
        `window_s`; 0: each clip on its own)."""
        return float(getattr(self.detector, "window_s", 0.0) or 0.0)

    def evidence(self, X: np.ndarray, errors: dict | None = None) -> tuple[dict, dict]:
        """(each block's share, each block's value): of the reconstruction error, weighted by the block's width
        (an autoencoder), or of the evidence -log10 p (a fused model; blocks the clip lacks left out);
        `errors`: each block's value already computed (`StreamEvidence`)."""
        errs = errors if errors is not None else {b: float(v[0]) for b, v in self.detector.block_errors(X).items()}
        if self.fused:
            have = {b: v for b, v in errs.items() if np.isfinite(v)}
            tot = sum(have.values()) or 1.0
            return {b: v / tot for b, v in have.items()}, errs
        tot = sum(errs[b] * w for b, w in self.blocks.items()) or 1.0
        return {b: errs[b] * w / tot for b, w in self.blocks.items()}, errs

    def pvalue(self, scores, phases=None) -> np.ndarray:
        """Conformal p-values (against the clips of the same phase, the online action's index, when the
        bundle was calibrated per phase)."""
        return self.calibration.pvalues(scores, phases)


class StreamEvidence:
    """A stream's clips scored one at a time as `Detector.stream_scores` scores the whole recording: for a
    detector whose evidence accumulates over time (`window_s`), each block's p-values of its recent clips
    within the window are kept and combined with the new clip's (`detectors.windowed_pvalues`); a detector that
    did not score the previous decision (another took over) starts afresh. Others: the clip on its own."""

    def __init__(self):
        self.recent: dict = {}  # detector name -> (its last decision, its clips' ends, their block p-values)

    def score(self, det: BundledDetector, X: np.ndarray, end_s: float, decision: int) -> tuple[float, dict]:
        """(the score, each block's evidence) of one clip (X: one row) ending at `end_s`, the stream's
        `decision`-th."""
        from ..detectors import combine_pvalues, windowed_pvalues
        if not det.window_s:
            return float(det.score(X)[0]), {b: float(v[0]) for b, v in det.detector.block_errors(X).items()}
        P = det.detector.block_pvalues(X)
        last, ends, rows = self.recent.get(det.name, (None, [], []))
        if last != decision - 1:
            ends, rows = [], []
        keep = [i for i, t in enumerate(ends) if t > end_s - det.window_s]
        ends, rows = [ends[i] for i in keep] + [float(end_s)], [rows[i] for i in keep] + [[P[b][0] for b in P]]
        self.recent[det.name] = (decision, ends, rows)
        W = windowed_pvalues(np.asarray(rows, np.float64), np.asarray(ends), det.window_s)[-1]
        score = float(combine_pvalues(W[None], det.detector.combine)[0])
        return score, {b: float(-np.log10(W[j])) for j, b in enumerate(P)}


@dataclass
class Bundle:
    path: Path
    meta: dict
    backbone: object
    detectors: dict       # model name -> BundledDetector
    grammar: object

    @property
    def model(self) -> str:
        return self.meta["model"]

    def detector_for(self, have: set) -> BundledDetector | None:
        """The bundled detector with the most modalities among those `have` (the main model first)."""
        best = None
        for d in self.detectors.values():
            if d.can_score(have) and (best is None or len(d.blocks) > len(best.blocks)):
                best = d
        return best


def _read_tensors(path: Path) -> dict:
    from safetensors import SafetensorError
    from safetensors.torch import load_file
    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError) as e:
        raise BundleError(f"{path}: not a readable safetensors file ({e})") from e


def read_json(path: Path, fmt: str, error=BundleError) -> dict:
    """A JSON object whose "format" is `fmt` (what the bundle manifest and an enrolment file are), else `error`."""
    try:
        d = json.loads(Path(path).read_text())
    except ValueError as e:
        raise error(f"{path}: not valid JSON ({e})") from e
    if not isinstance(d, dict) or d.get("format") != fmt:
        raise error(f"{path}: format {d.get('format') if isinstance(d, dict) else None!r}, expected {fmt!r}")
    return d


def verify(path: Path) -> dict:
    """The manifest of a bundle folder, after checking that it lists every file, holds nothing but JSON
    and safetensors, and that every file's sha256 matches."""
    path = Path(path)
    mpath = path / MANIFEST
    if not mpath.is_file():
        raise BundleError(f"{path}: no {MANIFEST} (not a MADRI bundle; write one with `python -m madri_core export`)")
    meta = read_json(mpath, FORMAT)
    files = meta.get("files", {})
    for f in sorted(x for x in path.rglob("*") if x.is_file() or x.is_symlink()):
        rel = f.relative_to(path).as_posix()
        if rel == MANIFEST:
            continue
        if f.suffix not in ALLOWED:
            raise BundleError(f"{f}: a bundle holds only {' and '.join(ALLOWED)} files; refusing to load "
                              f"{f.suffix or 'an extension-less file'} (a pickle could run code)")
        if rel not in files:
            raise BundleError(f"{f}: not listed in {MANIFEST}; refusing a bundle with unlisted files")
        if f.is_symlink():
            raise BundleError(f"{f}: a symbolic link; a bundle holds its files itself")
    for rel, sha in files.items():
        f = path / rel
        if Path(rel).suffix not in ALLOWED or ".." in Path(rel).parts:
            raise BundleError(f"{mpath}: lists {rel!r}, not a .json / .safetensors file inside the bundle")
        if not f.is_file():
            raise BundleError(f"{f}: listed in {MANIFEST} but missing")
        if _sha(f) != sha:
            raise BundleError(f"{f}: sha256 differs from {MANIFEST} (tampered with or corrupt); re-export the bundle")
    return meta


def load(path: Path) -> Bundle:
    """A verified bundle, ready to score (backbone in eval mode on the CPU)."""
    from ..detectors import FeatureAEDetector, Standardize
    from ..grammar import Grammar
    from ..models.autoencoder import FeatureAutoencoder
    from ..models.swin import build_backbone

    path = Path(path)
    meta = verify(path)
    bb = meta["backbone"]
    backbone, _ = build_backbone(dict(bb["config"], weights=""), len(bb["classes"]))
    sd = _read_tensors(path / bb["file"])
    try:
        backbone.load_state_dict(sd)
    except RuntimeError as e:
        raise BundleError(f"{path / bb['file']}: does not fit the backbone configuration in {MANIFEST} ({e})") from e
    backbone.eval()
    dets = {}
    for name, d in meta["detectors"].items():
        tens = _read_tensors(path / d["file"])
        if "class" in d:
            det = _detector_from_state(path / d["file"], name, d, tens)
            calib = Calibration(tens["calibration.scores"].numpy())
            calib.by_phase = {int(k.rsplit(".", 1)[1]): v.numpy() for k, v in tens.items()
                              if k.startswith("calibration.phase.")}
            dets[name] = BundledDetector(name, d["blocks"], det, calib, AlarmRule(**d["rule"]), d)
            continue
        # a bundle written before detectors carried their own state: the autoencoder's tensors by name
        det = FeatureAEDetector(**d["config"], blocks=d["blocks"], progress=False)
        net = FeatureAutoencoder(d["input_dim"], **d["config"])
        try:
            net.load_state_dict({k[4:]: v for k, v in tens.items() if k.startswith("net.")})
        except RuntimeError as e:
            raise BundleError(f"{path / d['file']}: does not fit the {name} autoencoder in {MANIFEST} ({e})") from e
        det.net_ = net.eval()
        sc = Standardize()
        sc.mean_, sc.scale_ = tens["scaler.mean"].numpy(), tens["scaler.scale"].numpy()
        det.scaler_, det.threshold_ = sc, d["threshold_"]
        calib = Calibration(tens["calibration.scores"].numpy())
        calib.by_phase = {int(k.rsplit(".", 1)[1]): v.numpy() for k, v in tens.items() if k.startswith("calibration.phase.")}
        dets[name] = BundledDetector(name, d["blocks"], det, calib, AlarmRule(**d["rule"]), d)
    return Bundle(path, meta, backbone, dets, Grammar.from_dict(meta["grammar"]))


def _detector_from_state(file: Path, name: str, d: dict, tens: dict):
    """A bundled detector from the state its own `_state()` gave (JSON in the manifest, arrays in its file)."""
    from ..detectors import FeatureAEDetector, FusedDetector
    classes = {c.__name__: c for c in (FeatureAEDetector, FusedDetector)}
    if d["class"] not in classes:
        raise BundleError(f"{file}: {name} is a {d['class']!r}; a bundle holds {' or '.join(classes)}")
    arrays = {k: v.numpy() for k, v in tens.items() if not k.startswith("calibration.")}
    try:
        det = classes[d["class"]].from_state(d["state"], arrays, None)
    except (KeyError, RuntimeError, ValueError, TypeError) as e:
        raise BundleError(f"{file}: does not fit the {name} detector described in {MANIFEST} "
                          f"({type(e).__name__}: {e})") from e
    det.threshold_ = d["threshold_"]
    return det
