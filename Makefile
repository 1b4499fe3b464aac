# The two commands of the README, plus helpers.
SHELL := /bin/bash
PY := .venv/bin/python
EXTRAS := dev,torch,real,ray,viz

.PHONY: demo test test-all test-shuffled fmt setup

setup:
	bash scripts/setup.sh $(EXTRAS)

## Main job end to end on the embedded defaults (no API key, no GPU, no download).
demo:
	bash scripts/setup.sh
	.venv/bin/labelkit build configs/demo.toml --out out/demo
	.venv/bin/labelkit show out/demo/benchmark --out out/demo/sample.png

## Lint, format check, then the test suite (slow and Ray tests excluded; `make test-all` runs them).
test: setup
	.venv/bin/ruff check .
	.venv/bin/ruff format --check .
	.venv/bin/pytest -m "not slow and not ray"

test-all: setup
	.venv/bin/pytest

## The fast tier in a shuffled order (modules and the tests in each; SEED=N picks another).
SEED ?= 20261222
test-shuffled: setup
	.venv/bin/pytest -m "not slow and not ray" --shuffle-seed $(SEED)

fmt:
	.venv/bin/ruff format .
	.venv/bin/ruff check --fix .
