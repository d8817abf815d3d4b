# Endo3R: `make help` lists every target. Targets that need the environment create `.venv` on first use.
#
# Which Python runs the targets:
#   (default)          $(VENV)/bin/python; make creates $(VENV) and installs the project editable with its dev extras
#                      into it, once, and again only when pyproject.toml or setup.py change in content
#   VENV=dir           the same with another folder (an existing venv gets the project installed into it once)
#   PY=/path/python    an environment you manage: make runs that interpreter and never installs into it
#   VENV_PYTHON=python3.11  the interpreter make creates $(VENV) with (default python3; the project needs 3.10-3.12);
#                      given on the command line, make refuses a $(VENV) another Python version made
MIX ?= synthetic
EXP ?= $(MIX)
ARGS ?=
VENV ?= .venv
VENV_PYTHON ?= python3
# A PY given on the command line or in the environment names the user's own environment: make must not pip-install
# into it, nor keep a stamp for it in a venv it did not create.
ifeq ($(origin PY),undefined)
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
else
STAMP :=
endif

.DEFAULT_GOAL := help
.PHONY: help install test test-all lint format check-data prepare-data status gc train eval report reconstruct export view demo demo-weights bench clean-cache

help: ## list every target with one line each
	@if [ -t 1 ]; then on=$$(printf '\033[36m'); off=$$(printf '\033[0m'); else on=; off=; fi; \
	grep -hE '^[a-zA-Z_-]+:.*?## ' $(MAKEFILE_LIST) | awk -v on="$$on" -v off="$$off" 'BEGIN {FS = ":.*?## "}; {printf "  %s%-14s%s %s\n", on, $$1, off, $$2}'
	@echo "  variables: MIX=$(MIX) EXP=$(EXP) ARGS='key=value ...'"
	@echo "  python:    $(PY)$(if $(STAMP), (make installs the project into $(VENV) when needed; VENV=dir for another venv), (PY= given: your environment, make installs nothing))"

# The stamp holds a checksum of the packaging files: a newer mtime with the same content (a checkout, a touch) only
# refreshes the stamp, so the editable install reruns only when the dependencies or packages really changed.
ifdef STAMP
# A VENV_PYTHON on the command line is checked against $(VENV) at every run, not only when the stamp is out of date.
ifeq ($(origin VENV_PYTHON),command line)
$(STAMP): FORCE
endif
$(STAMP): pyproject.toml setup.py
	@if [ "$(origin VENV_PYTHON)" = "command line" ] && ! command -v $(VENV_PYTHON) >/dev/null; then \
	  echo "VENV_PYTHON=$(VENV_PYTHON): no such interpreter on PATH (e.g. VENV_PYTHON=python3.11)" >&2; exit 2; fi
	@if [ -x $(PY) ] && [ "$(origin VENV_PYTHON)" = "command line" ]; then \
	  v() { "$$1" -c 'import sys; print("%d.%d" % sys.version_info[:2])'; }; \
	  if [ "$$(v $(PY))" != "$$(v $(VENV_PYTHON))" ]; then \
	    echo "$(VENV) runs Python $$(v $(PY)), not VENV_PYTHON=$(VENV_PYTHON)'s $$(v $(VENV_PYTHON)): delete it (rm -rf $(VENV)) and rerun" >&2; exit 2; fi; fi
	@test -x $(PY) || $(VENV_PYTHON) -m venv $(VENV)
	@sum=$$(cat pyproject.toml setup.py | cksum); \
	if [ -f $@ ] && [ "$$(cat $@)" = "$$sum" ]; then touch $@; else \
	  echo "installing the project into $(VENV) (editable, dev extras)"; \
	  $(PY) -m pip install -q --upgrade pip && $(PY) -m pip install -q -e ".[dev]" && echo "$$sum" > $@; fi
endif

.PHONY: FORCE
FORCE:

install: $(STAMP) ## create the venv (.venv, or VENV=dir) and install the project with its dev extras (torch 2.14.1 + torchvision 0.29.1); with PY= it does nothing
	@$(if $(STAMP),:,echo "PY=$(PY) is an environment you manage: make installs nothing; there run $(PY) -m pip install -e '.[dev]'")

test: $(STAMP) ## run the fast test suite (what CI runs)
	$(PY) -m pytest -m "not slow and not gpu" -q $(ARGS)

test-all: $(STAMP) ## run every test, slow ones included
	$(PY) -m pytest -q $(ARGS)

