"""Operator enrolment: a new person's normal handovers, recorded at commissioning, put their scores on the
calibration's scale.

Why: the calibration participants fix the p-values, and a person unlike all of them (another stance, another
reach, slower reactions) raises false alarms in normal work that no threshold can remove without silencing
the detector for everyone (docs/live-monitoring.md). A
cell commissioned for a new operator records a few of their handovers, confirmed normal; from those:

- every bundled detector scores the enrolment clips (cut at the monitor's stride, each detector on the
  clips whose modalities it needs);
- per detector, the median m_e and interquartile range q_e of log(score) on those clips, against the
  median m_c and IQR q_c of log(score) of the bundle's calibration clips;
- the monitor then takes each clip's p-value for  log s' = m_c + (log s - m_e) * q_c / q_e: the operator's
  typical score becomes the calibration's typical score, their spread its spread. The alarm rule stays the
  bundle's. Reconstruction errors are positive and right-skewed, hence the log; median and IQR, so that one
  odd enrolment clip moves little;
- a mapped score is never above the clip's own score: enrolment takes back the false alarms of a person whose
  scores sit higher or wider than the calibration's, and never makes the monitor quicker to alarm. Without that
  bound an operator whose few enrolment clips look lower or narrower (a fused model's scores, most of them in a
  low mode with a second one far above, give an IQR that jumps with the share of clips in either mode) would
  have every tail score stretched up and alarm in normal work.

What it costs: p-values are no longer exactly conformal (the map is fitted on a few dozen overlapping clips),
and an enrolment that holds a failure teaches the monitor that failure is this person's normal - `enrol`
refuses recordings the manifest labels anomalous. The file records the bundle it was measured with (the
sha256 of its bundle.json) and is refused with any other bundle. Plain JSON: loading one runs no code."""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

FORMAT = "madri-enrolment/1"
MIN_CLIPS = 20  # enrolment clips a detector needs for a map of its own (else its scores stay unmapped)


class EnrolmentError(ValueError):
    pass


def bundle_id(bundle_path) -> str:
    from .bundle import MANIFEST, _sha
    return _sha(Path(bundle_path) / MANIFEST)


def _log(s) -> np.ndarray:
    s = np.asarray(s, np.float64)
    return np.log(np.maximum(s, np.finfo(np.float64).tiny))


def _median_iqr(s) -> tuple[float, float]:
    q1, m, q3 = np.quantile(_log(s), [0.25, 0.5, 0.75])
    return float(m), float(q3 - q1)


@dataclass
class Enrolment:
    operator: str
    bundle_sha: str                               # sha256 of the bundle.json it was measured with
    maps: dict                                    # detector -> {median, iqr, cal_median, cal_iqr, clips}
    recordings: list = field(default_factory=list)
    unmapped: dict = field(default_factory=dict)  # detector -> why its scores stay as they are
    stride: int = 0
    scores: list = field(default_factory=list)    # the main detector's enrolment scores (for the figure, an audit)

    def map(self, detector: str, scores) -> np.ndarray:
        """The scores on the calibration's scale, never above the scores themselves (unchanged for a detector
        without a map)."""
        s = np.asarray(scores, np.float64)
        m = self.maps.get(detector)
        if m is None:
            return s
        return np.minimum(s, np.exp(m["cal_median"] + (_log(s) - m["median"]) * (m["cal_iqr"] / m["iqr"])))

    def describe(self, detector: str) -> str:
        """How the operator's scores compare with the calibration's, in words."""
        m = self.maps[detector]
        return (f"typical score x{np.exp(m['median'] - m['cal_median']):.2f} the calibration's, "
                f"spread x{m['iqr'] / m['cal_iqr']:.2f}")

    def to_dict(self) -> dict:
        return {"format": FORMAT, **asdict(self)}

    def save(self, path) -> Path:
        from .. import paths
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with paths.atomic_write(path) as tmp:
            tmp.write_text(json.dumps(self.to_dict(), indent=1))
        return path


def fit(bundle, scores: dict, operator: str, recordings=(), stride: int = 0,
        min_clips: int = MIN_CLIPS) -> Enrolment:
    """An enrolment from each bundled detector's scores of the operator's normal clips
    (`scores`: detector name -> scores). The bundle's main detector must get a map."""
    maps, unmapped = {}, {}
    for name, det in bundle.detectors.items():
        s = np.asarray(scores.get(name, []), np.float64)
        if s.size < min_clips:
            unmapped[name] = f"{s.size} enrolment clips with its modalities (needs {min_clips})"
            continue
        if not np.isfinite(s).all():
            raise EnrolmentError(f"{name}: non-finite enrolment scores")
        m, q = _median_iqr(s)
        cm, cq = _median_iqr(det.calibration.pooled)
        if q <= 0 or cq <= 0:
            unmapped[name] = f"no spread in its {'enrolment' if q <= 0 else 'calibration'} scores"
            continue
        maps[name] = {"median": m, "iqr": q, "cal_median": cm, "cal_iqr": cq, "clips": int(s.size)}
    if bundle.model not in maps:
        raise EnrolmentError(f"cannot enrol {operator!r} for the {bundle.model} detector: "
                             f"{unmapped.get(bundle.model, 'no scores')}; record more normal handovers")
    return Enrolment(operator, bundle_id(bundle.path), maps, list(recordings), unmapped, int(stride),
                     [float(x) for x in scores.get(bundle.model, [])])


