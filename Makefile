# make demo  — reconstruct a bundled SPlisHSPlasH frame into out/ (VDB, mesh, PNG)
# make test  — the default test run (slow checks: make test-slow)
PY := .venv/bin/python
STAMP := .venv/.installed

.PHONY: demo test test-slow bench env clean

$(STAMP): pyproject.toml scripts/setup_env.sh
	bash scripts/setup_env.sh

env: $(STAMP)

demo: $(STAMP)
	$(PY) pipelines/demo.py --out out

test: $(STAMP)
	$(PY) -m pytest -q

test-slow: $(STAMP)
	$(PY) -m pytest -q -m slow

bench: $(STAMP)
	$(PY) pipelines/bench_stages.py

clean:
	rm -rf out .pytest_cache
