# lapclip: two set-up commands. Each creates/updates .venv (Python 3.11) and the pinned stack itself.
#   make demo   the main job: the whole clipping procedure in simulation (writes out/demo/)
#   make test   the whole test suite
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.lapclip-installed
export DRAKE_DEPRECATION_RUNTIME_SEVERITY := error

.PHONY: demo test test-fast bench kernels train-data system-packages clean-venv franka-sim

$(PY):
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "error: $(PYTHON) not found (lapclip needs Python 3.11)"; exit 1; }
	$(PYTHON) -m venv $(VENV)

# System packages: open3d needs libusb-1.0-0; `lapclip diagram --svg` needs graphviz's dot; the
# operator-screen tests drive Debian's chromium through chromium-driver; the operator page's network test
# uses iproute2 (ip netns, ss); ptnet's native kernels build with g++ and ninja.
system-packages:
	@missing=""; \
	dpkg -s libusb-1.0-0 >/dev/null 2>&1 || missing="$$missing libusb-1.0-0"; \
	command -v dot >/dev/null 2>&1 || missing="$$missing graphviz"; \
	optional=""; \
	command -v chromium >/dev/null 2>&1 || optional="$$optional chromium"; \
	command -v chromedriver >/dev/null 2>&1 || optional="$$optional chromium-driver"; \
	command -v ip >/dev/null 2>&1 || optional="$$optional iproute2"; \
	command -v g++ >/dev/null 2>&1 || optional="$$optional g++"; \
	command -v ninja >/dev/null 2>&1 || optional="$$optional ninja-build"; \
	if [ -n "$$missing$$optional" ]; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    echo "installing system packages:$$missing$$optional"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing $$optional >/dev/null; \
	  elif [ -n "$$missing" ]; then \
	    echo "error: missing system packages:$$missing (install them: sudo apt-get install$$missing)"; exit 1; \
	  else echo "note: without$$optional some operator-screen, network or native-kernel tests skip (sudo apt-get install$$optional)"; fi; \
	fi

$(STAMP): $(PY) pyproject.toml constraints.txt
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c constraints.txt -e '.[test,franka]'
	touch $(STAMP)

# ptnet's native CPU kernels, built once per machine and source (about a minute; a no-op when built; without a
# compiler the segmenter uses torch's operators, which compute the same).
kernels: $(STAMP)
	-@$(PY) -m lapclip.systems.native

# franka-sim (the FCI server the driver is tested against) pins numpy 1.26.4 and mujoco < 3.3, so it
# gets its own venv. If it cannot be installed, the franka-sim tests skip and say why (pytest -rs).
SIMVENV := .venv-franka-sim
SIMSTAMP := $(SIMVENV)/.lapclip-installed
franka-sim: $(SIMSTAMP)
$(SIMSTAMP): tests/franka_sim/requirements.txt
	@command -v $(PYTHON) >/dev/null 2>&1 && $(PYTHON) -m venv $(SIMVENV) && \
	$(SIMVENV)/bin/python -m pip install -q -r tests/franka_sim/requirements.txt && touch $(SIMSTAMP) || \
	echo "note: franka-sim could not be installed into $(SIMVENV): its tests will be skipped"

demo: system-packages $(STAMP) kernels
	$(VENV)/bin/lapclip simulate --scenario Sim --out out/demo --overwrite

test: system-packages $(STAMP) $(SIMSTAMP) kernels
	$(VENV)/bin/ruff check systems diagrams models tests
	$(PY) -m pytest -q -rs --durations=15

test-fast: system-packages $(STAMP) kernels
	$(PY) -m pytest -q -m "not slow"

bench: system-packages $(STAMP) kernels
	$(VENV)/bin/lapclip bench --json out/bench.json

clean-venv:
	rm -rf $(VENV) $(SIMVENV)
