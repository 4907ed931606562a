# The two set-up commands: `make demo` (the main job end to end) and `make test` (lint, types, tests).
# Both build the virtual environment at .venv on first use and reuse it after.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DEMO_DIR ?= runs/demo

.PHONY: demo test lint docs bench clean browser image image-test

# the dashboard tests drive Debian's chromium through its chromedriver; installed where missing (root, as on CI)
browser:
	command -v chromium >/dev/null && command -v chromedriver >/dev/null || \
	  { $(if $(filter 0,$(shell id -u)),,sudo) apt-get update -qq && \
	    DEBIAN_FRONTEND=noninteractive $(if $(filter 0,$(shell id -u)),,sudo) apt-get install -y -qq \
	    --no-install-recommends chromium chromium-driver; }

$(STAMP): pyproject.toml constraints/dev.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -c constraints/dev.txt -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/caesar demo --out $(DEMO_DIR)

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy schemas pipeline service workers

# the docs site (dead links and pages left out of the nav fail it) and the figures against their result files
docs: $(STAMP)
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict --quiet --site-dir site
	$(BIN)/python benchmarks/render.py --check

test: lint browser docs
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_synth.py
	$(BIN)/python benchmarks/bench_sparse_conv.py

# the container image (docker/Dockerfile): docker build, or buildah without a Docker daemon; then run in the image
image:
	docker/image.sh build

image-test:
	docker/image.sh test

clean:
	rm -rf $(VENV) runs site
