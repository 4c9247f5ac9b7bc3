# Every target creates .venv on first use and installs the project into it.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test test-vcan lint bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

run: $(STAMP)  ## the main job on the embedded default
	$(BIN)/tiva-hil run

test: lint  ## the whole test suite (as CI runs it)
	$(BIN)/python -m pytest -n 2 -q --ignore=tests/system --deselect tests/integration/test_via_serial.py
	# the serial chain runs in real time (speed 5), its BIS compared with a lockstep session to
	# 0.5: alone, so that other tests' load cannot shift its commands in simulated time
	$(BIN)/python -m pytest -q tests/integration/test_via_serial.py
	# real SocketCAN vcan0 in the QEMU micro-VM: alone too, and its summary line names the kernel
	$(BIN)/python -m pytest -q -m system tests/system

test-vcan: $(STAMP)  ## the SocketCAN system tests in the QEMU micro-VM (apt-get install qemu-system-x86 busybox-static cpio can-utils)
	$(BIN)/python -m pytest tests/system -q -m system

lint: $(STAMP)  ## ruff, mypy and the import contracts of the layers
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy protocols bridge patient_emulator controllers tiva_hil
	$(BIN)/lint-imports --no-logo

bench: $(STAMP)
	for f in bench/bench_*.py; do $(BIN)/python $$f || exit 1; done

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .mypy_cache
