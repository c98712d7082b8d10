# make run   : create .venv, install, convert sample_cad/ with configs/nightly.yaml into out/
# make test  : install what the tests need (Python packages, npm gltf-validator), run pytest
# make samples: regenerate sample_cad/ from its script

PY      ?= python3.11
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed

.PHONY: run test samples clean

$(BIN)/python:
	@command -v $(PY) >/dev/null 2>&1 || { echo "make: $(PY) not found; set PY=/path/to/python3.11"; exit 2; }
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $@

.tools/.installed: prep/validator/package.json prep/validator/package-lock.json
	@command -v npm >/dev/null 2>&1 || { apt-get update -qq && apt-get install -y -qq nodejs npm; }
	mkdir -p .tools && cp prep/validator/package.json prep/validator/package-lock.json .tools/ && npm ci --prefix .tools --no-audit --no-fund
	touch $@

run: $(STAMP)
	$(BIN)/prep nightly configs/nightly.yaml

test: $(STAMP) .tools/.installed
	$(BIN)/python -m pytest -q

samples: $(STAMP)
	$(BIN)/python sample_cad/make_samples.py

clean:
	rm -rf out .pytest_cache
