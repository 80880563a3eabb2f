# The README's set-up commands: `make demo` (the main job: fake robot, daemon and TUI with the
# paper's case 2) and `make test`; `make plan` draws case 2's plan.
# Everything is installed into .venv from the project's own files; nothing by hand.
#
# .venv holds exactly requirements/all.lock (every dependency, every extra, the build backend
# and pip itself, each at one version with its hashes): installed with --require-hashes and
# --no-deps, so nothing is resolved anew; the project itself goes in editable, built by the
# lock's hatchling (--no-build-isolation). requirements/check_venv.py then proves the venv
# equals the lock. `make lock` refreshes the lock; `make test-latest` tries the newest of
# everything in .venv-latest first (README, "Updating a dependency").
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
LOCK := requirements/all.lock
TOOLS_LOCK := requirements/tools.lock
LATEST := .venv-latest
TOOLS := .venv-tools

.PHONY: test check lint typecheck unit fuzz plan demo bench table4 lock test-latest clean

# (written out, not $(VENV)/..., so that `make test VENV=.venv-latest` finds the rule below)
# --no-compile: Python compiles what is imported when it first is, not every file of scipy,
# mypy and matplotlib ahead (an install from an empty cache here: 208 -> 78 s)
.venv/.installed: $(LOCK) pyproject.toml requirements/check_venv.py
	@test -x .venv/bin/python || $(PY) -m venv .venv
	.venv/bin/python -m pip install -q --no-compile --require-hashes --no-deps -r $(LOCK)
	.venv/bin/python -m pip install -q --no-deps --no-build-isolation -e .
	.venv/bin/python requirements/check_venv.py --sync $(LOCK)
	@touch $@

# the newest release of everything pyproject.toml allows, resolved now (not from the lock)
.venv-latest/.installed:
	rm -rf $(LATEST)
	$(PY) -m venv $(LATEST)
	$(LATEST)/bin/python -m pip install -q --upgrade pip
	$(LATEST)/bin/python -m pip install -q --upgrade -e '.[test,plot,bench]'
	@echo "versions that differ from $(LOCK):"
	@$(LATEST)/bin/python requirements/check_venv.py --diff $(LOCK) || true
	@touch $@

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

# Three runs of pytest. Most tests wait (for a daemon, a motion at the planner's speed, the
# 9600-baud line): 719 of them took 855 s one at a time here with 310 s of CPU, so they run in
# TEST_WORKERS processes (pytest-xdist; worksteal evens out the long ones). The tests about
# the wire's real timing (`wire_timing`) then run alone, with no neighbour to delay a byte;
# the standing proof suites last, on their own, so that their tables (faults survived, fuzz
# counts) print in the log. `make unit TEST_WORKERS=1` runs everything one at a time.
TEST_WORKERS ?= 4
PROOF_SUITES := tests/faults tests/fuzz
PARALLEL := $(if $(filter-out 1,$(TEST_WORKERS)),-n $(TEST_WORKERS) --dist worksteal)
NOT_PROOF := $(PROOF_SUITES:%=--ignore=%)

unit: $(STAMP)
	@for args in "$(PARALLEL) -m 'not wire_timing' $(NOT_PROOF)" "-m wire_timing $(NOT_PROOF)" \
			"$(PROOF_SUITES)"; do \
		echo "pytest -q $$args"; eval $(BIN)/python -m pytest -q --durations=15 $$args; rc=$$?; \
		if [ $$rc -eq 5 ]; then echo "no tests collected: $$args"; exit 1; fi; \
		if [ $$rc -ne 0 ]; then exit $$rc; fi; \
	done

test: lint unit

# The edit loop: lint, types and the in-memory tests (planner, protocol, session, supervisor,
# schema, TUI units): those marked neither `process` (processes, ptys, Zenoh; a guard in
# tests/conftest.py fails an unmarked test that starts one) nor `slow`.
check: lint
	$(BIN)/python -m pytest -q -m "not process and not slow"

# Every property test with the explore profile (tests/profiles.py): new random examples
# each run, ten times the usual count, failures kept in .hypothesis/ and replayed first.
fuzz: $(STAMP)
	HYPOTHESIS_PROFILE=explore $(BIN)/python -m pytest -q -m hypothesis

plan: $(STAMP)
	$(BIN)/labvolt plan scenes/paper_case2.toml --plot docs/paper_case2.png
	@echo "wrote docs/paper_case2.png (the README's picture: the same bytes unless the plan or the drawing changed)"

# quitting the TUI (q) stops the daemon and the fake robot it started;
# `make demo ROBOT=nc2 ENDPOINT=tcp/127.0.0.1:7450` gives its daemon another robot id and
# endpoint (unset: $LABVOLT_ROBOT and $LABVOLT_ENDPOINT, else arm1 and tcp/127.0.0.1:7447)
ROBOT ?=
ENDPOINT ?=
demo: $(STAMP)
	$(BIN)/labvolt demo $(if $(ROBOT),--robot $(ROBOT)) $(if $(ENDPOINT),--endpoint $(ENDPOINT))

bench: $(STAMP)
	$(BIN)/python bench/planner.py
	$(BIN)/python bench/link.py
	$(BIN)/python bench/stream.py --seconds 60
	$(BIN)/python bench/tui.py

# The paper's Table 4: both cases executed on the fake robot, without and with the
# optimisation, and the paper's row beside ours (labvolt report --table4)
table4: $(STAMP)
	$(BIN)/python bench/table4.py

# The suite (lint included) against the newest of everything, in its own venv, made anew
# each time: an upgrade is tried here before the lock moves.
test-latest:
	rm -f $(LATEST)/.installed
	$(MAKE) $(LATEST)/.installed
	$(MAKE) test VENV=$(LATEST) STAMP=$(LATEST)/.installed

# `make lock` re-resolves every dependency at its newest; `make lock PACKAGE=NAME` (or
# NAME==VERSION) moves that one alone, the rest kept at their locked versions. The lock is
# for CPython 3.11 on Linux (markers are resolved here) and names no index.
PACKAGE ?=
COMPILE = CUSTOM_COMPILE_COMMAND="make lock" $(TOOLS)/bin/pip-compile -q --generate-hashes \
	--allow-unsafe --strip-extras --no-emit-index-url --no-emit-find-links \
	$(if $(PACKAGE),--upgrade-package $(PACKAGE),--upgrade)

$(TOOLS)/.installed: $(TOOLS_LOCK)
	@test -x $(TOOLS)/bin/python || $(PY) -m venv $(TOOLS)
	$(TOOLS)/bin/python -m pip install -q --require-hashes --no-deps -r $(TOOLS_LOCK)
	@touch $@

lock: $(TOOLS)/.installed
	$(COMPILE) --all-extras --output-file $(LOCK) pyproject.toml requirements/build.in
	$(if $(PACKAGE),,$(COMPILE) --output-file $(TOOLS_LOCK) requirements/tools.in)
	@echo "now: make test, then commit $(LOCK) (and $(TOOLS_LOCK))"

clean:
	rm -rf $(VENV) $(LATEST) $(TOOLS) .pytest_cache .mypy_cache .ruff_cache
