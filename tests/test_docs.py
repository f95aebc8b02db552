"""The product's text: a short README, no development diary in the product, no path outside the repository,
every make target the README names, and results that are generated from `results/` under their stamp."""
import io
import json
import os
import re
import shutil
from pathlib import Path

import pandas as pd
import pytest

from madri_core import __version__, docs_report, provenance

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
# what the product is made of: every text file of these, docs/archive/ aside (it keeps superseded pages as written)
PRODUCT = ["README.md", "CHANGELOG.md", "Makefile", "pyproject.toml", "docs", "params", "madri_core", "notebooks",
           "bench", "tools", ".ci"]
PROCESS_WORDS = re.compile(r"\b(session|issue|stop)s? \d+", re.I)
TEXT_SUFFIXES = {".md", ".py", ".yaml", ".yml", ".toml", ".ipynb", ".txt", ".cff", ""}


def product_files():
    for entry in PRODUCT:
        path = ROOT / entry
        files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
        for f in files:
            rel = f.relative_to(ROOT)
            if rel.parts[:2] == ("docs", "archive") or "__pycache__" in rel.parts or f.suffix not in TEXT_SUFFIXES:
                continue
            yield rel, f.read_text(errors="replace")


def test_the_readme_is_under_15_kb():
    assert README.stat().st_size <= 15_000, f"README.md is {README.stat().st_size} bytes: move detail to docs/"


def test_the_product_speaks_of_the_product_not_of_its_development():
    found = [f"{rel}:{text[:m.start()].count(chr(10)) + 1}: {m.group(0)!r}"
             for rel, text in product_files() for m in PROCESS_WORDS.finditer(text)]
    assert not found, "development-diary words in the product (they belong in the issue notes):\n" + "\n".join(found)


def test_no_path_outside_the_repository():
    found = [str(rel) for rel, text in product_files() if "../shared" in text or "shared/reference" in text]
    assert not found, f"paths outside the repository (a user's clone has none): {found}"


def test_the_word_checks_find_what_they_look_for():
    """The two checks above would see a diary line and an outside path (they are not vacuous)."""
    assert PROCESS_WORDS.search("measured in Session 22") and PROCESS_WORDS.search("for issue 14's budget")
    assert not PROCESS_WORDS.search("a test session's smoke dataset, once a session")
    assert any(rel == Path("README.md") for rel, _ in product_files())
    assert any(rel.parts[0] == "madri_core" for rel, _ in product_files())
    assert not any(rel.parts[:2] == ("docs", "archive") for rel, _ in product_files())


def makefile_targets() -> set[str]:
    return {m.group(1) for m in re.finditer(r"^([\w.-]+):", (ROOT / "Makefile").read_text(), re.M)}


def test_every_make_target_the_readme_names_exists():
    named = set(re.findall(r"`make ([\w-]+)", README.read_text())) | \
        set(re.findall(r"^make ([\w-]+)", README.read_text(), re.M))
    assert {"ablation", "test", "docs"} <= named
    missing = sorted(named - makefile_targets())
    assert not missing, f"the README names make targets the Makefile lacks: {missing}"


def test_the_shown_results_are_of_the_simulator_make_ablation_generates_today_or_say_they_are_not():
    """docs/results.md's single split and every stamp the README shows are of this checkout's simulator version,
    or say, right under the stamp, that they are of an older one."""
    page = (ROOT / "docs" / "results.md").read_text()
    section = page.split("## The single split", 1)[1].split("\n## ", 1)[0]
    assert re.search(r"`simulator ([\w.]+) · commit ", section), \
        "docs/results.md: the single split carries no stamp (run make ablation, then make docs)"
    for where, text in (("docs/results.md's single split", section), ("README.md", README.read_text())):
        stamps = list(docs_report.STAMP_BLOCK.finditer(text))
        assert stamps, f"{where}: no stamp"
        for m in stamps:
            if m["sim"] != __version__:
                after = text[m.end():m.end() + 200].lstrip("\n")
                assert after.startswith(f"> **From simulator {m['sim']}, not this checkout's {__version__}:**"), \
                    f"{where} shows simulator {m['sim']}'s results unmarked; make ablation generates {__version__}"
    assert docs_report.GENERATED in page


