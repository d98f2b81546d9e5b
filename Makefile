# Two entry points: `make demo` (set up + run the main job), `make test` (set up + run the tests).
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test setup browser clean policy compose-check

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# torch first and pinned: an unpinned torch pulls a multi-GB CUDA build.
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[test,cluster]'
	touch $(STAMP)

setup: $(STAMP)

# Debian chromium for the browser tests (playwright drives it; never `playwright install`).
browser:
	bash scripts/setup-browser.sh

# The main job: the whole stack (router, sim, planner, shipped SAC policy, fuzzy, dashboard, API)
# on the S2 factory floor, driving robot 0 through 5 of its 33 tasks drawn by seed 0 (not picked by outcome),
# each from its own start; one line per task and a total; exits 0 when every service stayed up and most were reached.
demo: $(STAMP)
	$(BIN)/swervenav up --scenario S2 --tour 5

# How services/policy/trained was produced (about 23 + 42 min; reproduces its policy.pt bit for bit: see its MODEL_CARD.md),
# from the two recipe files in services/policy/recipes: the clone (clone.yaml, run by the imitation experiment's code:
# a mode-head DWA clone with DAgger through the safety shield, the best of 3 fits), then SAC fine-tuned from it
# (shipped.yaml). Copy runs/policy's policy.pt, policy.json, config.json, metrics.csv and curves.png into services/policy/trained.
policy: $(STAMP)
	$(BIN)/python -m experiments.imitation clone --config services/policy/recipes/clone.yaml --out runs/clone
	$(BIN)/swervenav train --config services/policy/recipes/shipped.yaml --out runs/policy --force

# After the suite: compose.yaml and the Dockerfile built and run for real in podman
# (docs/compose.md); it reuses the base image and the build cache, so a repeat is short.
test: $(STAMP) browser
	$(BIN)/python -m pytest -q
	$(BIN)/python scripts/compose_check.py

# Build the image, start compose.yaml (podman-compose), drive robot 0 to S1 task 0 through
# the API, tear down; exits 0 on arrival. Skips only where no container engine can be installed.
compose-check: $(STAMP)
	$(BIN)/python scripts/compose_check.py

clean:
	rm -rf $(VENV) build *.egg-info
