# stiffbayes: `make demo`, `make test`, `make bench`. Each creates .venv and installs on first use.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench install clean browser lock lock-upgrade smoke-ranges

# The report test renders the HTML report in headless Chromium (Debian package).
browser:
	@command -v chromium >/dev/null 2>&1 || { \
	  if [ "$$(id -u)" = 0 ]; then \
	    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium) >/dev/null; \
	  else echo "make: the report test needs Debian's chromium: sudo apt-get install chromium" >&2; exit 1; fi; }

# The exact, tested set of every dependency is $(LOCK), generated from the ranges in
# pyproject.toml (`make lock`); `make` installs from it so that every run, CI's included,
# gets the same releases, while `pip install .` elsewhere resolves the ranges.
# The install compiles the CPU kernel of jacobian_base against jaxlib's FFI headers:
# the lock (jaxlib, setuptools and wheel in it) goes in first and the package is then
# built against that jaxlib, without an isolated build environment and without
# resolving anything again (--no-deps).
LOCK := requirements/lock.txt

$(STAMP): $(LOCK) pyproject.toml setup.py src/stiffbayes/kinematics/_kinematics_cpu.cc
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -r $(LOCK)
	$(BIN)/python -m pip install -q --no-build-isolation --no-deps -e .
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/stiffbayes demo --out demo-out

test: $(STAMP) browser
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	$(BIN)/python experiments/kinematics_benchmark.py

clean:
	rm -rf $(VENV) demo-out

# `make lock` regenerates $(LOCK) from pyproject.toml: the dependencies, the dev extra
# and the [build-system] requires, resolved for every platform and Python the package
# supports (uv's universal mode); releases already in the lock stay unless the ranges
# exclude them. `make lock-upgrade` moves everything to the newest release in range.
# uv (a pinned release) is installed on first use into build/uv.
UV_VERSION := 0.13.15
UV := build/uv/bin/uv
LOCK_CMD = $(PY) -c "import tomllib; print('\n'.join(tomllib.load(open('pyproject.toml', 'rb'))['build-system']['requires']))" \
	| $(UV) pip compile - pyproject.toml --extra dev --universal --quiet \
	  --custom-compile-command 'make lock  (or make lock-upgrade; inputs: pyproject.toml, its dev extra and [build-system] requires)' \
	  -o $(LOCK)

$(UV):
	$(PY) -m venv build/uv
	build/uv/bin/python -m pip install -q 'uv==$(UV_VERSION)'

lock: $(UV)
	$(LOCK_CMD)

lock-upgrade: $(UV)
	$(LOCK_CMD) --upgrade

# Install the package from its ranges alone (no lock) into a fresh venv in a temporary
# folder and run a smoke subset there: the ranges in pyproject.toml are tested, not guessed.
smoke-ranges: $(STAMP)
	STIFFBAYES_SMOKE_RANGES=1 $(BIN)/python -m pytest -q -rP -p no:cacheprovider tests/test_packaging.py
