# Reward Dynamics Lab: `make run` sets up and starts the main job, `make test` sets up and passes the tests.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
QUERY_DB := data/queries-s2-n10000-seed0.npz

.PHONY: install run test test-pg lint format bench bench-load querydb experiments clean

$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "$(PYTHON) not found; set PYTHON=..."; exit 1; }
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

$(QUERY_DB): | $(STAMP)
	$(BIN)/rdyn build-queries --n 10000 --subqueries 2 --seed 0 --out $(QUERY_DB)

querydb: $(QUERY_DB)

run: $(STAMP) $(QUERY_DB)
	$(BIN)/python scripts/warm_numba.py
	$(BIN)/rdyn db upgrade
	$(BIN)/rdyn demo --query-db $(QUERY_DB)
	$(BIN)/rdyn serve --host 127.0.0.1 --port 8000

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/python scripts/warm_numba.py
	$(BIN)/python -m pytest

bench: $(STAMP) $(QUERY_DB)
	$(BIN)/python scripts/bench_core.py
	@if [ -f scripts/bench_server.py ]; then $(BIN)/python scripts/bench_server.py; fi
	$(BIN)/python scripts/bench_learning_job.py
	$(BIN)/python scripts/bench_planner.py --db $(QUERY_DB)

# The API tests against a throw-away PostgreSQL server on loopback (stopped afterwards).
test-pg: $(STAMP)
	@export RDYN_PG_STATE=$$(mktemp -u /tmp/rdyn-pg-make.XXXXXX.env); \
	trap 'scripts/pg_test_server.sh stop' EXIT; \
	url=$$(scripts/pg_test_server.sh start) || exit 1; \
	echo "PostgreSQL test server: $$url"; \
	RDYN_TEST_DATABASE_URL=$$url $(BIN)/python -m pytest -q tests/web

# Many simulated participants at a human pace against a real uvicorn server (not a test).
# Options: make bench-load BENCH_ARGS="--participants 20 --database-url postgresql+psycopg://..."
bench-load: $(STAMP) $(QUERY_DB)
	$(BIN)/python scripts/bench_load.py $(BENCH_ARGS)

clean:
	rm -rf $(VENV) results .pytest_cache .hypothesis
