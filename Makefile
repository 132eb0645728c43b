# Two entry points for a fresh machine: `make demo` and `make test` (see README).
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin

.PHONY: venv demo test lint bench clean readme-images

$(BIN)/.installed: requirements.txt
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -r requirements.txt
	touch $@

venv: $(BIN)/.installed

demo: venv
	$(BIN)/python -m tools.render animation --out out/demo

readme-images: venv  # docs/images/sunset.png and demo_sheet.png rendered again (~6-8 min here)
	$(BIN)/python -m tools.readme_images

test: venv
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q tests

bench: venv
	$(BIN)/python benchmarks/bench_first_pass.py

clean:
	rm -rf $(VENV) out dist
