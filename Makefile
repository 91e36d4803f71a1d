# Two commands are the whole set-up: `make demo` and `make test`. Each creates the
# virtual environment when it is missing or older than pyproject.toml.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.bldgctl-installed

.PHONY: demo test lint typecheck check bench clean chromium constraints

# constraints.txt pins every dependency's version (tools/refresh_constraints.py).
$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	# torch first, pinned to the local CPU wheel, so no resolver pulls a CUDA build.
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -e '.[dev,postgres]' -c constraints.txt
	# The reference solver declares numpy<2; install it without its dependencies.
	$(BIN)/python -m pip install -q --no-deps mpc==0.0.6
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/bldgctl serve --demo

# The dashboard's browser tests drive Debian's Chromium. Install it only where that is
# possible (root, apt-get); elsewhere those tests skip and say why.
chromium:
	@if [ ! -x /usr/bin/chromium ] && command -v apt-get >/dev/null 2>&1 && [ "$$(id -u)" = 0 ]; then \
	  echo "installing chromium for the browser tests"; \
	  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null) \
	    || echo "chromium could not be installed: the browser tests will skip"; \
	fi

test: $(STAMP) chromium
	$(BIN)/ruff check controller service tests bench
	$(BIN)/lint-imports
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check controller service tests bench
	$(BIN)/lint-imports
	$(BIN)/ruff format --check controller service tests bench

typecheck: $(STAMP)
	$(BIN)/mypy

check: lint typecheck test

# After upgrading dependencies in the venv and passing the tests: pin what is installed.
constraints: $(STAMP)
	$(BIN)/python tools/refresh_constraints.py

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
