"""`monitor-compare`: bundles replayed on the same recordings, compared per participant with paired exact tests
(what the coverage experiment, `make coverage`, reports)."""
import subprocess
import sys

import pandas as pd
import pytest
from scipy.stats import binomtest

from madri_core.live import compare as C


def _eval(folder, false_alarms, detected):
    """A monitor-eval folder's recordings.csv: P1 and P2, two normal and two failure recordings each."""
    rows = []
    for i, (fa, det) in enumerate(zip(false_alarms, detected)):
        who = "P1" if i < 4 else "P2"
        kind = "normal" if i % 4 < 2 else "drop_cup"
        rows.append({"episode": f"e{i}", "participant": who, "kind": kind, "normal_min": 0.5, "false_alarms": fa,
                     "detected": bool(det) and kind != "normal"})
    folder.mkdir(parents=True)
    pd.DataFrame(rows).to_csv(folder / "recordings.csv", index=False)
    return folder


def test_counts_rates_and_the_paired_tests_come_from_the_same_recordings(tmp_path):
    a = _eval(tmp_path / "a", [3, 2, 1, 0, 4, 1, 0, 1], [0, 0, 1, 0, 0, 0, 1, 1])
    b = _eval(tmp_path / "b", [0, 1, 0, 0, 1, 0, 0, 0], [0, 0, 1, 1, 0, 0, 0, 0])
    table, tests = C.compare({"narrow": a, "wide": b})
    t = table.set_index(["arm", "participant"])
    assert t.loc[("narrow", "P1"), "false_alarms"] == 6 and t.loc[("narrow", "all"), "false_alarms"] == 12
    assert t.loc[("wide", "all"), "per_min"] == pytest.approx(2 / 4.0)
    assert t.loc[("narrow", "all"), "detected"] == 3 and t.loc[("wide", "all"), "failures"] == 4
    assert t.loc[("wide", "all"), "upper95_per_min"] > t.loc[("wide", "all"), "per_min"]
    r = tests.iloc[0]
    assert (r.arm, r.against, r.false_alarms, r.reference_false_alarms) == ("wide", "narrow", 2, 12)
    assert r.false_alarm_p == pytest.approx(binomtest(2, 14, 0.5).pvalue)
    # detections: e3 only wide, e6 and e7 only narrow (failures e2, e3, e6, e7): McNemar on 1 against 2
    assert (r.detected, r.reference_detected) == (2, 3)
    assert r.detection_p == pytest.approx(binomtest(1, 3, 0.5).pvalue)


def test_folders_of_different_recordings_are_refused_naming_them(tmp_path):
    a = _eval(tmp_path / "a", [0] * 8, [0] * 8)
    b = _eval(tmp_path / "b", [0] * 8, [0] * 8)
    (b / "recordings.csv").write_text((b / "recordings.csv").read_text().replace("e7,", "e9,"))
    with pytest.raises(ValueError, match=r"replayed different recordings \(e7, e9\)"):
        C.compare({"a": a, "b": b})
    with pytest.raises(FileNotFoundError, match="not a monitor-eval folder"):
        C.compare({"a": a, "c": tmp_path / "c"})


def test_the_cli_writes_the_tables_and_the_figure_and_prints_the_tests(tmp_path):
    a = _eval(tmp_path / "r1" / "monitor" / "eval_all", [1] * 8, [1] * 8)
    b = _eval(tmp_path / "r2" / "monitor" / "eval_all", [0] * 8, [1] * 8)
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "madri_core", "monitor-compare", str(a), str(b), "--out", str(out)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "r2 against r1, the same recordings: false alarms 0 against 8" in r.stdout  # names from the run folders
    assert {f.name for f in out.iterdir()} == {"participants.csv", "tests.csv", "false_alarms.png"}
    r = subprocess.run([sys.executable, "-m", "madri_core", "monitor-compare", str(a), "--out", str(out)],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "at least two" in r.stderr
