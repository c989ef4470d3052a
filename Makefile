# The README's commands: `make demo`, `make e2e` and `make test`. All set up .venv on first use, then
# run their work with no network but loopback (infra/offline.sh: a network namespace with only `lo`;
# OFFLINE=0 keeps the machine's network, e.g. for a model from the Hugging Face Hub).
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
PYTEST_ARGS ?=
OFFLINE ?= 1
OFFLINE_RUN := OFFLINE=$(OFFLINE) bash infra/offline.sh
# mkdocs-material's notice about MkDocs 2.0 is not about this site.
MKDOCS := NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs

.PHONY: demo e2e test test-main test-vllm test-deps vllm-env run-main run-vllm setup lint docs clean

setup: $(STAMP)

# pip picks torch/torchvision from the machine's own index or PyPI; the ranges in pyproject.toml
# admit the locally provided 2.14.1 / 0.29.1.
$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip setuptools wheel
	$(PY) -m pip install --quiet -e ".[dev]"
	touch $(STAMP)

demo: $(STAMP)
	$(OFFLINE_RUN) $(PY) jobs/distill.py $(ARGS)

# prepare -> distill -> export -> train -> evaluate on the demo data, each stage as `python jobs/<job>.py` (infra/e2e.py).
e2e: $(STAMP)
	$(OFFLINE_RUN) $(PY) infra/e2e.py $(ARGS)

# Everything is installed first (with the network), then both suites run in one offline namespace
# (-k: the vLLM phase runs, and prints its counts, even when the main one failed).
test: lint test-deps vllm-env
	$(OFFLINE_RUN) $(MAKE) -k --no-print-directory run-main run-vllm

test-main: test-deps
	$(OFFLINE_RUN) $(MAKE) --no-print-directory run-main

test-vllm: vllm-env
	$(OFFLINE_RUN) $(MAKE) --no-print-directory run-vllm

# System packages some tests need (chromium for the report tests), only when missing.
test-deps: $(STAMP)
	bash infra/setup-test-deps.sh

# vLLM needs its own environment (it pins another torch and transformers): see infra/setup-vllm-env.sh.
vllm-env: $(STAMP)
	bash infra/setup-vllm-env.sh

# The two phases, without setup (they run offline). -rs lists every skip with its reason, --durations=15
# the 15 slowest tests; pytest's last line counts the phase's tests and skips. The main run does not
# collect tests/vllm (tests/conftest.py); CI=true fails a phase on a skip outside the allowlist
# (tests/support/skip_policy.py).
run-main:
	@echo "== main suite (.venv): pytest tests"
	$(PY) -m pytest tests -q -rs --durations=15 $(PYTEST_ARGS)

run-vllm:
	@echo "== vLLM suite (.venv-vllm): pytest tests/vllm"
	SELFREVISION_MAIN_PYTHON=$(abspath $(PY)) .venv-vllm/bin/python -m pytest tests/vllm -q -rs --durations=15 -p no:cacheprovider $(PYTEST_ARGS)

lint: $(STAMP)
	$(VENV)/bin/ruff check platform pipelines benchmarks jobs tests infra docs
	$(VENV)/bin/lint-imports --no-cache
	site=$$(mktemp -d) && $(MKDOCS) build --strict --quiet --site-dir $$site; rc=$$?; rm -rf $$site; exit $$rc

# The documentation site (mkdocs.yml, docs/) into site/; it builds offline (no web fonts, no fetches).
docs: $(STAMP)
	$(MKDOCS) build --strict --site-dir site

clean:
	rm -rf runs .pytest_cache site
