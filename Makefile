# Two commands on a fresh machine: `make ablation` and `make test`. Both create .venv when missing.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
DATA ?= data/sim_default_seed0

.PHONY: ablation test lab dataset bench clean-venv

$(STAMP): environment.txt pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -r environment.txt
	$(PY) -m pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation -e .
	$(PY) -m ipykernel install --sys-prefix --name madri --display-name "MADRI (.venv)" >/dev/null
	touch $(STAMP)

# The ablation needs the detectors (issues 3-6); until they exist it runs what does: the default
# simulated dataset (generated when absent) and its overview notebook into results/default/.
ablation: $(STAMP)
	test -f $(DATA)/manifest.csv || $(PY) -m madri_core simulate --profile default --out $(DATA)
	$(PY) -m madri_core overview --data $(DATA) --name default

dataset: $(STAMP)
	$(PY) -m madri_core simulate --profile default --out $(DATA)

test: $(STAMP)
	$(PY) -m pytest -q

bench: $(STAMP)
	$(PY) bench/bench_simulate.py

lab: $(STAMP)
	$(VENV)/bin/jupyter lab --notebook-dir notebooks --ServerApp.root_dir=notebooks

clean-venv:
	rm -rf $(VENV)
