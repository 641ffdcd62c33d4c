# Two entry points, both doing all set-up on a fresh machine: `make app` and `make test`; `make check` is the
# fast lane for daily work (lint and every test not marked slow or browser, under 5 minutes on 2 cores).
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

$(STAMP): pyproject.toml constraints.txt
	python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c constraints.txt -e ".[test]"
	touch $(STAMP)

.PHONY: install app check test browser bench screenshots figures results-doc controller
install: $(STAMP)

# `make app PLANT=my_plant.py`: the dashboard offers that file's class too (CTXCTRL_PLANTS, a list of class files
# separated by ':', is what every ctxctrl process reads: ctxctrl.plants.ENV_FILES).
app: $(STAMP)
	$(if $(filter %.py,$(PLANT)),CTXCTRL_PLANTS="$(abspath $(PLANT))") $(VENV)/bin/streamlit run app.py

check: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(PY) -m pytest -q -m "not slow and not browser"

test: $(STAMP) browser
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(PY) -m pytest

browser:
	@command -v chromium >/dev/null && command -v chromedriver >/dev/null || \
	  (apt-get update -qq && apt-get install -y -qq chromium chromium-driver >/dev/null)

bench: $(STAMP)
	$(PY) benchmarks/bench_simulate.py
	$(PY) benchmarks/bench_dashboard.py

# The README's dashboard screenshots (docs/screenshots/*.png), retaken by the two browser tests that take them
# (every page with a comparison and a benchmark, and a training run's live curves); `make test` writes its
# screenshots into a temporary folder and leaves the tree as it was.
SHOT_TESTS := every_page_renders_and_a_comparison or training_runs_in_the_background
screenshots: $(STAMP) browser
	CTXCTRL_SCREENSHOTS=$(CURDIR)/docs/screenshots $(PY) -m pytest -q -m browser tests/test_browser.py -k "$(SHOT_TESTS)"

# The README's static figures (docs/figures/*.png), drawn from the committed code by headless Chromium.
figures: $(STAMP) browser
	$(PY) docs/figures/make.py

# docs/results.md and the README's results table, from the committed results/evaluate/*/ (tests/test_docs.py
# regenerates both and compares: run it after re-running an evaluation).
results-doc: $(STAMP)
	$(PY) docs/make_results.py

# A shipped controller from scratch (checkpoints/<class>/README.md). PLANT=evaporator (default): the budget recipe
# every class gets (ctxctrl train --budget 60min, both cores), then stage 4 again with the scheduled integral gain
# (checkpoints/evaporator/schedule.toml); about 35 minutes on this 2-core CPU. PLANT=cstr: stages 1-3 of the
# curriculum, checkpoints/cstr/config.toml (about 6 minutes on one thread), then stage 3 again with the measured
# output in the token on 200-sample episodes, checkpoints/cstr/observe.toml (about 15 minutes on a quiet core), then
# the same for 300 more iterations on fresh batches (about 70 minutes on a shared machine, 30 on a quiet core), then
# once more on fresh batches with a fresh learning-rate schedule on both cores (2 ranks x 48 episodes, 20 minutes),
# then once more, skipping the updates of gradient spikes (max_grad_ratio; 12 minutes on a quiet machine), then the
# same once more on fresh batches (11 minutes).
# Any other class (a file or an installed one): its config.toml; or `ctxctrl train --plant X --budget 60min`.
PLANT ?= evaporator
CSTR_OBSERVE = $(VENV)/bin/ctxctrl train --config checkpoints/cstr/observe.toml --quiet
controller: $(STAMP)
ifeq ($(PLANT),evaporator)
	$(VENV)/bin/ctxctrl train --plant evaporator --budget 60min --out runs/evap-budget --quiet
	$(VENV)/bin/ctxctrl train --config checkpoints/evaporator/schedule.toml --init runs/evap-budget/controller.pt \
	  --ranks 2 --batch-size 64 --set 'model.observe=["y"]' --set seed=11 --out runs/evap-budget-schedule --quiet
else ifeq ($(PLANT),cstr)
	$(VENV)/bin/ctxctrl train --config checkpoints/cstr/config.toml --out runs/cstr-ship --quiet
	$(CSTR_OBSERVE) --init runs/cstr-ship/controller.pt --out runs/cstr-observe
	$(CSTR_OBSERVE) --init runs/cstr-observe/controller.pt --out runs/cstr-continue --set seed=6 \
	  --set stages.3.max_iters=300
	$(CSTR_OBSERVE) --init runs/cstr-continue/controller.pt --out runs/cstr-continue-2 --set seed=7 \
	  --set stages.3.max_iters=300 --ranks 2 --batch-size 48
	$(CSTR_OBSERVE) --init runs/cstr-continue-2/controller.pt --out runs/cstr-continue-3 --set seed=8 \
	  --set stages.3.max_iters=300 --set max_grad_ratio=20 --ranks 2 --batch-size 48
	$(CSTR_OBSERVE) --init runs/cstr-continue-3/controller.pt --out runs/cstr-continue-4 --set seed=9 \
	  --set stages.3.max_iters=300 --set max_grad_ratio=20 --ranks 2 --batch-size 48
else
	$(VENV)/bin/ctxctrl train --config checkpoints/$(PLANT)/config.toml --out runs/$(PLANT)-ship --quiet
endif
