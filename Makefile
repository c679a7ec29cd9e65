# legfarm: `make demo` and `make test` set everything up from nothing (a .venv in this folder).
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: help demo demo-hexapod test soak lint bench bench-smoke experiments experiments-quick clean

EXPERIMENTS := termination representation queue rates bias speedup cmaes-evaluations cmaes-time gp-time

help:  ## list the targets
	@grep -E '^[a-z]+:.*## ' $(MAKEFILE_LIST) | sed 's/:.*## /\t/'

TWINS := $(wildcard farm/*.pyx record/*.pyx)  # the compiled twins (setup.py): a changed one is built again

# pip's own chatter goes to .venv/install.log; it is shown only if the install fails
$(STAMP): pyproject.toml setup.py $(TWINS)
	@echo "setting up $(VENV) (pip's output: $(VENV)/install.log)"
	@$(PYTHON) -m venv $(VENV)
	@$(BIN)/pip install --quiet --disable-pip-version-check --upgrade pip > $(VENV)/install.log 2>&1 \
		|| (cat $(VENV)/install.log; exit 1)
	@$(BIN)/pip install --quiet --disable-pip-version-check -e '.[dev]' >> $(VENV)/install.log 2>&1 \
		|| (cat $(VENV)/install.log; exit 1)
	@touch $(STAMP)

demo: $(STAMP)  ## a short real run on this machine
	$(BIN)/farm coordinator --config configs/demo.toml --local-workers 2

demo-hexapod: $(STAMP)  ## evolve a walk for the six-legged robot, about 5 minutes (docs/tasks.md)
	$(BIN)/farm coordinator --config configs/hexapod.toml --local-workers 2

test: $(STAMP)  ## the test suite (soak tests excluded), on two processes
	$(BIN)/python -m pytest -q -n 2

soak: $(STAMP)  ## the long soak tests only
	$(BIN)/python -m pytest -q -m soak

lint: $(STAMP)  ## ruff, mypy and the import rules (import-linter; docs/architecture.md)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy
	$(BIN)/lint-imports

bench: $(STAMP)  ## the benchmarks (prints tables; see docs/benchmarks.md)
	$(BIN)/python benchmarks/sim.py
	$(BIN)/python benchmarks/twins.py
	$(BIN)/python benchmarks/engines.py
	$(BIN)/python benchmarks/demo.py
	$(BIN)/python benchmarks/suite.py
	$(BIN)/python benchmarks/record.py
	$(BIN)/python benchmarks/engine.py
	$(BIN)/python benchmarks/throughput.py
	$(BIN)/python benchmarks/tailshare.py
	$(BIN)/python benchmarks/turn.py
	$(BIN)/python benchmarks/auth.py
	$(BIN)/python benchmarks/checkpoint.py
	$(BIN)/python benchmarks/islands.py
	$(BIN)/python benchmarks/termination.py --seeds 5 --seconds 480 --save runs/termination.json
	$(BIN)/python benchmarks/gp.py --evaluations 24000 --seeds 5 --save runs/gp24k.json

bench-smoke: $(STAMP)  ## every benchmark once, small (CI: they must keep running)
	$(BIN)/python benchmarks/sim.py --repeats 1 --genomes 20
	$(BIN)/python benchmarks/twins.py --rounds 1 --evaluations 4
	$(BIN)/python benchmarks/engines.py --seconds 4 --rate-seconds 1
	$(BIN)/python benchmarks/demo.py --seconds 8 --rate-seconds 2
	$(BIN)/python benchmarks/suite.py --top 3 -- tests/test_codec.py tests/test_config.py
	$(BIN)/python benchmarks/record.py --seconds 4
	$(BIN)/python benchmarks/engine.py --tournaments 500
	$(BIN)/python benchmarks/engine.py --populations 600,2000 --tournaments 300 --rounds 1
	$(BIN)/python benchmarks/throughput.py --quick
	$(BIN)/python benchmarks/capacity_by_build.py HEAD --evaluations 2000
	$(BIN)/python benchmarks/auth.py --quick
	$(BIN)/python benchmarks/checkpoint.py --evaluations 300 --every 0.5
	$(BIN)/python benchmarks/islands.py --quick
	$(BIN)/python benchmarks/gp.py --evaluations 300 --seeds 1 --variants pop100+self+growth,cmaes
	$(BIN)/python benchmarks/checks.py
	$(BIN)/python benchmarks/tailshare.py --rounds 1 --generations 3 --demo-seconds 4 --turn-generations 20
	$(BIN)/python benchmarks/turn.py --seconds 3
	$(BIN)/python benchmarks/sim.py --hexapod --repeats 1
	$(BIN)/python benchmarks/walk.py --gp --evaluations 20 --seeds 1 --jobs 1 --tripod --generations 1
	$(BIN)/python benchmarks/termination.py --config configs/smoke.toml --seeds 1 --seconds 3 --rules off,every-15th,adaptive,bound
	rm -rf runs/ci-quick-sweep && $(BIN)/farm sweep configs/experiments/termination.toml --quick -o runs/ci-quick-sweep
	test -s runs/ci-quick-sweep/summary.md && test -s runs/ci-quick-sweep/best_vs_evaluations.png

experiments: $(STAMP)  ## the paper's experiments, one sweep each (about 2 hours on 2 cores; docs/experiments.md)
	for e in $(EXPERIMENTS); do $(BIN)/farm sweep configs/experiments/$$e.toml -o runs/exp-$$e || exit 1; done

experiments-quick: $(STAMP)  ## every experiment in its short form (a check that each runs end to end)
	for e in $(EXPERIMENTS); do $(BIN)/farm sweep configs/experiments/$$e.toml --quick -o runs/quick-$$e || exit 1; done

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache build
	rm -f $(TWINS:.pyx=.c) $(wildcard farm/*.so record/*.so)
