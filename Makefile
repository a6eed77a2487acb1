# make demo  — reconstruct a bundled SPlisHSPlasH frame into out/ (VDB, mesh, PNG)
# make test  — the default test run (slow checks: make test-slow)
# make lint  — ruff, mypy and the import contracts (CI runs it before make test)
PY := .venv/bin/python
STAMP := .venv/.installed

.PHONY: warmup demo test test-slow lint format bench bench-compare report report-quick env clean

$(STAMP): pyproject.toml scripts/setup_env.sh
	bash scripts/setup_env.sh

env: $(STAMP)

# compile the numba kernels into their on-disk cache (the set-up does it; rerun after editing a kernel)
warmup: $(STAMP)
	.venv/bin/o3d-fluidsurf warmup

demo: $(STAMP)
	$(PY) -m pipelines.examples.demo --out out

test: $(STAMP)
	$(PY) -m pytest -q

# ruff (check and format), mypy on the package, import-linter's layer contracts
lint: $(STAMP)
	.venv/bin/ruff check o3d_fluidsurf tests pipelines training
	.venv/bin/ruff format --check o3d_fluidsurf tests pipelines training
	.venv/bin/mypy
	.venv/bin/lint-imports

format: $(STAMP)
	.venv/bin/ruff check --fix o3d_fluidsurf tests pipelines training
	.venv/bin/ruff format o3d_fluidsurf tests pipelines training

test-slow: $(STAMP)
	$(PY) -m pytest -q -m slow

bench: $(STAMP)
	$(PY) -m pipelines.benchmarks.bench_stages

# ours against splashsurf at 100 K … 3 M particles, then docs/performance.md (about 30 min)
bench-compare: $(STAMP)
	$(PY) -m pipelines.benchmarks.benchmark --particles 100000 300000 1000000 3000000 --repeat 2 --threads 2 --json docs/performance/benchmark.json
	$(PY) -m pipelines.benchmarks.benchmark --write-doc docs/performance/benchmark.json

# the evaluation against the baselines → docs/results.md (full: paper resolution)
report: $(STAMP)
	$(PY) -m pipelines.evaluation.report --size full

report-quick: $(STAMP)
	$(PY) -m pipelines.evaluation.report --size quick

clean:
	rm -rf out .pytest_cache
