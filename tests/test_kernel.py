"""Notebooks run on a kernel of the interpreter that runs the suite: the project's when it is registered for
this environment, else this interpreter's own, said so (a missing `madri` kernel used to fail every notebook)."""
import sys

import nbformat
import pytest

from madri_core import notebook


def test_the_projects_kernel_is_used_when_it_runs_this_environment():
    assert notebook.kernel_name() == notebook.KERNEL  # `make` registers it in .venv


def test_without_the_projects_kernel_notebooks_run_on_this_interpreter_and_say_so(monkeypatch, tmp_path, capsys):
    import papermill as pm
    monkeypatch.setattr(notebook, "KERNEL", "madri-not-registered")
    name = notebook.kernel_name()
    assert name == notebook.FALLBACK
    assert "no 'madri-not-registered' kernel" in capsys.readouterr().err
    nb = nbformat.v4.new_notebook()
    nb.cells = [nbformat.v4.new_code_cell("import sys\nprint(sys.executable)")]
    src, out = tmp_path / "in.ipynb", tmp_path / "out.ipynb"
    nbformat.write(nb, src)
    pm.execute_notebook(str(src), str(out), kernel_name=name, progress_bar=False)
    printed = nbformat.read(out, as_version=4).cells[0].outputs[0]["text"].strip()
    assert printed == sys.executable


def test_a_kernel_of_another_environment_is_not_used(monkeypatch):
    class Spec:
        argv = ["/somewhere/else/bin/python", "-m", "ipykernel_launcher"]

    from jupyter_client import kernelspec
    real = kernelspec.KernelSpecManager.get_kernel_spec

    def fake(self, name):
        return Spec() if name == notebook.KERNEL else real(self, name)
    monkeypatch.setattr(kernelspec.KernelSpecManager, "get_kernel_spec", fake)
    assert notebook.kernel_name() == notebook.FALLBACK
    monkeypatch.setattr(kernelspec.KernelSpecManager, "get_kernel_spec",
                        lambda self, name: Spec())  # and no kernel of this interpreter at all: the fix, named
    with pytest.raises(RuntimeError, match="ipykernel install --sys-prefix --name madri"):
        notebook.kernel_name()
