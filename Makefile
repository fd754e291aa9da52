# sean-together: `make demo` runs a complete simulated study session; `make test` runs every test.
# Both set up what they need when it is missing: the virtualenv, and (as root, through apt-get)
# the Debian packages the tests drive for real.

PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
NODE_DEPS := tests/node/node_modules/.package-lock.json

.PHONY: test lint demo setup system-deps clean bench fuzz soak

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[test]"
	@touch $(STAMP)

setup: $(STAMP)

# The independent MCAP reader (@mcap/core) the tests check recordings with.
$(NODE_DEPS): tests/node/package.json tests/node/package-lock.json
	cd tests/node && npm ci --no-audit --no-fund --loglevel=error

system-deps:
	@bash scripts/ensure-system-deps.sh

# Lint, format and types first (seconds); then the tests on both cores: most of them wait on
# real servers, browsers and ROS rather than compute. PYTEST_WORKERS=0 runs them in one process.
PYTEST_WORKERS ?= 2

lint: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .
	$(PY) -m mypy

test: $(STAMP) system-deps lint
	@$(MAKE) --no-print-directory $(NODE_DEPS)
	$(PY) -m pytest -n $(PYTEST_WORKERS) --dist loadscope

demo: $(STAMP)
	$(VENV)/bin/sean-together demo --data-dir data/demo

bench: $(STAMP)
	@for b in bench/[a-z]*.py; do [ $$b = bench/soak.py ] && continue; \
		echo "== $$b"; $(PY) $$b || exit 1; done

# The fuzz tests with many more examples than `make test` runs (minutes, not seconds).
fuzz: $(STAMP) system-deps
	@$(MAKE) --no-print-directory $(NODE_DEPS)
	SEAN_TOGETHER_FUZZ_EXAMPLES=2000 SEAN_TOGETHER_REST_FUZZ_EXAMPLES=100 \
		$(PY) -m pytest tests/test_fuzz_ws.py tests/test_rest_fuzz.py tests/test_wire_strict.py

# 20 concurrent sessions at realistic rates for 10 minutes (bench/soak.py; MINUTES=3 for less).
MINUTES ?= 10
soak: $(STAMP)
	$(PY) bench/soak.py --minutes $(MINUTES) --sessions 20

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis data
