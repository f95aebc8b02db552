"""Installable like a Python package: pyproject.toml declares every distribution the code imports, each range
admits the version environment.txt pins, and `pip install -e .` into a fresh environment gives a working
`madri` command whose notebooks run on that environment's own kernel.

The fresh environment borrows this one's installed packages through a .pth file (as a lab's shared
site-packages would) and pip runs with --no-index: every declared requirement must resolve against what is
installed, and nothing is downloaded. A fresh environment that installs everything from the registry took
4 min here (another copy of torch; docs/cli.md, "Installing without make")."""
import ast
import os
import re
import subprocess
import sys
import sysconfig
import tomllib
from importlib.metadata import packages_distributions
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = Path(__file__).resolve().parent.parent
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
OPTIONAL_MODULES = {"server.py"}  # `madri mlflow-server`: its imports may come from an extra


def _declared(extras: bool) -> dict[str, Requirement]:
    reqs = list(PYPROJECT["dependencies"])
    if extras:
        reqs += [r for group in PYPROJECT["optional-dependencies"].values() for r in group]
    return {canonicalize_name(Requirement(r).name): Requirement(r) for r in reqs}


def _imports(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names - set(sys.stdlib_module_names) - {"madri_core", "__future__"}


def test_every_distribution_the_code_imports_is_declared():
    dists = packages_distributions()
    missing = []
    for f in sorted((ROOT / "madri_core").rglob("*.py")):
        declared = _declared(extras=f.name in OPTIONAL_MODULES)
        for mod in sorted(_imports(f)):
            owners = {canonicalize_name(d) for d in dists.get(mod, [])}
            assert owners, f"{f.relative_to(ROOT)} imports {mod!r}, which no installed distribution provides"
            if not owners & set(declared):
                missing.append(f"{f.relative_to(ROOT)}: {mod} ({', '.join(sorted(owners))})")
    assert not missing, "imported but not in pyproject.toml's dependencies:\n" + "\n".join(missing)


def test_every_declared_range_admits_the_pinned_version():
    pins = {}
    for line in (ROOT / "environment.txt").read_text().splitlines():
        m = re.match(r"^([A-Za-z0-9_.\-]+)(\[[^\]]*\])?==([^\s;#]+)", line.strip())
        if m:
            pins[canonicalize_name(m.group(1))] = m.group(3)
    for name, req in _declared(extras=True).items():
        assert name in pins, f"pyproject.toml declares {req}, which environment.txt does not pin"
        assert req.specifier.contains(pins[name], prereleases=True), \
            f"pyproject.toml's {req} excludes environment.txt's {name}=={pins[name]}"


@pytest.mark.e2e
def test_pip_install_e_in_a_fresh_environment_gives_a_working_madri_command(tmp_path, smoke):
    venv = tmp_path / "venv"
    # without its own pip and setuptools: those are borrowed too (a venv's setuptools 65 cannot build an editable wheel)
    subprocess.run([getattr(sys, "_base_executable", sys.executable), "-m", "venv", "--without-pip", str(venv)], check=True)
    py = venv / "bin" / "python"
    site = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          capture_output=True, text=True, check=True).stdout.strip()
    (Path(site) / "borrowed.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PIP_", "VIRTUAL_ENV", "JUPYTER_"))}
    env.update(MADRI_RESULTS=str(tmp_path / "results"), PATH=f"{venv / 'bin'}:{env['PATH']}")
    pip = subprocess.run([str(py), "-m", "pip", "install", "--no-index", "--no-build-isolation",
                          "--disable-pip-version-check", "-e", str(ROOT)], capture_output=True, text=True, env=env)
    assert pip.returncode == 0, pip.stdout[-3000:] + pip.stderr[-3000:]
    madri = venv / "bin" / "madri"
    assert madri.exists(), "pip installed no `madri` command"
    assert subprocess.run([str(madri), "--help"], capture_output=True, text=True, env=env).stdout.startswith("usage:")
    # no `madri` kernel is registered for this environment: the notebook runs on its own python3 kernel, said so
    run = subprocess.run([str(madri), "overview", "--data", str(smoke), "--name", "fresh_env"], capture_output=True,
                         text=True, env=env, cwd=tmp_path)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-3000:]
    assert f"notebooks run on this interpreter's kernel (python3, {py})" in run.stderr
    executed = tmp_path / "results" / "fresh_env" / "00_simulated_dataset.ipynb"
    assert executed.exists()
    import nbformat
    nb = nbformat.read(executed, as_version=4)
    assert nb.metadata.kernelspec.name == "python3"
    assert not [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.output_type == "error"]


def test_the_environments_heavy_packages_are_byte_compiled():
    """Every notebook kernel and CLI process imports torch and MLflow: their modules need bytecode on disk. The
    packages are installed with `pip --no-compile` and the Makefile lets its commands write the bytecode of what
    they import; were PYTHONDONTWRITEBYTECODE (set here) left in force, no process would ever write it, and each
    would compile ~2,500 files from source (~8 s of a 23 s detector notebook)."""
    import importlib
    import importlib.util
    for name in ("torch", "mlflow", "pandas"):
        source = importlib.import_module(name).__spec__.origin  # imported here, as any process imports it
        assert Path(importlib.util.cache_from_source(source)).exists(), (
            f"{name}: no bytecode beside {source} after importing it: run the suite through `make test`, which "
            "lets Python write it (PYTHONDONTWRITEBYTECODE is set here), or byte-compile the environment")