# --- the renderer, on the smoke sweep's real outputs ----------------------------------------------------------
def _results_from_sweep(tmp_path: Path) -> Path:
    from madri_core import paths
    root = tmp_path / "results"
    shutil.copytree(paths.run_dir("smoke"), root / "default", ignore=shutil.ignore_patterns(".*", "*.ipynb"))
    return root


def _readme(tmp_path: Path) -> Path:
    readme = tmp_path / "README.md"
    readme.write_text(f"# title\n\nbefore\n\n{docs_report.RESULTS_BEGIN}\nold table\n{docs_report.RESULTS_END}\n\nafter\n")
    return readme


def _eval_folder(folder: Path, fa_events: int, minutes: float, detected: int, failures: int = 2,
                 data_root: Path | None = None) -> None:
    """A monitor-eval folder as `monitor-eval` writes it (summary.csv, recordings.csv, verdict.json), of the
    dataset at `data_root` when given."""
    from madri_core.events import target_verdict, upper_rate
    folder.mkdir(parents=True)
    rate = fa_events / minutes
    pd.DataFrame([{"kind": "false alarms", "videos": 3 + failures, "value": rate,
                   "detail": f"{fa_events} events in {minutes:.1f} min of normal video"},
                  {"kind": "collision", "videos": failures, "value": detected / failures, "median_delay_s": 0.8,
                   "detail": f"detected {detected}/{failures}, median delay 0.80 s; chance at this false-alarm rate 0.01"},
                  {"kind": "all failures", "videos": failures, "value": detected / failures, "median_delay_s": 0.8,
                   "detail": f"detected {detected}/{failures}, median delay 0.80 s; chance 0.01"}]).to_csv(
        folder / "summary.csv", index=False)
    pd.DataFrame({"episode": ["a", "b", "c", "d", "e"], "participant": ["P4", "P5", "P6", "P4", "P5"],
                  "false_alarms": [fa_events, 0, 0, 0, 0]}).to_csv(folder / "recordings.csv", index=False)
    (folder / "verdict.json").write_text(json.dumps({
        "target_per_min": 0.1, "false_alarm_events": fa_events, "normal_min": minutes,
        "upper95_per_min": upper_rate(fa_events, minutes), "verdict": target_verdict(fa_events, minutes, 0.1),
        "rule": {"k": 2, "n": 2, "alpha": 0.005}}))
    provenance.write(folder, "madri monitor-eval --bundle all", data_root)


def test_report_docs_renders_the_smoke_sweep_under_its_stamp(sweep, tmp_path):
    root = _results_from_sweep(tmp_path)
    stamp = provenance.read(root / "default")
    assert stamp["simulator"] == __version__ and stamp["commit"] == provenance.commit()
    assert stamp["command"].startswith("madri ablate") and stamp["machine"]
    readme = _readme(tmp_path)
    docs_report.write(root, tmp_path / "docs", readme)
    page = (tmp_path / "docs" / "results.md").read_text()
    line = f"`simulator {__version__} · commit {stamp['commit']} · {stamp['date']} · {stamp['machine']}"
    assert line in page
    metrics = pd.read_csv(root / "default" / "metrics.csv")
    detection = page.split("**Detection**", 1)[1].split("**Per failure kind**", 1)[0]
    for model in metrics.model.unique():  # every model of the sweep, with its matched AUROC as metrics.csv has it
        row = metrics[(metrics.model == model) & (metrics.kind == "all") & (metrics.eval_set == "full")].iloc[0]
        shown = re.search(rf"\| \*?{re.escape(model)}\*? \| ([\d.–]+) \|", detection)
        assert shown and shown.group(1) == docs_report._f(row.auroc_matched), model
    assert "`make confirm` makes them" in page and "`make study` makes them" in page  # not run: says which command
    text = readme.read_text()
    assert text.startswith("# title\n\nbefore") and text.endswith("after\n") and "old table" not in text
    assert line in text and "| vision |" in text
    bench = (tmp_path / "docs" / "benchmarks.md").read_text()
    assert "`make bench` makes them" in bench
    again = page
    docs_report.write(root, tmp_path / "docs", readme)
    assert (tmp_path / "docs" / "results.md").read_text() == again  # the same results give the same page


