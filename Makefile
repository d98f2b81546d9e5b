# Two entry points: `make demo` (set up + run the main job), `make test` (set up + run the tests).
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test setup browser clean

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
# on the S2 factory floor, driving robot 0 to task 29; exits 0 on arrival.
demo: $(STAMP)
	$(BIN)/swervenav up --scenario S2 --task 29

test: $(STAMP) browser
	$(BIN)/python -m pytest -q

clean:
	rm -rf $(VENV) build *.egg-info
