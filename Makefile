# `make fly` and `make test` each work on a fresh machine on their own.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: fly test test-fast lint clean bpy-env install-check render

$(PY):
	$(PYTHON) -m venv $(VENV)

$(STAMP): $(PY) pyproject.toml
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev,video]'
	touch $(STAMP)

fly: $(STAMP)
	$(VENV)/bin/p2a fly --out runs/default

# Test files run on TEST_JOBS worker processes (pytest-xdist), a file's tests on one worker so
# its compiled fixtures are shared; most of a test's time is a single-threaded compile, so two
# workers on two cores take about half the time of one. TEST_JOBS=0 runs in this process.
TEST_JOBS ?= 2
XDIST := $(if $(filter 0,$(TEST_JOBS)),-p no:xdist,-n $(TEST_JOBS) --dist loadfile)

test: $(STAMP)
	$(PY) -m pytest $(XDIST)

# The edit-test loop: every module's unit tests, without the end-to-end runs and the longest
# compiles (tests/conftest.py's SLOW).
test-fast: $(STAMP)
	$(PY) -m pytest $(XDIST) -m "not slow"

lint: $(STAMP)
	$(VENV)/bin/ruff check p2a_jax tests experiments
	$(VENV)/bin/ruff format --check p2a_jax tests experiments

# A user's install: a fresh environment, `pip install .` (not editable), then the main commands and
# the README's Python example from an empty folder, far from the checkout.
CHECK := $(or $(TMPDIR),/tmp)/p2a-install-check
install-check:
	rm -rf $(CHECK) && mkdir -p $(CHECK)/empty
	$(PYTHON) -m venv $(CHECK)/venv
	$(CHECK)/venv/bin/python -m pip install --quiet . && rm -rf build
	$(PY) -c "import re,sys; print(re.search(r'\x60\x60\x60python\n(.*?)\x60\x60\x60', open('README.md').read(), re.S).group(1))" > $(CHECK)/example.py
	cd $(CHECK)/empty && ../venv/bin/p2a fly map3 --out fly
	cd $(CHECK)/empty && ../venv/bin/p2a track course-helix --out track
	cd $(CHECK)/empty && ../venv/bin/python ../example.py
	@echo "install-check: a non-editable install runs p2a fly map3, p2a track course-helix and the README example"

clean:
	rm -rf $(VENV) runs results .pytest_cache

# Blender's bpy pins numpy < 2, so it gets an environment of its own; tests use it when present.
bpy-env: .venv-bpy/bin/python
.venv-bpy/bin/python:
	$(PYTHON) -m venv .venv-bpy
	.venv-bpy/bin/python -m pip install --quiet bpy

# A still of the default flight, rendered with Blender's bpy (Workbench, 1280 x 720): the scene of
# runs/default is written first when it has none.
render: .venv-bpy/bin/python runs/default/scene_blender.py
	cd runs/default && ../../.venv-bpy/bin/python scene_blender.py --render blender.png
	@echo "render: runs/default/blender.png"

runs/default/scene_blender.py: $(STAMP)
	$(VENV)/bin/p2a fly --blender --out runs/default
