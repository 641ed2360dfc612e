# roverd: `make run` starts the daemon against the built-in simulator; `make test` runs everything.
# Both set up what they need on a fresh Debian/Ubuntu machine (apt packages only when run as root).

PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
APT_STAMP := .venv/.apt-installed
# Debian packages the tests need: avr toolchain and simavr for the firmware, chromium for the page, curl for
# the README's shell session (tests/test_docs_commands.py), gcc and the Python headers for the filter's
# kernels compiled ahead of time (make kernels).
APT_PACKAGES := gcc-avr avr-libc arduino-core-avr simavr libsimavr-dev libsimavrparts1 libelf-dev pkg-config \
                chromium make gcc python3-dev curl

.PHONY: run test lint typecheck pytest bench venv kernels apt firmware clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test]'
	touch $(STAMP)

apt:
	@if [ "$$(id -u)" = "0" ] && command -v apt-get >/dev/null; then \
	  missing=""; for p in $(APT_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	  if [ -n "$$missing" ]; then echo "apt: installing$$missing"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing >/dev/null; fi; \
	else echo "apt: not root, skipping Debian packages ($(APT_PACKAGES))"; fi

# The filters' kernels compiled ahead of time (roverd/core/kernels_aot.py: the live daemon and replays run
# them without numba). Kept under the digest of the kernel files' contents: built again after an edit to one
# of them, else found at once (no numba imported).
kernels: venv
	@$(BIN)/python -m roverd.core.kernels_aot --if-missing

run: venv kernels
	@echo "make run: roverd from $(VENV) (to call roverd from your shell: . $(VENV)/bin/activate)"
	$(BIN)/roverd run

lint: venv
	$(BIN)/ruff check roverd tests bench

typecheck: venv
	$(BIN)/mypy

# One pytest worker per core (pytest-xdist). Whole files go to one worker (--dist loadfile): a module's
# fixtures (a recorded simulator run, a built firmware) are computed once, not once per worker. The files go
# out in collection order (--no-loadscope-reorder), which tests/conftest.py makes longest first, so the two
# workers end together. Schemathesis runs only the first API operation of a test inside an xdist worker: its
# file runs in a pytest of its own, beside the xdist one (a few seconds of CPU and no timing bounds), its
# output printed after the other's.
# The plugins are named rather than auto-loaded: pytest otherwise rewrites the asserts of every module of each
# plugin's package (all of hypothesis, schemathesis and anyio) in every worker, 2-3 s of CPU each; the xdist
# run does without schemathesis' and anyio's plugins.
PYTEST_WORKERS ?= auto
SERIAL_TESTS := tests/test_api_schemathesis.py
PYTEST_PLUGINS := -p pytest_asyncio.plugin -p pytest_timeout -p _hypothesis_pytestplugin
PYTEST := PYTEST_DISABLE_PLUGIN_AUTOLOAD=1 $(BIN)/python -m pytest -q -p no:cacheprovider $(PYTEST_PLUGINS)

# The daemon's modules are byte-compiled first, as an install does: with PYTHONDONTWRITEBYTECODE set (as on
# these machines) every daemon a test starts would otherwise compile roverd from source again.
pytest: venv kernels
	@$(BIN)/python -m compileall -q roverd
	@log=$$(mktemp); \
	echo "$(PYTEST) -p schemathesis.pytest.plugin $(SERIAL_TESTS) (beside)"; \
	$(PYTEST) -p schemathesis.pytest.plugin $(SERIAL_TESTS) >$$log 2>&1 & beside=$$!; \
	echo "$(PYTEST) -p xdist.plugin -n $(PYTEST_WORKERS) --dist loadfile --no-loadscope-reorder $(SERIAL_TESTS:%=--ignore=%)"; \
	$(PYTEST) -p xdist.plugin -n $(PYTEST_WORKERS) --dist loadfile --no-loadscope-reorder $(SERIAL_TESTS:%=--ignore=%); \
	status=$$?; wait $$beside; beside_status=$$?; \
	echo "--- $(SERIAL_TESTS):"; cat $$log; rm -f $$log; \
	test $$status = 0 && test $$beside_status = 0

test: apt venv lint typecheck pytest

bench: venv kernels
	$(BIN)/python -m bench

firmware:
	$(MAKE) -C firmware

clean:
	rm -rf $(VENV) build *.egg-info
	-$(MAKE) -C firmware clean

# install / uninstall (DESTDIR, PREFIX): see scripts/install.sh and docs/operations.md
include mk/install.mk
