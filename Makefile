# `make demo`: set up and serve the demo store.  `make test`: set up and run every test.
# `make test-fast`: every test but the browser and SeaweedFS ones.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-fast bench lint clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/pip install -q -e '.[dev,train]'
	touch $(STAMP)

/usr/bin/chromium:
	apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium

data: | $(STAMP)
	$(BIN)/conedata demo --out data --count 300 --seed 0

demo: $(STAMP) data
	$(BIN)/conedata serve --store data --no-auth --host 127.0.0.1 --port 5000

test: $(STAMP) /usr/bin/chromium
	$(BIN)/ruff check .
	$(BIN)/mypy
	$(BIN)/pytest -q

# A quick loop for contributors: no Chromium, no SeaweedFS. CI runs `make test`.
test-fast: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/pytest -q -m "not browser and not s3real"

bench: $(STAMP)
	@for f in bench/bench_*.py; do echo "== $$f"; $(BIN)/python $$f || exit 1; done

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy

clean:
	rm -rf $(VENV) data .pytest_cache
