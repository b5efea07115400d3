# One-command setup on a fresh Debian 12 machine: `make demo`, `make test`.
SHELL := /bin/bash
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
STAMP := $(VENV)/.installed
DEMO_OUT ?= runs/demo
JOBS ?= 2

.PHONY: install freefem demo test test-all bench clean

install: $(STAMP)
	@command -v FreeFem++ >/dev/null 2>&1 || $(MAKE) --no-print-directory freefem

freefem:
	@echo "FreeFem++ is missing: installing Debian's freefem++ libfreefem++ libfreefem++-dev"
	@SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	$$SUDO apt-get update -qq && \
	DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq freefem++ libfreefem++ libfreefem++-dev

$(STAMP): pyproject.toml
	@test -x $(PY) || python3 -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	$(PIP) install -q -e '.[test]'
	@touch $(STAMP)

demo: install
	$(VENV)/bin/cemgran run --preset small --out $(DEMO_OUT) --jobs $(JOBS)

test: install
	$(VENV)/bin/pytest -q

test-all: install
	$(VENV)/bin/pytest -q -m ''

bench: install
	@for b in benchmarks/bench_*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

clean:
	rm -rf runs .pytest_cache
