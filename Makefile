# The two commands a new user runs: `make demo` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-fast test-socketcan vcan-shell bench-plant bench-loop bench-codec bench-record bench-realtime bench-soak bench-sweep clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/hil demo --out out/demo

# Fast tier (ruff, mypy, pytest on python-can's virtual bus), then the SocketCAN tier on real vcan
# (natively where the kernel has vcan, otherwise in a QEMU microVM; see tools/vcan/README.md).
test: $(STAMP)
	bash tools/vcan/install.sh
	$(BIN)/ruff check hil plant_emulator tests benchmarks tools
	$(BIN)/mypy hil plant_emulator
	$(BIN)/pytest -q
	bash tools/vcan/run-tier.sh

test-fast: $(STAMP)
	$(BIN)/ruff check hil plant_emulator tests benchmarks tools
	$(BIN)/mypy hil plant_emulator
	$(BIN)/pytest -q

test-socketcan: $(STAMP)
	bash tools/vcan/install.sh
	bash tools/vcan/run-tier.sh

# Any command where vcan0..vcan4 are up (natively, or in the SocketCAN tier's microVM), e.g.
#   make vcan-shell CMD='hil emulate -i socketcan -c vcan0 & hil run -i socketcan -c vcan0; wait'
# Without CMD: an interactive shell in there. tools/vcan/run.sh CMD does the same.
vcan-shell: $(STAMP)
	bash tools/vcan/install.sh
	bash tools/vcan/run.sh $${CMD:+"$$CMD"}

bench-loop: $(STAMP)
	$(BIN)/python -m benchmarks.loop_bench

bench-codec: $(STAMP)
	$(BIN)/python -m benchmarks.codec_bench

bench-record: $(STAMP)
	$(BIN)/python -m benchmarks.record_bench

# BENCH_ARGS, e.g. make bench-realtime BENCH_ARGS="--load --levers"
bench-realtime: $(STAMP)
	$(BIN)/python -m benchmarks.realtime_bench $(BENCH_ARGS)

bench-plant: $(STAMP)
	$(BIN)/python -m benchmarks.plant_bench

# memory and per-cycle cost over a long run; BENCH_ARGS, e.g. --minutes 3 or --realtime
bench-soak: $(STAMP)
	$(BIN)/python -m benchmarks.soak_bench $(BENCH_ARGS)

# campaign throughput on Dask (1 and 2 workers), overhead per case, memory per worker
bench-sweep: $(STAMP)
	$(BIN)/python -m benchmarks.sweep_bench $(BENCH_ARGS)

clean:
	rm -rf $(VENV) out
