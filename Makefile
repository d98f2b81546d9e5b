# Two entry points: `make demo` (set up + run the main job), `make test` (set up + run the tests).
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test setup browser clean policy

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# torch first and pinned: an unpinned torch pulls a multi-GB CUDA build.
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[test]'
	touch $(STAMP)

setup: $(STAMP)

# Debian chromium for the browser tests (playwright drives it; never `playwright install`).
browser:
	bash scripts/setup-browser.sh

# The main job: the whole stack (router, sim, planner, shipped SAC policy, fuzzy, dashboard, API)
# on the S2 factory floor, driving robot 0 to task 5; exits 0 on arrival.
demo: $(STAMP)
	$(BIN)/swervenav up --scenario S2 --task 5

# How services/policy/trained was produced (about 23 + 42 min; re-run end to end 2026-12-17, reproducing its policy.pt bit for bit, see the README): a mode-head DWA clone with
# DAgger through the safety shield, labelled by DWA with a 0.25 m margin, the best of 3 fits on validation routes, then SAC fine-tuned from it. Copy runs/policy's
# policy.pt, policy.json, config.json, metrics.csv and curves.png into services/policy/trained.
policy: $(STAMP)
	$(BIN)/python -m experiments.imitation clone --out runs/clone --velocity-in-state --steer-in-state --shield --dagger 6 --steps 8000 --seed 0 \
		--expert-margin 0.25 --mode-head --select 3
	$(BIN)/swervenav train --init-actor runs/clone --routes 1 --min-dwell 2 --learning-starts 16000 --critic-warmup 5000 \
		--init-alpha 0.01 --prior-weight 5 --episodes 2459 --max-updates 53186 --seed 0 --out runs/policy --force

test: $(STAMP) browser
	$(BIN)/python -m pytest -q

clean:
	rm -rf $(VENV) build *.egg-info
