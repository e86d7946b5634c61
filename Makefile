# Set-up on a fresh machine is these two targets: each creates .venv and installs what it needs.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: test check test-arduplane demo lint bench clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test,gcs]'
	touch $(STAMP)

# Three passes: what runs without a process or a socket (the lockstep simulations are most of
# it: deterministic, CPU only) on every core; the real-process tests of one vehicle or one
# session, mostly waiting on sockets and timers, on every core too; then the teams of real
# processes flying at 10x (marked exclusive) and the ArduPlane tier one at a time, since their
# timing wants the cores to themselves. All three run whatever the others give.
test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy
	$(BIN)/python -m pytest -q -n $(JOBS) --dist worksteal -m "not integration and not arduplane"; a=$$?; \
	$(BIN)/python -m pytest -q -n $(JOBS) --dist worksteal -m "integration and not exclusive and not arduplane"; b=$$?; \
	$(BIN)/python -m pytest -q -m "exclusive or arduplane"; c=$$?; \
	test $$a -eq 0 -a $$b -eq 0 -a $$c -eq 0
JOBS ?= 2

# The edit-test loop, well under a minute: ruff, mypy and the unit tier (no process, no socket,
# no whole-mission simulation): the law, the agent, the mission file, the protocol, the layering.
UNIT := tests/test_layering.py tests/test_errors.py tests/onboard/law tests/onboard/agent tests/onboard/test_onboard_mission.py \
	tests/protocol tests/onboard/adapters/test_peers_unit.py tests/onboard/adapters/test_onboard_telemetry.py tests/gcs/test_gcs_swarmclock.py \
	tests/sitl/test_sitl_model.py tests/sitl/test_sitl_report_schema.py
check: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy
	$(BIN)/python -m pytest -q -m "not integration and not arduplane" $(UNIT)

# The mission on real ArduPlane SITL (VLSWARM_ARDUPLANE names the binary; .ci/run sets it).
test-arduplane: $(STAMP)
	$(BIN)/python -m pytest -q tests/arduplane

demo: $(STAMP)
	$(BIN)/vl-sitl demo --out runs/demo

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy

bench: $(STAMP)
	for b in bench/*.py; do $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(VENV) runs .pytest_cache
