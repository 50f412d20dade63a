# rgdagger: every stage is a command that reads files and writes files.
# `make demo` and `make test` set up what they need on their own.

PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
export RERUN_ANALYTICS := off
export PYTHONHASHSEED := 0

CONFIG ?= configs/quick.toml
RUNS   ?= runs
ALGO   ?= rg
N      ?= 1
EXECUTOR ?= make
RAY_ADDRESS ?=
EXPERIMENT = $(MAKE) --no-print-directory -f experiment.mk CONFIG=$(CONFIG) RUNS=$(RUNS) PY=$(PY)

.PHONY: setup test lint demo bench clean experiment iter report replay look docs

setup: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --upgrade --quiet pip
	$(PY) -m pip install --quiet -c constraints.txt -e '.[dev,human,carracing]'
	touch $(STAMP)

# ruff; the dependency arrows (import-linter's contract in pyproject.toml); mypy on the package.
lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(PY) tools/package_tree.py imports
	$(PY) tools/package_tree.py types

test: $(STAMP) lint
	$(VENV)/bin/pytest

# The quick experiment, end to end: every algorithm, its report and its Rerun replays.
demo: $(STAMP)
	$(EXPERIMENT) -j2 CONFIG=configs/quick.toml experiment report replay
	@echo
	@echo "report:  $(RUNS)/quick/report/report.md (tables in report/tables, plots in report/plots)"
	@echo "replay:  rerun $(RUNS)/quick/replay/rg_seed0.rrd"
	-@$(PY) -m rgdagger.evaluate.docs --check $(RUNS)/quick

# Every algorithm, iteration and seed of CONFIG, then its report. EXECUTOR=ray runs the same
# plan on Ray: a local one, or the cluster at RAY_ADDRESS (auto, HOST:PORT, ray://HOST:PORT).
experiment: $(STAMP)
ifeq ($(EXECUTOR),ray)
	$(PY) -m rgdagger.experiment run --config $(CONFIG) --set experiment.runs_dir=$(RUNS) \
		--executor ray $(if $(RAY_ADDRESS),--address $(RAY_ADDRESS)) experiment report
else
	$(EXPERIMENT) -j2 experiment report
endif

# One iteration of one algorithm (and everything it needs): make iter ALGO=rg N=3
iter: $(STAMP)
	@$(PY) -m rgdagger.experiment plan --config $(CONFIG) --set experiment.runs_dir=$(RUNS) iter-$(ALGO)-$(N) >/dev/null
	$(EXPERIMENT) -j2 iter-$(ALGO)-$(N)

report: $(STAMP)
	$(EXPERIMENT) report

replay: $(STAMP)
	$(EXPERIMENT) replay

# The README's result blocks (between <!-- results:NAME:begin/end --> comments) and the
# pictures in docs/images, regenerated from a run folder: make docs [DOCS_RUN=runs/quick]
DOCS_RUN ?= $(RUNS)/quick
docs: $(STAMP)
	$(PY) -m rgdagger.evaluate.docs $(DOCS_RUN)

# A look at the simulator: driver-view contact sheet and top-down maps.
look: $(STAMP)
	$(PY) -m rgdagger.collect.demo --out out/look

bench: $(STAMP)
	$(PY) -m bench

clean:
	rm -rf out .pytest_cache .ruff_cache build dist *.egg-info
