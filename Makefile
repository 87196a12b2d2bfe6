# Two commands for users: `make run` and `make test`. Both create .venv from the lock first.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
SWEEP ?= tune_configs/quick.yaml

.PHONY: run test ui bench lock clean

$(VENV)/.installed: requirements.lock pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q -r requirements.lock
	$(PY) -m pip install -q --no-deps -e .
	touch $@

run: $(VENV)/.installed
	$(PY) jobs/launch.py $(SWEEP)

test: $(VENV)/.installed
	$(PY) -m pytest -q

ui: $(VENV)/.installed
	$(VENV)/bin/mlflow ui --host 127.0.0.1 --port 5000 --backend-store-uri sqlite:///$(CURDIR)/mlruns/mlflow.db --default-artifact-root $(CURDIR)/mlruns/artifacts

bench: $(VENV)/.installed
	$(PY) jobs/bench.py

# Re-pin the lock from the current venv (after changing pyproject.toml).
lock:
	$(PY) -m pip freeze --exclude-editable | sed 's/^torch==\(.*\)+cpu$$/torch==\1/' > requirements.lock

clean:
	rm -rf $(VENV) results
