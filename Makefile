# nmr_formation: every target creates or refreshes the local virtual environment first.
#   make demo   - the paper's V in lockstep simulation time and the fleet's V in wall time, state and
#                 output feedback: recordings, summaries, reports, in a fresh $(OUT)/demo[-N] each time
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

# Each `make demo` writes into a fresh directory, $(OUT)/demo, or $(OUT)/demo-2, -3, ... when that holds an
# earlier demo (claimed atomically by nmr_formation.outdir, printed first): no demo output is ever replaced.
DEMO := config/v_formation.yaml
demo: install
	@set -e; D=$$($(PY) -m nmr_formation.outdir new $(OUT)/demo); echo "make demo: writing to $$D"; set -x; \
	$(PY) -m nmr_formation.cli sim config/v_formation_paper.yaml --feedback state --out $$D/sim_paper_state; \
	$(PY) -m nmr_formation.cli sim config/v_formation_paper.yaml --feedback output --out $$D/sim_paper_output; \
	$(PY) -m nmr_formation.cli run config/v_formation_paper.yaml --clock lockstep --feedback state \
		--out $$D/paper_lockstep_state; \
	$(PY) -m nmr_formation.cli run config/v_formation_paper.yaml --clock lockstep --feedback output \
		--out $$D/paper_lockstep_output; \
	$(PY) -m nmr_formation.cli analyze $$D/paper_lockstep_output/v_formation_paper \
		--compare $$D/paper_lockstep_state/v_formation_paper --out $$D/paper_lockstep_compare; \
	$(PY) -m nmr_formation.cli run $(DEMO) --feedback state --out $$D/v_formation_state; \
	$(PY) -m nmr_formation.cli run $(DEMO) --feedback output --out $$D/v_formation_output; \
	$(PY) -m nmr_formation.cli analyze $$D/v_formation_output/v_formation \
		--compare $$D/v_formation_state/v_formation --out $$D/v_formation_compare; \
	set +x; echo "make demo: results in $$D"

test: install
	$(PY) -m pytest -q -p no:cacheprovider

bench: install
	$(PY) bench/bench_core.py
	$(PY) bench/bench_fleet_sim.py
	$(PY) bench/bench_executor.py
	@set -e; B=$$($(PY) -m nmr_formation.outdir new $(OUT)/bench_stack); set -x; \
	$(PY) bench/bench_stack.py --feedback both --duration 8 --out $$B; \
	$(PY) bench/bench_timing.py $$B/state/v_formation $$B/output/v_formation
	$(PY) bench/bench_analysis.py
	$(PY) bench/bench_bag_read.py
	$(PY) bench/bench_replay_loop.py --rate 50 --seconds 30
	$(PY) bench/profile_controller.py --feedback output --top 15
	$(PY) bench/bench_agreement.py --scenario config/v_formation.yaml
	$(PY) bench/bench_agreement.py --scenario config/v_formation_paper.yaml
	$(PY) bench/bench_lockstep.py
	$(PY) bench/bench_scale.py
	$(PY) bench/bench_tls.py
	$(PY) bench/bench_hosts.py --hosts 3 10

clean:
	rm -rf $(OUT) build *.egg-info .pytest_cache
