# The two entry points of the setup contract: `make demo` and `make test`.
# Both create .venv from scratch when it is missing and install the project into it.
PYTHON ?= python3.11
VENV := .venv
STAMP := $(VENV)/.installed
export MUJOCO_GL ?= egl
export HF_HUB_OFFLINE := 1
export TOKENIZERS_PARALLELISM := false

.PHONY: demo test install clean

$(STAMP): pyproject.toml
	test -x $(VENV)/bin/python || $(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install --quiet --upgrade pip
	$(VENV)/bin/pip install --quiet -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/foam demo

test: $(STAMP)
	$(VENV)/bin/python -m pytest -n 2 --timeout 900 -q

clean:
	rm -rf $(VENV) build *.egg-info src/*.egg-info