def test_notes_are_kept_and_flagged_once_their_tables_come_from_other_results(sweep, tmp_path):
    root = _results_from_sweep(tmp_path)
    docs = tmp_path / "docs"
    docs_report.write(root, docs, _readme(tmp_path))
    page = (docs / "results.md").read_text()
    stamp = provenance.read(root / "default")
    mine = f"*Written for simulator {__version__} · commit {stamp['commit']}.*\nvision leads here.\n"
    page = re.sub(r"(<!-- note:single-split -->\n).*?(<!-- /note -->)", lambda m: m.group(1) + mine + m.group(2),
                  page, flags=re.S)
    (docs / "results.md").write_text(page)
    docs_report.write(root, docs, tmp_path / "README.md")
    page = (docs / "results.md").read_text()
    assert "vision leads here." in page and docs_report.STALE not in page
    (root / "default" / "provenance.json").write_text(json.dumps({**stamp, "commit": "0123456789ab"}))
    for _ in range(2):  # flagged, and once only however often it is regenerated
        docs_report.write(root, docs, tmp_path / "README.md")
    page = (docs / "results.md").read_text()
    assert "vision leads here." in page and page.count(docs_report.STALE) == 1
    assert f"commit {stamp['commit']}, against the tables' simulator {__version__} · commit 0123456789ab" in page
    # a partial re-run (`ablate --only`) at another commit changes the tables: the note written before is flagged
    (root / "default" / "provenance.json").write_text(json.dumps({**stamp, "updates": [{"commit": "fedcba987654"}]}))
    docs_report.write(root, docs, tmp_path / "README.md")
    page = (docs / "results.md").read_text()
    assert page.count(docs_report.STALE) == 1 and "against the tables' simulator" in page and "commit fedcba987654" in page


def test_results_of_another_simulator_version_are_marked_as_such(sweep, tmp_path):
    root = _results_from_sweep(tmp_path)
    stamp = provenance.read(root / "default")
    (root / "default" / "provenance.json").write_text(json.dumps({**stamp, "simulator": "0.3.1"}))
    docs_report.write(root, tmp_path / "docs", _readme(tmp_path))
    for text in ((tmp_path / "docs" / "results.md").read_text(), (tmp_path / "README.md").read_text()):
        assert f"From simulator 0.3.1, not this checkout's {__version__}" in text


def test_tables_kept_from_another_machine_are_marked_with_their_older_simulator_too():
    """A section whose results are not here keeps its earlier text: when that was made by another simulator
    version, it says so like a fresh one; a mark under a stamp of this version goes; regenerating adds nothing."""
    old_stamp = "`simulator 0.3.1 · commit aaa · d0 · m · madri monitor-eval --bundle all`\n`then: x · commit b · d1`"
    here = f"`simulator {__version__} · commit ccc · d2 · m · madri ablate`"
    stale = f"> **From simulator 0.3.1, not this checkout's {__version__}:** old words"
    old = docs_report.render_page("R", "intro", [docs_report.Section("a", "Kept", {}, ""),
                                                 docs_report.Section("b", "Here", {}, "")])
    old = old.replace("## Kept\n", f"## Kept\n\n{old_stamp}\n\n| t |\n|---|\n| 1 |\n", 1)
    old = old.replace("## Here\n", f"## Here\n\n{here}\n\n{stale}\n\n| u |\n|---|\n| 2 |\n", 1)
    page = docs_report.render_page("R", "intro", [docs_report.Section("a", "Kept", {}, ""),
                                                  docs_report.Section("b", "Here", {}, "")], old)
    kept, fresh = page.split("## Here", 1)
    assert f"`then: x · commit b · d1`\n\n> **From simulator 0.3.1, not this checkout's {__version__}:**" in kept
    assert "From simulator" not in fresh and "| 2 |" in fresh
    assert docs_report.render_page("R", "intro", [docs_report.Section("a", "Kept", {}, ""),
                                                  docs_report.Section("b", "Here", {}, "")], page) == page
    real = "`simulator (recordings, not simulated) · commit d · d3 · m · bench`"
    assert docs_report.mark_older(real) == real


