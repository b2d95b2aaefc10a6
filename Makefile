# Intus: `make run` opens the workbench on the demo study, `make test` runs the test suite.
# Both do all set-up first (system libraries, .venv, torch, the project): scripts/bootstrap.sh.
VENV ?= .venv
PY := $(VENV)/bin/python
PYTEST_ARGS ?=

.PHONY: run test bootstrap demo bench package clean

bootstrap:
	@bash scripts/bootstrap.sh

run: bootstrap
	@bash scripts/run.sh

test: bootstrap
	@bash scripts/test.sh $(PYTEST_ARGS)

demo: bootstrap
	$(VENV)/bin/intus demo --out demo

bench: bootstrap
	@for b in benchmarks/[!_]*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

# the desktop application (PyInstaller one-folder build, .tar.gz and .deb, smoke-tested): packaging/build.sh
package: bootstrap
	@bash packaging/build.sh

clean:
	rm -rf $(VENV) .pytest_cache
