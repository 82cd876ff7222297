# The README's two commands: `make demo` and `make test`. Both set up .venv from scratch when needed.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test install lint bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# The CPU build of PyTorch first: a bare `torch` requirement would pull a multi-GB CUDA build.
	$(BIN)/pip install -q torch==2.13.0 || $(BIN)/pip install -q torch --index-url https://download.pytorch.org/whl/cpu
	$(BIN)/pip install -q -e '.[train,dev,ros2,viz]'
	# Bytecode now, as a wheel's install does: an editable install leaves it to the first import, which writes
	# none where PYTHONDONTWRITEBYTECODE is set, and then every start compiles the package again (~0.1 s).
	$(BIN)/python -m compileall -q src/threedeg
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/threedeg demo

test: $(STAMP)
	$(BIN)/python -m pytest

lint: $(STAMP)
	$(BIN)/ruff check src tests benchmarks

clean:
	rm -rf $(VENV) threedeg-demo