def test_the_confirmation_and_benchmark_tables_come_from_their_files(tmp_path):
    from madri_core import paths
    root = tmp_path / "results"
    base = root / "default" / "monitor"
    _eval_folder(base / "holdout_all", 0, 40.0, 2)
    _eval_folder(base / "holdout_all_pooled", 48, 40.0, 1)
    (base / "holdout_compare").mkdir()
    pd.DataFrame([{"arm": "chosen", "against": "pooled", "false_alarms": 0, "reference_false_alarms": 48,
                   "false_alarm_p": 1e-6, "detected": 2, "reference_detected": 1, "failures": 2,
                   "detection_p": 1.0}]).to_csv(base / "holdout_compare" / "tests.csv", index=False)
    bench = root / "bench" / "monitor.csv"
    bench.parent.mkdir(parents=True)
    pd.DataFrame([{"stride": 8, "latency_p95_ms": 57.25}]).to_csv(bench, index=False)
    provenance.write_sidecar(bench, "python bench/bench_monitor.py")
    docs_report.write(root, tmp_path / "docs", _readme(tmp_path))
    page = (tmp_path / "docs" / "results.md").read_text()
    conf = page.split("## The confirmation set", 1)[1].split("\n## ", 1)[0]
    assert "0.00 (0 events in 40.0 min; 95 % bound 0.07)" in conf and "**met**" in conf
    assert "1.20 (48 events in 40.0 min" in conf and "**above**" in conf
    assert "false alarms 0 against 48" in conf and "P4 0 / P5 0 / P6 0" in conf
    assert "`make ablation` makes them" in page  # no single split in these results
    text = (tmp_path / "docs" / "benchmarks.md").read_text()
    assert "| 8 | 57.25 |" in text and "python bench/bench_monitor.py" in text
    assert paths.results_dir() != root  # nothing of the project's own results was touched


def test_the_detectors_confirmation_leads_the_readme_with_each_target_met_or_not(tmp_path):
    """A `confirm_<model>` monitor-eval folder: its targets table (bound, detected share, median delay, every
    kind) says met / not met from the numbers, and the README's results block starts with it."""
    root = tmp_path / "results"
    _eval_folder(root / "default" / "monitor" / "confirm_phase_gauss", 1, 40.0, 9, failures=10)
    docs_report.write(root, tmp_path / "docs", _readme(tmp_path))
    page = (tmp_path / "docs" / "results.md").read_text()
    sec = page.split("## The detectors' confirmation set", 1)[1].split("\n## ", 1)[0]
    rows = {line.split("|")[1].strip(): line for line in sec.splitlines() if line.startswith("| ")}
    fa = rows["false alarms: 95 % bound per minute ≤ 0.1"]
    assert "0.12" in fa and "not met" in fa and "**met**" not in fa  # 1 event in 40 min: the bound is 0.119
    assert "90 %" in rows["failures detected ≥ 85 %"] and "**met**" in rows["failures detected ≥ 85 %"]
    assert "**met**" in rows["median delay onset → alarm ≤ 1.0 s"]
    block = (tmp_path / "README.md").read_text().split("<!-- results:begin -->", 1)[1]
    assert block.lstrip().startswith("**The detectors' targets, the confirmation set** (`phase_gauss`")
    # a later confirmation of another model: the README shows it alone, docs/results.md both, the newest first
    later = root / "default" / "monitor" / "confirm_phase_ext_seed8"
    data = tmp_path / "data"
    data.mkdir()
    (data / "dataset.json").write_text(json.dumps({"generator": "0.4.0", "profile": "confirm_long", "seed": 8}))
    _eval_folder(later, 0, 43.0, 5, failures=10, data_root=data)
    t = (root / "default" / "monitor" / "confirm_phase_gauss" / "summary.csv").stat().st_mtime
    os.utime(later / "summary.csv", (t + 60, t + 60))
    docs_report.write(root, tmp_path / "docs", tmp_path / "README.md")
    block = (tmp_path / "README.md").read_text().split("<!-- results:begin -->", 1)[1]
    assert block.lstrip().startswith("**The detectors' targets, the confirmation set** (`phase_ext_seed8`, the "
                                     "`confirm_long` profile, seed 8: 13 new recordings, 10 failures;")
    assert "(`phase_gauss`" not in block
    sec = (tmp_path / "docs" / "results.md").read_text().split("## The detectors' confirmation set", 1)[1]
    assert 0 < sec.index("**`phase_ext_seed8`** (the `confirm_long` profile, seed 8") < sec.index("**`phase_gauss`**")
    assert "**`phase_gauss`** (13 new recordings, 10 failures;" in sec  # a set that names no profile


