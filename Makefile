# One command per job; each sets up what it needs on a fresh machine.
#   make test   lint (ruff + mypy), full environment (torch, training, export, world) + lean robot environment
#   make lint   ruff and mypy only (config in pyproject.toml); fails on any finding
#   make demo   the main job on the shipped default model
# A second run skips installs when pyproject.toml has not changed.

PYTHON ?= python3
VENV   := .venv
LEAN   := .venv-lean
FULL_STAMP := $(VENV)/.a4d-installed
LEAN_STAMP := $(LEAN)/.a4d-installed
# torch and torchvision are pinned as the pair that works from this machine's disk,
# installed first so that nothing else pulls another build.
TORCH_PAIR := torch==2.14.1 torchvision==0.29.1
PYTEST_ARGS ?=
# Debian's chromium + chromium-driver for the console's browser test, and Debian's postgresql for the
# shared-store tests (tests/helpers/postgres.py) (root here; sudo elsewhere)
SUDO := $(shell [ "$$(id -u)" -eq 0 ] || echo sudo)

.PHONY: install install-lean lint test test-full test-lean demo bench clean

install: $(FULL_STAMP)
install-lean: $(LEAN_STAMP)

$(FULL_STAMP): pyproject.toml
	test -x $(VENV)/bin/python || $(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install -q --upgrade pip setuptools wheel
	$(VENV)/bin/python -m pip install -q $(TORCH_PAIR)
	$(VENV)/bin/python -m pip install -q -e ".[train,sim,ros,dev,console,postgres]"
	command -v chromium >/dev/null 2>&1 && command -v chromedriver >/dev/null 2>&1 || { \
	  $(SUDO) apt-get update -q && \
	  $(SUDO) env DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium chromium-driver; }
	ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1 || { \
	  $(SUDO) apt-get update -q && \
	  $(SUDO) env DEBIAN_FRONTEND=noninteractive apt-get install -y -q postgresql; }
	touch $@

# The robot's install: the base distribution alone (no extras), plus the test runner.
$(LEAN_STAMP): pyproject.toml $(shell find a4d_edge runtime -name '*.py' 2>/dev/null)
	test -x $(LEAN)/bin/python || $(PYTHON) -m venv $(LEAN)
	$(LEAN)/bin/python -m pip install -q --upgrade pip setuptools wheel
	$(LEAN)/bin/python -m pip install -q --force-reinstall --no-deps . && $(LEAN)/bin/python -m pip install -q . pytest hypothesis tomli-w
	touch $@

# ruff (lint + import order) and mypy (strict on the method, bundles, schema, contract, errors
# and the runtime; gradual elsewhere). mypy runs on the installed layout, see .ci/typecheck.py.
lint: $(FULL_STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/python .ci/typecheck.py

# The lean suite runs even when the full one fails: both results are reported, exit non-zero if either failed.
test: lint
	@full=0; lean=0; \
	$(MAKE) --no-print-directory test-full || full=$$?; \
	$(MAKE) --no-print-directory test-lean || lean=$$?; \
	echo "make test: full suite $$([ $$full -eq 0 ] && echo passed || echo FAILED)," \
	     "lean suite $$([ $$lean -eq 0 ] && echo passed || echo FAILED)"; \
	[ $$full -eq 0 ] && [ $$lean -eq 0 ]

test-full: $(FULL_STAMP)
	A4D_REQUIRE_BROWSER=1 A4D_REQUIRE_POSTGRES=1 $(VENV)/bin/python -m pytest tests -q $(PYTEST_ARGS)

# Runs from a directory outside the source tree, so only the installed package is importable.
# The tests that must hold on the robot carry the `lean` marker (pytestmark in their modules).
test-lean: $(LEAN_STAMP)
	cd tests && A4D_LEAN=1 ../$(LEAN)/bin/python -m pytest -q -p no:cacheprovider -m lean . $(PYTEST_ARGS)

demo: $(FULL_STAMP)
	$(VENV)/bin/a4d-edge demo

bench: $(FULL_STAMP)
	$(VENV)/bin/a4d-edge bench export --arch a4d-small
	$(VENV)/bin/a4d-edge bench runtime

clean:
	rm -rf $(VENV) $(LEAN) build *.egg-info
