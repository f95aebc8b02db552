"""The notebooks' one source is the jupytext percent-format `.py` beside each `.ipynb` (reviewed, linted);
papermill executes the `.ipynb`. `python tools/sync_notebooks.py` writes every `.ipynb` from its `.py`
(outputs stripped, stable cell ids); `--from-ipynb` goes the other way, for edits made in a JupyterLab
without jupytext's pairing. tests/test_notebooks.py fails when a pair drifts."""
from __future__ import annotations

import sys
from pathlib import Path

import jupytext
import nbformat

NOTEBOOKS = Path(__file__).resolve().parent.parent / "notebooks"


def to_ipynb(py: Path) -> nbformat.NotebookNode:
    nb = jupytext.read(py)
    for i, c in enumerate(nb.cells):
        c.id = f"cell-{i:02d}"  # stable ids: regenerating changes nothing
        if c.cell_type == "code":
            c.outputs, c.execution_count = [], None
    nb.metadata["jupytext"] = {"formats": "ipynb,py:percent"}
    return nb


def main(argv: list[str]) -> int:
    for py in sorted(NOTEBOOKS.glob("[0-9][0-9]_*.py")):
        ipynb = py.with_suffix(".ipynb")
        if "--from-ipynb" in argv:
            jupytext.write(jupytext.read(ipynb), py, fmt="py:percent")
            print(f"{ipynb.name} -> {py.name}")
        else:
            nbformat.write(to_ipynb(py), ipynb)
            print(f"{py.name} -> {ipynb.name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
