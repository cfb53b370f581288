# relight: `make demo` and `make test` do all the set-up on a fresh Debian machine.
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
PYTHON ?= python3
DEMO_OUT ?= demo-out
LLVM   := /usr/lib/x86_64-linux-gnu/libLLVM-19.so
export DRJIT_LIBLLVM_PATH ?= $(wildcard $(LLVM))

.PHONY: setup system-packages demo test lint format bench clean

# Debian packages: libusb for Open3D, LLVM 19 for Mitsuba's fast variant (tests only).
system-packages:
	@if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	  if ! dpkg -s libusb-1.0-0 >/dev/null 2>&1 || ! dpkg -s libllvm19 >/dev/null 2>&1; then \
	    echo "installing Debian packages: libusb-1.0-0 libllvm19"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 libllvm19 >/dev/null \
	      || DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null; \
	  fi; \
	elif ! ldconfig -p 2>/dev/null | grep -q libusb-1.0; then \
	  echo "warning: libusb-1.0-0 missing (Open3D needs it); install it as root"; \
	fi

$(STAMP): pyproject.toml
	@$(MAKE) --no-print-directory system-packages
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e ".[dev]"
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

test: setup lint
	$(VENV)/bin/pytest -q -ra

bench: setup
	for b in bench/*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

clean:
	rm -rf $(DEMO_OUT) .pytest_cache .ruff_cache