lint: $(STAMP) ## ruff check
	$(PY) -m ruff check .

format: $(STAMP) ## ruff format + import sort
	$(PY) -m ruff format . && $(PY) -m ruff check --fix --select I .

check-data: $(STAMP) ## read-only check of the mix's raw datasets before a long prepare (exit 1 on problems): MIX=hybrid ARGS='frames=all'
	$(PY) -m endo3r.data.check $(if $(filter command line environment,$(origin MIX)),mix=$(MIX)) $(ARGS)

prepare-data: $(STAMP) ## run every data-prep stage the mix needs (cached, resumable): MIX=synthetic ARGS='--only optical_flow'
	$(PY) -m endo3r.cli prepare mix=$(MIX) $(ARGS)

status: $(STAMP) ## dataset x stage table: cached / partial k of n / stale (what changed) / missing
	$(PY) -m endo3r.cli status mix=$(MIX) $(ARGS)

gc: $(STAMP) ## list cache folders of old keys no mix or recorded prepare reaches; ARGS=--yes deletes them
	$(PY) -m endo3r.cli gc $(ARGS)

train: $(STAMP) ## train Endo3R on a mix into runs/<mix>/<exp> (EXP defaults to MIX); rerunning resumes (EXP=debug: tiny CPU run)
	$(PY) -m endo3r.training.train mix=$(MIX) exp=$(EXP) $(ARGS)

eval: $(STAMP) ## depth + pose protocols on a dataset: ARGS='dataset=scared_test ckpt=endo3r.pth protocol=all'
	$(PY) -m endo3r.evaluation.evaluate $(ARGS)

report: $(STAMP) ## the paper's depth / pose / FPS tables from eval runs: ARGS='outputs/eval/* --out table.md'
	$(PY) -m endo3r.evaluation.report $(ARGS)

reconstruct: $(STAMP) ## online reconstruction of a video or image folder: ARGS='input=clip.mp4 ckpt=...'
	$(PY) -m endo3r.reconstruct $(ARGS)

export: $(STAMP) ## a reconstruct out= folder to COLMAP / nerfstudio: ARGS='outputs/clip --to colmap,nerfstudio'
	$(PY) -m endo3r.export.scene $(ARGS)

view: $(STAMP) ## browse a reconstruct out= folder in 3D in the browser (viser): ARGS=outputs/demo
	$(PY) -m endo3r.export.view $(ARGS)

demo: $(STAMP) ## reconstruct a held-out synthetic clip with the trained tiny model (CPU, no downloads)
	$(PY) -m endo3r.demo $(ARGS)

demo-weights: $(STAMP) ## retrain the demo's tiny model into endo3r/assets/demo_tiny.pth (~10 min CPU)
	$(PY) -m endo3r.demo_train $(ARGS)

# The quick CPU benchmarks (minutes in all). Run by hand: bench/selfsup_demo.py (training runs, ~1 h),
# memory_ablation.py (~5 min), stereo_scale.py, writer.py, export.py, prepare_memory.py, and bench/gpu.sh on a GPU
# machine (it runs stream.py --model full, cameras.py, train_step.py and gpu_checks.py there).
BENCHES := engine synthetic prepare prepare_cache stream cameras realism sgbm_bias loader

# BENCH_OUT=dir writes the records there (<name>.json) instead of over the tracked ones in bench/results/.
BENCH_OUT ?=

bench: $(STAMP) ## the quick CPU benchmarks (BENCHES in the Makefile; JSON lines, also under bench/results/, or BENCH_OUT=dir); the others and bench/gpu.sh by hand
	@for b in $(BENCHES); do echo "== bench/$$b.py"; \
	  $(PY) bench/$$b.py $(if $(BENCH_OUT),--out $(BENCH_OUT)/$$b.json) || exit 1; done

# the same folder configs/prepare.yaml writes to: $$ENDO3R_CACHE when set, else ./cache
clean-cache: ## delete the cache folder (ENDO3R_CACHE when set, else cache/; asks first)
	@dir="$${ENDO3R_CACHE:-cache}"; \
	if [ ! -e "$$dir" ]; then echo "$$dir does not exist: nothing to delete"; exit 0; fi; \
	read -p "Delete everything under $$dir/ ? [y/N] " ans; \
	if [ "$$ans" = y ]; then rm -rf -- "$$dir" && echo "deleted $$dir/"; else echo "kept $$dir/"; fi
