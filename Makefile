# moonshine: every target works on a fresh clone with only Python 3.11 present.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install test test-all earth-year figures bench bench-scale fuzz faults lint clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest -q

test-all: $(STAMP)
	$(BIN)/python -m pytest -q -m ""

# One BLAS thread: OpenBLAS's spinning threads slow a loaded 2-core machine several-fold.
earth-year: $(STAMP)
	OPENBLAS_NUM_THREADS=1 $(BIN)/moonshine run configs/earth-year.yaml

FIG5 := earth-night earth-week earth-month earth-year

figures: $(STAMP)
	for c in $(FIG5) earth-year-rgb; do OPENBLAS_NUM_THREADS=1 $(BIN)/moonshine run configs/$$c.yaml --quiet || exit 1; done
	$(BIN)/moonshine table $(addprefix results/,$(FIG5) earth-year-rgb) | tee results/fig5-table.md

bench: $(STAMP)
	OPENBLAS_NUM_THREADS=1 $(BIN)/python bench/run.py

faults: $(STAMP)
	$(BIN)/python -m pytest -q -s -m slow tests/test_faults.py

bench-scale: $(STAMP)
	OPENBLAS_NUM_THREADS=1 $(BIN)/python bench/bench_scale.py

fuzz: $(STAMP)
	MOONSHINE_FUZZ_CASES=3000 $(BIN)/python -m pytest -q tests/test_fuzz.py tests/test_fuzz_files.py

lint: $(STAMP)
	$(BIN)/ruff check moonshine tests bench

clean:
	rm -rf .cache results
