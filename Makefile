# The two commands a newcomer needs: `make demo` and `make test`. Both bootstrap .venv from requirements.txt.
PYTHON ?= python3
VENV := .venv
STAMP := $(VENV)/.installed

.PHONY: demo test model bench clean

$(STAMP): requirements.txt pyproject.toml scripts/bootstrap.sh
	bash scripts/bootstrap.sh $(PYTHON) $(VENV)
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/binseg demo --out out/demo

test: $(STAMP)
	$(VENV)/bin/python -m pytest

model: $(STAMP)
	bash scripts/make_model.sh

bench: $(STAMP)
	for b in benchmarks/*.py; do $(VENV)/bin/python $$b || exit 1; done

clean:
	rm -rf $(VENV) out
