# volpipe quick start:  make demo   (set up + run the pipeline on the synthetic phantom)
#                       make test   (set up + lint + dry-run + the test suite, end-to-end run included)
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
CORES  ?= 2
# make test's pytest-xdist worker processes
WORKERS ?= 2

.PHONY: demo test lint dry-run report clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/volpipe run --cores $(CORES)
	@echo "Rendered animations:"; ls -1 results/*/animation/*.gif

lint: $(STAMP)
	$(BIN)/ruff check src tests benchmarks workflow/scripts
	$(BIN)/snakemake --lint --cores 1

dry-run: $(STAMP)
	$(BIN)/volpipe run --dry-run --cores 1

test: lint dry-run
	$(BIN)/python -m pytest -n $(WORKERS) --dist loadgroup

report: $(STAMP)
	$(BIN)/volpipe report

clean:
	rm -rf results .snakemake
