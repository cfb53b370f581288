# relight: `make demo` and `make test` do all the set-up on a fresh Debian machine.
# Python packages come from the lock (requirements.lock, requirements-build.lock): exactly the
# tested versions. `make lock` refreshes the lock on purpose.
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
PYTHON ?= python3
LOCK       := requirements.lock
TOOLS_LOCK := requirements-tools.lock
TOOLS_VENV ?= .venv-tools
BUILD_LOCK := requirements-build.lock
LOCK_VENV  ?= /tmp/relight-lock-venv
WHEEL_VENV ?= /tmp/relight-wheel-venv
WHEEL_OUT  ?= /tmp/relight-wheel-out
DEMO_OUT ?= demo-out
LLVM   := /usr/lib/x86_64-linux-gnu/libLLVM-19.so
export DRJIT_LIBLLVM_PATH ?= $(wildcard $(LLVM))

.PHONY: setup system-packages demo test lint typecheck format bench clean lock wheel-check tools

# Debian packages: libusb for Open3D, LLVM 19 for Mitsuba's fast variant (tests only),
# chromium for the web app's browser tests (tests/test_webapp.py; Playwright drives it).
system-packages:
	@if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	  if ! dpkg -s libusb-1.0-0 >/dev/null 2>&1 || ! dpkg -s libllvm19 >/dev/null 2>&1 \
	      || ! dpkg -s chromium >/dev/null 2>&1; then \
	    echo "installing Debian packages: libusb-1.0-0 libllvm19 chromium"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 libllvm19 chromium >/dev/null \
	      || DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null; \
	  fi; \
	elif ! ldconfig -p 2>/dev/null | grep -q libusb-1.0; then \
	  echo "warning: libusb-1.0-0 missing (Open3D needs it); install it as root"; \
	fi

# Exactly the locked set (no resolution), the project editable on top; `pip check` fails if
# the lock no longer satisfies pyproject.toml. Re-run only when one of the three changed.
$(STAMP): pyproject.toml $(LOCK) $(BUILD_LOCK)
	@$(MAKE) --no-print-directory system-packages
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q -c $(LOCK) pip
	$(PY) -m pip install -q --no-deps -r $(LOCK) --build-constraint $(BUILD_LOCK) -e .
	@$(PY) -m pip check || { echo "$(LOCK) does not satisfy pyproject.toml: run make lock"; exit 1; }
	@touch $(STAMP)

setup: $(STAMP)

demo: setup
	@$(VENV)/bin/relight run examples/demo-room/bundle --out $(DEMO_OUT) --cache $(DEMO_OUT)/.cache; \
	  rc=$$?; if [ $$rc -eq 3 ]; then echo "demo incomplete: the stages listed above are not implemented yet"; elif [ $$rc -ne 0 ]; then exit $$rc; fi

lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

format: setup
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

typecheck: setup
	$(VENV)/bin/mypy --config-file mypy.ini relight/pipeline relight/service

test: setup tools lint typecheck
	$(VENV)/bin/pytest -q -ra

# A separate venv for openapi-python-client (its httpx < 0.29 conflicts with the project's
# lock): exactly requirements-tools.lock; tests/test_service_client.py runs it from there.
$(TOOLS_VENV)/.installed-stamp: $(TOOLS_LOCK)
	@test -x $(TOOLS_VENV)/bin/python || $(PYTHON) -m venv $(TOOLS_VENV)
	$(TOOLS_VENV)/bin/python -m pip install -q --no-deps -r $(TOOLS_LOCK)
	@$(TOOLS_VENV)/bin/python -m pip check
	@touch $@

tools: $(TOOLS_VENV)/.installed-stamp

bench: setup
	for b in bench/*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

clean:
	rm -rf $(DEMO_OUT) .pytest_cache .ruff_cache

# Refresh the lock on purpose: resolve pyproject.toml afresh in a scratch venv and pin what it
# installed (and the setuptools that built the project). Then `make test`, and commit the lock.
lock:
	rm -rf $(LOCK_VENV)
	$(PYTHON) -m venv $(LOCK_VENV)
	$(LOCK_VENV)/bin/pip install -q --upgrade pip
	$(LOCK_VENV)/bin/pip install -q -e ".[dev]"
	@{ echo "# $(LOCK): every distribution of the tested environment, pinned (pip freeze --all"; \
	  echo "# of a fresh venv holding pip install -e \".[dev]\", without the project). Written by"; \
	  echo "# make lock; make setup (so make demo, make test, .ci/run) installs exactly this set."; \
	  $(LOCK_VENV)/bin/pip freeze --all --exclude-editable; } > $(LOCK).new
	@{ echo "# $(BUILD_LOCK): the setuptools that builds the project (pip's isolated build"; \
	  echo "# environment). Written by make lock."; \
	  $(LOCK_VENV)/bin/python -I -c "from importlib.metadata import distribution as d; \
	    print('setuptools==' + d('relight').read_text('WHEEL').split('setuptools (')[1].split(')')[0])"; \
	  } > $(BUILD_LOCK).new
	mv $(LOCK).new $(LOCK) && mv $(BUILD_LOCK).new $(BUILD_LOCK)
	rm -rf $(LOCK_VENV)
	@echo "$(LOCK) and $(BUILD_LOCK) refreshed: run make test, then commit them"

# The package as users get it: a wheel (not editable) in a scratch venv, the runtime
# dependencies from the lock, run from outside the checkout.
wheel-check:
	rm -rf $(WHEEL_VENV) $(WHEEL_OUT)
	$(PYTHON) -m venv $(WHEEL_VENV)
	$(WHEEL_VENV)/bin/pip install -q -c $(LOCK) pip
	$(WHEEL_VENV)/bin/pip install -q -c $(LOCK) --build-constraint $(BUILD_LOCK) .
	cd /tmp && $(WHEEL_VENV)/bin/relight options >/dev/null
	cd /tmp && $(WHEEL_VENV)/bin/relight plan $(CURDIR)/examples/demo-room/bundle
	cd /tmp && $(WHEEL_VENV)/bin/relight run $(CURDIR)/examples/demo-room/bundle --out $(WHEEL_OUT) \
	  --cache $(WHEEL_OUT)/.cache
	@echo "wheel-check: the installed relight works outside the checkout ($(WHEEL_OUT))"
