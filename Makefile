# Two commands on a fresh machine:  make demo  (set up + run the main job)  and  make test.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: venv demo test bench clean

venv: $(STAMP)

$(STAMP): requirements.txt setup.py setup.cfg
	python3 -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check -r requirements.txt
	$(PY) -m pip install -q --disable-pip-version-check --no-deps -e .
	touch $(STAMP)

demo: venv
	mkdir -p out
	$(VENV)/bin/pointdifformer replay --out out/demo --overwrite

test: venv
	$(PY) -m pytest -q test

bench: venv
	$(VENV)/bin/pointdifformer bench

clean:
	rm -rf $(VENV) build *.egg-info out
