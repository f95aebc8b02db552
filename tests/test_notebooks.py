"""The notebooks have one source: the jupytext .py beside each .ipynb. A pair that drifted, an .ipynb
committed with outputs, or a notebook that breaks the report conventions fails here."""
import ast
import sys
from pathlib import Path

import jupytext
import nbformat
import pytest

from madri_core import paths

sys.path.insert(0, str(paths.ROOT / "tools"))
from sync_notebooks import to_ipynb  # noqa: E402

PAIRS = sorted(paths.NOTEBOOKS.glob("[0-9][0-9]_*.py"))


def cells(nb):
    return [(c.cell_type, c.source, tuple(c.metadata.get("tags", []))) for c in nb.cells]


def test_every_notebook_has_its_pair():
    ipynbs = sorted(paths.NOTEBOOKS.glob("*.ipynb"))
    assert len(PAIRS) == 7 and [p.with_suffix(".ipynb") for p in PAIRS] == ipynbs


def drifted(py: Path, ipynb: Path) -> bool:
    committed = nbformat.read(ipynb, as_version=4)
    return cells(committed) != cells(jupytext.read(py)) or committed != to_ipynb(py)


@pytest.mark.parametrize("py", PAIRS, ids=lambda p: p.stem)
def test_the_ipynb_is_its_py(py):
    assert not drifted(py, py.with_suffix(".ipynb")), f"{py.name} and its .ipynb drifted: run tools/sync_notebooks.py"


@pytest.mark.parametrize("py", PAIRS, ids=lambda p: p.stem)
def test_committed_without_outputs_and_written_as_a_report(py):
    nb = nbformat.read(py.with_suffix(".ipynb"), as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert all(not c.outputs and c.execution_count is None for c in code), f"{py.name}: commit notebooks without outputs"
    assert nb.cells[0].cell_type == "markdown" and nb.cells[0].source.startswith("# ")
    params = [c for c in code if "parameters" in c.metadata.get("tags", [])]
    assert len(params) == 1 and "record_to" in params[0].source
    tree = ast.parse(py.read_text())
    assert not [n for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.ClassDef))], "helpers belong in madri_core"
    src = py.read_text()
    assert "__enter__" not in src and "end_run" not in src and "eval(" not in src
    assert "notebook.record(" in code[-1].source  # the last cell records through the JSON mechanism


def test_drift_is_caught(tmp_path):
    """An edit made on one side only (here: the .ipynb, in JupyterLab without pairing) is seen."""
    py = PAIRS[1]
    nb = to_ipynb(py)
    nb.cells[3].source += "\nprint('edited in JupyterLab only')"
    nbformat.write(nb, tmp_path / "edited.ipynb")
    assert drifted(py, tmp_path / "edited.ipynb")
