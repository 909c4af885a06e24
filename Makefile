# DexStudio — `make run` starts the product, `make test` runs every test. Both install what is
# missing first (Python venv with the pinned CPU torch, npm assets, Chromium for browser tests).

SHELL := /bin/bash
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
STAMPS := .stamps
# torch is pinned exactly: a CPU build of 2.13.0 is on the machine's disk; others are CUDA builds.
TORCH := torch==2.13.0
# Every other package at the exact version the suite last passed with (see constraints.txt),
# build-time ones (setuptools in pip's isolated build) included.
PIN := -c constraints.txt --build-constraint constraints.txt

.PHONY: run test test-durations test-fast fuzz wheel lint bench install install-dev clean-venv help constraints docs

help:
	@echo "make run    - install what is missing, then serve http://127.0.0.1:8000 with local workers"
	@echo "make test   - install what is missing (incl. dev tools, Ray, Chromium), then run all tests"
	@echo "make test-fast - the tests without browser, Ray, server subprocesses or slow ones (edit loop)"
	@echo "make test-durations - run all tests and re-measure tests/durations.json (the file order)"
	@echo "make fuzz   - the REST fuzzers (schemathesis, and the hostile-input classes) with 100 examples each"
	@echo "make docs   - build the docs site into site/ (served at /guide; --strict: a broken link fails)"
	@echo "make wheel  - build dist/dexstudio-*.whl (pages, studio and npm assets inside)"
	@echo "make lint   - ruff"
	@echo "make bench  - run the benchmarks (slow; prints one JSON line each)"
	@echo "make constraints - rewrite constraints.txt from the venv (after upgrading packages in it)"

$(STAMPS):
	mkdir -p $(STAMPS)

$(STAMPS)/venv: pyproject.toml constraints.txt | $(STAMPS)
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet "pip==26.3"  # pip too: its resolver and build isolation change between releases
	$(PIP) install --quiet $(PIN) $(TORCH)
	$(PIP) install --quiet $(PIN) -e .
	touch $@

$(STAMPS)/venv-dev: $(STAMPS)/venv pyproject.toml constraints.txt
	$(PIP) install --quiet $(PIN) -e ".[dev,ray]"
	touch $@

$(STAMPS)/npm: frontend/package.json frontend/package-lock.json | $(STAMPS)
	cd frontend && npm ci --no-audit --no-fund --loglevel=error
	touch $@

# Offscreen rendering without a GPU (videos of demos and runs, render_mode="rgb_array"): EGL
# with Mesa's software driver. These are the libraries a render loads (libegl-mesa0 comes with
# libegl1, the swrast driver does not: --no-install-recommends machines lack it); libosmesa6
# is not needed while EGL works (backend/core/gl.py falls back to it).
GL_PACKAGES := libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0

$(STAMPS)/gl: | $(STAMPS)
	@if ! dpkg -s $(GL_PACKAGES) >/dev/null 2>&1; then \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo -n ); \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq --no-install-recommends $(GL_PACKAGES); \
	fi
	touch $@

$(STAMPS)/chromium: | $(STAMPS)
	@if ! command -v chromium >/dev/null 2>&1; then \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo -n ); \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq chromium; \
	fi
	touch $@

install: $(STAMPS)/venv $(STAMPS)/npm $(STAMPS)/gl

install-dev: install $(STAMPS)/venv-dev $(STAMPS)/chromium

# The docs site (guides, CLI and REST reference generated from the code, results), served by
# `dexstudio serve` at /guide; tests/test_docs.py builds it with --strict as part of make test.
docs: $(STAMPS)/venv
	$(VENV)/bin/mkdocs build --strict --quiet

run: install docs
	$(VENV)/bin/dexstudio serve

# Two pytest processes, one test file each at a time (module-scoped servers and browsers are
# set up once per file): the suite is CPU-bound in one process, and on the 2-core reference
# machine two use both cores (times in docs/benchmarks.md). TEST_WORKERS=0: one process.
# Files go heaviest first (tests/durations.json; tests/helpers/schedule.py says why), not in
# xdist's most-tests-first order. `make test-durations` re-measures that table.
TEST_WORKERS ?= 2
XDIST = $(if $(filter 0,$(TEST_WORKERS)),,-n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder)
test: install-dev docs
	$(VENV)/bin/pytest -q $(XDIST)

test-durations: install-dev
	$(VENV)/bin/pytest -q $(XDIST) --record-durations tests/durations.json

# The edit loop: everything in-process (no Chromium, Ray head, server/worker/CLI subprocesses).
test-fast: $(STAMPS)/venv-dev $(STAMPS)/npm $(STAMPS)/gl
	$(VENV)/bin/pytest -q -m "not browser and not ray and not server and not slow"

# The REST fuzzers at depth (make test runs them with 8 examples per operation and class).
fuzz: install-dev
	DEXSTUDIO_FUZZ_EXAMPLES=100 $(VENV)/bin/pytest -q tests/test_security_fuzz.py tests/test_security_fuzz_classes.py

wheel: $(STAMPS)/venv $(STAMPS)/npm
	rm -rf build  # setuptools' staging folder: stale files in it would go into the wheel
	$(PIP) wheel --no-deps --no-build-isolation --quiet -w dist .

# Rewrites the pins from the venv as it is (no install first: that would put the old pins
# back). Upgrade in the venv, `make constraints`, then `make test`, then commit both.
# pip is pinned in the venv recipe; torch's +cpu build label is not part of its pin.
constraints:
	test -x $(PIP) || { echo "no venv: run make test first"; exit 1; }
	set -o pipefail; { sed -n '/^#/p' constraints.txt; $(PIP) freeze --all --exclude-editable \
	  | grep -v -e '^dexstudio' -e '^pip==' | sed 's/^torch==\(.*\)+cpu$$/torch==\1/'; } \
	  > constraints.txt.new
	mv constraints.txt.new constraints.txt
	touch $(STAMPS)/venv $(STAMPS)/venv-dev  # the venv already has these versions

lint: $(STAMPS)/venv-dev
	$(VENV)/bin/ruff check backend workers tests benchmarks

bench: install-dev
	$(PY) benchmarks/sampler.py
	$(PY) benchmarks/retarget.py
	$(PY) benchmarks/jobs.py
	$(PY) benchmarks/studio.py
	$(PY) benchmarks/load.py
	$(PY) benchmarks/crash.py

clean-venv:
	rm -rf $(VENV) $(STAMPS)