def test_results_made_on_another_machine_are_kept_marked_and_a_new_set_joins_the_earlier_ones(tmp_path):
    """Results are made on several machines: regenerated where only a later confirmation exists, docs/results.md
    lists it first, keeps each earlier set's stamped table below it and every other section's stamped text,
    each marked as kept; the README leads with the new set and keeps the stamped parts it cannot regenerate;
    a section never measured anywhere still says which command makes it."""
    root = tmp_path / "results"
    base = root / "default" / "monitor"
    _eval_folder(base / "confirm_phase_gauss", 1, 40.0, 9, failures=10)
    _eval_folder(base / "holdout_all", 0, 40.0, 2)
    _eval_folder(base / "holdout_all_pooled", 48, 40.0, 1)
    docs_report.write(root, tmp_path / "docs", _readme(tmp_path))
    first = (tmp_path / "docs" / "results.md").read_text()
    assert docs_report.KEPT not in first
    elsewhere = tmp_path / "elsewhere"  # another machine: only the new confirmation
    _eval_folder(elsewhere / "default" / "monitor" / "confirm_phase_mass_seed9", 0, 80.0, 38, failures=42)
    docs_report.write(elsewhere, tmp_path / "docs", tmp_path / "README.md")
    page = (tmp_path / "docs" / "results.md").read_text()
    sec = page.split("## The detectors' confirmation set", 1)[1].split("\n## ", 1)[0]
    new, old = sec.index("**`phase_mass_seed9`**"), sec.index("**`phase_gauss`**")
    assert new < old and sec.count(docs_report.KEPT) == 1 and sec.index(docs_report.KEPT) > old
    assert "detected 9/10" in sec[old:] and "detected 38/42" in sec[new:old]
    conf = page.split("## The confirmation set (`make confirm`)", 1)[1].split("\n## ", 1)[0]
    assert docs_report.KEPT in conf and "0.00 (0 events in 40.0 min; 95 % bound 0.07)" in conf
    assert "`make ablation` makes them" in page  # measured nowhere: still missing
    block = (tmp_path / "README.md").read_text().split("<!-- results:begin -->", 1)[1]
    assert block.lstrip().startswith("**The detectors' targets, the confirmation set** (`phase_mass_seed9`")
    live = block.split("**Live monitoring", 1)[1]
    assert docs_report.KEPT in live and "0.00 (0 events in 40.0 min" in live
    # regenerated again there: the same page, each kept text marked once
    docs_report.write(elsewhere, tmp_path / "docs", tmp_path / "README.md")
    assert (tmp_path / "docs" / "results.md").read_text() == page
    assert (tmp_path / "README.md").read_text().split("<!-- results:begin -->", 1)[1] == block


def test_a_readme_without_the_results_markers_is_refused(tmp_path):
    (tmp_path / "README.md").write_text("# no markers\n")
    with pytest.raises(ValueError, match="results:begin"):
        docs_report.write(tmp_path / "results", tmp_path / "docs", tmp_path / "README.md")


