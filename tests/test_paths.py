"""atomic_write: a result appears whole under its name or not at all; a test session cleans up its results folder."""
import pytest

from madri_core import paths


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    out = tmp_path / "metrics.csv"
    out.write_text("old")
    with pytest.raises(RuntimeError):
        with paths.atomic_write(out) as tmp:
            assert tmp.suffix == ".csv" and tmp.parent == out.parent and tmp != out
            tmp.write_text("half")
            raise RuntimeError("killed half-way")
    assert out.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["metrics.csv"]
    with paths.atomic_write(out) as tmp:
        tmp.write_text("new")
        assert out.read_text() == "old"  # nothing changes under the name until the write is complete
    assert out.read_text() == "new" and sorted(p.name for p in tmp_path.iterdir()) == ["metrics.csv"]


def test_a_folder_is_replaced_whole(tmp_path):
    out = tmp_path / "cache" / "key"
    for content in ("first", "second"):
        with paths.atomic_write(out) as tmp:
            tmp.mkdir()
            (tmp / "done").write_text(content)
        assert (out / "done").read_text() == content
    assert sorted(p.name for p in out.parent.iterdir()) == ["key"]


def test_every_artefact_lives_under_the_run_folder(monkeypatch, tmp_path):
    monkeypatch.setenv("MADRI_RESULTS", str(tmp_path))
    run = paths.run_dir("r")
    for p in (paths.metrics_csv("r"), paths.checkpoint("r"), paths.checkpoint("r", "last"), paths.grammar_file("r"),
              paths.detector_file("r", "all"), paths.scores_file("r", "all"), paths.recorded("r", "01_x.ipynb")):
        assert run in p.parents
    assert paths.recorded("r", "03_train_autoencoder_vision+sensor.ipynb").name == "03_train_autoencoder_vision+sensor.json"
    with pytest.raises(ValueError, match="'best' or 'last'"):
        paths.checkpoint("r", "newest")


def test_a_test_session_removes_the_results_folder_it_made(tmp_path):
    """Each `make test` used to leave its ~190 MB results folder in the temp directory; one it was given stays."""
    import os
    import subprocess
    import sys
    (tmp_path / "test_one.py").write_text("import os\n\ndef test_writes():\n"
                                          "    open(os.path.join(os.environ['MADRI_RESULTS'], 'x'), 'w').write('x')\n")
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("MADRI_RESULTS", "PYTEST_XDIST_WORKER")}
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "tests.conftest", str(tmp_path / "test_one.py")]
    r = subprocess.run(cmd, env={**env, "TMPDIR": str(tmp)}, cwd=paths.ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout[-2000:]
    assert not list(tmp.glob("madri-test-results-*"))
    given = tmp_path / "given"
    given.mkdir()
    r = subprocess.run(cmd, env={**env, "MADRI_RESULTS": str(given)}, cwd=paths.ROOT, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0 and (given / "x").exists()


def test_the_test_files_are_handed_out_the_sweeps_runner_first_and_its_readers_last(monkeypatch):
    """Under xdist a file that reads the smoke sweep waits for it: those files go last, after every file that
    needs nothing from it, each file's tests in their order, and every file its own xdist group."""
    from pathlib import Path
    from types import SimpleNamespace

    from tests import conftest

    class Item(SimpleNamespace):
        def add_marker(self, mark):
            self.group = mark.kwargs.get("name", mark.args[0] if mark.args else None)

    def item(stem, name, *fixtures):
        return Item(path=Path(f"tests/{stem}.py"), name=name, fixturenames=list(fixtures))

    monkeypatch.setattr(conftest, "SWEEP_SCHEDULED", conftest.SWEEP_SCHEDULED)  # this session's, restored after
    items = [item("test_a", "1", "sweep"), item("test_ablation", "1", "sweep"), item("test_b", "1", "smoke"),
             item("test_a", "2"), item("test_c", "1"), item("test_ablation", "2")]
    conftest.pytest_collection_modifyitems(None, items)
    assert [(i.path.stem, i.name) for i in items] == [("test_ablation", "1"), ("test_ablation", "2"), ("test_b", "1"),
                                                      ("test_c", "1"), ("test_a", "1"), ("test_a", "2")]
    assert [i.group for i in items] == [i.path.stem for i in items]
    assert conftest.SWEEP_SCHEDULED
