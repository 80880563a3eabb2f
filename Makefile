# The README's set-up commands: `make demo` (the main job: fake robot, daemon and TUI with the
# paper's case 2) and `make test`; `make plan` draws case 2's plan.
# Everything is installed into .venv from the project's own files; nothing by hand.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: test lint typecheck unit plan demo bench clean

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PY) -m venv $(VENV) || python3 -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test,plot]'
	@touch $(STAMP)

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

# The standing proof suites run last, on their own, so that their tables (faults survived,
# fuzz counts) print in the log. `make unit TEST_WORKERS=2` runs the rest in two processes
# (pytest-xdist: the suite mostly waits for motions at 9600 baud; 508 -> 279 s here), but not
# by default: on two cores the other worker's CPU-bound tests can delay a daemon's control
# loop past its overrun bound (seen once: a 126 ms late tick), and CI's verdict must not
# depend on the draw of neighbours.
TEST_WORKERS ?= 1
PROOF_SUITES := tests/faults tests/fuzz
PARALLEL := $(if $(filter-out 1,$(TEST_WORKERS)),-n $(TEST_WORKERS))

unit: $(STAMP)
	@for args in "$(PARALLEL) $(PROOF_SUITES:%=--ignore=%)" "$(PROOF_SUITES)"; do \
		echo "pytest -q $$args"; $(BIN)/python -m pytest -q $$args; rc=$$?; \
		if [ $$rc -eq 5 ]; then echo "no tests collected: $$args"; exit 1; fi; \
		if [ $$rc -ne 0 ]; then exit $$rc; fi; \
	done

test: lint unit

plan: $(STAMP)
	$(BIN)/labvolt plan scenes/paper_case2.toml --plot docs/paper_case2.png
	@echo "wrote docs/paper_case2.png (the README's picture)"

# quitting the TUI (q) stops the daemon and the fake robot it started;
# `make demo ROBOT=nc2 ENDPOINT=tcp/127.0.0.1:7450` gives its daemon another robot id and
# endpoint (unset: $LABVOLT_ROBOT and $LABVOLT_ENDPOINT, else arm1 and tcp/127.0.0.1:7447)
ROBOT ?=
ENDPOINT ?=
demo: $(STAMP)
	$(BIN)/labvolt demo $(if $(ROBOT),--robot $(ROBOT)) $(if $(ENDPOINT),--endpoint $(ENDPOINT))

bench: $(STAMP)
	$(BIN)/python -m pip install -q -e '.[test,plot,bench]'
	$(BIN)/python bench/planner.py
	$(BIN)/python bench/link.py
	$(BIN)/python bench/stream.py --seconds 60
	$(BIN)/python bench/tui.py

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
