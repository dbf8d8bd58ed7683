# The README's two commands, `make test` and `make demo`, bootstrap .venv from nothing.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: test demo lint audit bench lock clean image image-test

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -c constraints.txt -e ".[dev]"
	touch $(STAMP)

# Two passes: the tests that do not depend on the wall clock on two processes (pytest-xdist,
# a test file to a process: its module fixtures are made once; files with a test marked slow
# first, tests/conftest.py), then those marked serial
# (real-time cells, deadlines, latency, loopback sockets) on their own, so that no other
# test's load runs beside them. Both share the session's calibrations (CELL_TEST_SHARED);
# both run to the end, and the target fails if either failed. `pytest -q` runs them all in
# one process.
test: $(STAMP)
	@shared=$$(mktemp -d) && trap 'rm -rf "$$shared"' EXIT && rc=0 && \
	CELL_TEST_SHARED=$$shared $(BIN)/python -m pytest -q -m "not serial" -n 2 --dist loadfile --no-loadscope-reorder || rc=1; \
	CELL_TEST_SHARED=$$shared $(BIN)/python -m pytest -q -m serial || rc=1; \
	exit $$rc

demo: $(STAMP)
	$(BIN)/cell demo

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy
	$(BIN)/hadolint Dockerfile

# The service image, built offline from a debootstrap base and a host wheelhouse (root; the
# first run installs docker.io and debootstrap and takes minutes, later runs reuse both).
image:
	PYTHON=$(PYTHON) docker/build-image.sh

# Run the image: /health, the non-root user, a calibration across a restart, cell demo.
image-test:
	docker/image-test.sh

# pip-audit of the installed dependencies: exit 1 on a known vulnerability, 3 when its
# database cannot be reached (AUDIT_FLAGS=--allow-unreachable: say so and pass; CI does).
audit: $(STAMP)
	$(BIN)/python .ci/audit.py $(AUDIT_FLAGS)

bench: $(STAMP)
	$(BIN)/cell bench all

# Re-pin every dependency after editing pyproject.toml (--all: setuptools is pinned too,
# since tests/test_packaging.py builds the wheel with it offline).
lock: $(STAMP)
	$(BIN)/python -m pip freeze --all --exclude-editable | grep -v -e '^cell-controller' -e '^pip==' > constraints.txt.new
	{ echo '# Pinned versions for a reproducible install: pip install -c constraints.txt -e ".[dev]".'; \
	  echo '# Regenerate with `make lock` after changing dependencies in pyproject.toml.'; \
	  cat constraints.txt.new; } > constraints.txt && rm constraints.txt.new

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache
