# One-command setup on a fresh Debian 12 machine: `make demo`, `make test`.
SHELL := /bin/bash
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
STAMP := $(VENV)/.installed
DEMO_OUT ?= runs/demo
JOBS ?= 2

# Debian packages: FreeFEM (with its MUMPS and gmsh plugins, and the idp includes) and
# OpenBLAS, which MUMPS's factorisations run on (one thread, as the project runs one FreeFEM
# process per core; twice as fast as Debian's reference BLAS on a factorisation of 696k
# dofs: benchmarks/bench_blas.py, docs/performance.md); the MUMPS headers and g++ to build
# the project's FreeFEM plugin (edp/plugin/).
APT_PACKAGES := freefem++ libfreefem++ libfreefem++-dev libopenblas0-serial libmumps-seq-dev g++

.PHONY: install apt demo test test-all bench clean

install: $(STAMP)
	@$(MAKE) --no-print-directory apt
	@$(PY) -c "from cemgran.freefem import build_all_plugins; build_all_plugins()"

apt:
	@missing=$$(for p in $(APT_PACKAGES); do \
	  dpkg-query -W -f='$${Status}\n' $$p 2>/dev/null | grep -q '^install ok installed' || echo $$p; \
	done); \
	if [ -n "$$missing" ]; then \
	  echo "installing the missing Debian packages:" $$missing; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && \
	  DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing; \
	fi

$(STAMP): pyproject.toml
	@test -x $(PY) || python3 -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	$(PIP) install -q -e '.[test]'
	@touch $(STAMP)

demo: install
	$(VENV)/bin/cemgran run --preset small --out $(DEMO_OUT) --jobs $(JOBS)

# The fast tier (every module, no case marked slow), on every core; test-all adds the slow
# FreeFEM and paper-scale cases.
PYTEST_PARALLEL := -n $(JOBS) --dist loadfile

test: install
	$(VENV)/bin/pytest -q $(PYTEST_PARALLEL)

test-all: install
	$(VENV)/bin/pytest -q $(PYTEST_PARALLEL) -m ''

bench: install
	@for b in benchmarks/bench_*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

clean:
	rm -rf runs .pytest_cache
