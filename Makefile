# The README's commands: `make demo`, `make e2e` and `make test`. All set up .venv on first use.
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
PYTEST_ARGS ?=

.PHONY: demo e2e test test-main test-vllm setup lint clean

setup: $(STAMP)

# pip picks torch/torchvision from the machine's own index or PyPI; the ranges in pyproject.toml
# admit the locally provided 2.14.1 / 0.29.1.
$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip setuptools wheel
	$(PY) -m pip install --quiet -e ".[dev]"
	touch $(STAMP)

demo: $(STAMP)
	$(PY) jobs/distill.py $(ARGS)

# prepare -> distill -> train -> evaluate on the demo data, each stage as `python jobs/<job>.py` (infra/e2e.py).
e2e: $(STAMP)
	$(PY) infra/e2e.py $(ARGS)

test: lint test-main test-vllm

# -rs lists every skip with its reason, --durations=15 the 15 slowest tests.
# infra/setup-test-deps.sh: system packages some tests need (chromium for the report tests), only when missing.
test-main: $(STAMP)
	bash infra/setup-test-deps.sh
	$(PY) -m pytest tests -q -rs --durations=15 $(PYTEST_ARGS)

# vLLM needs its own environment (it pins another torch and transformers): see infra/setup-vllm-env.sh.
test-vllm: $(STAMP)
	bash infra/setup-vllm-env.sh
	.venv-vllm/bin/python -m pytest tests/vllm -q -rs --durations=15 -p no:cacheprovider $(PYTEST_ARGS)

lint: $(STAMP)
	$(VENV)/bin/ruff check platform pipelines benchmarks jobs tests infra
	$(VENV)/bin/lint-imports --no-cache

clean:
	rm -rf runs .pytest_cache
