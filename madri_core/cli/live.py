"""The live-monitoring commands: `monitor`, `enrol`, `monitor-eval`, `monitor-compare` (their parsers: __init__.py)."""
from __future__ import annotations

import sys
from pathlib import Path

from .. import paths


def run_monitor(args) -> int:
    """`madri monitor`: stream one recording through a bundle."""
    import json

    from ..live.bundle import BundleError, load as load_bundle
    from ..live.monitor import Monitor
    from ..live.replay import episode_paths, find_video_start, replay, write_outputs
    try:
        b = load_bundle(args.bundle)
    except (BundleError, FileNotFoundError) as e:
        print(f"madri monitor: error: {e}", file=sys.stderr)
        return 2
    if args.episode:
        try:
            ep = episode_paths(Path(args.data), args.episode)
        except (FileNotFoundError, ValueError) as e:
            print(f"madri monitor: error: {e}", file=sys.stderr)
            return 2
        args.video, args.bag, args.scene_graph = ep["video"], args.bag or ep["bag"], args.scene_graph or ep["scene_graph"]
    if not args.video:
        print("madri monitor: error: give --video FILE (or --data DIR --episode NAME)", file=sys.stderr)
        return 2
    video = Path(args.video)
    found = find_video_start(video)
    start = _video_start(args, video, found)
    onset = args.onset_s
    if onset is None and found is not None and found[1].get("anomaly_onset_s"):
        onset = float(found[1]["anomaly_onset_s"])
    enrolment = None
    if getattr(args, "enrolment", None):
        from ..live.enrol import EnrolmentError, load as load_enrolment
        try:
            enrolment = load_enrolment(args.enrolment, b)
        except (EnrolmentError, FileNotFoundError) as e:
            print(f"madri monitor: error: {e}", file=sys.stderr)
            return 2
    m = Monitor(b, stride=args.stride, video_start_s=start, enrolment=enrolment)
    if enrolment is not None and not args.quiet:
        print(f"enrolment of {enrolment.operator} ({', '.join(enrolment.recordings)}): their scores mapped onto the "
              f"calibration's ({enrolment.describe(b.model)})", flush=True)
    show = None if args.quiet else (lambda o: print(o.line() if hasattr(o, "line") else f"          EVENT  {o['message']}",
                                                     flush=True))
    try:
        res = replay(m, video, Path(args.bag) if args.bag else None, Path(args.scene_graph) if args.scene_graph else None,
                     realtime=args.realtime, on_output=show)
    except ValueError as e:
        print(f"madri monitor: error: {e}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else paths.monitor_dir(b.meta["params"]["name"], video.parent.name)
    s = write_outputs(out, res, m, f"{b.model} on {video.parent.name}/{video.name}", onset)
    for p in s["problems"]:
        print(f"note: {p}", file=sys.stderr)
    print(_summary_line(s, out))
    with paths.atomic_write(out / "summary.json") as tmp:
        tmp.write_text(json.dumps(s, indent=1))
    return 0


def _video_start(args, video: Path, found) -> float:
    """The video's first frame on the bag's clock: --video-start-s, else the manifest that lists the video, else
    the bag's first message (said on stderr), else 0."""
    from ..live.replay import bag_messages, bag_topics
    if args.video_start_s is not None:
        return args.video_start_s
    if found is not None:
        return found[0]
    if not args.bag:
        return 0.0
    first = next(bag_messages(Path(args.bag), bag_topics(Path(args.bag)), []), None)
    start = first[0] if first else 0.0
    print(f"video_start_s not given and no manifest lists {video}: taking the bag's first stamp {start:.3f} s",
          file=sys.stderr)
    return start


def _summary_line(s: dict, out: Path) -> str:
    """One recording's outcome (write_outputs' summary) as the line `monitor` ends with."""
    d = "" if s["delay_s"] is None else f", delay {s['delay_s']:.2f} s after the onset"
    first = "none" if s["first_alarm_s"] is None else f"first at {s['first_alarm_s']:.2f} s{d}"
    return (f"{s['clips']} clips, {s['alarm_events']} alarm event(s) ({first}); latency "
            f"p50 {1000 * (s['latency_p50_s'] or 0):.0f} ms, p95 {1000 * (s['latency_p95_s'] or 0):.0f} ms"
            + (f"; max lag behind real time {s['max_lag_s']:.2f} s" if s["max_lag_s"] is not None else "") + f" -> {out}")


def run_enrol(args) -> int:
    """`madri enrol`: a new operator's enrolment from a few of their normal recordings."""
    from ..live.bundle import BundleError, load as load_bundle
    from ..live.enrol import EnrolmentError, enrol, manifest_recordings, save_with_figure
    try:
        b = load_bundle(args.bundle)
        recs = manifest_recordings(Path(args.data), args.episode)
        who = args.operator or "+".join(sorted({r["participant"] for r in recs}))
        e = enrol(b, recs, who, args.stride, args.min_clips, progress=not args.quiet)
    except (BundleError, EnrolmentError, FileNotFoundError, ValueError) as e:
        print(f"madri enrol: error: {e}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else paths.enrolment_file(b.meta["params"]["name"], Path(args.bundle).resolve().name, who)
    save_with_figure(e, b, out)
    print(f"enrolled {who} for the {b.model} bundle on {len(recs)} recording(s), {e.maps[b.model]['clips']} clips: "
          f"{e.describe(b.model)}"
          + (f"; unmapped: {', '.join(f'{k} ({v})' for k, v in e.unmapped.items())}" if e.unmapped else "")
          + f" -> {out} (and {out.with_suffix('.png').name})")
    return 0


def run_eval(args) -> int:
    """`madri monitor-eval`: every recording of some participants through a bundle."""
    from ..live.bundle import BundleError, load as load_bundle
    from ..live.evaluate import evaluate
    try:
        b = load_bundle(args.bundle)
        per, summary = evaluate(b, Path(args.data), args.participants, args.stride, not args.quiet,
                                getattr(args, "enrol", 0), getattr(args, "min_clips", None))
    except (BundleError, ValueError, FileNotFoundError) as e:
        print(f"madri monitor-eval: error: {e}", file=sys.stderr)
        return 2
    suffix = f"_enrol{args.enrol}" if getattr(args, "enrol", 0) else ""
    out = Path(args.out) if args.out else paths.monitor_dir(b.meta["params"]["name"],
                                                            f"eval_{Path(args.bundle).resolve().name}{suffix}")
    out.mkdir(parents=True, exist_ok=True)
    _write_eval(out, b, per, summary, args)
    _print_eval(b.meta, per, summary, args)
    _verdict(out, b.meta, per)
    print(f"  decision latency p95 (worst recording): {1000 * summary.latency_p95_s.iloc[0]:.0f} ms -> {out}")
    return 0


def _write_eval(out: Path, b, per, summary, args) -> None:
    """monitor-eval's tables (per recording, summary, trade-off, events; with enrolment, each without it too), the
    enrolments, the provenance and the trade-off figure."""
    meta, trade = b.meta, summary.attrs["tradeoff"]
    tables = [("recordings.csv", per), ("summary.csv", summary), ("tradeoff.csv", trade),
              ("events.csv", summary.attrs["events"])]
    if "without_enrolment" in summary.attrs:
        per0, summary0, ev0 = summary.attrs["without_enrolment"]
        tables += [("recordings_without_enrolment.csv", per0), ("summary_without_enrolment.csv", summary0),
                   ("events_without_enrolment.csv", ev0)]
        from ..live.enrol import save_with_figure
        for who, e in summary.attrs["enrolments"].items():
            save_with_figure(e, b, out / "enrolments" / f"{who}.json")
    for name, df in tables:
        with paths.atomic_write(out / name) as tmp:
            df.to_csv(tmp, index=False)
    from .. import provenance
    provenance.write(out, f"madri monitor-eval --bundle {Path(args.bundle).name}", Path(args.data),
                     bundle=str(Path(args.bundle).resolve().name))
    from ..live.evaluate import tradeoff_figure
    fig = tradeoff_figure(trade, meta["detectors"][meta["model"]]["rule"], f"{meta['model']}: every candidate rule on "
                          f"{', '.join(sorted(per.participant.unique()))} (stride {meta['preprocess']['stride']})")
    with paths.atomic_write(out / "tradeoff.png") as tmp:
        fig.savefig(tmp, dpi=110)


def _print_eval(meta: dict, per, summary, args) -> None:
    """The summary as it is printed: per kind, with and without enrolment, the best candidate rule at 0.1 false
    alarms a minute (a description), and which modality and action the false alarms came from."""
    from ..live.evaluate import paired_events
    trade = summary.attrs["tradeoff"]
    enrolled = "without_enrolment" in summary.attrs
    print(f"{meta['model']} bundle, stride {args.stride or meta['preprocess']['stride']} frames, participants "
          f"{', '.join(sorted(per.participant.unique()))}"
          + (f", each enrolled on their first {args.enrol} normal recording(s) (left out below):" if enrolled else ":"))
    if enrolled:
        for who, e in summary.attrs["enrolments"].items():
            print(f"  {who}: enrolled on {', '.join(e.recordings)} ({e.maps[meta['model']]['clips']} clips): "
                  f"{e.describe(meta['model'])}")
    blocks = [("enrolled" if enrolled else "", summary)]
    if enrolled:
        blocks.append(("without enrolment, same recordings", summary.attrs["without_enrolment"][1]))
    for title, summ in blocks:
        if title:
            print(f" {title}:")
        for r in summ.itertuples():
            val = f"{r.value:.2f}/min" if r.kind == "false alarms" else f"{r.value:.2f}"
            print(f"  {r.kind:20s} {r.videos:3d} videos  {val:>9s}  {r.detail}")
    if enrolled:
        a, b0 = int(per.false_alarms.sum()), int(summary.attrs["without_enrolment"][0].false_alarms.sum())
        print(f"  false-alarm events {a} enrolled against {b0} without, on the same {per.normal_min.sum():.1f} min: "
              f"exact paired test p = {paired_events(a, b0):.3f}")
    low = trade[trade.false_alarms_per_min <= 0.1]
    best = low.sort_values(["detection_rate", "median_delay_s"], ascending=[False, True]).head(1)
    if len(best):
        top = best.iloc[0]
        print(f"  of every candidate rule on these participants, at <= 0.1 false alarms/min the most detected "
              f"{top.detection_rate:.2f} ({int(top.k)} of {int(top.n)}, p <= {top.alpha:g}): a description, not a choice")
    fa = summary.attrs["events"][summary.attrs["events"].false_alarm]
    if len(fa):
        by = fa.groupby("fired").size().sort_values(ascending=False)
        print("  false alarms by the modality that fired: " + ", ".join(f"{k} {v}" for k, v in by.items())
              + "; by action: " + ", ".join(f"{k} {v}" for k, v in fa.groupby("action").size().sort_values(
                  ascending=False).items()) + " (events.csv)")


def _verdict(out: Path, meta: dict, per) -> None:
    """The false-alarm rate against the bundle's target, printed and written (verdict.json, what `report-docs`
    shows beside the tables)."""
    import json
    from ..events import target_verdict, upper_rate
    target = float(meta["detectors"][meta["model"]]["calibration"]["target_per_min"])
    n_fa, minutes = int(per.false_alarms.sum()), float(per.normal_min.sum())
    verdict = target_verdict(n_fa, minutes, target)
    why = {"met": "the 95 % upper bound is within it",
           "consistent": f"the estimate is within it, the 95 % upper bound {upper_rate(n_fa, minutes):.2f}/min is not "
                         f"(0 events would need {upper_rate(0, 1.0) / target:.0f} min)",
           "above": "the estimate exceeds it"}[verdict]
    print(f"  target {target:g} false alarms/min: {verdict.upper() if verdict == 'met' else verdict} ({why})")
    with paths.atomic_write(out / "verdict.json") as tmp:
        tmp.write_text(json.dumps({"target_per_min": target, "false_alarm_events": n_fa, "normal_min": round(minutes, 2),
                                   "upper95_per_min": upper_rate(n_fa, minutes), "verdict": verdict,
                                   "rule": meta["detectors"][meta["model"]]["rule"]}, indent=1))


def run_compare(args) -> int:
    """`madri monitor-compare`: evaluations of the same recordings side by side."""
    from ..live.compare import compare, figure

    names = args.names or [Path(f).resolve().parent.parent.name if Path(f).name.startswith("eval_") else Path(f).name
                           for f in args.evals]
    if len(names) != len(args.evals) or len(set(names)) != len(names):
        print("madri monitor-compare: error: --names needs one distinct name per folder", file=sys.stderr)
        return 2
    try:
        table, tests = compare(dict(zip(names, map(Path, args.evals))))
    except (FileNotFoundError, ValueError) as e:
        print(f"madri monitor-compare: error: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)
    for name, df in (("participants.csv", table), ("tests.csv", tests)):
        with paths.atomic_write(out / name) as tmp:
            df.to_csv(tmp, index=False)
    with paths.atomic_write(out / "false_alarms.png") as tmp:
        figure(table).savefig(tmp, dpi=110)
    for arm, g in table.groupby("arm", sort=False):
        print(f"{arm}:")
        for r in g.itertuples():
            print(f"  {r.participant:4s} {r.false_alarms:3d} false alarms in {r.normal_min:5.1f} min = {r.per_min:.2f}/min "
                  f"(95 % bound {r.upper95_per_min:.2f}); failures detected {r.detected}/{r.failures}")
    for r in tests.itertuples():
        print(f"{r.arm} against {r.against}, the same recordings: false alarms {r.false_alarms} against "
              f"{r.reference_false_alarms}, exact conditional test p = {r.false_alarm_p:.3f}; failures detected "
              f"{r.detected} against {r.reference_detected} of {r.failures}, exact McNemar p = {r.detection_p:.3f}")
    print(f"-> {out}")
    return 0
