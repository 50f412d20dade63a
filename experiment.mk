# The experiment's make rules, generated from a config's plan (see rgdagger/experiment/).
# Driven from the Makefile: `make experiment`, `make iter ALGO=rg N=3`, `make report`, ...
CONFIG ?= configs/quick.toml
RUNS ?= runs
PY ?= .venv/bin/python
export RERUN_ANALYTICS := off
RUN_DIR := $(RUNS)/$(basename $(notdir $(CONFIG)))

# A failed command leaves no half target behind (the stages also write to temporary names).
.DELETE_ON_ERROR:

include $(RUN_DIR)/targets.mk

$(RUN_DIR)/targets.mk: $(CONFIG) $(wildcard rgdagger/experiment/plan.py rgdagger/experiment/makefile.py)
	$(PY) -m rgdagger.experiment makefile --config $(CONFIG) --set experiment.runs_dir=$(RUNS) --out $@
