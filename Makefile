# Two entry points for a fresh clone; each creates .venv with the tested versions first.
#   make demo   - the whole HIL stack with embedded defaults (emulator, params, servo, recorder)
#   make test   - the test suite (real processes over the harness CAN bus)
# The first one builds the compiled core (opspace_core, C++17): a C++ compiler is the one host
# requirement beyond Python 3.11; after a change to core/ the next `make` rebuilds only what changed.
PYTHON ?= python3
CXX    ?= c++
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp
# what the core is built with (no build isolation: it links the venv's own pinocchio)
BUILD_REQUIREMENTS := scikit-build-core nanobind cmake ninja cmeel-eigen cmeel-urdfdom-headers pin
CORE_SOURCES := CMakeLists.txt $(wildcard core/include/opspace/*.hpp core/src/*.cpp)

.PHONY: demo test bench clean compiler

$(STAMP): pyproject.toml constraints.txt $(CORE_SOURCES) | compiler
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -c constraints.txt $(BUILD_REQUIREMENTS)
	$(BIN)/pip install --quiet --no-build-isolation -c constraints.txt -e '.[test]'
	touch $(STAMP)

compiler:
	@command -v $(CXX) >/dev/null 2>&1 || { echo "error: no C++ compiler ($(CXX)). opspace-hil builds its real-time core in C++17:" \
	  "install g++ (Debian/Ubuntu: apt install g++; Fedora: dnf install gcc-c++; macOS: xcode-select --install)," \
	  "or point CXX at one." >&2; exit 1; }

demo: $(STAMP)
	$(BIN)/opspace up --out out/demo

test: $(STAMP)
	$(BIN)/python -m pytest $(PYTEST_ARGS)

bench: $(STAMP)
	$(BIN)/opspace bench --out out/bench

clean:
	rm -rf $(VENV) out build .pytest_cache
