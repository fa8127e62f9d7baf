# The two set-up commands of the README: `make demo` and `make test`.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: install demo test lint weights

$(BIN)/reflectdepth: pyproject.toml
	bash scripts/install.sh "$(VENV)"

install: $(BIN)/reflectdepth

demo: install
	$(BIN)/reflectdepth demo --out demo_out

test: install
	$(BIN)/python -m pytest -q

lint: install
	$(BIN)/ruff check src tests benchmarks research

# Train the shipped default model on synthetic data (about 1.5 h on two CPU cores).
weights: install
	bash scripts/train_default.sh
