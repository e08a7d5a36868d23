# The two commands a new user needs: `make demo` and `make test`. Both install what is missing first.
VENV ?= .venv
PY := $(VENV)/bin/python
PYTEST_ARGS ?=

.PHONY: setup demo test bench

setup:
	@bash tools/setup_env.sh

demo: setup
	@$(VENV)/bin/flat-ros demo

test: setup
	@bash tools/run_tests.sh $(PYTEST_ARGS)

bench: setup
	@for b in benchmarks/bench_*.py; do echo "== $$b"; $(PY) $$b || exit 1; done
