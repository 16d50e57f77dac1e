# Two entry points for a fresh clone; each creates .venv with the tested versions first.
#   make demo   - the whole HIL stack with embedded defaults (emulator, params, servo, recorder)
#   make test   - the test suite (real processes over the harness CAN bus)
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp

.PHONY: demo test bench clean

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -c constraints.txt -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/opspace up --out out/demo

test: $(STAMP)
	$(BIN)/python -m pytest $(PYTEST_ARGS)

bench: $(STAMP)
	$(BIN)/opspace bench --out out/bench

clean:
	rm -rf $(VENV) out .pytest_cache
