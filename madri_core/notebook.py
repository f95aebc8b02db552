"""Execute the project's notebooks through papermill into results/<name>/, and what they record.

Each notebook's last cell calls `record(values, record_to)`: the values go to a JSON file beside the
executed notebook (`paths.recorded`), which tests and later notebooks read — never a cell's printed text."""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from . import paths

KERNEL = "madri"  # registered by `make` (python -m ipykernel install --sys-prefix --name madri)
FALLBACK = "python3"  # ipykernel's own kernel: the interpreter that runs it
_said: set = set()


def _same_env(argv0: str) -> bool:
    """Whether a kernel's interpreter lives in this interpreter's environment (same bin folder; symlinks not
    followed: a venv's python links to the system one)."""
    return Path(argv0).absolute().parent == Path(sys.executable).absolute().parent


def kernel_name() -> str:
    """The kernel notebooks run on: the project's when it runs this interpreter's environment, else this
    interpreter's own (`python3`), said once; an error naming the fix when neither does."""
    from jupyter_client.kernelspec import KernelSpecManager, NoSuchKernel
    ksm = KernelSpecManager()
    try:
        spec = ksm.get_kernel_spec(KERNEL)
        if _same_env(spec.argv[0]):
            return KERNEL
        why = f"the {KERNEL!r} kernel runs {spec.argv[0]}, another environment than {sys.executable}"
    except NoSuchKernel:
        why = f"no {KERNEL!r} kernel is registered"
    try:
        native = ksm.get_kernel_spec(FALLBACK)
    except NoSuchKernel:
        native = None
    argv0 = native.argv[0] if native else ""
    if native is None or not (argv0 in ("python", "python3", "{python}") or _same_env(argv0)):
        raise RuntimeError(f"{why}, and no kernel runs {sys.executable}: register one with `{sys.executable} -m "
                           f"ipykernel install --sys-prefix --name {KERNEL}`")
    if why not in _said:
        _said.add(why)
        print(f"notebooks run on this interpreter's kernel ({FALLBACK}, {sys.executable}): {why}", file=sys.stderr)
    return FALLBACK


def run_notebook(notebook: str, name: str, parameters: dict, out_name: str | None = None,
                 progress: bool = False) -> Path:
    """Execute notebooks/<notebook> with `parameters`; the executed copy goes to results/<name>/ and its
    recorded values beside it. A failing notebook is kept there, showing the error, and the error is raised."""
    import papermill as pm

    out = paths.executed_notebook(name, out_name or notebook)
    out.parent.mkdir(parents=True, exist_ok=True)
    rec = paths.recorded(name, out.name)
    rec.unlink(missing_ok=True)  # a stale record must not outlive a failed re-run
    kernel = kernel_name()
    try:
        pm.execute_notebook(str(paths.notebook_source(notebook)), str(out), parameters={**parameters, "record_to": str(rec)},
                            kernel_name=kernel, cwd=str(paths.NOTEBOOKS), progress_bar=progress)
    finally:
        if kernel != KERNEL and out.exists():
            _name_kernel(out, kernel)
    return out


def _name_kernel(path: Path, kernel: str) -> None:
    """papermill keeps the source's kernelspec ("madri"); the executed copy names the kernel it ran on, so that
    opening it again picks that one."""
    import nbformat
    from jupyter_client.kernelspec import KernelSpecManager
    nb = nbformat.read(path, as_version=4)
    spec = KernelSpecManager().get_kernel_spec(kernel)
    nb.metadata["kernelspec"] = {"name": kernel, "display_name": spec.display_name, "language": spec.language}
    with paths.atomic_write(path) as tmp:
        nbformat.write(nb, str(tmp))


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
