# The two set-up commands of the README: `make demo` and `make test`.
# Both run scripts/setup.sh first (idempotent: seconds once done).
SHELL := /bin/bash
VENV := .venv
export ANNY_CACHE_DIR := $(CURDIR)/.cache/anny

.PHONY: setup demo test bench clean

setup:
	@scripts/setup.sh

demo: setup
	$(VENV)/bin/cha demo $(DEMO_ARGS)

test: setup
	@scripts/run_tests.sh $(TEST_ARGS)

clean:
	rm -rf out .cache/build
