# rgdagger: every stage is a command that reads files and writes files.
# `make demo` and `make test` set up what they need on their own.

PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
export RERUN_ANALYTICS := off
export PYTHONHASHSEED := 0

.PHONY: setup test lint demo bench clean

setup: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --upgrade --quiet pip
	$(PY) -m pip install --quiet -c constraints.txt -e '.[dev,human]'
	touch $(STAMP)

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

test: $(STAMP) lint
	$(VENV)/bin/pytest

demo: $(STAMP)
	$(PY) -m rgdagger.collect.demo --out out/demo

bench: $(STAMP)
	$(PY) -m bench

clean:
	rm -rf out .pytest_cache .ruff_cache build dist *.egg-info
