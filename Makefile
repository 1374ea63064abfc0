# bayesrl — the whole set-up is `make demo` or `make test`; both install on first use.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# CPU torch for installs here: a plain torch requirement pulls a multi-GB CUDA build.
CONSTRAINTS := constraints.txt
# PyTensor links BLAS only when told where: Debian's OpenBLAS and this flag.
PYTENSOR_BLAS := blas__ldflags=-lopenblas
PYTEST_ARGS ?= -n 2
# pip stays quiet (--quiet keeps its errors and warnings): no version or root-user notices.
export PIP_DISABLE_PIP_VERSION_CHECK := 1
export PIP_ROOT_USER_ACTION := ignore

.PHONY: install test demo lab notebooks lint bench clean

install: $(STAMP)

$(STAMP): pyproject.toml $(CONSTRAINTS) scripts/install_blas.sh scripts/precompile.py
	bash scripts/install_blas.sh
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -c $(CONSTRAINTS) -e '.[dev,distributed,baselines,lab,render]'
	$(BIN)/python scripts/write_pytensor_flags.py "$(PYTENSOR_BLAS)"
	$(BIN)/python -c "import pytensor; assert 'openblas' in pytensor.config.blas__ldflags, pytensor.config.blas__ldflags"
	# The ch. 3 and ch. 4 PyMC models' C modules into PyTensor's disk cache (~100 s once).
	$(BIN)/python scripts/precompile.py
	touch $(STAMP)

test: install
	$(BIN)/python -m pytest $(PYTEST_ARGS)

demo: install
	$(BIN)/bayesrl demo

# JupyterLab on the venv's interpreter, opened in notebooks/.
lab: install
	$(BIN)/jupyter lab --notebook-dir=notebooks

# Re-execute every notebook in place at its default settings (slow: minutes to an hour each).
notebooks: install
	@for nb in notebooks/*.ipynb; do echo "== $$nb"; \
	  env -u SMOKE_TEST $(BIN)/jupyter execute --inplace --timeout=-1 "$$nb" || exit 1; done

lint: install
	$(BIN)/ruff check src tests benchmarks scripts
	$(BIN)/ruff format --check src tests benchmarks scripts
	$(BIN)/mypy
	$(BIN)/lint-imports

bench: install
	@for f in benchmarks/bench_*.py; do echo "== $$f"; $(BIN)/python $$f || exit 1; done

clean:
	rm -rf $(VENV) build *.egg-info src/*.egg-info .pytest_cache .ruff_cache .mypy_cache
