# nmr_formation: every target creates or refreshes the local virtual environment first.
#   make demo   - the paper's V in lockstep simulation time and the fleet's V in wall time, state and
#                 output feedback: recordings, summaries, reports
#   make test   - the whole test suite (what CI runs)
#   make bench  - benchmarks that print the figures quoted in README.md
VENV   ?= .venv
PYTHON ?= python3
PY     := $(VENV)/bin/python
export AMENT_PREFIX_PATH := $(abspath $(VENV))
export PYTHONDONTWRITEBYTECODE := 1
OUT    ?= out

.PHONY: venv install demo test bench clean

$(VENV)/.deps: requirements.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -r requirements.txt
	touch $@

# (re)install the package itself with its test extra, non-editable, so that data_files put the `ros2 run`
# launchers, the ament index marker and package.xml under the venv prefix.  pip resolves the dependencies
# against the pins (and fails if one is outside pyproject.toml's ranges); the source tree stays clean.
install: $(VENV)/.deps
	$(PY) -m pip install -q --no-build-isolation -r requirements.txt '.[test]'

venv: install

DEMO := config/v_formation.yaml
demo: install
	$(PY) -m nmr_formation.cli sim config/v_formation_paper.yaml --feedback state --out $(OUT)/sim_paper_state
	$(PY) -m nmr_formation.cli sim config/v_formation_paper.yaml --feedback output --out $(OUT)/sim_paper_output
	$(PY) -m nmr_formation.cli run config/v_formation_paper.yaml --clock lockstep --feedback state \
		--out $(OUT)/paper_lockstep_state
	$(PY) -m nmr_formation.cli run config/v_formation_paper.yaml --clock lockstep --feedback output \
		--out $(OUT)/paper_lockstep_output
	$(PY) -m nmr_formation.cli analyze $(OUT)/paper_lockstep_output/v_formation_paper \
		--compare $(OUT)/paper_lockstep_state/v_formation_paper --out $(OUT)/paper_lockstep_compare
	$(PY) -m nmr_formation.cli run $(DEMO) --feedback state --out $(OUT)/v_formation_state
	$(PY) -m nmr_formation.cli run $(DEMO) --feedback output --out $(OUT)/v_formation_output
	$(PY) -m nmr_formation.cli analyze $(OUT)/v_formation_output/v_formation \
		--compare $(OUT)/v_formation_state/v_formation --out $(OUT)/v_formation_compare

test: install
	$(PY) -m pytest -q -p no:cacheprovider

bench: install
	$(PY) bench/bench_core.py
	$(PY) bench/bench_executor.py
	$(PY) bench/bench_stack.py --feedback both --duration 8
	$(PY) bench/bench_timing.py out/bench_stack/state/v_formation out/bench_stack/output/v_formation
	$(PY) bench/bench_analysis.py
	$(PY) bench/bench_replay_loop.py --rate 50 --seconds 30
	$(PY) bench/profile_controller.py --feedback output --top 15
	$(PY) bench/bench_agreement.py --scenario config/v_formation.yaml
	$(PY) bench/bench_agreement.py --scenario config/v_formation_paper.yaml
	$(PY) bench/bench_lockstep.py

clean:
	rm -rf $(OUT) build *.egg-info .pytest_cache
