# make run   : create .venv, install, convert sample_cad/ with configs/nightly.yaml into out/
# make test  : install what the tests need (Python packages, npm gltf-validator), run pytest
# make samples: regenerate sample_cad/ from its script
# make bench : install the bench extras (cascadio, matplotlib), run bench/*.py

# PYTHON: the interpreter that creates .venv, 3.11 to 3.13 (make test PYTHON=python3.12).
# PY is its former name. PYTHON is taken from the command line only, never from the
# environment, where another tool may have exported it.
PY      ?= python3.11
PYTHON  := $(PY)
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed

.PHONY: run test samples clean bench

# Run, not just looked up: a pyenv shim for a version that is not selected is on PATH
# but fails.
$(BIN)/python:
	@$(PYTHON) -c '' >/dev/null 2>&1 || { echo "make: $(PYTHON) does not run; set PYTHON=/path/to/python3.11 (3.11 to 3.13)"; exit 2; }
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

# An interpreter named on the command line must be the one .venv was made with: make
# would otherwise go on quietly in the old one. Switching means removing .venv.
.PHONY: python-check
python-check:
ifneq ($(filter command line,$(origin PYTHON) $(origin PY)),)
	@if [ -x $(BIN)/python ]; then \
	  want=$$($(PYTHON) -c 'import sys; print("%d.%d" % sys.version_info[:2])') || exit 2; \
	  have=$$($(BIN)/python -c 'import sys; print("%d.%d" % sys.version_info[:2])'); \
	  test "$$want" = "$$have" || { echo "make: $(VENV) has Python $$have, PYTHON=$(PYTHON) is $$want; remove $(VENV) to switch"; exit 2; }; \
	fi
endif

# The C kernels too: pip builds them into the tree (an editable install), so a changed
# source must reinstall. A C compiler is installed with apt-get where there is none (and
# apt-get is there); without one pip skips the kernels and prep runs slower.
$(STAMP): $(BIN)/python pyproject.toml prep/kernel/_surfaces.c prep/mesh/_edges.c prep/scene/_closest.c prep/kernel/_checks.c | python-check
	@command -v cc >/dev/null 2>&1 || ! command -v apt-get >/dev/null 2>&1 || { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends gcc libc6-dev; } || echo "make: no C compiler: prep installs without its C kernels (slower)"
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $@

.tools/.installed: prep/gltf/validator/package.json prep/gltf/validator/package-lock.json
	@command -v npm >/dev/null 2>&1 || { apt-get update -qq && apt-get install -y -qq nodejs npm; }
	mkdir -p .tools && cp prep/gltf/validator/package.json prep/gltf/validator/package-lock.json .tools/ && npm ci --prefix .tools --no-audit --no-fund
	touch $@

# report.html's 3D view: three.js and its addons bundled by esbuild (both pinned in
# prep/gltf/validator/package.json) into one classic script, since a page opened from
# file:// may not import ES modules; prep copies it into OUT/report-assets/.
.tools/report-three.js: .tools/.installed prep/report/three_entry.js prep/report/bundle.py | $(STAMP)
	$(BIN)/python -m prep.report.bundle

# Debian's Chromium, the browser tests/test_viewer.py drives through playwright-core
# (Playwright's own browser download is not used).
/usr/bin/chromium:
	@test -x $@ || { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends chromium; }

# EGL and Mesa's llvmpipe for the renderer tests (tests/test_render.py renders headless
# through EGL); installed only when one of the three packages is missing.
.PHONY: egl
egl:
	@test "$$(dpkg-query -W -f='$${Status}\n' libegl1 libegl-mesa0 libgl1-mesa-dri 2>/dev/null | grep -c 'ok installed')" = 3 || { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends libegl1 libegl-mesa0 libgl1-mesa-dri; }

# The nightly job validates every file it writes (the npm validator) and draws a preview
# of each (EGL).
run: $(STAMP) .tools/.installed .tools/report-three.js | egl
	$(BIN)/prep nightly configs/nightly.yaml

# Chromium is order-only (after the |): a missing binary is still installed, but its mtime
# never makes anything rebuild.
test: $(STAMP) .tools/.installed .tools/report-three.js | /usr/bin/chromium egl
	$(BIN)/python -m pytest -q

samples: $(STAMP)
	$(BIN)/python sample_cad/make_samples.py

# Each script prints its table at the end and writes bench/results/; niced, since the
# sweep is long and the machine shared. The corpus parts skip when ../shared is absent.
bench: $(STAMP)
	$(BIN)/python -m pip install --quiet -e '.[bench]'
	nice -n 10 $(BIN)/python bench/mesh_algo.py
	nice -n 10 $(BIN)/python bench/cracks.py
	nice -n 10 $(BIN)/python bench/tradeoff.py
	nice -n 10 $(BIN)/python bench/lod.py
	nice -n 10 $(BIN)/python bench/scaling.py

clean:
	rm -rf out .pytest_cache
