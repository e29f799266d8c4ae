# edgerecon: the two set-up commands are `make demo` and `make test`; each installs what it needs.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
OUT ?= out/demo
PYTEST_ARGS ?=
export OPENBLAS_NUM_THREADS ?= 1
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)

.PHONY: deps venv demo test test-deps test-compose test-overload lint format clean

# Open3D's wheels link against libusb-1.0 from Debian.
deps:
	@if ! /sbin/ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then \
	  echo "installing Debian package libusb-1.0-0"; \
	  $(SUDO) apt-get install -y -qq libusb-1.0-0 >/dev/null 2>&1 || \
	  { $(SUDO) apt-get update -qq && $(SUDO) apt-get install -y -qq libusb-1.0-0; }; \
	fi

$(BIN)/.installed: pyproject.toml
	@[ -x $(BIN)/python ] || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test]'
	@touch $@

venv: deps $(BIN)/.installed

demo: venv
	$(BIN)/edgerecon demo --out $(OUT)

# Browser tests (report.html, the live view) take screenshots with Debian's Chromium.
test-deps:
	@command -v chromium >/dev/null 2>&1 || { echo "installing Debian package chromium"; \
	  $(SUDO) env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null 2>&1 || \
	  { $(SUDO) apt-get update -qq && $(SUDO) env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium; }; }

test: venv test-deps
	$(BIN)/python -m pytest $(PYTEST_ARGS)

# 8 edges in real time for 5 minutes against one cloud (about 8 minutes; also part of `make test`).
test-overload: venv
	$(BIN)/python -m pytest tests/test_overload.py -m overload -s $(PYTEST_ARGS)

# The docker compose bench (installs docker.io/docker-compose/debootstrap, starts dockerd).
test-compose: venv
	$(BIN)/python -m pytest tests/compose -m compose $(PYTEST_ARGS)

lint: venv
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: venv
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

clean:
	rm -rf $(VENV) out build *.egg-info .pytest_cache .ruff_cache
