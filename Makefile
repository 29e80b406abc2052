# `make demo` and `make test` do all set-up on a fresh machine (see scripts/setup.sh).
export MUJOCO_GL ?= egl
export LP_NUM_THREADS ?= 0
PY := .venv/bin/python

.PHONY: setup demo test lint
setup: .venv/.setup-done
.venv/.setup-done: pyproject.toml scripts/setup.sh
	bash scripts/setup.sh
	touch $@

demo: setup
	.venv/bin/guidedvla-workbench --demo

test: setup
	$(PY) -m pytest -q -x -n 2 --dist loadfile --durations=15

lint: setup
	.venv/bin/ruff check .
