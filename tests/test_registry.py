"""The registries. A new detector is one file and one registration line (`modalities.MODELS`): the file below,
registered, is validated as a model name, built from the parameters, fitted and scored by notebook 03's stage on
the smoke sweep's features, listed by the sweep, and its saved folder loads in a process that never imported it.
A new command is one file and its entry in `cli.COMMANDS` (a new failure kind: tests/test_simulator_failures.py)."""
import shutil
import subprocess
import sys
import textwrap

import numpy as np
import pandas as pd
import pytest

from madri_core import modalities, params, paths, sweep as sweep_runner
from madri_core.pipeline import detect

NAME = "smoke_registry"

DETECTOR_FILE = '''
"""Distance to the normal clips' mean, standardised: the smallest detector the contract allows."""
import numpy as np

from madri_core.detectors import Detector


class MeanDistance(Detector):
    name = "mean_distance"

    def _fit(self, X, X_val, groups=None):
        X = np.asarray(X, np.float64)
        self.mean_, self.scale_ = X.mean(0), X.std(0) + 1e-6

    def decision_function(self, X):
        return np.sqrt((((np.asarray(X, np.float64) - self.mean_) / self.scale_) ** 2).mean(1))

    def to_state(self):
        return {}, {"mean": self.mean_, "scale": self.scale_}, None

    @classmethod
    def from_state(cls, meta, arrays, sk):
        det = cls()
        det.mean_, det.scale_ = arrays["mean"], arrays["scale"]
        return det


def build(p, model, blocks, progress=True):
    return MeanDistance(percentile=p["threshold_percentile"], k=p["threshold_k"])
'''


@pytest.fixture
def registered(tmp_path, monkeypatch):
    (tmp_path / "mean_distance.py").write_text(textwrap.dedent(DETECTOR_FILE))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setitem(modalities.MODELS, "mean_distance",
                        modalities.Model("custom", ("vision", "scene_graph"), "mean_distance:build"))
    return tmp_path


def test_a_new_detector_is_one_file_and_one_registration_line(sweep, smoke, registered):
    assert sweep.returncode == 0
    p = params.with_overrides(params.load("smoke.yaml"), {"data_dir": str(smoke), "name": NAME,
                                                          "models": ["vision", "mean_distance"]})
    assert ("mean_distance", modalities.DETECTOR_NOTEBOOK, {"model": "mean_distance"}) in sweep_runner.jobs(p)
    shutil.copytree(paths.finetune_dir("smoke"), paths.finetune_dir(NAME), dirs_exist_ok=True)
    res = detect.run(p, "mean_distance", progress=False)
    scores = pd.read_parquet(paths.scores_file(NAME, "mean_distance"))
    assert len(scores) and np.isfinite(scores.score).all()
    full = res.metrics[(res.metrics.kind == "all") & (res.metrics.eval_set == "full")].iloc[0]
    assert 0.0 <= full.auroc <= 1.0 and res.threshold > 0
    # its saved folder loads where nothing imported its module: Detector.load imports the registered ones
    probe = (f"import sys; sys.path.insert(0, {str(registered)!r}); import numpy as np\n"
             "from madri_core import modalities\n"
             "modalities.MODELS['mean_distance'] = modalities.Model('custom', ('vision',), 'mean_distance:build')\n"
             "from madri_core.detectors import Detector\n"
             f"d = Detector.load({str(paths.detector_file(NAME, 'mean_distance'))!r})\n"
             "print(type(d).__name__, d.threshold_)")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, cwd=paths.ROOT)
    assert out.returncode == 0, out.stderr[-2000:]
    name, threshold = out.stdout.split()
    assert name == "MeanDistance" and float(threshold) == pytest.approx(res.threshold)


def test_an_unregistered_model_name_is_refused_with_the_registered_ones():
    p = params.load("smoke.yaml")
    with pytest.raises(params.ParamsError, match="unknown model 'mean_distance'.*phase_gauss"):
        params.with_overrides(p, {"models": ["vision", "mean_distance"]})


COMMAND_FILE = '''
"""`madri clip-count`: how many clips a dataset's episodes hold, from the manifest alone."""
import csv
from pathlib import Path


def add(sub):
    s = sub.add_parser("clip-count", help="episodes and frames of a dataset, from its manifest")
    s.add_argument("--data", required=True, help="dataset folder")
    s.set_defaults(func=run)


def run(args):
    rows = list(csv.DictReader(open(Path(args.data) / "manifest.csv")))
    print(f"{len(rows)} episodes")
    return 0
'''


def test_a_new_command_is_one_file_and_one_registration_line(tmp_path, monkeypatch, capsys):
    """A command group is an `add(sub)` function and its entry in `cli.COMMANDS`: it is listed by `--help`,
    parses its own arguments and runs through `cli.main` with its exit status."""
    from madri_core import cli
    (tmp_path / "clip_count.py").write_text(textwrap.dedent(COMMAND_FILE))
    monkeypatch.syspath_prepend(str(tmp_path))
    import clip_count
    monkeypatch.setattr(cli, "COMMANDS", cli.COMMANDS + (clip_count.add,))
    data = tmp_path / "data"
    data.mkdir()
    (data / "manifest.csv").write_text("episode,participant\np1_t01,P1\np1_t02,P1\n")
    assert cli.main(["clip-count", "--data", str(data)]) == 0
    assert capsys.readouterr().out == "2 episodes\n"
    with pytest.raises(SystemExit):
        cli.main(["--help"])
    assert "clip-count" in capsys.readouterr().out
    with pytest.raises(SystemExit) as e:
        cli.main(["clip-count"])  # its own required argument
    assert e.value.code == 2 and "--data" in capsys.readouterr().err