def load(path, bundle=None) -> Enrolment:
    """An enrolment file, checked: its format, finite maps with positive spreads, and (with `bundle`) that
    it was measured with that very bundle."""
    from .bundle import read_json
    path = Path(path)
    d = read_json(path, FORMAT, EnrolmentError)
    maps = d.get("maps")
    if not isinstance(maps, dict) or not maps:
        raise EnrolmentError(f"{path}: no detector maps")
    for name, m in maps.items():
        try:
            vals = [float(m[k]) for k in ("median", "iqr", "cal_median", "cal_iqr")]
        except (KeyError, TypeError, ValueError) as e:
            raise EnrolmentError(f"{path}: the map of {name!r} is incomplete ({e})") from e
        if not all(np.isfinite(vals)) or vals[1] <= 0 or vals[3] <= 0:
            raise EnrolmentError(f"{path}: the map of {name!r} needs finite values and positive spreads, got {m}")
    e = Enrolment(str(d.get("operator", "")), str(d.get("bundle_sha", "")), maps, list(d.get("recordings", [])),
                  dict(d.get("unmapped", {})), int(d.get("stride", 0)), [float(x) for x in d.get("scores", [])])
    if bundle is not None:
        have = bundle_id(bundle.path)
        if e.bundle_sha != have:
            raise EnrolmentError(f"{path}: measured with another bundle (bundle.json sha256 {e.bundle_sha[:12]}...), "
                                 f"not {bundle.path} ({have[:12]}...): enrol the operator again with this bundle")
        unknown = sorted(set(maps) - set(bundle.detectors))
        if unknown:
            raise EnrolmentError(f"{path}: maps detectors the bundle does not hold: {', '.join(unknown)}")
    return e


def enrol(bundle, recordings: list[dict], operator: str, stride: int | None = None,
          min_clips: int = MIN_CLIPS, progress: bool = False) -> Enrolment:
    """Replay the operator's normal recordings (dicts of video, bag, scene_graph, video_start_s, and a name)
    through the monitor, every bundled detector scoring each clip it can, and fit the maps."""
    from tqdm.auto import tqdm

    from .monitor import Monitor
    from .replay import replay
    if not recordings:
        raise EnrolmentError("enrolment needs at least one normal recording of the operator")
    scores: dict = {}
    for r in tqdm(recordings, desc="enrol", unit="recording", disable=not progress):
        mon = Monitor(bundle, stride=stride, video_start_s=float(r.get("video_start_s") or 0.0), score_all=True)
        res = replay(mon, Path(r["video"]), Path(r["bag"]) if r.get("bag") else None,
                     Path(r["scene_graph"]) if r.get("scene_graph") else None)
        if res["problems"]:
            raise EnrolmentError(f"{r['video']}: {'; '.join(res['problems'])}: an enrolment recording must be whole")
        for name, s in mon.all_scores.items():
            scores.setdefault(name, []).extend(s)
    names = [str(r.get("name") or r["video"]) for r in recordings]
    return fit(bundle, scores, operator, names, stride or bundle.meta["preprocess"]["stride"], min_clips)


def figure(e: Enrolment, bundle):
    """The main detector's log scores: the calibration clips, the operator's enrolment clips as they are and
    mapped, with the score a clip needs for p <= the rule's alpha."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    det = bundle.detectors[bundle.model]
    cal = _log(det.calibration.pooled)
    raw = _log(e.scores)
    fig, ax = plt.subplots(figsize=(7, 3.6))
    bins = np.linspace(min(cal.min(), raw.min()), max(cal.max(), raw.max(), _log(e.map(bundle.model, e.scores)).max()), 40)
    ax.hist(cal, bins, density=True, alpha=0.45, label=f"calibration clips ({cal.size})")
    ax.hist(raw, bins, density=True, histtype="step", lw=1.8, label=f"{e.operator}: enrolment clips ({raw.size})")
    ax.hist(_log(e.map(bundle.model, e.scores)), bins, density=True, histtype="step", lw=1.8, ls="--",
            label=f"{e.operator}: mapped")
    alpha = det.rule.alpha
    ax.axvline(np.quantile(cal, 1 - alpha), color="k", lw=1, ls=":", label=f"p <= {alpha:g} beyond")
    ax.set_title(f"{bundle.model}: {e.operator}'s {e.describe(bundle.model)}", fontsize=10)
    ax.set_xlabel("log reconstruction error")
    ax.set_ylabel("density")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def save_with_figure(e: Enrolment, bundle, path) -> Path:
    """The enrolment file and its figure beside it (same name, .png)."""
    from .. import paths
    path = e.save(path)
    if e.scores:
        fig = figure(e, bundle)
        with paths.atomic_write(path.with_suffix(".png")) as tmp:
            fig.savefig(tmp, dpi=110)
        import matplotlib.pyplot as plt
        plt.close(fig)
    return path


def manifest_recordings(data: Path, episodes: list[str]) -> list[dict]:
    """The manifest rows of `episodes`, refusing any the manifest labels anomalous or unlabelled."""
    from ..ingest.table import read_manifest
    m = read_manifest(data)
    out = []
    for ep in episodes:
        row = m[m.episode == ep]
        if not len(row):
            raise EnrolmentError(f"{Path(data) / 'manifest.csv'}: no episode {ep!r}")
        r = row.iloc[0]
        if r.anomaly_type or not r.labels:
            why = f"labelled {r.anomaly_type}" if r.anomaly_type else "without labels"
            raise EnrolmentError(f"{ep}: {why}; enrolment takes normal recordings only (a failure in it would "
                                 f"become the operator's normal)")
        out.append({"name": ep, "participant": r.participant, "video_start_s": float(r.video_start_s),
                    **{k: (str(Path(data) / r[k]) if r[k] else None) for k in ("video", "bag", "scene_graph")}})
    return out
