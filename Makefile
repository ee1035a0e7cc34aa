# kinesoft developer entry points. Everything runs inside .venv, which `install` creates on demand.
#
#   make demo    mesh the hand, simulate a short trajectory, write a small dataset and a figure
#   make test    ruff check + pytest (what CI runs, via .ci/run)
#   make bench   simulator benchmark (one JSON object on stdout)

SHELL := /bin/bash
VENV ?= .venv
PY := $(VENV)/bin/python

.PHONY: help install demo test lint format bench clean

help:
	@echo "make demo | make test | make bench | make lint | make format | make install | make clean"

install:
	@VENV=$(VENV) bash scripts/bootstrap.sh

demo: install
	$(VENV)/bin/kinesoft demo

test: install
	$(VENV)/bin/ruff check src tests
	$(PY) -m pytest -q

lint: install
	$(VENV)/bin/ruff check src tests

format: install
	$(VENV)/bin/ruff check --fix src tests

bench: install
	$(VENV)/bin/kinesoft bench sim

clean:
	rm -rf runs/demo .pytest_cache .ruff_cache
