# The two set-up commands of the README: `make test` and `make plan` (later `make demo`).
# Everything is installed into .venv from the project's own files; nothing by hand.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: test lint typecheck unit plan bench clean

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PY) -m venv $(VENV) || python3 -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test,plot]'
	@touch $(STAMP)

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

unit: $(STAMP)
	$(BIN)/python -m pytest -q; rc=$$?; if [ $$rc -eq 5 ]; then echo "no tests collected"; exit 1; fi; exit $$rc

test: lint unit

plan: $(STAMP)
	$(BIN)/labvolt plan scenes/paper_case2.toml --plot docs/paper_case2.png
	@echo "wrote docs/paper_case2.png (the README's picture)"

bench: $(STAMP)
	$(BIN)/python -m pip install -q -e '.[test,plot,bench]'
	$(BIN)/python bench/planner.py
	$(BIN)/python bench/link.py
	$(BIN)/python bench/stream.py --seconds 60

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