def test_a_sweep_updated_with_only_keeps_the_rest_and_its_stamp_names_the_update(sweep, smoke, tmp_path):
    """`madri ablate --only compare` on a finished sweep re-runs just the comparison: the metrics come out the
    same, the other stages keep their times, and provenance.json (so the stamp) records the update beside the
    run. In a process of its own, on a copy of the sweep's outputs, with a tracking store of its own."""
    import os
    import subprocess
    import sys
    from madri_core import paths
    results = tmp_path / "results"
    shutil.copytree(paths.run_dir("smoke"), results / "smoke", ignore=shutil.ignore_patterns(".*"))
    before = {n: (results / "smoke" / n).read_bytes() for n in ("metrics.csv", "timings.csv")}
    env = {k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"}
    env["MADRI_RESULTS"] = str(results)
    cmd = [sys.executable, "-m", "madri_core", "ablate", "--params", "smoke.yaml", "--data", str(smoke), "--only"]
    bad = subprocess.run(cmd + ["nonsense"], capture_output=True, text=True, env=env)
    assert bad.returncode == 2 and "not a stage" in bad.stderr and "compare" in bad.stderr
    r = subprocess.run(cmd + ["compare"], capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert (results / "smoke" / "metrics.csv").read_bytes() == before["metrics.csv"]
    old = pd.read_csv(io.BytesIO(before["timings.csv"]))
    new = pd.read_csv(results / "smoke" / "timings.csv")
    assert list(new.stage) == list(old.stage)  # every stage still there, in order
    keep = new.stage != "compare"
    assert new[keep].seconds.tolist() == old[keep].seconds.tolist()
    rec = provenance.read(results / "smoke")
    assert rec["command"] == "madri ablate --params smoke.yaml" and len(rec["updates"]) == 1
    assert rec["updates"][0]["command"] == "madri ablate --params smoke.yaml --only compare"
    line = docs_report.stamp_line(rec)
    assert "`then: madri ablate --params smoke.yaml --only compare · commit " in line


def test_the_readme_stamp_counts_the_re_runs_and_names_the_last_while_results_md_lists_each():
    rec = {"simulator": "0.4.0", "commit": "aaa", "date": "d0", "machine": "m", "command": "madri ablate",
           "updates": [{"command": f"madri ablate --only s{i}", "commit": f"c{i}", "date": f"d{i}"} for i in range(3)]}
    full, short = docs_report.stamp_line(rec), docs_report.stamp_line(rec, last_update_only=True)
    assert all(f"--only s{i} · commit c{i}" in full for i in range(3)) and "re-runs" not in full
    assert "then 3 re-runs of some stages" in short and "--only s2 · commit c2" in short
    assert "--only s0" not in short and "--only s1" not in short
    one = {**rec, "updates": rec["updates"][:1]}
    assert docs_report.stamp_line(one, last_update_only=True) == docs_report.stamp_line(one)


def test_make_confirm_detectors_calibrates_as_asked_and_refuses_another_word():
    """`make confirm-detectors`: the calibration dataset of people the detectors never saw (generated with its
    profile when absent), scored by the deployed detector by default, with cross-calibration as well for
    CONFIRM_CALIBRATION=cross, each bundle named by both; any other value refused before any work."""
    import subprocess
    import sys
    make = ["make", "-s", "-o", f"{sys.prefix}/.installed", f"VENV={sys.prefix}", "confirm-detectors"]
    plan = {c: subprocess.run(make + ["-n"] + ([f"CONFIRM_CALIBRATION={c}"] if c else []), cwd=ROOT,
                              capture_output=True, text=True) for c in ("", "cross")}
    export = {c: next(line for line in r.stdout.splitlines() if " export " in line) for c, r in plan.items()}
    assert "--calibration-data data/sim_calibration_unseen_seed0" in export[""] and "--cross-calibration" not in export[""]
    assert export[""].endswith("phase_mass_fa0.02_direct_calibration_unseen")
    assert "--profile calibration_unseen --seed 0 --out data/sim_calibration_unseen_seed0" in plan[""].stdout
    assert "--cross-calibration" in export["cross"] and export["cross"].endswith("phase_mass_fa0.02_cross_calibration_unseen")
    assert "--profile confirm_long --seed 9" in plan[""].stdout and "confirm_phase_mass_seed9" in plan[""].stdout
    bad = subprocess.run(make + ["CONFIRM_CALIBRATION=pooled"], cwd=ROOT, capture_output=True, text=True)
    assert bad.returncode != 0 and "CONFIRM_CALIBRATION is direct or cross, not pooled" in bad.stdout + bad.stderr


def test_every_test_file_has_its_row_in_the_testing_guide():
    """docs/testing.md's table names every tests/test_*.py, so a newcomer finds what each one holds the code to."""
    guide = (ROOT / "docs" / "testing.md").read_text()
    missing = [f.name for f in sorted((ROOT / "tests").glob("test_*.py")) if f"| `{f.name}` |" not in guide]
    assert not missing, f"docs/testing.md has no row for {missing}"
