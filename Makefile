# Everything runs inside .venv, created on first use from the system python3.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
OUT    ?= runs/demo
# the robots' bases limited to 2 m/s, as real ones are: the unlimited law does not
# always survive the recording's extra load (docs/performance.md, "The consequence for the formation");
# `make demo DEMO_SET=` runs the paper's unlimited law
DEMO_SET ?= control.v_max=2.0

.PHONY: help venv bytecode demo simulate test lint format bench clean

help:
	@echo "make demo      run the paper scenario and write $(OUT)"
	@echo "make test      lint and run the test suite"
	@echo "make simulate  the centralized reference simulator on the paper scenario"
	@echo "make bench     benchmarks (bench/*.py)"

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e ".[dev]"
	touch $(STAMP)

venv: $(STAMP)

# The project's own modules compiled ahead, as pip compiles a package it
# installs (an editable install is not): where PYTHONDONTWRITEBYTECODE is set,
# as on the project's CI machine, every start compiled them again, some 50 ms of
# each command's start (docs/performance.md, "bytecode"). Only what changed
# is compiled again.
PACKAGES := zenform agent leader worldsim launch
bytecode: $(STAMP)
	$(BIN)/python -m compileall -q $(PACKAGES)

# The paper's Section 5, distributed: one process per robot over Zenoh, in
# realtime at 1x (about 4.5 minutes here), then the summary and where the
# report and the rerun recording are (--force: each demo replaces the last one's folder).
demo: bytecode
	$(BIN)/zenform run scenarios/paper.toml --out $(OUT) --force --run-mode realtime --speed 1 \
		$(if $(DEMO_SET),--set $(DEMO_SET))


simulate: bytecode
	$(BIN)/zenform simulate scenarios/paper.toml --out runs/simulate --force

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

test: lint bytecode
	$(BIN)/python -m pytest

bench: bytecode
	$(BIN)/python bench/reference.py
	$(BIN)/python bench/agent_load.py
	$(BIN)/python bench/runtime.py

clean:
	rm -rf $(VENV) runs .pytest_cache .ruff_cache .hypothesis
