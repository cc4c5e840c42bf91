# The two commands a new user runs: `make demo` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench-plant bench-loop bench-codec clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/hil demo --out out/demo

test: $(STAMP)
	$(BIN)/ruff check hil plant_emulator tests benchmarks
	$(BIN)/pytest -q

bench-loop: $(STAMP)
	$(BIN)/python -m benchmarks.loop_bench

bench-codec: $(STAMP)
	$(BIN)/python -m benchmarks.codec_bench

bench-plant: $(STAMP)
	$(BIN)/python -m benchmarks.plant_bench

clean:
	rm -rf $(VENV) out
