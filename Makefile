# Two commands on a fresh machine:  `make demo` (the main job on the bundled samples) and `make test`.
VENV ?= .venv
PY := $(VENV)/bin/python

.PHONY: venv demo test benchmark clean

venv: $(VENV)/.installed

# pip takes torch 2.14.1 / torchvision 0.29.1 from the local wheel store where one is configured (see README).
$(VENV)/.installed: pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install -q -e '.[dev]'
	touch $@

demo: venv
	$(VENV)/bin/tooltipnet demo --out out/demo

test: venv
	$(PY) -m pytest -q -p no:cacheprovider

clean:
	rm -rf out runs
