# `make fly` and `make test` each work on a fresh machine on their own.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: fly test lint clean bpy-env

$(PY):
	$(PYTHON) -m venv $(VENV)

$(STAMP): $(PY) pyproject.toml
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev,video]'
	touch $(STAMP)

fly: $(STAMP)
	$(VENV)/bin/p2a fly --out runs/default

test: $(STAMP)
	$(PY) -m pytest

lint: $(STAMP)
	$(VENV)/bin/ruff check p2a_jax tests experiments

clean:
	rm -rf $(VENV) runs results .pytest_cache

# Blender's bpy pins numpy < 2, so it gets an environment of its own; tests use it when present.
bpy-env: .venv-bpy/bin/python
.venv-bpy/bin/python:
	$(PYTHON) -m venv .venv-bpy
	.venv-bpy/bin/python -m pip install --quiet bpy
