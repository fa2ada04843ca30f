# stiffbayes: `make demo`, `make test`, `make bench`. Each creates .venv and installs on first use.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench install clean browser

# The report test renders the HTML report in headless Chromium (Debian package).
browser:
	@command -v chromium >/dev/null 2>&1 || { \
	  if [ "$$(id -u)" = 0 ]; then \
	    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium) >/dev/null; \
	  else echo "make: the report test needs Debian's chromium: sudo apt-get install chromium" >&2; exit 1; fi; }

# The install compiles the CPU kernel of jacobian_base against jaxlib's FFI headers:
# jaxlib (pinned in pyproject.toml, a runtime dependency anyway) goes in first and the
# package is built against it, instead of in an isolated build environment.
JAXLIB_PIN = $(shell grep -o '"jaxlib==[^"]*"' pyproject.toml | head -1 | tr -d '"')

$(STAMP): pyproject.toml setup.py src/stiffbayes/kinematics/_kinematics_cpu.cc
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q 'setuptools>=77' wheel '$(JAXLIB_PIN)'
	$(BIN)/python -m pip install -q --no-build-isolation -e '.[dev]'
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
