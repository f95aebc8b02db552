"""Execute the project's notebooks through papermill into results/<name>/."""
from __future__ import annotations

from pathlib import Path

from . import paths

KERNEL = "madri"  # registered by `make` (python -m ipykernel install --sys-prefix --name madri)


def run_notebook(notebook: str, name: str, parameters: dict, out_name: str | None = None,
                 progress: bool = False) -> Path:
    """Execute notebooks/<notebook> with `parameters`; the executed copy goes to results/<name>/.
    A failing notebook is kept there, showing the error, and the error is raised."""
    import papermill as pm

    out = paths.executed_notebook(name, out_name or notebook)
    out.parent.mkdir(parents=True, exist_ok=True)
    pm.execute_notebook(str(paths.NOTEBOOKS / notebook), str(out), parameters=parameters, kernel_name=KERNEL,
                        cwd=str(paths.NOTEBOOKS), progress_bar=progress)
    return out
