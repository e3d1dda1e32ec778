# Two set-up commands on a fresh machine: `make demo` and `make test` (each creates .venv).
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test bench clean-venv system-deps lerobot-env

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

# LeRobot itself, for the tests that load our exports, in an isolated folder beside the venv (its
# torch pin conflicts with ours; tools/lerobot-env.sh says how). The export's own packages are in dev.
LEROBOT_STAMP := $(VENV)/.lerobot-env
$(LEROBOT_STAMP): $(STAMP) tools/lerobot-env.sh
	bash tools/lerobot-env.sh $(PY) $(VENV)/lerobot-env
	touch $(LEROBOT_STAMP)

lerobot-env: $(LEROBOT_STAMP)

demo: $(STAMP)
	$(VENV)/bin/dexwild demo

system-deps:
	@bash tools/system-deps.sh

# Two workers, a test file each at a time (module fixtures stay in one process): many tests wait on
# real processes, sockets and devices' rates, so two run in about 40% of the time of one. Then the
# `realtime` tests alone: a recording judged under the other worker's load failed for a stalled
# stream (a glove gap of 0.26 s) in one fresh-clone run of three.
test: $(STAMP) system-deps
	$(PY) -m pytest -q -n 2 --dist loadfile -m "not realtime"
	$(PY) -m pytest -q -m realtime

bench: $(STAMP)
	$(PY) benchmarks/bench_recorder.py

clean-venv:
	rm -rf $(VENV)
