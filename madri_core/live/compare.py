"""Two or more bundles replayed on the same recordings (`monitor-eval` folders), compared with paired tests.

Per arm and participant: minutes of normal video, false-alarm events and their rate with its 95 % upper
bound, failures detected. Each arm after the first is tested against the first on exactly the same
recordings: false alarms by the exact conditional test (given the total, one arm's count is binomial(total,
1/2) under equal rates: `evaluate.paired_events`), detections by the exact McNemar test (the failures one arm
detects and the other misses)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

COLUMNS = ["episode", "participant", "kind", "normal_min", "false_alarms", "detected"]


def read_eval(folder: Path) -> pd.DataFrame:
    """`recordings.csv` of a `monitor-eval` folder, checked."""
    path = Path(folder) / "recordings.csv"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not a monitor-eval folder (run `python -m madri_core monitor-eval` first)")
    df = pd.read_csv(path, dtype={"participant": str, "episode": str})
    missing = [c for c in COLUMNS if c not in df.columns]
    if missing:
        raise ValueError(f"{path}: lacks the column(s) {', '.join(missing)}")
    df["kind"] = df.kind.fillna("normal")
    df["detected"] = df.detected.astype(str).str.strip().str.lower().isin(["true", "1", "1.0"])
    return df


def mcnemar(a: np.ndarray, b: np.ndarray) -> float:
    """Exact two-sided McNemar test of two paired detection outcomes."""
    from scipy.stats import binomtest
    only_a, only_b = int(np.sum(a & ~b)), int(np.sum(~a & b))
    n = only_a + only_b
    return float(binomtest(only_b, n, 0.5).pvalue) if n else 1.0


def compare(folders: dict[str, Path]) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(per arm and participant, tests of each arm against the first). `folders`: arm name -> monitor-eval folder,
    the reference first. Refuses folders that did not replay the same recordings."""
    from ..events import upper_rate
    from .evaluate import paired_events
    if len(folders) < 2:
        raise ValueError("comparing needs at least two monitor-eval folders")
    evals = {name: read_eval(f) for name, f in folders.items()}
    ref_name, ref = next(iter(evals.items()))
    for name, df in evals.items():
        if sorted(df.episode) != sorted(ref.episode):
            only = sorted(set(df.episode) ^ set(ref.episode))
            raise ValueError(f"{folders[name]} and {folders[ref_name]} replayed different recordings "
                             f"({', '.join(only[:5])}{' ...' if len(only) > 5 else ''}): a paired comparison needs the same")
    rows = []
    for name, df in evals.items():
        for who, g in [*df.groupby("participant", sort=True), ("all", df)]:
            fa, minutes = int(g.false_alarms.sum()), float(g.normal_min.sum())
            f = g[g.kind != "normal"]
            rows.append({"arm": name, "participant": who, "normal_min": minutes, "false_alarms": fa,
                         "per_min": fa / minutes if minutes else np.nan, "upper95_per_min": upper_rate(fa, minutes),
                         "failures": len(f), "detected": int(f.detected.sum())})
    table = pd.DataFrame(rows)
    tests = []
    r = ref.set_index("episode")
    for name, df in list(evals.items())[1:]:
        d = df.set_index("episode").loc[r.index]
        fail = (r.kind != "normal").to_numpy()
        a, b = int(d.false_alarms.sum()), int(r.false_alarms.sum())
        da, db = d.detected.to_numpy()[fail], r.detected.to_numpy()[fail]
        tests.append({"arm": name, "against": ref_name, "false_alarms": a, "reference_false_alarms": b,
                      "false_alarm_p": paired_events(a, b), "detected": int(da.sum()), "reference_detected": int(db.sum()),
                      "failures": int(fail.sum()), "detection_p": mcnemar(db, da)})
    return table, pd.DataFrame(tests)


def figure(table: pd.DataFrame, target: float = 0.1):
    """False alarms per minute per participant and arm (bars; the 95 % upper bound as a whisker), the target."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    arms = list(dict.fromkeys(table.arm))
    who = list(dict.fromkeys(table.participant))
    fig, ax = plt.subplots(figsize=(max(6.5, 1.2 + 0.6 * len(who) * len(arms)), 3.8))
    w = 0.8 / len(arms)
    for i, arm in enumerate(arms):
        t = table[table.arm == arm].set_index("participant").loc[who]
        x = np.arange(len(who)) + (i - (len(arms) - 1) / 2) * w
        ax.bar(x, t.per_min, w, label=arm)
        ax.errorbar(x, t.per_min, yerr=[np.zeros(len(t)), t.upper95_per_min - t.per_min], fmt="none", ecolor="k",
                    lw=0.8, capsize=2)
        for xi, h, n, det, nf in zip(x, t.per_min, t.false_alarms, t.detected, t.failures):
            ax.annotate(f"{n}\n{det}/{nf}", (xi, h), xytext=(0, 2), textcoords="offset points", ha="center",
                        va="bottom", fontsize=7)
    ax.axhline(target, color="k", ls=":", lw=1, label=f"target {target:g}/min")
    ax.set_xticks(np.arange(len(who)), who)
    ax.set_ylabel("false alarms per minute of normal video")
    ax.set_title("above the bars: false-alarm events, failures detected; whiskers: 95 % upper bounds", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig
