# The README's two commands: `make demo` and `make test`. Both build .venv from nothing.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test venv venv-osl bench clean schemas

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test]'
	$(BIN)/python -m services.common.jit
	touch $(STAMP)

venv: $(STAMP)

# The Open Source Leg's environment beside the main one (opensourceleg 3.5 needs numpy < 2): the
# `osl` and `osl-test` lists of pyproject.toml, and this package without its main dependencies.
OSL_VENV := .venv-osl
OSL_STAMP := $(OSL_VENV)/.installed

$(OSL_STAMP): pyproject.toml
	test -x $(OSL_VENV)/bin/python || $(PY) -m venv $(OSL_VENV)
	$(OSL_VENV)/bin/python -c "import tomllib; d = tomllib.load(open('pyproject.toml', 'rb'))['project']['optional-dependencies']; print('\n'.join(d['osl'] + d['osl-test']))" > $(OSL_VENV)/requirements.txt
	$(OSL_VENV)/bin/python -m pip install -q -r $(OSL_VENV)/requirements.txt
	$(OSL_VENV)/bin/python -m pip install -q --no-deps -e .
	touch $(OSL_STAMP)

venv-osl: $(OSL_STAMP)

demo: $(STAMP)
	$(BIN)/swingsafe up

test: $(STAMP) $(OSL_STAMP)
	$(BIN)/python -m pytest -q -p no:cacheprovider tests

bench: $(STAMP)
	$(BIN)/swingsafe bench --json

schemas: $(STAMP)
	$(BIN)/python -m schemas.export

clean:
	rm -rf $(VENV) $(OSL_VENV) build *.egg-info
