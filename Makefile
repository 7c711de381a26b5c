# The project's commands. `make test` and `make demo` set everything up from nothing.
VENV ?= .venv
PY := $(VENV)/bin/python
BIN := $(VENV)/bin
STAMP := $(VENV)/.overlay-setup
DEFAULT := bags/default
OUT ?= out

.PHONY: setup test test-core demo bench bag clean

setup: $(STAMP)

$(STAMP): requirements.txt setup.py msg_defs/CMakeLists.txt $(wildcard msg_defs/msg/*.msg) scripts/setup_env.sh
	scripts/setup_env.sh $(VENV)
	touch $@

test: setup
	$(PY) -m pytest

test-core: setup
	$(PY) -m pytest test/core

# The main job: replay the bundled surgery through the graph, then report on it.
demo: setup
	rm -rf $(OUT)/demo $(OUT)/demo_report
	$(BIN)/overlay-launch --bag $(DEFAULT)/bag --case $(DEFAULT)/case/case.yaml --record $(OUT)/demo
	$(BIN)/overlay-report --run $(OUT)/demo --case $(DEFAULT)/case/case.yaml --out $(OUT)/demo_report --video

bench: setup
	$(PY) bench/graph_latency.py --bag $(DEFAULT)/bag --case $(DEFAULT)/case/case.yaml --out $(OUT)/bench

# Regenerate the bundled default surgery (about ten minutes on two cores).
bag: setup
	rm -rf $(DEFAULT)/bag $(DEFAULT)/case
	$(BIN)/overlay-make-surgery --out $(DEFAULT) --seconds 10 --jpeg-quality 70

clean:
	rm -rf build $(OUT) .pytest_cache
