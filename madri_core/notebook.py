"""Execute the project's notebooks through papermill into results/<name>/, and what they record.

Each notebook's last cell calls `record(values, record_to)`: the values go to a JSON file beside the
executed notebook (`paths.recorded`), which tests and later notebooks read — never a cell's printed text."""
from __future__ import annotations

import json
import math
from pathlib import Path

from . import paths

KERNEL = "madri"  # registered by `make` (python -m ipykernel install --sys-prefix --name madri)


def run_notebook(notebook: str, name: str, parameters: dict, out_name: str | None = None,
                 progress: bool = False) -> Path:
    """Execute notebooks/<notebook> with `parameters`; the executed copy goes to results/<name>/ and its
    recorded values beside it. A failing notebook is kept there, showing the error, and the error is raised."""
    import papermill as pm

    out = paths.executed_notebook(name, out_name or notebook)
    out.parent.mkdir(parents=True, exist_ok=True)
    rec = paths.recorded(name, out.name)
    rec.unlink(missing_ok=True)  # a stale record must not outlive a failed re-run
    pm.execute_notebook(str(paths.notebook_source(notebook)), str(out), parameters={**parameters, "record_to": str(rec)},
                        kernel_name=KERNEL, cwd=str(paths.NOTEBOOKS), progress_bar=progress)
    return out


def _plain(v):
    if hasattr(v, "item") and not isinstance(v, (list, dict, str)):
        v = v.item()  # numpy scalars
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, Path):
        return str(v)
    return v


def record(values: dict, record_to: str = "") -> dict:
    """Write a notebook's recorded values (JSON, atomically) to `record_to` when set; returns them."""
    values = _plain(values)
    if record_to:
        with paths.atomic_write(Path(record_to)) as tmp:
            tmp.write_text(json.dumps(values, indent=1, sort_keys=True))
    return values


def recorded(path: Path) -> dict:
    """The values an executed notebook recorded (paths.recorded(name, notebook))."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: nothing recorded (the notebook failed before its last cell, or never ran)")
    return json.loads(path.read_text())
